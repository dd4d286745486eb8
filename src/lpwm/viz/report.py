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
reference, so it opens offline (and can be copied together with the run folder). Every value read
from a file is HTML-escaped. Lines of metrics.jsonl and evaluation files that cannot be used (not
UTF-8, not JSON, a "step" that is not a number, fields of the wrong type) are left out, and each
is listed under "Problems" in the page, naming the file and the line or field.
"""
from __future__ import annotations

import base64
import html
import json
import math
import sys
from pathlib import Path
from typing import Optional

from lpwm.safety import (
    OutputError,
    UnsafeInputError,
    check_writable,
    get_field,
    os_error_message,
    read_json_file,
    read_jsonl,
)
from lpwm.utils import atomic_write_bytes
from lpwm.viz.svg import line_chart

SKIP_KEYS = {"kind", "step", "time", "lr", "epoch", "warmup", "steps_per_s", "samples_per_s"}
EMBED_LIMIT = 16 * 2 ** 20
MIME = {".png": "image/png", ".gif": "image/gif", ".mp4": "video/mp4"}


def read_metrics(path, problems: Optional[list] = None) -> list[dict]:
    """The records of a metrics.jsonl whose "step" is an integer (when present); every line
    left out is described in `problems` (a run may be writing its last line)."""
    records, bad = read_jsonl(path)
    out = []
    for rec in records:
        step = rec.get("step", 0)
        if isinstance(step, bool) or not isinstance(step, int):
            bad.append(f"{path}: a {str(rec.get('kind'))[:20]!r} record has step {step!r:.40}, "
                       "not an integer")
            continue
        out.append(rec)
    if problems is not None:
        problems += bad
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


def find_eval_results(run: Path, problems: Optional[list] = None) -> list[tuple[Path, dict]]:
    """Evaluation results JSON files (with "lpwm_eval") in RUN and RUN/eval/; one whose fields
    are not what `lpwm eval` writes is left out and described in `problems`."""
    found = []
    for folder in (run, run / "eval"):
        for p in sorted(folder.glob("*.json")) if folder.is_dir() else []:
            try:
                data = read_json_file(p)
            except UnsafeInputError:
                continue  # not JSON: not an evaluation file (other JSON files live here too)
            if not (isinstance(data, dict) and "lpwm_eval" in data):
                continue
            try:
                found.append((p, check_eval_results(data, str(p))))
            except UnsafeInputError as e:
                if problems is not None:
                    problems.append(f"{e} (left out)")
    return found


def check_eval_results(res: dict, where: str) -> dict:
    """The fields of an `lpwm eval` results file that the report shows, checked; UnsafeInputError
    naming the file and the field otherwise."""
    for key in ("cond", "pred", "clips", "predicted_frames"):
        get_field(res, key, int, where)
    get_field(res, "split", str, where, default="")
    for method in ("model", "copy_last"):
        for metric, entry in get_field(res, method, dict, where).items():
            at = f"{method}.{metric}"
            if entry is None:
                continue
            get_field(res, f"{at}.mean", float, where)
            get_field(res, f"{at}.std", float, where)
            steps = get_field(res, f"{at}.per_step", list, where, default=[])
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in steps):
                raise UnsafeInputError(f"{where}: field {at + '.per_step'!r}: expected a list of numbers")
    notes = get_field(res, "notes", list, where, default=[])
    if res.get("fvd") is not None:
        get_field(res, "fvd.value", float, where)
        get_field(res, "fvd.samples", int, where)
    return dict(res, notes=[str(n) for n in notes])


def _table(rows: list[list[str]]) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in rows[0])
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows[1:])
    return f"<table><tr>{head}</tr>{body}</table>"


def _eval_section(path: Path, res: dict) -> str:
    from lpwm.eval.protocol import table_rows

    esc = _esc
    cap = (f"{esc(path.name)}: split {esc(res.get('split'))}, {esc(res.get('clips'))} clip(s), "
           f"cond {esc(res.get('cond'))}, pred {esc(res.get('pred'))}, "
           f"{esc(res.get('predicted_frames'))} predicted frames (mean ± std over frames)")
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


def _esc(value) -> str:
    """Any value read from a file, as HTML text."""
    return html.escape(str(value))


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
        except (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError):
            rows.append(["config.json", "unreadable or not an lpwm config"])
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
figcaption{font-size:.8em;color:#555}.note{color:#8a5a00;font-size:.9em}"""  # noqa: E501 (CSS as written into every report)


def write_report(run, out: Optional[str | Path] = None, embed_limit: int = EMBED_LIMIT) -> Path:
    """Write the HTML report of run folder `run` to `out` (default RUN/report.html)."""
    run = Path(run)
    if not run.is_dir():
        raise FileNotFoundError(f"{run}: no such run folder")
    out = Path(out) if out is not None else run / "report.html"
    check_writable(out, "report")
    problems: list[str] = []
    records = read_metrics(run / "metrics.jsonl", problems)
    charts = loss_charts(records)
    evals = find_eval_results(run, problems)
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
            f"<li>step {_esc(r.get('step'))}: {_esc(r['message'])}</li>" for r in notes) + "</ul>")
    if problems:
        for p in problems:
            print(f"warning: {p}", file=sys.stderr)
        body.append("<h2>Problems</h2><ul>" + "".join(f"<li class=note>{_esc(p)}</li>"
                                                      for p in problems) + "</ul>")
    page = (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>lpwm report: "
            f"{html.escape(run.name)}</title><style>{STYLE}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")
    try:
        atomic_write_bytes(out, page.encode("utf-8"))
    except OSError as e:
        raise OutputError(f"report {out}: cannot write ({os_error_message(e)})") from None
    return out
