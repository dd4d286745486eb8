"""Time to quality: train from scratch on generated worlds and record, against training time and
steps, the validation ELBO, `lpwm eval` PSNR / SSIM (cond 2, pred 10) beside copy-last (and
the first predicted frame's PSNR, and the reconstruction of the predicted frames: the ceiling
of the prediction), and object discovery (`lpwm.eval.discovery`: the share of objects with an active particle within a
few pixels, the share of them that keeps its particle from one frame to the next, and the
IoU of the particles' foreground with the true one).

    .venv/bin/python benchmarks/time_to_quality.py                          # 32x32, 4 worlds
    .venv/bin/python benchmarks/time_to_quality.py --size 64 --minutes 45 --points 5
    .venv/bin/python benchmarks/time_to_quality.py --worlds sprites --recipe reference

Each world: `lpwm data make WORLD --episodes 160 --frames 20 --size S` (kept in --work and
reused), then `lpwm train --preset tiny|small` (`tiny-reference|small-reference` with
--recipe reference) for --minutes of training time (or --steps), split into --points equal
segments (the run is checkpointed and resumed exactly between them, and measured after each).
The presets' learning-rate decay (`train.lr_decay`) follows each segment's end, so every point
is measured after a decay, as a run of that length would be, and the rate rises again after it:
--points 1 gives the plain run of that budget. Time is training time (the trainer's own
clock, without the measurements); CPU time is reported beside it for loaded machines. The table
is printed and every point is written to --out (JSON).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Optional

WORLDS = {
    "sprites": ("sprites", {}),
    "balls-stochastic": ("balls-stochastic", {"n_balls": 3, "shapes": "mixed"}),
    "physics2d": ("physics2d", {}),
    "obj3d": ("obj3d", {}),
}
# the recipes: the preset trained at each image size. "default" is lpwm's training recipe
# (docs/training.md); "reference" is this project at the reference's settings: its
# architecture choices, initialisation and Adam at 8e-5, no warm-ups (docs/reference.md §7)
RECIPES = {
    "default": {32: "tiny", 64: "small"},
    "reference": {32: "tiny-reference", 64: "small-reference"},
}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", default=",".join(WORLDS),
                   help=f"comma-separated, from {', '.join(WORLDS)}")
    p.add_argument("--size", type=int, default=32, choices=(32, 64))
    p.add_argument("--minutes", type=float, default=10.0, help="training time per world")
    p.add_argument("--steps", type=int, default=0,
                   help="train for this many optimizer steps instead of --minutes (for a loaded "
                        "machine: the table then gives the CPU time those steps took)")
    p.add_argument("--points", type=int, default=4,
                   help="measurements per world (with train.lr_decay each segment ends with a decay)")
    p.add_argument("--recipe", default="default", choices=sorted(RECIPES))
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="more config overrides (repeatable)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--episodes", type=int, default=160)
    p.add_argument("--seed", type=int, default=0, help="training seed (data seed stays 0)")
    p.add_argument("--work", default="/tmp/lpwm-ttq", help="data and run folders")
    p.add_argument("--out", default="", help="JSON file (default WORK/ttq-SIZE-RECIPE.json)")
    p.add_argument("--eval-episodes", type=int, default=16, help="test episodes measured")
    args = p.parse_args(argv)
    unknown = sorted(set(args.worlds.split(",")) - set(WORLDS))
    if unknown:
        p.error(f"--worlds: unknown {', '.join(unknown)}; choose from {', '.join(WORLDS)}")
    if args.minutes <= 0 or args.points < 1 or args.steps < 0:
        p.error("--minutes must be > 0, --steps >= 0 and --points >= 1")
    if args.steps and args.steps < args.points:
        p.error(f"--steps {args.steps} is fewer than --points {args.points}")
    return args


def make_data(world: str, size: int, episodes: int, work: Path) -> Path:
    from lpwm.data.generators import generate

    out = work / "data" / f"{world}{size}"
    if (out / "index.json").exists():
        return out
    name, opts = WORLDS[world]
    generate(name, out, episodes, 20, image_size=size, seed=0, **opts)
    return out


def validation_elbo(model, data: Path, cfg, max_batches: int = 20) -> float:
    """Mean loss over the first windows of the val split, posterior means off (as training)."""
    import torch

    from lpwm.data.dataset import WindowDataset, collate

    ds = WindowDataset(str(data), "val", cfg.model.world.horizon + 1)
    bs, total, n = cfg.data.batch_size, 0.0, 0
    with torch.no_grad():
        state = torch.random.get_rng_state()
        torch.manual_seed(0)
        for i in range(0, min(len(ds), bs * max_batches), bs):
            batch = collate([ds[j] for j in range(i, min(i + bs, len(ds)))])
            loss, _ = model.compute_loss(batch, cfg.loss)
            total, n = total + float(loss), n + 1
        torch.random.set_rng_state(state)
    return total / max(n, 1)


def reconstruction_scores(model, data: Path, eval_episodes: int, cond: int = 2, pred: int = 10
                          ) -> tuple[Optional[float], Optional[float]]:
    """PSNR and SSIM of the model's reconstruction (encode, render) of the frames that the
    evaluation predicts: the ceiling of its predictions. (None, None) for a model without
    particles (the DVAE)."""
    import torch

    from lpwm.eval.protocol import clip_batches, model_inputs
    from lpwm.metrics.image import psnr, ssim

    if not callable(getattr(model, "decode_selected", None)):
        return None, None
    device = next(model.parameters()).device
    batches, _, _ = clip_batches(data, "test", cond + pred, 8, eval_episodes)
    ps, ss = [], []
    with torch.no_grad():
        for batch, _names in batches:
            x = model_inputs(model, batch, device).x[:, cond:cond + pred]
            enc = model.encode(x, deterministic=True)
            rec = model.to_rgb(model.decode_selected(enc.state, enc.render_idx).rec).clamp(0, 1)
            ps.append(psnr(rec, x).flatten())
            ss.append(ssim(rec, x).flatten())
    return float(torch.cat(ps).mean()), float(torch.cat(ss).mean())


def measure(model, data: Path, cfg, eval_episodes: int) -> dict:
    from lpwm.eval.discovery import DiscoveryUnavailable, object_discovery
    from lpwm.eval.protocol import EvalSettings, evaluate

    model.eval()
    t0 = time.monotonic()
    res = evaluate(model, data, EvalSettings(cond=2, pred=10, lpips=False, split="test",
                                             max_episodes=eval_episodes))
    row = {"val_elbo": validation_elbo(model, data, cfg),
           "psnr": res["model"]["psnr"]["mean"], "ssim": res["model"]["ssim"]["mean"],
           "copy_psnr": res["copy_last"]["psnr"]["mean"], "copy_ssim": res["copy_last"]["ssim"]["mean"],
           "psnr_first": res["model"]["psnr"]["per_step"][0]}
    row["rec_psnr"], row["rec_ssim"] = reconstruction_scores(model, data, eval_episodes)
    try:
        d = object_discovery(model, data, split="test", max_episodes=eval_episodes)
        row.update(found=d.found, kept=d.kept, fg_iou=d.fg_iou, active=d.active_per_frame,
                   objects=d.objects_per_frame, missed=d.missed)
    except (DiscoveryUnavailable, AttributeError):  # a model without particles (DVAE)
        row.update(found=None, kept=None, fg_iou=None, active=None, objects=None, missed=None)
    row["measure_s"] = round(time.monotonic() - t0, 1)
    return row


def last_train_value(run: Path, key: str):
    """`key` of the last "train" record in RUN/metrics.jsonl (None when absent): the context KL
    at the end of training says whether the latent actions still carry information
    (docs/training.md, "Latent actions that collapse")."""
    from lpwm.safety import read_jsonl  # skips a line cut short by a crash; no file -> no records

    records, _problems = read_jsonl(Path(run) / "metrics.jsonl")
    values = [r[key] for r in records if r.get("kind") == "train" and key in r]
    return values[-1] if values else None


def train_world(world: str, args, work: Path) -> list[dict]:
    import torch

    from lpwm.config import apply_overrides
    from lpwm.presets import get_preset
    from lpwm.train.checkpoint import CheckpointManager
    from lpwm.train.trainer import Trainer

    data = make_data(world, args.size, args.episodes, work)
    run = work / "runs" / f"{world}{args.size}-{args.recipe}-s{args.seed}"
    seg = args.minutes / args.points
    budget = ([f"train.steps={args.steps // args.points}", "train.max_minutes=0"] if args.steps
              else ["train.steps=10000000", f"train.max_minutes={seg}"])
    cfg = apply_overrides(get_preset(RECIPES[args.recipe][args.size]), args.set + budget + [
        f"data.path={data}",
        f"train.seed={args.seed}", "train.ckpt_every=1000000", "train.eval_every=0"])
    rows = []
    cpu = 0.0
    for k in range(args.points):
        c0 = time.process_time()
        if k == 0:
            tr = Trainer(cfg, run, overwrite=True, progress=False, tensorboard=False)
        else:
            more = args.steps * (k + 1) // args.points if args.steps else None
            tr = Trainer.resume(run, steps=more, progress=False, tensorboard=False)
        tr.fit()
        cpu += time.process_time() - c0
        last = CheckpointManager(run / "checkpoints").path("last")
        state = json.loads((last / "state.json").read_text())
        row = {"world": world, "size": args.size, "recipe": args.recipe, "seed": args.seed,
               "step": tr.step, "train_min": round(state.get("elapsed_s", 0.0) / 60, 2),
               "cpu_min": round(cpu / 60, 2), "threads": torch.get_num_threads()}
        row.update(measure(tr.model, data, tr.cfg, args.eval_episodes))
        row["ctx_kl"] = last_train_value(run, "loss_kl_context")
        rows.append(row)
        print(format_row(row), flush=True)
    return rows


def _f(v, digits=2, pct=False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{100 * v:.0f}%" if pct else f"{v:.{digits}f}"


HEADER = ("| world | size | step | train min | CPU min | val ELBO | PSNR (copy) | SSIM (copy) | "
          "PSNR 1st | rec PSNR / SSIM | found | kept | active / objects | fg IoU | ctx KL | met |")


def met(row: dict) -> bool:
    """The targets: PSNR and SSIM above copy-last, at least 90% of the objects found."""
    return (row["psnr"] > row["copy_psnr"] and row["ssim"] > row["copy_ssim"]
            and row["found"] is not None and row["found"] >= 0.9)


def format_row(r: dict) -> str:
    return (f"| {r['world']} | {r['size']} | {r['step']} | {r['train_min']:.1f} | "
            f"{r['cpu_min']:.1f} | {r['val_elbo']:.2f} | {_f(r['psnr'])} ({_f(r['copy_psnr'])}) | "
            f"{_f(r['ssim'], 3)} ({_f(r['copy_ssim'], 3)}) | {_f(r.get('psnr_first'))} | "
            f"{_f(r.get('rec_psnr'))} / {_f(r.get('rec_ssim'), 3)} | {_f(r['found'], pct=True)} | "
            f"{_f(r.get('kept'), pct=True)} | {_f(r['active'], 1)} / {_f(r['objects'], 1)} | "
            f"{_f(r['fg_iou'])} | {_f(r.get('ctx_kl'), 3)} | {'yes' if met(r) else 'no'} |")


def main(argv=None) -> int:
    args = parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    work = Path(args.work)
    out = Path(args.out or work / f"ttq-{args.size}-{args.recipe}-s{args.seed}.json")
    rows = []
    print(HEADER)
    print("|---" * (HEADER.count("|") - 1) + "|")
    for world in args.worlds.split(","):
        rows += train_world(world, args, work)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1) + "\n")
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
