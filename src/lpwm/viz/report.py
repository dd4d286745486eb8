"""One self-contained HTML page about a run folder: `lpwm report RUN` -> RUN/report.html.

What it shows, from what the run folder holds (missing parts are said to be missing):

- the run: config.json (model size, horizon, training settings), run.json, the last step;
- loss curves: inline SVG charts of every numeric series of metrics.jsonl ("train" records,
  with the "val" loss on the loss chart), log scale where a positive series spans > 2 decades;
- metrics: a table for each evaluation results JSON (`lpwm eval --out`, files carrying
  "lpwm_eval") found in RUN or RUN/eval/, with the PSNR per prediction step;
- pictures: the PNGs in RUN and RUN/viz/, and the first / last of RUN/samples/;
- videos: GIFs and MP4s in RUN and RUN/videos/ (embedded up to `embed_limit` bytes each, else
  linked by relative path).

Everything is embedded as base64 or linked relatively; the page has no script and no external
reference, so it opens offline (and can be copied together with the run folder).
"""
from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path
from typing import Optional

from lpwm.viz.svg import line_chart

SKIP_KEYS = {"kind", "step", "time", "lr", "epoch", "warmup", "steps_per_s", "samples_per_s"}
EMBED_LIMIT = 16 * 2 ** 20
MIME = {".png": "image/png", ".gif": "image/gif", ".mp4": "video/mp4"}


def read_metrics(path) -> list[dict]:
    """The records of a metrics.jsonl (unreadable lines are skipped: a run may be writing)."""
    out = []
    path = Path(path)
    if not path.is_file():
        return out
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict):
            out.append(rec)
    return out


def series_of(records: list[dict], kind: str) -> dict[str, tuple[list, list]]:
    """{key: (steps, values)} of the numeric fields of the records of `kind`."""
    out: dict[str, tuple[list, list]] = {}
    for r in records:
        if r.get("kind") != kind or "step" not in r:
            continue
        for k, v in r.items():
            if k in SKIP_KEYS or isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            xs, ys = out.setdefault(k, ([], []))
            xs.append(r["step"])
            ys.append(float(v))
    return out


def _wants_log(ys: list) -> bool:
    pos = [y for y in ys if math.isfinite(y) and y > 0]
    return len(pos) == len(ys) and len(pos) > 1 and max(pos) / min(pos) > 100


def loss_charts(records: list[dict], max_charts: int = 16) -> list[str]:
    """SVG charts: the loss (with the validation loss) first, then one per other train series."""
    train, val = series_of(records, "train"), series_of(records, "val")
    charts = []
    if "loss" in train or "val_loss" in val:
        series = [(name, *data) for name, data in (("train", train.get("loss")), ("val", val.get("val_loss")))
                  if data is not None]
        charts.append(line_chart(series, "loss", log_y=all(_wants_log(s[2]) for s in series)))
    for key in sorted(train):
        if key == "loss" or len(charts) >= max_charts:
            continue
        xs, ys = train[key]
        charts.append(line_chart([(key, xs, ys)], key, width=300, height=190, log_y=_wants_log(ys)))
    return charts


def find_eval_results(run: Path) -> list[tuple[Path, dict]]:
    """Evaluation results JSON files (with "lpwm_eval") in RUN and RUN/eval/."""
    found = []
    for folder in (run, run / "eval"):
        for p in sorted(folder.glob("*.json")) if folder.is_dir() else []:
            try:
                data = json.loads(p.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            if isinstance(data, dict) and "lpwm_eval" in data:
                found.append((p, data))
    return found


def _table(rows: list[list[str]]) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in rows[0])
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows[1:])
    return f"<table><tr>{head}</tr>{body}</table>"


def _eval_section(path: Path, res: dict) -> str:
    from lpwm.eval.protocol import table_rows

    cap = (f"{html.escape(path.name)}: split {html.escape(str(res.get('split')))}, "
           f"{res.get('clips')} clip(s), cond {res.get('cond')}, pred {res.get('pred')}, "
           f"{res.get('predicted_frames')} predicted frames (mean ± std over frames)")
    parts = [f"<h3>{cap}</h3>", _table(table_rows(res))]
    curves = []
    for name, entry in (("model", res["model"].get("psnr")), ("copy last", res["copy_last"].get("psnr"))):
        if entry and entry.get("per_step"):
            steps = list(range(res["cond"] + 1, res["cond"] + 1 + len(entry["per_step"])))
            curves.append((name, steps, entry["per_step"]))
    if curves:
        parts.append(line_chart(curves, "PSNR per predicted frame", x_label="frame"))
    parts += [f"<p class=note>{html.escape(n)}</p>" for n in res.get("notes", [])]
    return "\n".join(parts)


def _media(path: Path, base: Path, embed_limit: int) -> str:
    mime = MIME[path.suffix.lower()]
    try:
        rel = path.relative_to(base).as_posix()
    except ValueError:
        rel = path.as_posix()
    if path.stat().st_size <= embed_limit:
        src = f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode("ascii")
    else:
        src = html.escape(rel)
    cap = f"<figcaption>{html.escape(rel)}</figcaption>"
    if mime == "video/mp4":
        return f'<figure><video controls loop muted src="{src}"></video>{cap}</figure>'
    return f'<figure><img src="{src}" alt="{html.escape(rel)}">{cap}</figure>'


def _media_files(run: Path) -> tuple[list[Path], list[Path]]:
    pictures, videos = [], []
    for folder in (run, run / "viz", run / "videos"):
        if folder.is_dir():
            for p in sorted(folder.iterdir()):
                if p.is_file() and p.suffix.lower() == ".png":
                    pictures.append(p)
                elif p.is_file() and p.suffix.lower() in (".gif", ".mp4"):
                    videos.append(p)
    samples = run / "samples"
    if samples.is_dir():
        for prefix in ("data_", "model_"):
            found = sorted(samples.glob(f"{prefix}*.png"))
            pictures += found[:1] + found[-1:] if len(found) > 1 else found
    return pictures, videos


def _run_summary(run: Path, records: list[dict]) -> str:
    rows = [["item", "value"]]
    cfg_path = run / "config.json"
    if cfg_path.is_file():
        try:
            cfg = json.loads(cfg_path.read_text())
            p, w, t = cfg["model"]["particles"], cfg["model"]["world"], cfg["train"]
            rows += [["model", f"{cfg['model']['kind']}, {'LPWM' if w['horizon'] > 1 else 'DLP'} "
                               f"(T = {w['horizon']})"],
                     ["images", f"{p['image_size']}x{p['image_size']}, {p['n_views']} view(s)"],
                     ["particles", f"M = {p['n_particles']}, L = {p['n_render']}"],
                     ["training", f"{t['steps']} steps, lr {t['lr']}, batch {cfg['data']['batch_size']}"],
                     ["data", str(cfg["data"]["path"])]]
        except (OSError, json.JSONDecodeError, KeyError, TypeError):
            rows.append(["config.json", "unreadable"])
    steps = [r["step"] for r in records if r.get("kind") == "train" and "step" in r]
    if steps:
        rows.append(["last logged step", str(max(steps))])
    for r in records:
        if r.get("kind") == "stop":
            rows.append(["stopped", f"step {r.get('step')}: {r.get('reason')}"])
    return _table(rows) if len(rows) > 1 else "<p>no config.json in this folder</p>"


STYLE = """body{font-family:sans-serif;margin:2em;max-width:1400px;color:#222}
h1{font-size:1.5em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:left}
th{background:#f3f3f3}.charts svg{margin:.3em;border:1px solid #eee}
figure{display:inline-block;margin:.5em;vertical-align:top}figure img,figure video{max-width:100%;image-rendering:pixelated}
figcaption{font-size:.8em;color:#555}.note{color:#8a5a00;font-size:.9em}"""


def write_report(run, out: Optional[str | Path] = None, embed_limit: int = EMBED_LIMIT) -> Path:
    """Write the HTML report of run folder `run` to `out` (default RUN/report.html)."""
    run = Path(run)
    if not run.is_dir():
        raise FileNotFoundError(f"{run}: no such run folder")
    out = Path(out) if out is not None else run / "report.html"
    records = read_metrics(run / "metrics.jsonl")
    charts = loss_charts(records)
    evals = find_eval_results(run)
    pictures, videos = _media_files(run)
    base = out.parent
    body = [f"<h1>lpwm run report: {html.escape(str(run))}</h1>", "<h2>Run</h2>", _run_summary(run, records),
            "<h2>Training curves</h2>",
            f"<div class=charts>{''.join(charts)}</div>" if charts else "<p>no metrics.jsonl records</p>",
            "<h2>Evaluation</h2>"]
    body += [_eval_section(p, r) for p, r in evals] or ["<p>no evaluation results (run <code>lpwm eval "
                                                         "RUN --data DIR --out RUN/eval.json</code>)</p>"]
    body.append("<h2>Pictures</h2>")
    body += [_media(p, base, embed_limit) for p in pictures if p != out] or ["<p>none</p>"]
    body.append("<h2>Videos</h2>")
    body += [_media(p, base, embed_limit) for p in videos] or ["<p>none</p>"]
    notes = [r for r in records if r.get("kind") == "note" and r.get("message")]
    if notes:
        body.append("<h2>Notes from training</h2><ul>" + "".join(
            f"<li>step {r.get('step')}: {html.escape(str(r['message']))}</li>" for r in notes) + "</ul>")
    page = (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>lpwm report: "
            f"{html.escape(run.name)}</title><style>{STYLE}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page, encoding="utf-8")
    return out
