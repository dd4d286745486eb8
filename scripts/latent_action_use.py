"""How much does a trained LPWM's dynamics rely on its latent actions, and through what?

For random training windows (T+1 frames) of a split, the teacher-forced dynamics KL of the
training objective (`lpwm.objective.elbo`, per attribute) is computed with the same posterior
particles three times, changing only the latent actions fed to the dynamics:

- inverse: the inverse head's samples, as in training (the objective's own value);
- policy means: the latent policy's means p(z_c^t | z^<=t, goal), what a rollout without
  sampling gives the dynamics;
- zeros: no latent action at all.

`--frames 2` uses two-frame windows: one transition, no history for the dynamics to predict the
motion from. With actions in the data, the particles switching on or off per transition
(transparency mean crossing 0.5) are also counted, for small and for large actions.

The gap between "zeros" and "inverse" is what the latent actions tell the dynamics; the
per-attribute columns say through what (positions, transparency, scale, ...); the gap between
"policy means" and "inverse" is what the latent policy fails to predict. The context KL of the
objective is printed too. Numbers are nats as the objective weighs them (summed over a
window's T transitions and divided by its T+1 frames, episode padding masked), averaged over the
windows.

    python scripts/latent_action_use.py runs/pusher --data data_local/pusher --split val
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from lpwm.data.dataset import WindowDataset, collate
from lpwm.eval.loading import load_checkpoint_model
from lpwm.objective import elbo
from lpwm.utils import sample_gauss
from lpwm.world_model import WorldOutput

TERMS = {"total": "kl_dyn", "positions": "loss_kl_kp_dyn", "transparency": "loss_kl_obj_on_dyn",
         "scale": "loss_kl_scale_dyn", "depth": "loss_kl_depth_dyn", "features": "loss_kl_feat_dyn"}
FEEDS = ("inverse", "policy means", "zeros")


@torch.no_grad()
def measure(world, cfg, batch) -> dict[str, dict[str, float]]:
    """{feed: {term: value}} for one batch (`lpwm.types.Batch`) of windows."""
    x = batch.images()
    b, f, v = x.shape[:3]
    x = x.transpose(1, 2).flatten(0, 1)  # [B*V, F, 3, H, W], view inner
    valid = batch.valid.repeat_interleave(v, 0) if batch.valid is not None else None
    goal = batch.goal_images().flatten(0, 1) if cfg.model.world.goal_condition else None
    post = world.encode(x)
    rend = world.decode_selected(post.state, post.render_idx)
    gp = world.goal_projection(goal) if goal is not None else None
    ctx = world.context(post.state, goal_proj=gp)
    feeds = {"inverse": sample_gauss(ctx.post_mu, ctx.post_logvar, False)[:, 1:],
             "policy means": ctx.prior_mu[:, :-1],
             "zeros": torch.zeros_like(ctx.post_mu[:, 1:])}
    out = {}
    for name, zc in feeds.items():
        dyn = world.dynamics(post.state[:, :f - 1], zc)
        wo = WorldOutput(post=post, rec=rend.rec, render=rend, ctx=ctx, dyn=dyn)
        _, logs = elbo(wo, x, cfg.model.particles, cfg.loss, valid=valid,
                       perceptual=world.perceptual(cfg.loss))
        out[name] = {k: float(logs[key]) for k, key in TERMS.items()}
        out[name]["context KL"] = float(logs["loss_kl_context"])
    return out


@torch.no_grad()
def switches(world, batch) -> tuple[torch.Tensor, torch.Tensor]:
    """(particles switching on or off per real transition [n], |action| [n]) of a batch with
    actions, from the posterior transparency means (crossing 0.5); the first view only."""
    x = batch.images()[:, :, 0]  # [B, F, 3, H, W]
    enc = world.encode(x, deterministic=True)
    on = (enc.transp_a / (enc.transp_a + enc.transp_b))[..., 0] > 0.5  # [B, F, M]
    flips = (on[:, 1:] != on[:, :-1]).sum(-1).float()  # [B, F-1]
    size = batch.actions[:, :-1].float().norm(dim=-1)
    real = batch.valid[:, 1:] if batch.valid is not None else torch.ones_like(size, dtype=torch.bool)
    return flips[real], size[real]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="an `lpwm train` run folder or checkpoint folder")
    ap.add_argument("--data", required=True, help="dataset folder")
    ap.add_argument("--split", default="val")
    ap.add_argument("--windows", type=int, default=512, help="random windows to average over")
    ap.add_argument("--frames", type=int, help="frames per window, 2 <= F <= T+1 (default T+1)")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    world, cfg = load_checkpoint_model(args.checkpoint)
    if not world.dynamic:
        raise SystemExit(f"{args.checkpoint}: a single-image DLP has no dynamics to measure")
    if cfg.model.world.action_dim or cfg.model.world.language_dim:
        raise SystemExit(f"{args.checkpoint}: this script feeds no actions or language; use a "
                         "goal-conditioned or unconditioned world model")
    T = cfg.model.world.horizon
    frames = args.frames or T + 1
    if not 2 <= frames <= T + 1:
        raise SystemExit(f"--frames {frames}: expected 2 <= frames <= T+1 = {T + 1}")
    data = WindowDataset(args.data, args.split, window=frames, short="skip")
    rng = np.random.default_rng(args.seed)
    idx = rng.choice(len(data), size=min(args.windows, len(data)), replace=False)
    torch.manual_seed(args.seed)
    sums: dict[str, dict[str, float]] = {}
    flips, sizes = [], []
    for s in range(0, len(idx), args.batch):
        chunk = idx[s:s + args.batch]
        batch = collate([data[int(i)] for i in chunk])
        res = measure(world, cfg, batch)
        if batch.actions is not None:
            f, a = switches(world, batch)
            flips.append(f)
            sizes.append(a)
        for feed, terms in res.items():
            acc = sums.setdefault(feed, {})
            for k, val in terms.items():
                acc[k] = acc.get(k, 0.0) + val * len(chunk)
    cols = list(TERMS) + ["context KL"]
    print(f"{len(idx)} windows of {frames} frames of {args.split!r}; dynamics KL by the latent "
          "actions fed (nats)")
    print(f"{'latent actions':<14} " + " ".join(f"{c:>12}" for c in cols))
    for feed in FEEDS:
        print(f"{feed:<14} " + " ".join(f"{sums[feed][c] / len(idx):>12.3f}" for c in cols))
    if flips:
        f, a = torch.cat(flips), torch.cat(sizes)
        for name, m in (("|a| < 0.2", a < 0.2), ("|a| > 0.8", a > 0.8), ("all", a >= 0)):
            if m.any():
                print(f"particles switching on or off per transition, {name}: "
                      f"{float(f[m].mean()):.2f} ({int(m.sum())} transitions)")


if __name__ == "__main__":
    main()
