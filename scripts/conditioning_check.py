"""Does each conditioning train, and does it change (and improve) the predictions?

Trains small LPWMs on the CPU on a generated dataset, one per conditioning plus an
unconditioned one, with the same seed, data order and size, then rolls out held-out test clips
in policy mode (latent actions from the latent policy, as at generation time) and reports, per
clip and as mean ± std over the clips:

- mse_true: mean squared error of the generated frames against the ground truth, with the
  clip's own conditioning (psnr_true: 10 log10(1 / mse) per clip);
- mse_shuffled: the same with the conditioning of another clip (actions / instruction / goal
  rolled by half the batch, so the other clip comes from a distant episode): if the model follows
  its conditioning, the error rises;
- change: mean |frames(true) - frames(shuffled)|, how much the conditioning moves the prediction;
- mse_oracle: latent actions inferred from the ground truth (mode "latent_action"), a floor;
- vs_none: mse_true of the unconditioned (`none`) model minus this model's, per clip (positive:
  this model is closer to the ground truth), and the fraction of clips it wins.

Each of these is measured twice: with the policy's means (`det`) and with latent actions sampled
from the policy (`sampled`, the same torch seed for every model and conditioning).

Data (`--generator`):

- `pusher` (default; `lpwm data make pusher`): actions, instructions, goal images, two views;
  made with 60 episodes of 24 frames at 32x32 when `--data` is absent. Variants: all.
- `balls-action` (`lpwm data make balls-action`): ball 0 follows 2-d actions, the others move
  deterministically; goal = last frame. Made with 400 episodes of 24 frames at 32x32 when
  `--data` is absent. Variants: none, actions, goal.

Model (`--model`): `check` (this script's small LPWM, the pusher default) or `tiny` (the `tiny`
preset's particles and world sizes, the balls-action default).

    python scripts/conditioning_check.py --out runs/conditioning_check.json
    python scripts/conditioning_check.py --variants none,actions --steps 300
    python scripts/conditioning_check.py --generator balls-action --data /tmp/cond/balls-action \\
        --variants none,actions --steps 1500 --clips 64 --ckpt-dir /tmp/cond/ckpt \\
        --out /tmp/cond/balls_action.json

With `--ckpt-dir` each trained model is saved as DIR/<variant>.pt; `--reuse` loads a saved one
instead of training it again (the step count must match). Numbers are in docs/conditioning.md.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from lpwm.conditioning import conditioned_rollout
from lpwm.config import LossConfig, ModelConfig, ParticleConfig, WorldConfig, get_preset
from lpwm.data.dataset import WindowDataset, collate
from lpwm.data.format import read_index
from lpwm.types import Batch
from lpwm.world_model import build_model

VARIANTS = {
    "none": dict(views=1),
    "actions": dict(views=1, action_dim=2),
    "language": dict(views=1, language_dim=384),
    "goal": dict(views=1, goal_condition=True),
    "views2": dict(views=2, action_dim=2),
}
# what each variant needs from the data (fields of the index's "conditioning")
NEEDS = {"none": (), "actions": ("actions",), "language": ("instruction",), "goal": ("goal",),
         "views2": ("actions",)}
GENERATORS = {
    "pusher": dict(data=Path("runs/data/pusher32"), episodes=60, model="check"),
    "balls-action": dict(data=Path("runs/data/balls-action32"), episodes=400, model="tiny"),
}


def model_config(views: int = 1, kind: str = "check", **world) -> ModelConfig:
    """The model of `kind` at 32x32 with conditioning options `world` (WorldConfig fields).

    check: M = 16 particles, L = 8 rendered, D = 64, T = 4 (this script's original model).
    tiny: the `tiny` preset's model (M = 16, L = 6, D = 64, T = 4, deeper glimpse CNN).
    """
    if kind == "tiny":
        m = get_preset("tiny").model
        return replace(m, particles=replace(m.particles, n_views=views),
                       world=replace(m.world, language_max_len=16, **world))
    if kind != "check":
        raise ValueError(f"--model {kind!r}: choose 'check' or 'tiny'")
    p = ParticleConfig(image_size=32, patch_size=8, n_particles=16, n_render=8, feat_dim=4,
                       bg_feat_dim=4, obj_ch_mult_prior=(1, 2), obj_ch_mult=(1, 2),
                       obj_base_ch=16, obj_final_cnn_ch=16, bg_ch_mult=(1, 1, 2), bg_base_ch=16,
                       bg_final_cnn_ch=16, mlp_hidden_dim=64, n_views=views)
    w = WorldConfig(horizon=4, context_dim=7, dim=64, ctx_layers=1, ctx_heads=2, dyn_layers=2,
                    dyn_heads=2, language_max_len=16, **world)
    return ModelConfig(particles=p, world=w)


def select_views(batch: Batch, views: int) -> Batch:
    """Keep the first `views` views of a batch (frames [B, F, V, H, W, 3] and goal [B, V, ...])."""
    if batch.frames.shape[2] == views:
        return batch
    return replace(batch, frames=batch.frames[:, :, :views].contiguous(),
                   goal=None if batch.goal is None else batch.goal[:, :views].contiguous())


def shuffled(batch: Batch, variant: str) -> dict:
    """The conditioning of another clip, as `conditioned_rollout` keywords: rolled by half the
    batch (clips are spread over the test episodes, so the other clip is from a distant one)."""
    shift = max(1, batch.frames.shape[0] // 2)
    roll = lambda t: None if t is None else torch.roll(t, shift, 0)  # noqa: E731
    if variant in ("actions", "views2"):
        return dict(actions=roll(batch.actions))
    if variant == "language":
        return dict(instruction=batch.instruction[-shift:] + batch.instruction[:-shift])
    if variant == "goal":
        return dict(goal=roll(batch.goal))
    return {}


def check_data(data: Path, variants: list[str]) -> None:
    """SystemExit naming the variant when the dataset lacks what it needs."""
    info = read_index(data)["splits"]
    for split in ("train", "test"):
        if split not in info:
            raise SystemExit(f"{data}: no {split!r} split (the check trains on train and "
                             "evaluates on test)")
    carried = info["train"].get("conditioning") or {}
    have = {k for k, v in carried.items() if v} if isinstance(carried, dict) else set(carried)
    for v in variants:
        missing = [f for f in NEEDS[v] if f not in have]
        if v == "language" and "text_embed" in have:
            missing = []
        if missing or (v == "views2" and info["train"]["views"] < 2):
            raise SystemExit(f"--variants {v}: the data in {data} lacks "
                             f"{missing or ['a second view']} (it carries {sorted(have)})")


def train(variant: str, data: Path, steps: int, batch_size: int, lr: float, seed: int,
          log_every: int, kind: str):
    """Train one variant; returns (model, views, history, seconds). The same seed gives every
    variant the same initial draws for the shared modules' order and the same data order."""
    spec = dict(VARIANTS[variant])
    views = spec.pop("views")
    torch.manual_seed(seed)
    model = build_model(model_config(views, kind, **spec))
    ds = WindowDataset(data, "train", window=model.cfg.world.horizon + 1)
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr, eps=1e-6)
    loss_cfg = LossConfig()
    model.train()
    history, t0 = [], time.time()
    for step in range(1, steps + 1):
        idx = torch.randint(len(ds), (batch_size,), generator=g).tolist()
        batch = select_views(collate(ds.__getitems__(idx)), views)
        loss, logs = model.compute_loss(batch, loss_cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % log_every == 0 or step in (1, 10):
            history.append({"step": step, "loss": logs["loss"], "psnr": logs["psnr"],
                            "kl_context": logs["loss_kl_context"],
                            "seconds": round(time.time() - t0, 1)})
            print(f"  [{variant}] step {step:4d} loss {logs['loss']:.2f} psnr {logs['psnr']:.2f} "
                  f"kl_ctx {logs['loss_kl_context']:.3f} ({time.time() - t0:.0f}s)", flush=True)
    return model, views, history, time.time() - t0


def per_clip_mse(frames: torch.Tensor, gt: torch.Tensor, views: int) -> np.ndarray:
    """mse per clip [B] of generated frames [B*V, h, 3, H, W] against gt (views averaged)."""
    err = ((frames - gt) ** 2).flatten(1).mean(1)
    return err.view(-1, views).mean(1).numpy()


@torch.no_grad()
def evaluate(model, variant: str, views: int, data: Path, cond: int, horizon: int,
             n_clips: int, seed: int) -> dict:
    """Per-clip metrics of one model on `n_clips` test clips (module docstring); returns
    {"det": {metric: [B] array}, "sampled": {...}, "clips": B}."""
    model.eval()
    ds = WindowDataset(data, "test", window=cond + horizon, short="skip")
    idx = np.linspace(0, len(ds) - 1, min(n_clips, len(ds))).astype(int).tolist()
    batch = select_views(collate(ds.__getitems__(idx)), views)
    gt = batch.images().transpose(1, 2).flatten(0, 1)[:, cond:]  # [B*V, h, 3, H, W]
    other = shuffled(batch, variant)
    out: dict = {"clips": len(idx)}
    for name, det in (("det", True), ("sampled", False)):
        def roll(**kw):
            torch.manual_seed(seed + 1)  # the same policy noise for every model and conditioning
            return conditioned_rollout(model, batch, cond, horizon, deterministic=det, **kw)
        true = roll()
        m = {"mse_true": per_clip_mse(true.frames[:, cond:], gt, views),
             "mse_oracle": per_clip_mse(roll(mode="latent_action").frames[:, cond:], gt, views)}
        if other:
            shuf = roll(**other)
            m["mse_shuffled"] = per_clip_mse(shuf.frames[:, cond:], gt, views)
            diff = (true.frames[:, cond:] - shuf.frames[:, cond:]).abs().flatten(1).mean(1)
            m["change"] = diff.view(-1, views).mean(1).numpy()
        m["psnr_true"] = 10 * np.log10(1.0 / np.maximum(m["mse_true"], 1e-10))
        if "mse_shuffled" in m:
            m["psnr_shuffled"] = 10 * np.log10(1.0 / np.maximum(m["mse_shuffled"], 1e-10))
        out[name] = m
    return out


def summary(x: np.ndarray) -> dict:
    """mean, std (over clips) and the values, JSON-able."""
    return {"mean": float(np.mean(x)), "std": float(np.std(x)), "values": [float(v) for v in x]}


def fmt(x: np.ndarray, digits: int = 5) -> str:
    return f"{np.mean(x):.{digits}f} ± {np.std(x):.{digits}f}"


def load_or_train(variant: str, args, ckpt_dir: Optional[Path]):
    """A trained model of `variant`: from ckpt_dir/<variant>.pt with --reuse, else trained (and
    saved there when ckpt_dir is given). Returns (model, views, history, seconds)."""
    path = ckpt_dir / f"{variant}.pt" if ckpt_dir else None
    if path is not None and args.reuse and path.is_file():
        saved = torch.load(path, map_location="cpu", weights_only=False)
        if saved["steps"] != args.steps or saved["model"] != args.model:
            raise SystemExit(f"{path}: trained for {saved['steps']} steps with --model "
                             f"{saved['model']}, not {args.steps} / {args.model}; drop --reuse")
        spec = dict(VARIANTS[variant])
        views = spec.pop("views")
        model = build_model(model_config(views, args.model, **spec))
        model.load_state_dict(saved["state_dict"])
        print(f"{variant}: loaded {path}", flush=True)
        return model, views, saved["history"], saved["seconds"]
    model, views, history, seconds = train(variant, args.data, args.steps, args.batch_size,
                                           args.lr, args.seed, max(1, args.steps // 10),
                                           args.model)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"state_dict": model.state_dict(), "steps": args.steps, "model": args.model,
                    "history": history, "seconds": seconds}, path)
    return model, views, history, seconds


def compare(evals: dict, results: dict) -> None:
    """Add vs_none (the unconditioned model's per-clip mse minus each conditioned model's, and
    the fraction of clips won) to every evaluated variant once `none` is evaluated; printed
    once per variant."""
    if "none" not in evals:
        return
    for variant, ev in evals.items():
        res = results["variants"][variant]
        if variant == "none" or "vs_none" in res["det"]:
            continue
        for name in ("det", "sampled"):
            gain = evals["none"][name]["mse_true"] - ev[name]["mse_true"]
            res[name]["vs_none"] = {**summary(gain), "wins": float((gain > 0).mean())}
            print(f"{variant} [{name}] vs none: mse(none) - mse(true) = {fmt(gain)}, "
                  f"wins {100 * (gain > 0).mean():.0f}% of {len(gain)} clips", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--generator", choices=list(GENERATORS), default="pusher",
                    help="which generated data (module docstring)")
    ap.add_argument("--data", type=Path, help="dataset folder (made if absent; default "
                    + ", ".join(f"{k}: {v['data']}" for k, v in GENERATORS.items()) + ")")
    ap.add_argument("--model", choices=["check", "tiny"],
                    help="model sizes (default: check for pusher, tiny for balls-action)")
    ap.add_argument("--variants", default=None,
                    help=f"subset of {list(VARIANTS)} (default: all the data supports)")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cond", type=int, default=2)
    ap.add_argument("--horizon", type=int, default=6)
    ap.add_argument("--clips", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--ckpt-dir", type=Path, help="save each trained model as DIR/<variant>.pt")
    ap.add_argument("--reuse", action="store_true", help="load models saved in --ckpt-dir")
    ap.add_argument("--out", type=Path, help="write the results as JSON")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    gen = GENERATORS[args.generator]
    args.data = args.data or gen["data"]
    args.model = args.model or gen["model"]
    default_variants = ("none", "actions", "goal") if args.generator == "balls-action" else VARIANTS
    variants = [v.strip() for v in (args.variants or ",".join(default_variants)).split(",")
                if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        ap.error(f"--variants: unknown {bad}; choose from {list(VARIANTS)}")
    if args.reuse and not args.ckpt_dir:
        ap.error("--reuse needs --ckpt-dir")
    if not (args.data / "index.json").is_file():
        print(f"making {args.generator} data in {args.data}", flush=True)
        from lpwm.data import generators
        generators.generate(args.generator, args.data, episodes=gen["episodes"], frames=24,
                            image_size=32, seed=0)
    check_data(args.data, variants)
    results = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
               "variants": {}}
    evals = {}
    for variant in variants:
        model, views, history, seconds = load_or_train(variant, args, args.ckpt_dir)
        ev = evaluate(model, variant, views, args.data, args.cond, args.horizon, args.clips,
                      args.seed)
        evals[variant] = ev
        res = {"train_seconds": round(seconds, 1), "steps": args.steps, "history": history,
               "clips": ev["clips"]}
        for name in ("det", "sampled"):
            res[name] = {k: summary(v) for k, v in ev[name].items()}
            print(f"{variant} [{name}]: " + ", ".join(f"{k}={fmt(v)}" for k, v in ev[name].items()
                                                      if not k.startswith("psnr"))
                  + f", psnr_true={fmt(ev[name]['psnr_true'], 2)}", flush=True)
        results["variants"][variant] = res
        compare(evals, results)
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
