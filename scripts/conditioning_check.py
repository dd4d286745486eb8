"""Does each conditioning train, and does it change (and improve) the predictions?

Trains small LPWMs for a few hundred steps on the CPU on `pusher` data (actions, instructions,
goal images, two views; `lpwm data make pusher`), one per conditioning plus an unconditioned
one, with the same seed, data order and size, then rolls out held-out clips in policy mode
(latent actions from the latent policy, as at generation time) and reports

- mse_true: mean squared error of the generated frames against the ground truth, with the
  clip's own conditioning;
- mse_shuffled: the same with the conditioning of another clip (actions / instruction / goal
  rolled by one in the batch): if the model follows its conditioning, the error rises;
- change: mean |frames(true) - frames(shuffled)|, how much the conditioning moves the prediction;
- mse_oracle: latent actions inferred from the ground truth (mode "latent_action"), a floor;
- the unconditioned model's mse_true is the bar the conditioned models must beat.

    python scripts/conditioning_check.py --out runs/conditioning_check.json
    python scripts/conditioning_check.py --variants none,actions --steps 300

Numbers from one run are in docs/conditioning.md.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from lpwm.conditioning import conditioned_rollout
from lpwm.config import LossConfig, ModelConfig, ParticleConfig, WorldConfig
from lpwm.data.dataset import WindowDataset, collate
from lpwm.world_model import build_model

VARIANTS = {
    "none": dict(views=1),
    "actions": dict(views=1, action_dim=2),
    "language": dict(views=1, language_dim=384),
    "goal": dict(views=1, goal_condition=True),
    "views2": dict(views=2, action_dim=2),
}


def model_config(views: int = 1, **world) -> ModelConfig:
    """A small LPWM at 32x32: M = 16 particles, L = 8 rendered, D = 64, T = 4."""
    p = ParticleConfig(image_size=32, patch_size=8, n_particles=16, n_render=8, feat_dim=4,
                       bg_feat_dim=4, obj_ch_mult_prior=(1, 2), obj_ch_mult=(1, 2),
                       obj_base_ch=16, obj_final_cnn_ch=16, bg_ch_mult=(1, 1, 2), bg_base_ch=16,
                       bg_final_cnn_ch=16, mlp_hidden_dim=64, n_views=views)
    w = WorldConfig(horizon=4, context_dim=7, dim=64, ctx_layers=1, ctx_heads=2, dyn_layers=2,
                    dyn_heads=2, language_max_len=16, **world)
    return ModelConfig(particles=p, world=w)


def select_views(batch, views: int):
    """Keep the first `views` views of a batch (frames and goal)."""
    if batch.frames.shape[2] == views:
        return batch
    return replace(batch, frames=batch.frames[:, :, :views].contiguous(),
                   goal=None if batch.goal is None else batch.goal[:, :views].contiguous())


def shuffled(batch, variant: str):
    """The batch with the conditioning of the next clip (rolled by one)."""
    roll = lambda t: None if t is None else torch.roll(t, 1, 0)  # noqa: E731
    if variant in ("actions", "views2"):
        return dict(actions=roll(batch.actions))
    if variant == "language":
        return dict(instruction=batch.instruction[-1:] + batch.instruction[:-1])
    if variant == "goal":
        return dict(goal=roll(batch.goal))
    return {}


def train(variant: str, data: Path, steps: int, batch_size: int, lr: float, seed: int, log_every: int):
    spec = dict(VARIANTS[variant])
    views = spec.pop("views")
    torch.manual_seed(seed)
    model = build_model(model_config(views, **spec))
    ds = WindowDataset(data, "train", window=5)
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
        if step % log_every == 0 or step == 1:
            history.append({"step": step, "loss": logs["loss"], "psnr": logs["psnr"],
                            "kl_context": logs["loss_kl_context"]})
            print(f"  [{variant}] step {step:4d} loss {logs['loss']:.2f} psnr {logs['psnr']:.2f} "
                  f"({time.time() - t0:.0f}s)", flush=True)
    return model, views, history, time.time() - t0


@torch.no_grad()
def evaluate(model, variant: str, views: int, data: Path, cond: int, horizon: int, n_clips: int):
    model.eval()
    ds = WindowDataset(data, "test", window=cond + horizon, short="skip")
    idx = np.linspace(0, len(ds) - 1, min(n_clips, len(ds))).astype(int).tolist()
    batch = select_views(collate(ds.__getitems__(idx)), views)
    gt = batch.images().transpose(1, 2).flatten(0, 1)[:, cond:]  # [B*V, h, 3, H, W]

    def mse(roll):
        return float(((roll.frames[:, cond:] - gt) ** 2).mean())

    true = conditioned_rollout(model, batch, cond, horizon)
    out = {"mse_true": mse(true),
           "mse_oracle": mse(conditioned_rollout(model, batch, cond, horizon, mode="latent_action"))}
    other = shuffled(batch, variant)
    if other:
        shuf = conditioned_rollout(model, batch, cond, horizon, **other)
        out["mse_shuffled"] = mse(shuf)
        out["change"] = float((true.frames[:, cond:] - shuf.frames[:, cond:]).abs().mean())
    out["clips"] = len(idx)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path("runs/data/pusher32"),
                    help="pusher dataset (made with 60 episodes of 24 frames at 32x32 if absent)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"subset of {list(VARIANTS)}")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cond", type=int, default=2)
    ap.add_argument("--horizon", type=int, default=6)
    ap.add_argument("--clips", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, help="write the results as JSON")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        ap.error(f"unknown variants {bad}; choose from {list(VARIANTS)}")
    if not (args.data / "index.json").is_file():
        print(f"making pusher data in {args.data}", flush=True)
        from lpwm.data.generators.pusher import generate
        generate(args.data, episodes=60, frames=24, image_size=32, seed=0)
    results = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
               "variants": {}}
    for variant in variants:
        model, views, history, seconds = train(variant, args.data, args.steps, args.batch_size,
                                               args.lr, args.seed, max(1, args.steps // 6))
        ev = evaluate(model, variant, views, args.data, args.cond, args.horizon, args.clips)
        results["variants"][variant] = {"train_seconds": round(seconds, 1), "history": history, **ev}
        print(f"{variant}: " + ", ".join(f"{k}={v:.5f}" if isinstance(v, float) else f"{k}={v}"
                                         for k, v in ev.items()), flush=True)
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
