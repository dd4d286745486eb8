"""lpwm.viz: boxes, NMS and segmentation on hand-made inputs; the decomposition of micro DLP and
LPWM models (consistent with the model's own rendering); `lpwm viz`; the SVG charts and the
offline HTML report (`lpwm report`)."""
from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from test_eval import load_micro, make_micro_run

from lpwm.cli import main as lpwm_main
from lpwm.data.dataset import EpisodeDataset, collate
from lpwm.data.generators.balls import tiny_dataset
from lpwm.viz.decompose import (
    boxes_from_masks,
    boxes_from_scales,
    decompose,
    nms,
    save_batch_grid,
    segmentation,
    select_particles,
)
from lpwm.viz.draw import palette, tile
from lpwm.viz.report import loss_charts, write_report
from lpwm.viz.svg import line_chart, nice_ticks


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """{"lpwm": run, "dlp": run, "data": dataset} (micro models, 32x32 balls)."""
    base = tmp_path_factory.mktemp("viz")
    data = tiny_dataset(base / "data", episodes=6, frames=8, image_size=32, seed=1)
    return {"lpwm": make_micro_run(base / "lpwm"), "dlp": make_micro_run(base / "dlp", horizon=1),
            "data": data}


# ------------------------------------------------------------------------------- geometry


def test_boxes_from_scales_are_the_glimpse_footprint():
    pos = torch.tensor([[0.0, 0.0], [-0.5, 0.5]])
    scale = torch.zeros(2, 2)  # sigmoid(0) = 0.5: the glimpse spans pos ± 0.5
    boxes = boxes_from_scales(pos, scale, 32, 64)
    assert boxes.tolist() == [[8.0, 16.0, 24.0, 48.0], [0.0, 32.0, 16.0, 64.0]]


def test_boxes_from_masks():
    masks = torch.zeros(3, 10, 20)
    masks[0, 3:7, 10:15] = 0.8
    masks[1, 0, 19] = 0.5
    masks[2] = 0.05  # below the threshold: empty
    boxes, nonempty = boxes_from_masks(masks, threshold=0.1)
    assert boxes[0].tolist() == [3, 10, 7, 15] and boxes[1].tolist() == [0, 19, 1, 20]
    assert nonempty.tolist() == [True, True, False] and boxes[2].tolist() == [0, 0, 0, 0]


def test_nms_and_selection():
    boxes = torch.tensor([[0, 0, 10, 10], [1, 1, 10, 10], [20, 20, 30, 30], [0, 0, 9, 10.0]])
    scores = torch.tensor([0.5, 0.9, 0.3, 0.4])
    assert nms(boxes, scores, iou=0.2).tolist() == [1, 2]  # 1 beats the boxes it overlaps
    transp = torch.tensor([0.5, 0.9, 0.3, 0.1])  # particle 3 is off (z_t < 0.2)
    assert select_particles(transp, boxes, topk=10, iou=0.2).tolist() == [1, 2]
    assert select_particles(transp, boxes, topk=1, iou=0.2).tolist() == [1]
    assert select_particles(torch.zeros(4), boxes, topk=3, iou=0.2).numel() == 0


def test_segmentation_owner_colours():
    masks = torch.zeros(2, 1, 2, 2)
    masks[0, 0, 0, 0] = 0.9
    masks[1, 0, 1, 1] = 0.7
    bg = 1 - masks.sum(0)
    colors = palette(2)
    seg = segmentation(masks, bg, colors, bg_color=(1, 2, 3))
    assert seg[0, 0].tolist() == colors[0].tolist() and seg[1, 1].tolist() == colors[1].tolist()
    assert seg[0, 1].tolist() == [1, 2, 3]


def test_palette_is_stable_and_tile_shape():
    assert np.array_equal(palette(3), palette(7)[:3])
    img = np.zeros((8, 8, 3), np.uint8)
    grid = tile([[img, img], [img]], labels=["a", "b"], pad=2, label_width=20)
    assert grid.shape == (2 * 10 + 2, 20 + 2 * 10 + 2, 3)


# ------------------------------------------------------------------------------- decomposition


@pytest.mark.parametrize("kind", ["lpwm", "dlp"])
def test_decomposition_matches_the_model(runs, kind):
    model, cfg = load_micro(runs[kind])
    ds = EpisodeDataset(runs["data"], "train")
    x = collate([ds[0], ds[1]]).images()[:, :5, 0]  # [2, 5, 3, 32, 32]
    dec = decompose(model, x)
    L = cfg.model.particles.n_render
    assert dec.images.shape == dec.rec.shape == (10, 3, 32, 32)
    assert dec.pos.shape == (10, L, 2) and dec.masks.shape == (10, L, 1, 32, 32)
    assert dec.proposals.shape == (10, cfg.model.particles.n_particles, 2)
    # compositing: background mask + particle masks = 1; rec = bg_mask * bg + fg
    assert torch.allclose(dec.bg_mask[:, 0] + dec.masks[:, :, 0].sum(1), torch.ones(10, 32, 32), atol=1e-5)
    assert torch.allclose(dec.rec, dec.bg_mask * dec.bg + dec.fg, atol=1e-5)
    with torch.no_grad():
        out = model(x, deterministic=True)
    assert torch.allclose(dec.rec, out.rec.flatten(0, 1), atol=1e-5)


def test_save_batch_grid(runs, tmp_path):
    model, _ = load_micro(runs["lpwm"])
    ds = EpisodeDataset(runs["data"], "train")
    grid = save_batch_grid(model, collate([ds[0]]), tmp_path / "g.png", max_images=5)
    img = np.asarray(Image.open(tmp_path / "g.png"))
    assert img.shape == grid.shape
    # 9 rows of 128-pixel frames (32 x 4) with 2-pixel gaps, 5 columns after the labels
    assert img.shape[0] == 9 * 130 + 2 and img.shape[1] == 110 + 5 * 130 + 2


@pytest.mark.parametrize("kind, columns", [("lpwm", 5), ("dlp", 1)])
def test_viz_cli(runs, tmp_path, kind, columns, capsys):
    out = tmp_path / f"{kind}.png"
    rc = lpwm_main(["viz", str(runs[kind]), "--data", str(runs["data"]), "--out", str(out), "--count", "8"])
    assert rc == 0 and out.is_file()
    w = np.asarray(Image.open(out)).shape[1]
    # LPWM: the first T+1 = 5 frames of one episode; DLP: frame 0 of each test episode (1 here)
    assert w == 110 + columns * 130 + 2
    assert str(out) in capsys.readouterr().out


def test_viz_cli_errors(runs, tmp_path, capsys):
    base = ["viz", str(runs["lpwm"]), "--data", str(runs["data"])]
    assert lpwm_main(base + ["--out", str(tmp_path / "x.jpg")]) == 2
    assert ".png" in capsys.readouterr().err
    assert lpwm_main(base + ["--out", str(tmp_path / "x.png"), "--episode", "5"]) == 2
    assert "--episode 5" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        lpwm_main(["viz", str(runs["lpwm"]), "--out", "x.png"])  # no --data
    assert e.value.code == 2


# ------------------------------------------------------------------------------- svg, report


def test_nice_ticks():
    assert nice_ticks(0, 10, 5) == [0, 2.5, 5, 7.5, 10]
    assert nice_ticks(0.13, 0.91, 5) == [0.2, 0.4, 0.6, 0.8]
    assert nice_ticks(3, 3) == [3]


def test_line_chart_is_valid_svg():
    svg = line_chart([("a", [0, 1, 2], [3.0, float("nan"), 1.0]), ("b", [0], [2.0])], "t <&> x")
    root = ET.fromstring(svg)
    assert root.tag.endswith("svg")
    assert "t &lt;&amp;&gt; x" in svg and svg.count("<polyline") == 1 and svg.count("<circle") == 1
    log = line_chart([("l", [1, 2, 3], [1000.0, 10.0, 0.1])], "log", log_y=True)
    ET.fromstring(log)
    assert "1.0e+03" in log or "1000" in log
    assert "no data" in line_chart([("e", [], [])], "empty")


def _fake_run(run: Path) -> None:
    run.mkdir(parents=True)
    lines = [{"kind": "train", "step": s, "time": 0.0, "loss": 100.0 / s, "psnr": 10 + s, "lr": 1e-3,
              "warmup": False} for s in range(1, 6)]
    lines += [{"kind": "val", "step": 5, "val_loss": 30.0}, {"kind": "note", "step": 0, "message": "hello <b>"},
              {"kind": "stop", "step": 5, "reason": "time limit"}]
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n{broken\n")
    entry = {"mean": 20.0, "std": 1.0, "per_step": [21.0, 19.0], "frames": 4}
    res = {"lpwm_eval": 1, "split": "test", "clips": 2, "cond": 2, "pred": 2, "predicted_frames": 4,
           "videos": 2, "data": "d", "model": {"psnr": entry, "ssim": dict(entry, mean=0.9), "lpips": None},
           "copy_last": {"psnr": dict(entry, mean=15.0), "ssim": entry, "lpips": None}, "fvd": None,
           "notes": ["LPIPS not computed: trunk missing"]}
    (run / "eval.json").write_text(json.dumps(res))
    (run / "other.json").write_text("{}")  # not an evaluation: ignored
    Image.fromarray(np.full((8, 8, 3), 200, np.uint8)).save(run / "pic.png")
    (run / "videos").mkdir()
    import imageio.v3 as iio

    iio.imwrite(run / "videos" / "v.gif", np.zeros((3, 8, 8, 3), np.uint8), duration=100)


def test_report_is_self_contained(tmp_path):
    run = tmp_path / "run"
    _fake_run(run)
    out = write_report(run)
    assert out == run / "report.html"
    page = out.read_text()
    assert "<script" not in page.lower()
    # every src is embedded (data:) or relative; the only URL is the SVG namespace
    srcs = re.findall(r'src="([^"]*)"', page)
    assert srcs and all(s.startswith("data:") for s in srcs)
    assert set(re.findall(r"https?://[^\s\"'<>]+", page)) == {"http://www.w3.org/2000/svg"}
    assert "20.00 ± 1.00" in page and "15.00 ± 1.00" in page and "copy last frame" in page
    assert "LPIPS not computed" in page and "hello &lt;b&gt;" in page and "time limit" in page
    assert "data:image/gif;base64," in page and "data:image/png;base64," in page
    assert page.count("<svg") == 3  # loss (train + val), psnr, and the PSNR-per-frame chart
    for svg in re.findall(r"<svg.*?</svg>", page, flags=re.S):
        ET.fromstring(svg)


def test_report_links_large_videos_and_handles_an_empty_run(tmp_path):
    run = tmp_path / "run"
    _fake_run(run)
    page = write_report(run, tmp_path / "elsewhere" / "r.html", embed_limit=0).read_text()
    assert 'src="../run/videos/v.gif"' in page or "run/videos/v.gif" in page
    empty = tmp_path / "empty"
    empty.mkdir()
    page = write_report(empty).read_text()
    assert "no metrics.jsonl records" in page and "no evaluation results" in page


def test_loss_charts_skip_bookkeeping_series():
    recs = [{"kind": "train", "step": 1, "loss": 2.0, "lr": 0.1, "epoch": 0, "kl": 1.0, "warmup": True}]
    titles = [re.findall(r'font-size="12">([^<]*)</text>', c)[0] for c in loss_charts(recs)]
    assert titles == ["loss", "kl"]  # lr, epoch and warmup are bookkeeping, not curves


def test_report_cli(tmp_path, capsys):
    run = tmp_path / "run"
    _fake_run(run)
    assert lpwm_main(["report", str(run)]) == 0
    assert "report.html" in capsys.readouterr().out
    assert lpwm_main(["report", str(tmp_path / "missing")]) == 2
    assert "no such run folder" in capsys.readouterr().err
