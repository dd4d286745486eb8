"""Does fast mode train to the same loss as float32?

    .venv/bin/python benchmarks/fast_vs_fp32.py [--preset tiny] [--steps 100] [--seeds 3] \
        [--precision fast|bf16] [--data DIR]

Generates balls data (``lpwm data make balls --out DIR --episodes 20 --frames 20``) unless
--data names a dataset, then trains the preset from the same initial weights on the same batches,
for each of --seeds noise seeds once in float32 and once in fast mode (--precision fast: fast
mode's precision on this CPU, ``lpwm.perf.fast_autocast``, bf16 autocast where bf16 is native and
float32 elsewhere; --precision bf16: bf16 autocast whatever the CPU). The float32 runs of the
different seeds give the yardstick: how far float32 training drifts with the noise alone.
Prints one JSON line: per run the mean training loss over the last 10 steps, the float32
evaluation loss of the final model on the same validation windows (deterministic posterior) and
seconds per step; the float32 seeds' spread (min, max) of both losses and whether the fast
runs' mean loss lies inside it (``fast_within_fp32_spread``), and the mean relative difference of
fast to float32 with the same seed beside that of float32 seeds to each other.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch


def make_balls(out: Path, episodes: int, frames: int, size: int) -> None:
    """The benchmark data: `lpwm data make balls` into `out` (an error names the command)."""
    cmd = [sys.executable, "-m", "lpwm.cli", "data", "make", "balls", "--out", str(out),
           "--episodes", str(episodes), "--frames", str(frames), "--size", str(size)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"fast_vs_fp32: {' '.join(cmd)} failed:\n{proc.stderr.strip()}")


def batches(ds, batch: int, steps: int, seed: int):
    """`steps` training batches drawn with a fixed generator (the same for both runs)."""
    from lpwm.data.dataset import collate
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(len(ds), (batch,), generator=g).tolist()
        yield collate([ds[i] for i in idx])


def _precision(fast: bool, precision: str):
    """The autocast context of a run: none in float32; fast mode's or forced bf16 otherwise."""
    if not fast:
        return contextlib.nullcontext()
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    from lpwm.perf import fast_autocast
    return fast_autocast("cpu")


def train(model, cfg, data, fast: bool, seed: int,
          precision: str = "fast") -> tuple[list[float], float]:
    """Adam on `data` (list of Batch); returns (losses per step, seconds per step)."""
    torch.manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr, betas=cfg.train.adam_betas,
                           eps=cfg.train.adam_eps)
    model.train()
    losses = []
    t0 = time.perf_counter()
    for b in data:
        opt.zero_grad(set_to_none=True)
        with _precision(fast, precision):
            loss, _ = model.compute_loss(b, cfg.loss)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if len(losses) % 50 == 0:
            print(f"{'fast' if fast else 'fp32'} step {len(losses)}: loss {losses[-1]:.3f}",
                  file=sys.stderr, flush=True)
    return losses, (time.perf_counter() - t0) / max(len(data), 1)


@torch.no_grad()
def evaluate(model, cfg, data) -> float:
    """Mean float32 loss with the deterministic posterior (eval mode) on `data`."""
    model.eval()
    vals = [float(model.compute_loss(b, cfg.loss, deterministic=True)[0]) for b in data]
    return statistics.fmean(vals)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--batch", type=int, default=0, help="default: the preset's data.batch_size")
    p.add_argument("--data", default="", help="an existing dataset folder (default: generate balls)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0, help="the first noise seed")
    p.add_argument("--seeds", type=int, default=3, help="noise seeds per mode (>= 2)")
    p.add_argument("--precision", choices=("fast", "bf16"), default="fast",
                   help="fast: fast mode's precision on this CPU; bf16: bf16 autocast anyway")
    args = p.parse_args(argv)
    if args.seeds < 2:
        p.error("--seeds must be >= 2 (the float32 seeds' spread is the yardstick)")

    from lpwm.data.dataset import WindowDataset
    from lpwm.models import build_model
    from lpwm.perf import fast_dtype
    from lpwm.presets import get_preset

    torch.set_num_threads(args.threads)
    cfg = get_preset(args.preset)
    window = cfg.model.world.horizon + 1
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.data) if args.data else Path(tmp) / "balls"
        if not args.data:
            make_balls(root, 20, 20, cfg.model.particles.image_size)
        train_ds = WindowDataset(root, "train", window)
        val_ds = WindowDataset(root, "val", window)
        batch = args.batch or cfg.data.batch_size
        train_data = list(batches(train_ds, batch, args.steps, args.seed))
        val_data = list(batches(val_ds, batch, 8, args.seed + 1))
    torch.manual_seed(args.seed)
    init = build_model(cfg.model)
    dtype = "bfloat16" if args.precision == "bf16" else str(fast_dtype("cpu")).removeprefix("torch.")
    res = dict(preset=args.preset, steps=args.steps, batch=batch, threads=args.threads,
               fast_dtype=dtype, seeds=list(range(args.seed, args.seed + args.seeds)))
    runs: dict[str, list[dict]] = {"fp32": [], "fast": []}
    for seed in res["seeds"]:
        for name in ("fp32", "fast"):
            model = copy.deepcopy(init)
            losses, per_step = train(model, cfg, train_data, name == "fast", seed, args.precision)
            runs[name].append(dict(seed=seed, first_loss=round(losses[0], 4),
                                   last10_loss=round(statistics.fmean(losses[-10:]), 4),
                                   eval_loss_fp32=round(evaluate(model, cfg, val_data), 4),
                                   s_per_step=round(per_step, 3)))
    res.update(runs)
    for key in ("eval_loss_fp32", "last10_loss"):
        ref = [r[key] for r in runs["fp32"]]
        lo, hi = min(ref), max(ref)
        res[f"{key}_fp32_spread"] = [lo, hi]
        fast_mean = statistics.fmean(r[key] for r in runs["fast"])
        res[f"{key}_fast_mean"] = round(fast_mean, 4)
        res[f"{key}_fast_within_fp32_spread"] = bool(lo <= fast_mean <= hi)
        res[f"{key}_rel_diff_fast_vs_fp32"] = round(statistics.fmean(
            abs(f[key] - r[key]) / max(abs(r[key]), 1e-9)
            for f, r in zip(runs["fast"], runs["fp32"], strict=True)), 4)
        res[f"{key}_rel_diff_fp32_seeds"] = round(statistics.fmean(
            abs(a - b) / max(abs(a), 1e-9) for i, a in enumerate(ref) for b in ref[i + 1:]), 4)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
