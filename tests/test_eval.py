"""`lpwm eval` and `lpwm generate`: the evaluation numbers against an independent computation on a
micro model and a tiny balls dataset, FVD with an injected feature network, the copy-last
baseline, LPIPS present or missing, the rollout videos, and the errors on bad arguments."""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.linalg import sqrtm

from lpwm.cli import main as lpwm_main
from lpwm.data.dataset import EpisodeDataset, collate
from lpwm.data.generators.balls import tiny_dataset
from lpwm.demo import micro_config
from lpwm.eval.protocol import EvalSettings, copy_last_frames, evaluate
from lpwm.metrics.fvd import preprocess_videos
from lpwm.metrics.image import ssim
from lpwm.models import build_model
from lpwm.train.checkpoint import CheckpointManager

COND, PRED = 2, 8
torch.set_num_threads(1)  # the machines running the tests are shared


def make_micro_run(root: Path, horizon: int = 4, seed: int = 0, world: dict | None = None) -> Path:
    """A run folder with one checkpoint of a micro model (`world` overrides model.world keys)
    whose weights are perturbed, so that the zero-initialised heads do not make every rollout
    the same; returns the run folder."""
    cfg = micro_config()
    cfg.model.world.horizon = horizon
    for k, v in (world or {}).items():
        setattr(cfg.model.world, k, v)
    cfg.validate()
    torch.manual_seed(seed)
    model = build_model(cfg.model)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * (0.3 / max(1, p[0].numel()) ** 0.5))
    CheckpointManager(root / "checkpoints").save(1, model.state_dict(), None, {"config": cfg.to_dict()})
    cfg.to_json(root / "config.json")
    return root


def load_micro(run: Path):
    from lpwm.eval.loading import load_checkpoint_model

    return load_checkpoint_model(run, "last", "cpu")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """(run folder, dataset folder): 4 test episodes of 12 frames, 32x32."""
    base = tmp_path_factory.mktemp("eval")
    data = tiny_dataset(base / "data", episodes=10, frames=12, image_size=32, seed=3,
                        split_fracs=(0.4, 0.2, 0.4))
    return make_micro_run(base / "run"), data


def split_clips(data, n=COND + PRED) -> torch.Tensor:
    """The test episodes' first n frames, read with the dataset API: [E, n, 3, H, W]."""
    ds = EpisodeDataset(data, "test")
    return collate([ds[e] for e in range(len(ds))]).images()[:, :n, 0]


def _np_psnr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """PSNR per frame, by hand: a, b [N, 3, H, W] in [0, 1]."""
    mse = ((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2).reshape(len(a), -1).mean(1)
    return 10 * np.log10(1.0 / (mse + 1e-8))


def _mean_std(v: np.ndarray) -> tuple[float, float]:
    return float(v.mean()), float(v.std(ddof=1))


def _expected(model, clips: torch.Tensor) -> dict:
    """The protocol computed here, from the model's rollout and hand formulas."""
    with torch.no_grad():
        frames = model.rollout(clips, cond=COND, horizon=PRED, mode="latent_action",
                               deterministic=True).frames
    gt = clips[:, COND:].reshape(-1, *clips.shape[2:])
    pred = frames[:, COND:].reshape(-1, *clips.shape[2:])
    last = clips[:, COND - 1:COND].expand(-1, PRED, -1, -1, -1).reshape(-1, *clips.shape[2:])
    return {"model": {"psnr": _mean_std(_np_psnr(pred.numpy(), gt.numpy())),
                      "ssim": _mean_std(ssim(pred, gt).double().numpy())},
            "copy_last": {"psnr": _mean_std(_np_psnr(last.numpy(), gt.numpy())),
                          "ssim": _mean_std(ssim(last, gt).double().numpy())},
            "pred": pred, "gt": gt}


def _assert_close(results: dict, expected: dict) -> None:
    for method in ("model", "copy_last"):
        for metric in ("psnr", "ssim"):
            m, s = expected[method][metric]
            got = results[method][metric]
            assert got["mean"] == pytest.approx(m, rel=1e-6, abs=1e-7), (method, metric)
            assert got["std"] == pytest.approx(s, rel=1e-5, abs=1e-7), (method, metric)


# ------------------------------------------------------------------------------- the numbers


def test_eval_cli_reproduces_psnr_ssim(setup, tmp_path, monkeypatch, capsys):
    run, data = setup
    monkeypatch.setenv("LPWM_LPIPS_TRUNK", str(tmp_path / "absent-vgg16.pth"))  # LPIPS unavailable
    out = tmp_path / "results.json"
    rc = lpwm_main(["eval", str(run), "--data", str(data), "--cond", str(COND), "--pred", str(PRED),
                    "--out", str(out), "--no-progress", "--batch-size", "3"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "PSNR" in printed and "copy last frame" in printed and "LPIPS" in printed
    res = json.loads(out.read_text())
    model, _ = load_micro(run)
    clips = split_clips(data)
    assert res["clips"] == res["videos"] == 4 and res["predicted_frames"] == 4 * PRED
    assert res["step"] == 1 and res["cond"] == COND and res["pred"] == PRED
    _assert_close(res, _expected(model, clips))
    # LPIPS: reported missing, with the reason; the rest is there
    assert res["model"]["lpips"] is None and res["copy_last"]["lpips"] is None
    assert any("LPIPS not computed" in n and "absent-vgg16.pth" in n for n in res["notes"])
    assert len(res["model"]["psnr"]["per_step"]) == PRED


def test_copy_last_frames():
    x = torch.arange(5.0).reshape(1, 5, 1, 1, 1).expand(2, 5, 3, 4, 4)
    y = copy_last_frames(x, 3, 4)
    assert y.shape == (2, 7, 3, 4, 4)
    assert y[0, :, 0, 0, 0].tolist() == [0, 1, 2, 2, 2, 2, 2]


def test_lpips_is_used_when_given(setup):
    run, data = setup
    model, _ = load_micro(run)

    def fake_lpips(a, b):  # any [B, 3, H, W] x 2 -> [B] distance will do
        return (a - b).abs().mean(dim=(1, 2, 3))

    res = evaluate(model, data, EvalSettings(cond=COND, pred=PRED), lpips_metric=fake_lpips)
    exp = _expected(model, split_clips(data))
    d = (exp["pred"].clamp(0, 1) - exp["gt"]).abs().mean(dim=(1, 2, 3)).double().numpy()
    m, s = _mean_std(d)
    assert res["model"]["lpips"]["mean"] == pytest.approx(m, rel=1e-6)
    assert res["model"]["lpips"]["std"] == pytest.approx(s, rel=1e-5)
    assert res["copy_last"]["lpips"] is not None


def _tiny_features(videos: torch.Tensor) -> torch.Tensor:
    """A fixed random "I3D": [B, 3, T, 224, 224] -> [B, 3] (3 < the 4 distinct test clips, so
    the covariances are not singular)."""
    pooled = torch.nn.functional.adaptive_avg_pool3d(videos, (2, 2, 2)).flatten(1)  # [B, 24]
    w = torch.randn(pooled.shape[1], 3, generator=torch.Generator().manual_seed(5))
    return torch.tanh(pooled @ w * 3)


def _frechet(a: np.ndarray, b: np.ndarray) -> float:
    s1, s2 = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    root = np.real(sqrtm(s1 @ s2))
    return float(((a.mean(0) - b.mean(0)) ** 2).sum() + np.trace(s1 + s2 - 2 * root))


def test_fvd_with_injected_network(setup):
    run, data = setup
    model, _ = load_micro(run)
    k, seed = 3, 11
    res = evaluate(model, data, EvalSettings(cond=COND, pred=PRED, fvd=True, samples=k, seed=seed,
                                             batch_size=16, lpips=False), feature_fn=_tiny_features)
    clips = split_clips(data)
    torch.manual_seed(seed)  # the documented order: one batch, repeated k times, sample-major
    with torch.no_grad():
        fake = model.rollout(clips[:, :COND].repeat(k, 1, 1, 1, 1), cond=COND, horizon=PRED,
                             mode="policy", deterministic=False).frames
    real_f = _tiny_features(preprocess_videos(clips)).double().numpy()
    fake_f = _tiny_features(preprocess_videos(fake.clamp(0, 1))).double().numpy()
    assert res["fvd"]["samples"] == k and res["fvd"]["clip_length"] == COND + PRED
    assert res["fvd"]["generated_videos"] == res["fvd"]["real_videos"] == 4 * k
    assert res["fvd"]["value"] == pytest.approx(_frechet(np.tile(real_f, (k, 1)), fake_f), rel=1e-5, abs=1e-8)
    # sampling really samples: the k rollouts of a clip differ
    assert not torch.allclose(fake[0], fake[4])
    # and the PSNR/SSIM part is unchanged by --fvd
    _assert_close(res, _expected(model, clips))


def test_eval_cli_fvd_uses_the_feature_network(setup, tmp_path, monkeypatch):
    import lpwm.metrics.fvd as fvd_mod

    run, data = setup
    monkeypatch.setattr(fvd_mod, "default_feature_fn", lambda device=None: _tiny_features)
    out = tmp_path / "r.json"
    rc = lpwm_main(["eval", str(run), "--data", str(data), "--cond", str(COND), "--pred", str(PRED),
                    "--fvd", "--samples", "2", "--no-lpips", "--no-progress", "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    model, _ = load_micro(run)
    api = evaluate(model, data, EvalSettings(cond=COND, pred=PRED, fvd=True, samples=2, lpips=False),
                   feature_fn=_tiny_features)
    assert res["fvd"]["value"] == pytest.approx(api["fvd"]["value"], rel=1e-9)
    assert math.isfinite(res["fvd"]["value"]) and res["fvd"]["value"] >= -1e-9


@pytest.mark.parametrize("args, message", [
    (["--cond", "0", "--pred", "8"], "--cond 0"),
    (["--cond", "6", "--pred", "4"], "[1, T+1] = [1, 5]"),
    (["--cond", "2", "--pred", "0"], "--pred 0"),
    (["--cond", "2", "--pred", "5", "--fvd"], "at least 10 frames"),
    (["--cond", "2", "--pred", "8", "--out", "r.txt"], ".json"),
    (["--cond", "2", "--pred", "8", "--samples", "3"], "needs --fvd"),
    (["--cond", "2", "--pred", "30"], "no episode has the 32 real frames"),
    (["--cond", "2", "--pred", "8", "--split", "nope"], "no split 'nope'"),
])
def test_eval_bad_arguments(setup, capsys, args, message):
    run, data = setup
    rc = lpwm_main(["eval", str(run), "--data", str(data), "--no-progress", "--no-lpips"] + args)
    assert rc == 2
    assert message in capsys.readouterr().err


def test_eval_missing_checkpoint_and_required_args(setup, tmp_path, capsys):
    _, data = setup
    rc = lpwm_main(["eval", str(tmp_path / "nothing"), "--data", str(data), "--cond", "2", "--pred", "8"])
    assert rc == 2 and "no such run or checkpoint folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    rc = lpwm_main(["eval", str(tmp_path / "empty"), "--data", str(data), "--cond", "2", "--pred", "8"])
    assert rc == 2 and "neither a run folder nor a checkpoint folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        lpwm_main(["eval", str(tmp_path), "--data", str(data), "--cond", "2"])  # no --pred
    assert e.value.code == 2


def test_eval_refuses_a_dlp_checkpoint(tmp_path, setup, capsys):
    _, data = setup
    run = make_micro_run(tmp_path / "dlp", horizon=1)
    rc = lpwm_main(["eval", str(run), "--data", str(data), "--cond", "1", "--pred", "8", "--no-lpips"])
    assert rc == 2 and "single-image DLP" in capsys.readouterr().err


# ------------------------------------------------------------------------------- generate


def test_generate_video_panels(setup, tmp_path, capsys):
    import imageio.v3 as iio

    run, data = setup
    out = tmp_path / "v.gif"
    rc = lpwm_main(["generate", str(run), "--data", str(data), "--cond", "2", "--horizon", "6",
                    "--sample", "--samples", "2", "--overlay", "--out", str(out), "--device", "cpu"])
    assert rc == 0
    assert "ground truth, latent actions, sample 1, sample 2" in capsys.readouterr().out
    frames = iio.imread(out)
    assert frames.shape[0] == 8 and frames.shape[-1] == 3
    # four panels side by side: the width is four panel widths (128 px frames + borders + gaps)
    assert frames.shape[2] >= 4 * 128
    mp4 = tmp_path / "v.mp4"
    assert lpwm_main(["generate", str(run), "--data", str(data), "--cond", "2", "--horizon", "6",
                      "--out", str(mp4)]) == 0
    import imageio.v2 as iio2

    reader = iio2.get_reader(mp4)
    assert sum(1 for _ in reader) == 8
    reader.close()


def test_generate_policy_mean_panel_matches_rollout(setup):
    from lpwm.eval.generate import rollout_panels
    from lpwm.eval.protocol import ModelInputs

    run, data = setup
    model, _ = load_micro(run)
    clip = split_clips(data)[:1]
    panels, notes = rollout_panels(model, ModelInputs(clip), 2, 6)
    assert [p.title for p in panels] == ["ground truth", "latent actions", "policy (mean)"]
    with torch.no_grad():
        ref = model.rollout(clip, cond=2, horizon=6, mode="policy", deterministic=True).frames[0]
        lat = model.rollout(clip, cond=2, horizon=6, mode="latent_action").frames[0]
    assert torch.allclose(panels[2].frames, ref) and torch.allclose(panels[1].frames, lat)
    assert torch.equal(panels[0].frames, clip[0, :8])
    assert notes == []


def test_generate_from_an_image(setup, tmp_path, capsys):
    from PIL import Image

    run, data = setup
    img = (split_clips(data)[0, 0].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    Image.fromarray(img).resize((48, 48)).save(tmp_path / "start.png")
    out = tmp_path / "img.gif"
    rc = lpwm_main(["generate", str(run), "--image", str(tmp_path / "start.png"), "--cond", "1",
                    "--horizon", "5", "--sample", "--out", str(out)])
    assert rc == 0
    cap = capsys.readouterr()
    assert "resized" in cap.err and "no latent-action panel" in cap.err
    assert "input, sample 1" in cap.out


@pytest.mark.parametrize("args, message", [
    (["--cond", "2", "--horizon", "4", "--out", "v.avi"], ".mp4 or .gif"),
    (["--cond", "2", "--horizon", "4", "--samples", "2", "--out", "v.gif"], "add --sample"),
    (["--cond", "9", "--horizon", "4", "--out", "v.gif"], "[1, T+1]"),
    (["--cond", "2", "--horizon", "4", "--episode", "99", "--out", "v.gif"], "--episode 99"),
    (["--cond", "2", "--horizon", "4", "--actions", "a.npy", "--out", "v.gif"], "not action-conditioned"),
    (["--cond", "2", "--horizon", "4", "--instruction", "go", "--out", "v.gif"], "not language-conditioned"),
    (["--cond", "2", "--horizon", "0", "--out", "v.gif"], "--horizon 0"),
])
def test_generate_bad_arguments(setup, tmp_path, capsys, monkeypatch, args, message):
    run, data = setup
    monkeypatch.chdir(tmp_path)
    np.save(tmp_path / "a.npy", np.zeros((10, 2), np.float32))
    rc = lpwm_main(["generate", str(run), "--data", str(data)] + args)
    assert rc == 2
    assert message in capsys.readouterr().err


def test_generate_needs_data_or_image(setup, capsys):
    run, _ = setup
    assert lpwm_main(["generate", str(run), "--cond", "2", "--horizon", "3", "--out", "x.gif"]) == 2
    assert "--data DIR" in capsys.readouterr().err


# ------------------------------------------------------------------------------- conditioning


@pytest.fixture(scope="module")
def conditioned(tmp_path_factory):
    """A micro model conditioned on actions, (precomputed) text tokens and a goal image, and a
    dataset carrying all three: (run, data, model config)."""
    from lpwm.data.format import Episode, write_dataset
    from lpwm.data.generators.balls import tiny_episodes

    base = tmp_path_factory.mktemp("cond")
    rng = np.random.default_rng(0)
    eps = [Episode(frames=ep.frames, actions=rng.normal(size=(12, 2)).astype(np.float32),
                   text_embed=rng.normal(size=(3, 8)).astype(np.float32), instruction="push",
                   goal=ep.frames[-1]) for ep in tiny_episodes(5, 12, 32, seed=2)]
    data = write_dataset(base / "data", {"train": eps[:2], "test": eps[2:]})
    w = {"action_dim": 2, "language_dim": 8, "goal_condition": True, "text_encoder": "precomputed"}
    run = make_micro_run(base / "run", world=w)
    return run, data


def test_eval_passes_the_data_conditioning(conditioned):
    run, data = conditioned
    model, _ = load_micro(run)
    res = evaluate(model, data, EvalSettings(cond=COND, pred=PRED, lpips=False))
    batch = collate([EpisodeDataset(data, "test")[e] for e in range(3)])
    clips = batch.images()[:, :COND + PRED, 0]
    kwargs = dict(cond=COND, horizon=PRED, mode="latent_action", deterministic=True,
                  lang=batch.text_embed, goal=batch.goal_images()[:, 0])
    with torch.no_grad():
        frames = model.rollout(clips, actions=batch.actions[:, :COND + PRED], **kwargs).frames
        other = model.rollout(clips, actions=torch.zeros(3, COND + PRED, 2), **kwargs).frames
    assert not torch.allclose(frames, other)  # the actions matter, so the check below can fail
    gt = clips[:, COND:].reshape(-1, 3, 32, 32)
    m, s = _mean_std(_np_psnr(frames[:, COND:].reshape(-1, 3, 32, 32).numpy(), gt.numpy()))
    assert res["model"]["psnr"]["mean"] == pytest.approx(m, rel=1e-6)
    assert res["model"]["psnr"]["std"] == pytest.approx(s, rel=1e-5)


def test_generate_with_actions_and_goal(conditioned, tmp_path, capsys):
    from PIL import Image

    run, data = conditioned
    np.save(tmp_path / "a.npy", np.ones((9, 2), np.float32))
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(tmp_path / "goal.png")
    out = tmp_path / "c.gif"
    rc = lpwm_main(["generate", str(run), "--data", str(data), "--cond", "2", "--horizon", "8",
                    "--actions", str(tmp_path / "a.npy"), "--goal", str(tmp_path / "goal.png"),
                    "--out", str(out)])
    assert rc == 0 and out.is_file()
    capsys.readouterr()
    np.save(tmp_path / "short.npy", np.ones((3, 2), np.float32))
    rc = lpwm_main(["generate", str(run), "--data", str(data), "--cond", "2", "--horizon", "8",
                    "--actions", str(tmp_path / "short.npy"), "--out", str(out)])
    assert rc == 2 and "expected an array [>= 9, 2]" in capsys.readouterr().err
    # this model reads precomputed text embeddings: an instruction cannot be embedded
    rc = lpwm_main(["generate", str(run), "--data", str(data), "--cond", "2", "--horizon", "8",
                    "--instruction", "push it", "--out", str(out)])
    assert rc == 2 and re.search(r"text.encoder", capsys.readouterr().err)
    # an image alone lacks the conditioning this model needs
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(tmp_path / "start.png")
    rc = lpwm_main(["generate", str(run), "--image", str(tmp_path / "start.png"), "--cond", "1",
                    "--horizon", "4", "--out", str(out)])
    assert rc == 2 and "actions" in capsys.readouterr().err


def test_eval_cli_discovery_matches_the_library(setup, tmp_path, capsys):
    """--discovery adds lpwm.eval.discovery's numbers (here on the generated balls) to the JSON
    and the table."""
    from lpwm.eval.discovery import object_discovery

    run, data = setup
    out = tmp_path / "results.json"
    rc = lpwm_main(["eval", str(run), "--data", str(data), "--cond", str(COND), "--pred", str(PRED),
                    "--out", str(out), "--no-progress", "--no-lpips", "--discovery"])
    assert rc == 0
    shown = capsys.readouterr().out
    assert "object discovery:" in shown and "missed:" in shown  # this model misses most balls
    got = json.loads(out.read_text())["discovery"]
    model, _ = load_micro(run)
    expected = object_discovery(model, data, split="test")
    want = expected.to_dict()
    assert got.pop("missed") == pytest.approx(want.pop("missed"))
    assert got == pytest.approx(want)
    assert got["objects"] > 0 and 0 <= got["found"] <= 1
