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
- agent_px (balls-action): mean distance in pixels between the true agent (ball 0) and the
  centroid of agent-coloured pixels in the generated frames (`agent_error`), with the true and
  the shuffled actions; agent_px_gt is the tracker's error on the ground truth frames;
- agent_cover, agent_iou (balls-action, colour-free, `agent_cover`): the fraction of the true
  agent's disc the generated frames fill with some object, and the intersection over union of
  the generated and true object pixels, with the true and the shuffled actions;
- KL(context) (actions, goal): the objective's KL between the inverse model's latent actions
  and the latent policy on test windows, with the clip's own conditioning and a shuffled one:
  lower with its own when the latent policy uses the conditioning (`context_kl`);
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

Model (`--model`): `check` (this script's small LPWM, the pusher default) or `tiny-v1`
(that preset's particles and world sizes, the balls-action default).

    python scripts/conditioning_check.py --out runs/conditioning_check.json
    python scripts/conditioning_check.py --variants none,actions --steps 300
    python scripts/conditioning_check.py --generator balls-action --data /tmp/cond/balls-action \\
        --variants none,actions --steps 1500 --clips 64 --ckpt-dir /tmp/cond/ckpt \\
        --out /tmp/cond/balls_action.json

With `--ckpt-dir` each trained model is saved as DIR/<variant>.pt (weights, Adam state, history;
read back with weights_only=True); `--reuse` loads a saved one instead of training it again (the
step count must match), `--continue` trains a saved shorter run on to `--steps`. Numbers are in docs/conditioning.md.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import fields, replace
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from lpwm.conditioning import conditioned_rollout
from lpwm.config import LossConfig, ModelConfig, ParticleConfig, WorldConfig
from lpwm.data.dataset import WindowDataset, collate
from lpwm.data.format import read_index
from lpwm.eval.protocol import copy_last_frames
from lpwm.models import build_model
from lpwm.presets import get_preset
from lpwm.types import Batch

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
    "balls-action": dict(data=Path("runs/data/balls-action32"), episodes=400, model="tiny-v1"),
}


def model_config(views: int = 1, kind: str = "check", **world) -> ModelConfig:
    """The model of `kind` at 32x32 with conditioning options `world` (WorldConfig fields).

    check: M = 16 particles, L = 8 rendered, D = 64, T = 4 (this script's original model).
    tiny-v1: that preset's model (M = 16, L = 6, D = 64, T = 4, deeper glimpse CNN).
    """
    if kind == "tiny-v1":
        m = get_preset("tiny-v1").model
        return replace(m, particles=replace(m.particles, n_views=views),
                       world=replace(m.world, language_max_len=16, **world))
    if kind != "check":
        raise ValueError(f"--model {kind!r}: choose 'check' or 'tiny-v1'")
    p = ParticleConfig(image_size=32, patch_size=8, n_particles=16, n_render=8, feat_dim=4,
                       bg_feat_dim=4, obj_ch_mult_prior=(1, 2), obj_ch_mult=(1, 2),
                       obj_base_ch=16, obj_final_cnn_ch=16, bg_ch_mult=(1, 1, 2), bg_base_ch=16,
                       bg_final_cnn_ch=16, mlp_hidden_dim=64, n_views=views)
    w = WorldConfig(horizon=4, context_dim=7, dim=64, ctx_layers=1, ctx_heads=2, dyn_layers=2,
                    dyn_heads=2, language_max_len=16, **world)
    return ModelConfig(particles=p, world=w)


def build_variant(variant: str, kind: str):
    """(model, views): a freshly initialised model of `variant` (VARIANTS) and `kind`."""
    spec = dict(VARIANTS[variant])
    views = spec.pop("views")
    return build_model(model_config(views, kind, **spec)), views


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
          log_every: int, kind: str, start: Optional[dict] = None):
    """Train one variant; returns (model, views, history, seconds, state). The same seed gives
    every variant the same initial draws for the shared modules' order and the same data order.

    `start` (a saved state, see `load_or_train`) continues a shorter run from its step + 1 to
    `steps`: its weights, history and time, its Adam state when saved (files of older versions of
    this script have none: a fresh Adam, said), and the same data order (the draws of the steps
    done are replayed). Dropout draws are not restored, so a continued run is close to, not
    bit-equal with, an uninterrupted one. `state` is what `load_or_train` saves."""
    torch.manual_seed(seed)
    model, views = build_variant(variant, kind)
    ds = WindowDataset(data, "train", window=model.cfg.world.horizon + 1)
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr, eps=1e-6)
    history, done, spent = [], 0, 0.0
    if start is not None:
        model.load_state_dict(start["state_dict"])
        if "optimizer" in start:
            opt.load_state_dict(start["optimizer"])
        history, done, spent = list(start["history"]), start["steps"], start["seconds"]
        for _ in range(done):  # the same data order as an uninterrupted run
            torch.randint(len(ds), (batch_size,), generator=g)
        print(f"  [{variant}] continuing from step {done}"
              + ("" if "optimizer" in start else " with a fresh Adam (none saved)"), flush=True)
    loss_cfg = LossConfig()
    model.train()
    t0 = time.time() - spent
    for step in range(done + 1, steps + 1):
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
    seconds = time.time() - t0
    state = {"state_dict": model.state_dict(), "optimizer": opt.state_dict(),
             "history": history, "seconds": seconds}
    return model, views, history, seconds, state


def per_clip_mse(frames: torch.Tensor, gt: torch.Tensor, views: int) -> np.ndarray:
    """mse per clip [B] of generated frames [B*V, h, 3, H, W] against gt (views averaged)."""
    err = ((frames - gt) ** 2).flatten(1).mean(1)
    return err.view(-1, views).mean(1).numpy()


def agent_error(frames: torch.Tensor, batch: Batch, cond: int) -> Optional[np.ndarray]:
    """How far the generated agent is from the true one: per clip, the mean distance in pixels
    (over the generated frames) between object 0's true position (``batch.states`` [B, F, N, 5],
    y, x in [-1, 1]) and the centroid of the agent-coloured pixels of frames [B, h, 3, H, W].

    The agent's colour is read from the last conditioning frame at its true centre. Pixels count
    with weight max(0, 1 - |pixel - colour| / 0.3); a frame with less than half a pixel of that
    colour (the agent vanished) counts its centroid at the image centre. None without states
    (pusher) or with several views.
    """
    if batch.states is None or batch.frames.shape[2] != 1:
        return None
    B, h, _, H, W = frames.shape
    pos = (batch.states[:, :, 0, :2].float() + 1.0) * torch.tensor([H, W]) / 2  # [B, F, 2] px
    gt = batch.images()[:, :, 0]  # [B, F, 3, H, W]
    yx = pos[:, cond - 1].floor().long()
    y, x = yx[:, 0].clamp(0, H - 1), yx[:, 1].clamp(0, W - 1)
    color = gt[torch.arange(B), cond - 1, :, y, x]  # [B, 3]
    dist = (frames - color[:, None, :, None, None]).norm(dim=2)  # [B, h, H, W]
    w = (1.0 - dist / 0.3).clamp(min=0.0)
    gy = (torch.arange(H, dtype=torch.float32) + 0.5)[:, None].expand(H, W)
    gx = (torch.arange(W, dtype=torch.float32) + 0.5)[None, :].expand(H, W)
    mass = w.sum((2, 3))  # [B, h]
    cy = (w * gy).sum((2, 3)) / mass.clamp(min=1e-6)
    cx = (w * gx).sum((2, 3)) / mass.clamp(min=1e-6)
    lost = mass < 0.5
    cy, cx = torch.where(lost, H / 2, cy), torch.where(lost, W / 2, cx)
    true = pos[:, cond:cond + h]
    err = torch.sqrt((cy - true[..., 0]) ** 2 + (cx - true[..., 1]) ** 2)  # [B, h]
    return err.mean(1).numpy()


def occupancy(frames: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """Which pixels of frames [B, h, 3, H, W] show an object: bool [B, h, H, W], the colour more
    than 0.15 (RGB distance) from the clip's background colour background [B, 3]."""
    return (frames - background[:, None, :, None, None]).norm(dim=2) > 0.15


def agent_cover(frames: torch.Tensor, batch: Batch, cond: int) -> Optional[dict]:
    """Colour-free agent and object placement (a model may draw the right shapes in the wrong
    colours early in training, which defeats `agent_error`): per clip, averaged over the
    generated frames [B, h, 3, H, W],

    - cover: the fraction of the true agent's disc (object 0's centre and radius from
      ``batch.states``) that the generated frame fills with some object;
    - iou: the intersection over union of the generated and the true object pixels (all objects;
      a smeared or misplaced prediction lowers it).

    The background colour is the median colour of the last conditioning frame. None without
    states or with several views."""
    if batch.states is None or batch.frames.shape[2] != 1:
        return None
    B, h, _, H, W = frames.shape
    gt = batch.images()[:, :, 0]  # [B, F, 3, H, W]
    background = gt[:, cond - 1].flatten(2).median(dim=2).values  # [B, 3]
    pred_occ = occupancy(frames, background)
    true_occ = occupancy(gt[:, cond:cond + h], background)
    st = batch.states[:, cond:cond + h, 0].float()  # [B, h, 5]: y, x, vy, vx, radius in [-1, 1]
    cy, cx = (st[..., 0] + 1) * H / 2, (st[..., 1] + 1) * W / 2
    r = st[..., 4] * H / 2
    gy = (torch.arange(H, dtype=torch.float32) + 0.5)[:, None]
    gx = (torch.arange(W, dtype=torch.float32) + 0.5)[None, :]
    disc = ((gy - cy[..., None, None]) ** 2 + (gx - cx[..., None, None]) ** 2
            <= r[..., None, None] ** 2)  # [B, h, H, W]
    cover = (pred_occ & disc).sum((2, 3)) / disc.sum((2, 3)).clamp(min=1)
    inter = (pred_occ & true_occ).sum((2, 3)).float()
    union = (pred_occ | true_occ).sum((2, 3)).clamp(min=1).float()
    return {"cover": cover.mean(1).numpy(), "iou": (inter / union).mean(1).numpy()}


def agent_metrics(frames: torch.Tensor, batch: Batch, cond: int) -> dict:
    """{"px": `agent_error`, "cover", "iou": `agent_cover`} per clip of generated frames
    [B, h, 3, H, W]; {} without states or with several views."""
    px = agent_error(frames, batch, cond)
    return {} if px is None else {"px": px, **agent_cover(frames, batch, cond)}


def test_clips(data: Path, window: int, n_clips: int) -> Batch:
    """`n_clips` windows of `window` frames spread evenly over the test split, as one batch."""
    ds = WindowDataset(data, "test", window=window, short="skip")
    idx = np.linspace(0, len(ds) - 1, min(n_clips, len(ds))).astype(int).tolist()
    return collate(ds.__getitems__(idx))


@torch.no_grad()
def evaluate(model, variant: str, views: int, data: Path, cond: int, horizon: int,
             n_clips: int, seed: int) -> dict:
    """Per-clip metrics of one model on `n_clips` test clips (module docstring); returns
    {"det": {metric: [B] array}, "sampled": {...}, "clips": B}."""
    model.eval()
    batch = select_views(test_clips(data, cond + horizon, n_clips), views)
    B = batch.frames.shape[0]
    gt = batch.images().transpose(1, 2).flatten(0, 1)[:, cond:]  # [B*V, h, 3, H, W]
    other = shuffled(batch, variant)
    out: dict = {"clips": B}
    gt_err = agent_error(gt.view(B, views, *gt.shape[1:])[:, 0], batch, cond)
    if gt_err is not None:  # the tracker on the ground truth itself: its own error
        out["agent_px_gt"] = gt_err
    for name, det in (("det", True), ("sampled", False)):
        def roll(det=det, **kw):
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
        for key, r in (("true", true), ("shuffled", shuf if other else None)):
            if r is not None:
                for k, v in agent_metrics(r.frames[:, cond:], batch, cond).items():
                    m[f"agent_{k}_{key}"] = v
        m["psnr_true"] = 10 * np.log10(1.0 / np.maximum(m["mse_true"], 1e-10))
        if "mse_shuffled" in m:
            m["psnr_shuffled"] = 10 * np.log10(1.0 / np.maximum(m["mse_shuffled"], 1e-10))
        out[name] = m
    return out


def take(batch: Batch, i: int) -> Batch:
    """Clip i of a batch, as a batch of one."""
    kw = {}
    for f in fields(batch):
        v = getattr(batch, f.name)
        kw[f.name] = v[i:i + 1] if isinstance(v, torch.Tensor) else ([v[i]] if isinstance(v, list) else v)
    return Batch(**kw)


@torch.no_grad()
def context_kl(model, variant: str, views: int, data: Path, n_clips: int, seed: int) -> Optional[dict]:
    """Does the latent policy use its conditioning? Per test window of T + 1 frames, the
    training objective's KL(context) (the inverse model's latent actions against the
    conditioned latent policy, nats) with the clip's own actions or goal and with another
    clip's (rolled by half the clips, as `shuffled`); the same noise for both. A policy that
    uses the conditioning gets the lower KL with the clip's own. None for `none` and language."""
    if variant not in ("actions", "views2", "goal"):
        return None
    model.eval()
    full = select_views(test_clips(data, model.cfg.world.horizon + 1, n_clips), views)
    other = replace(full, **shuffled(full, variant))
    out = {"kl_true": [], "kl_shuffled": []}
    for i in range(full.frames.shape[0]):
        for key, b in (("kl_true", full), ("kl_shuffled", other)):
            torch.manual_seed(seed + 2)
            _, logs = model.compute_loss(take(b, i), LossConfig())
            out[key].append(float(logs["loss_kl_context"]))
    return {k: np.asarray(v) for k, v in out.items()}


def copy_last(data: Path, cond: int, horizon: int, n_clips: int) -> dict:
    """The copy-last-frame baseline on the same test clips (first view): per-clip mse and, with
    states, agent_px."""
    batch = test_clips(data, cond + horizon, n_clips)
    x = batch.images()[:, :, 0]  # [B, F, 3, H, W]
    pred = copy_last_frames(x, cond, horizon)[:, cond:]
    out = {"mse": ((pred - x[:, cond:]) ** 2).flatten(1).mean(1).numpy()}
    out.update({f"agent_{k}": v for k, v in agent_metrics(pred, batch, cond).items()})
    return out


def summary(x: np.ndarray) -> dict:
    """mean, std (over clips) and the values, JSON-able."""
    return {"mean": float(np.mean(x)), "std": float(np.std(x)), "values": [float(v) for v in x]}


def fmt(x: np.ndarray, digits: int = 5) -> str:
    return f"{np.mean(x):.{digits}f} ± {np.std(x):.{digits}f}"


def load_or_train(variant: str, args, ckpt_dir: Optional[Path]):
    """A trained model of `variant`: from ckpt_dir/<variant>.pt with --reuse (trained for
    --steps), continued from a shorter saved run with --continue, else trained; saved to
    ckpt_dir when given (read back with weights_only=True). Returns (model, views, history,
    seconds)."""
    path = ckpt_dir / f"{variant}.pt" if ckpt_dir else None
    saved = None
    if path is not None and (args.reuse or args.continue_) and path.is_file():
        saved = torch.load(path, map_location="cpu", weights_only=True)
        if saved["model"] != args.model:
            raise SystemExit(f"{path}: trained with --model {saved['model']}, not {args.model}")
        if saved["steps"] > args.steps or (not args.continue_ and saved["steps"] != args.steps):
            raise SystemExit(f"{path}: trained for {saved['steps']} steps, not {args.steps}; "
                             + ("raise --steps" if args.continue_ else
                                "drop --reuse, or --continue to train on to --steps"))
    if saved is not None and saved["steps"] == args.steps:
        model, views = build_variant(variant, args.model)
        model.load_state_dict(saved["state_dict"])
        print(f"{variant}: loaded {path}", flush=True)
        return model, views, saved["history"], saved["seconds"]
    model, views, history, seconds, state = train(
        variant, args.data, args.steps, args.batch_size, args.lr, args.seed,
        max(1, args.steps // 10), args.model, start=saved)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".pt.tmp")
        torch.save({**state, "steps": args.steps, "model": args.model}, tmp)
        tmp.replace(path)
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
            for key, sign in (("agent_px", -1.0), ("agent_cover", 1.0)):  # px: lower is better
                if f"{key}_true" not in ev[name]:
                    continue
                d = sign * (ev[name][f"{key}_true"] - evals["none"][name][f"{key}_true"])
                res[name][f"{key}_vs_none"] = {**summary(d), "wins": float((d > 0).mean())}
                print(f"{variant} [{name}] vs none: {key} gain = {fmt(d, 3)}, "
                      f"wins {100 * (d > 0).mean():.0f}%", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--generator", choices=list(GENERATORS), default="pusher",
                    help="which generated data (module docstring)")
    ap.add_argument("--data", type=Path, help="dataset folder (made if absent; default "
                    + ", ".join(f"{k}: {v['data']}" for k, v in GENERATORS.items()) + ")")
    ap.add_argument("--model", choices=["check", "tiny-v1"],
                    help="model sizes (default: check for pusher, tiny-v1 for balls-action)")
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
    ap.add_argument("--continue", dest="continue_", action="store_true",
                    help="train models saved in --ckpt-dir with fewer steps on to --steps")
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
    base = copy_last(args.data, args.cond, args.horizon, args.clips)
    results["copy_last"] = {k: summary(v) for k, v in base.items()}
    print("copy-last baseline: " + ", ".join(f"{k}={fmt(v)}" for k, v in base.items()), flush=True)
    evals = {}
    for variant in variants:
        model, views, history, seconds = load_or_train(variant, args, args.ckpt_dir)
        ev = evaluate(model, variant, views, args.data, args.cond, args.horizon, args.clips,
                      args.seed)
        evals[variant] = ev
        res = {"train_seconds": round(seconds, 1), "steps": args.steps, "history": history,
               "clips": ev["clips"]}
        if "agent_px_gt" in ev:
            res["agent_px_gt"] = summary(ev["agent_px_gt"])
        for name in ("det", "sampled"):
            res[name] = {k: summary(v) for k, v in ev[name].items()}
            print(f"{variant} [{name}]: " + ", ".join(f"{k}={fmt(v)}" for k, v in ev[name].items()
                                                      if not k.startswith("psnr"))
                  + f", psnr_true={fmt(ev[name]['psnr_true'], 2)}", flush=True)
        kl = context_kl(model, variant, views, args.data, args.clips, args.seed)
        if kl is not None:
            gap = kl["kl_shuffled"] - kl["kl_true"]
            res["context_kl"] = {**{k: summary(v) for k, v in kl.items()},
                                 "gap": {**summary(gap), "wins": float((gap > 0).mean())}}
            print(f"{variant} KL(context): own {fmt(kl['kl_true'], 3)}, shuffled "
                  f"{fmt(kl['kl_shuffled'], 3)}, lower with its own in {100 * (gap > 0).mean():.0f}% "
                  f"of {len(gap)} windows", flush=True)
        results["variants"][variant] = res
        compare(evals, results)
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
