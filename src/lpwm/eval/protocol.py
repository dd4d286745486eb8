"""The paper's video-prediction evaluation (docs/reference.md §6), and the copy-last baseline.

    results = evaluate(model, "data/obj3d", EvalSettings(cond=6, pred=44, fvd=False))
    print(format_table(results)); save_results(results, "results.json")

Protocol, as the reference's `eval_gen_metrics.py` / `eval_fvd.py`:

- Test clips: the first `cond + pred` frames of every episode of the split (episodes with fewer
  real frames are left out and counted in `results["skipped"]`). Views are separate videos.
- PSNR / SSIM / LPIPS: latent-action-conditioned prediction (`rollout(mode="latent_action",
  deterministic=True)`: the latent actions are the inverse-dynamics means on the ground-truth
  clip) scored on the **predicted frames only** (x[:, cond:]), clamped to [0, 1], one value per
  frame; mean and unbiased std over all frames of all videos, flat (`lpwm.metrics.image`).
  LPIPS needs the VGG16 trunk file (`lpwm.metrics.lpips`); without it LPIPS is reported as
  missing, with the reason, and the rest is still computed.
- Copy-last-frame baseline: every predicted frame replaced by the last conditioning frame,
  scored the same way. A model that does not beat it has not learnt the dynamics.
- FVD (`fvd=True`): sampled generation (`rollout(mode="policy", deterministic=False)`),
  `samples` clips per test clip; both sets are whole clips, conditioning frames included (the
  generated ones reconstructed); the real set is repeated `samples` times. cond + pred >= 10.
  Sampling order: `torch.manual_seed(seed)`, then for each batch of test clips (in split order)
  the batch repeated `samples` times (sample-major, `clips.repeat(samples, ...)`) is generated
  in chunks of `batch_size` videos.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from lpwm.conditioning.helpers import condition_inputs
from lpwm.metrics.image import psnr, ssim, summarize

RESULTS_FORMAT = 1  # results JSON files carry {"lpwm_eval": RESULTS_FORMAT}
_TIME_KEYS = ("frames", "done", "valid", "actions", "states")  # item fields with a time axis


@dataclass
class EvalSettings:
    """What `evaluate` computes. `cond` conditioning frames (1..T+1), `pred` predicted frames."""

    cond: int
    pred: int
    split: str = "test"
    fvd: bool = False
    samples: int = 1  # generated clips per test clip for FVD
    batch_size: int = 8  # test clips per forward pass
    lpips: bool = True  # try LPIPS (skipped with a note when the trunk file is missing)
    lpips_trunk: Optional[str] = None  # torchvision VGG16 file; default lookup otherwise
    seed: int = 0
    max_episodes: int = 0  # 0 = every episode of the split

    def check(self, horizon: int) -> None:
        """ValueError for settings the model (training horizon T) cannot run."""
        if not 1 <= self.cond <= horizon + 1:
            raise ValueError(f"--cond {self.cond}: must be in [1, T+1] = [1, {horizon + 1}] for "
                             f"this model (trained with T={horizon}); the reference caps the "
                             "conditioning at its context block size")
        if self.pred < 1:
            raise ValueError(f"--pred {self.pred}: must be >= 1")
        if self.samples < 1:
            raise ValueError(f"--samples {self.samples}: must be >= 1")
        if self.batch_size < 1:
            raise ValueError(f"--batch-size {self.batch_size}: must be >= 1")
        if self.fvd and self.cond + self.pred < 10:
            raise ValueError(f"FVD needs clips of at least 10 frames; cond + pred = "
                             f"{self.cond} + {self.pred} = {self.cond + self.pred}")


# ------------------------------------------------------------------------------- model inputs


@dataclass
class ModelInputs:
    """One batch as `model.rollout` takes it: views folded into the batch (view inner).

    x [B*V, F, C, H, W] in [0, 1]; actions [B*V, F, A]; lang [B, K, E] (a tensor, or
    `lpwm.nn.tokens.TextTokens` with its padding mask); goal [B*V, C, H, W]; each None when the
    model is not conditioned on it.
    """

    x: torch.Tensor
    actions: Optional[torch.Tensor] = None
    lang: Optional[object] = None
    goal: Optional[torch.Tensor] = None
    views: int = 1

    def clips(self, lo: int, hi: int) -> ModelInputs:
        """The inputs of clips lo..hi-1 (all their views)."""
        v = slice(lo * self.views, hi * self.views)
        return ModelInputs(self.x[v], _rows(self.actions, v), _rows(self.lang, slice(lo, hi)),
                           _rows(self.goal, v), self.views)

    def repeat(self, k: int) -> ModelInputs:
        """Every clip k times, sample-major (clips.repeat(k, ...))."""
        return ModelInputs(*(_repeat(t, k) for t in (self.x, self.actions, self.lang, self.goal)), self.views)

    @property
    def n_clips(self) -> int:
        return self.x.shape[0] // self.views

    def conditioning(self) -> dict:
        """actions / lang / goal as keyword arguments of `model.rollout`."""
        return {"actions": self.actions, "lang": self.lang, "goal": self.goal}


def _rows(t, index):
    if t is None:
        return None
    if hasattr(t, "embed"):  # TextTokens
        return type(t)(t.embed[index], None if t.mask is None else t.mask[index])
    return t[index]


def _repeat(t, k: int):
    if t is None or k == 1:
        return t
    if hasattr(t, "embed"):
        return type(t)(_repeat(t.embed, k), None if t.mask is None else _repeat(t.mask, k))
    return t.repeat(k, *([1] * (t.dim() - 1)))


def model_inputs(model, batch, device: torch.device, actions=None, instruction=None,
                 goal=None) -> ModelInputs:
    """A `lpwm.types.Batch` -> `ModelInputs` for `model`, with views folded as in training.

    actions ([F, A] or [B, F, A]), instruction (str) and goal (an image) replace the data's own.
    Uses `lpwm.conditioning.condition_inputs` (instructions through the model's text encoder,
    language padding masks). Conditioning the model needs but nobody gives is a ValueError.
    """
    batch = batch.to(device)
    ci = condition_inputs(model, batch, actions=actions, instruction=instruction, goal=goal)
    return ModelInputs(ci.clip, ci.actions, ci.lang, ci.goal, model.cfg.particles.n_views)


# ------------------------------------------------------------------------------- test clips


def check_data_fits(root, split: str, model_cfg) -> dict:
    """The split's index entry, after checking its image size and views against the model."""
    from lpwm.data.format import split_info

    info = split_info(root, split)
    p = model_cfg.particles
    if (info["height"], info["width"]) != (p.image_size, p.image_size) or info["views"] != p.n_views:
        raise ValueError(f"{root} split {split!r} has {info['views']} view(s) of "
                         f"{info['height']}x{info['width']} frames; the model expects "
                         f"{p.n_views} of {p.image_size}x{p.image_size}")
    return info


def clip_batches(root, split: str, length: int, batch_size: int, max_episodes: int = 0
                 ) -> tuple[Iterator, list, int]:
    """Batches of the first `length` frames of every episode of a split.

    Returns (iterator of (Batch, episode names), skipped [(name, real frames)], clip count).
    Episodes with fewer than `length` real frames are skipped; none left is a ValueError.
    """
    from lpwm.data.dataset import EpisodeDataset, collate

    ds = EpisodeDataset(root, split)
    names = list(getattr(ds.store, "names", [f"episode {e}" for e in range(len(ds))]))
    real = [int(ds[e]["valid"].sum()) for e in range(len(ds))]  # frames before the padding
    keep = [e for e in range(len(ds)) if real[e] >= length]
    skipped = [(names[e], real[e]) for e in range(len(ds)) if real[e] < length]
    if max_episodes > 0:
        keep = keep[:max_episodes]
    if not keep:
        raise ValueError(f"{root} split {split!r}: no episode has the {length} real frames that "
                         f"cond + pred needs (longest: {max(real)})")

    def first_frames(item: dict) -> dict:
        return {k: (v[:length] if k in _TIME_KEYS else v) for k, v in item.items()}

    def gen():
        for i in range(0, len(keep), batch_size):
            idx = keep[i:i + batch_size]
            yield collate([first_frames(ds[e]) for e in idx]), [names[e] for e in idx]

    return gen(), skipped, len(keep)


# ------------------------------------------------------------------------------- predictions


@torch.no_grad()
def predict_latent_action(model, inp: ModelInputs, cond: int, pred: int) -> torch.Tensor:
    """Latent-action-conditioned prediction (deterministic) -> frames [B, cond+pred, C, H, W]."""
    return model.rollout(inp.x, cond=cond, horizon=pred, mode="latent_action", deterministic=True,
                         **inp.conditioning()).frames


def copy_last_frames(x: torch.Tensor, cond: int, pred: int) -> torch.Tensor:
    """The copy-last-frame baseline: x [B, >=cond, ...] -> [B, cond+pred, ...] (the cond frames,
    then frame cond-1 repeated pred times)."""
    last = x[:, cond - 1:cond]
    return torch.cat([x[:, :cond], last.expand(-1, pred, *last.shape[2:])], 1)


@torch.no_grad()
def sample_policy(model, inp: ModelInputs, cond: int, pred: int, samples: int,
                  chunk: int) -> torch.Tensor:
    """`samples` sampled rollouts (policy, deterministic=False) of each clip ->
    [samples*B, cond+pred, C, H, W], sample-major, generated `chunk` clips at a time."""
    rep = inp.repeat(samples)
    rep.x = rep.x[:, :cond]
    out = []
    for i in range(0, rep.n_clips, chunk):
        part = rep.clips(i, i + chunk)
        out.append(model.rollout(part.x, cond=cond, horizon=pred, mode="policy", deterministic=False,
                                 **part.conditioning()).frames)
    return torch.cat(out)


# ------------------------------------------------------------------------------- evaluation


def load_lpips_metric(trunk: Optional[str] = None, device: Optional[torch.device] = None):
    """(LPIPS module, None) when its files are found, else (None, the reason)."""
    from lpwm.metrics._weights import WeightsNotFoundError
    from lpwm.metrics.lpips import load_lpips

    try:
        metric = load_lpips(trunk_path=trunk)
    except WeightsNotFoundError as e:
        return None, f"LPIPS not computed: {e}"
    return (metric.to(device) if device is not None else metric), None


class _Scores:
    """Per-frame values of one method, kept as [B, pred] tensors per batch."""

    def __init__(self):
        self.values: dict[str, list[torch.Tensor]] = {}

    def add(self, name: str, per_frame: torch.Tensor, b: int) -> None:
        self.values.setdefault(name, []).append(per_frame.detach().double().cpu().reshape(b, -1))

    def summary(self) -> dict:
        out = {}
        for name, chunks in self.values.items():
            allv = torch.cat(chunks)
            out[name] = dict(summarize(allv), per_step=[float(v) for v in allv.mean(0)],
                             frames=int(allv.numel()))
        return out


def _score(scores: _Scores, pred: torch.Tensor, gt: torch.Tensor, lpips_metric) -> None:
    b = pred.shape[0]
    scores.add("psnr", psnr(pred, gt), b)
    scores.add("ssim", ssim(pred, gt), b)
    if lpips_metric is not None:
        from lpwm.metrics.lpips import lpips_per_frame

        scores.add("lpips", lpips_per_frame(lpips_metric, pred, gt), b)


def evaluate(model, data_root, settings: EvalSettings, *, feature_fn: Optional[Callable] = None,
             lpips_metric=None, device: Optional[torch.device] = None, progress: bool = False,
             log: Callable[[str], None] = lambda s: None) -> dict:
    """Run the protocol (module docstring) on `model` (a dynamic `WorldModel`, eval mode).

    feature_fn: FVD features ([B, 3, T, 224, 224] in [-1, 1] -> [B, D]); default I3D.
    lpips_metric: an LPIPS module; default `load_lpips_metric(settings.lpips_trunk)` when
    `settings.lpips`. Returns the results dict that `save_results` writes (see docs/evaluation.md).
    """
    from lpwm.progress import progress_bar

    t0 = time.monotonic()
    mcfg = model.cfg
    if not mcfg.is_dynamic:
        raise ValueError("this checkpoint is a single-image DLP model (model.world.horizon = 1): "
                         "it has no dynamics to evaluate; `lpwm viz` shows its decomposition")
    settings.check(mcfg.world.horizon)
    device = device if device is not None else next(model.parameters()).device
    cond, pred = settings.cond, settings.pred
    check_data_fits(data_root, settings.split, mcfg)
    notes = []
    if lpips_metric is None and settings.lpips:
        lpips_metric, note = load_lpips_metric(settings.lpips_trunk, device)
        if note:
            notes.append(note)
    elif not settings.lpips:
        notes.append("LPIPS not computed: turned off")
    if settings.fvd and feature_fn is None:
        from lpwm.metrics.fvd import default_feature_fn

        feature_fn = default_feature_fn(device)  # fails here, before any work, without I3D
    model.eval()
    batches, skipped, n_clips = clip_batches(data_root, settings.split, cond + pred,
                                             settings.batch_size, settings.max_episodes)
    if skipped:
        notes.append(f"{len(skipped)} episode(s) shorter than cond + pred = {cond + pred} real "
                     "frames were left out")
    log(f"evaluating {n_clips} clip(s) of {cond} + {pred} frames from {data_root} ({settings.split})")
    model_scores, base_scores = _Scores(), _Scores()
    n_videos = 0
    bar = progress_bar(total=n_clips, desc="predict", unit="clip", disable=not progress)
    for batch, names in batches:
        inp = model_inputs(model, batch, device)
        gt = inp.x[:, cond:cond + pred]
        frames = predict_latent_action(model, inp, cond, pred)
        _score(model_scores, frames[:, cond:], gt, lpips_metric)
        _score(base_scores, copy_last_frames(inp.x, cond, pred)[:, cond:], gt, lpips_metric)
        n_videos += inp.x.shape[0]
        bar.update(len(names))
    bar.close()
    fvd_result = None
    if settings.fvd:
        fvd_result = fvd_of_samples(model, data_root, settings, feature_fn, device, progress)
    results = {
        "lpwm_eval": RESULTS_FORMAT,
        "data": str(data_root),
        "split": settings.split,
        "cond": cond,
        "pred": pred,
        "clips": n_clips,
        "videos": n_videos,
        "predicted_frames": n_videos * pred,
        "skipped": [{"episode": name, "frames": n} for name, n in skipped],
        "model": model_scores.summary(),
        "copy_last": base_scores.summary(),
        "fvd": fvd_result,
        "settings": asdict(settings),
        "notes": notes,
        "seconds": round(time.monotonic() - t0, 2),
    }
    results["model"].setdefault("lpips", None)
    results["copy_last"].setdefault("lpips", None)
    return results


@torch.no_grad()
def fvd_of_samples(model, data_root, settings: EvalSettings, feature_fn: Callable,
                   device: torch.device, progress: bool = False) -> dict:
    """FVD between the test clips (repeated `samples` times) and sampled rollouts of them."""
    from lpwm.metrics.fvd import frechet_distance, video_features
    from lpwm.progress import progress_bar

    cond, pred, k = settings.cond, settings.pred, settings.samples
    batches, _, n_clips = clip_batches(data_root, settings.split, cond + pred, settings.batch_size,
                                       settings.max_episodes)
    real, fake = [], []
    torch.manual_seed(settings.seed)
    bar = progress_bar(total=n_clips, desc="fvd", unit="clip", disable=not progress)
    for batch, names in batches:
        inp = model_inputs(model, batch, device)
        gen = sample_policy(model, inp, cond, pred, k, settings.batch_size)
        real.append(video_features(inp.x.clamp(0, 1), feature_fn, device=device))
        fake.append(video_features(gen.clamp(0, 1), feature_fn, device=device))
        bar.update(len(names))
    bar.close()
    real_feats = np.concatenate(real)
    fake_feats = np.concatenate(fake)
    value = frechet_distance(np.tile(real_feats, (k, 1)), fake_feats)
    return {"value": value, "samples": k, "clip_length": cond + pred,
            "real_videos": int(real_feats.shape[0]) * k, "generated_videos": int(fake_feats.shape[0])}


# ------------------------------------------------------------------------------- output


def save_results(results: dict, path) -> Path:
    """Write the results as JSON (atomically)."""
    import json

    from lpwm.utils import atomic_write_json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, json.loads(json.dumps(results, default=float)))
    return path


def _cell(entry: Optional[dict], digits: int) -> str:
    if entry is None:
        return "n/a"
    m, s = entry["mean"], entry["std"]
    if not math.isfinite(m):
        return str(m)
    return f"{m:.{digits}f} ± {s:.{digits}f}"


METRIC_ROWS = (("psnr", "PSNR (dB) ↑", 2), ("ssim", "SSIM ↑", 4), ("lpips", "LPIPS ↓", 4))


def table_rows(results: dict) -> list[list[str]]:
    """[[metric, model, copy-last], ...] for the table (also used by the HTML report)."""
    rows = [["metric", "model", "copy last frame"]]
    for key, label, digits in METRIC_ROWS:
        rows.append([label, _cell(results["model"].get(key), digits),
                     _cell(results["copy_last"].get(key), digits)])
    f = results.get("fvd")
    if f is not None:
        rows.append(["FVD ↓", f"{f['value']:.2f} ({f['samples']} sample(s) per clip)", "-"])
    return rows


def format_table(results: dict) -> str:
    """A plain-text table of the results (mean ± std over predicted frames)."""
    head = (f"{results.get('checkpoint', 'model')}"
            + (f" (step {results['step']})" if results.get("step") is not None else "")
            + f" on {results['data']} [{results['split']}]: {results['clips']} clip(s), "
              f"{results['videos']} video(s), cond {results['cond']}, pred {results['pred']}, "
              f"{results['predicted_frames']} predicted frames")
    rows = table_rows(results)
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = [head]
    for i, r in enumerate(rows):
        lines.append("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
        if i == 0:
            lines.append("  ".join("-" * w for w in widths))
    d = results.get("discovery")
    if d is not None:
        lines.append(f"object discovery: {100 * d['found']:.1f}% of {d['objects']} visible objects "
                     f"have an active particle within {d['tol_px']:g} px; foreground IoU "
                     f"{d['fg_iou']:.3f}; {d['active_per_frame']:.1f} active particles per frame "
                     f"for {d['objects_per_frame']:.1f} objects")
        if d.get("kept") is not None:
            lines.append(f"  {100 * d['kept']:.1f}% of the objects found in consecutive frames "
                         "kept their particle")
        m = d.get("missed")
        if m and sum(m.values()) > 0:
            lines.append(f"  missed: {100 * m['off']:.1f}% under a rendered particle that is off, "
                         f"{100 * m['unrendered']:.1f}% near a particle that is not rendered, "
                         f"{100 * m['taken']:.1f}% near an active particle that holds another "
                         f"object, {100 * m['none']:.1f}% with no particle near")
    for note in results.get("notes", []):
        lines.append(f"note: {note}")
    return "\n".join(lines)
