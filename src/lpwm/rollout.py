"""Rollouts of the world model (paper Sec. 4 "generation"; reference-spec 3, fixtures README 4.6).

`rollout(model, clip, cond, horizon, mode)` follows the reference's `sample_from_x`: the `cond`
first frames are encoded with means; latent actions inside the conditioning window come from the
inverse head; later ones from the latent policy ("policy") or from the inverse head on the
ground-truth clip ("latent_action"); the context and dynamics see the last <= T frames.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from lpwm.world_model import WorldModel, sample_gauss


@dataclass
class Rollout:
    """A generated clip: `frames` [B, c+h, C, H, W] (the c conditioning frames reconstructed,
    then h generated), particle states [B, c+h, M, ·], bg [B, c+h, d_bg], latent actions
    `z_context` [B, c+h-1, M+1, d_c] (index j: transition j -> j+1) and the particles rendered
    in generated frames `render_idx_generated` [B, h, L]."""

    frames: torch.Tensor
    z_pos: torch.Tensor
    z_scale: torch.Tensor
    z_transp: torch.Tensor
    z_depth: torch.Tensor
    z_feat: torch.Tensor
    z_bg: torch.Tensor
    z_context: torch.Tensor
    render_idx_generated: torch.Tensor
    cond_render_idx: torch.Tensor
    goal_proj: Optional[torch.Tensor] = None


def rollout(model: "WorldModel", clip, cond, horizon, mode, deterministic, actions, lang, goal):
    """Reference `sample_from_x` semantics (reference-spec 3 and fixtures README 4.6), with each
    ground-truth frame encoded once instead of once per step."""
    T = model.cfg.world.horizon
    if not 1 <= cond <= T + 1:
        raise ValueError(f"cond={cond} must be in [1, T+1={T + 1}]")
    need = cond + horizon if mode == "latent_action" else cond
    if clip.shape[1] < need:
        raise ValueError(f"clip has {clip.shape[1]} frames; mode={mode!r} with cond={cond} and "
                         f"horizon={horizon} needs {need}")
    n_total = cond + horizon
    if actions is not None and actions.shape[1] < n_total:
        actions = torch.cat([actions, actions[:, -1:].expand(-1, n_total - actions.shape[1], -1)], 1)
    goal_proj = model.goal_projection(goal) if goal is not None else None
    gt = model.encode(clip[:, :need], deterministic=True)
    keys = ("z_pos", "z_scale", "z_transp", "z_depth", "z_feat", "z_bg")
    hist = {k: getattr(gt, k)[:, :cond] for k in keys}

    def ctx_on(states, lo, hi):
        return model.context(*(states[k][:, lo:hi] for k in ("z_pos", "z_scale", "z_transp", "z_depth", "z_feat", "z_bg")),
                             actions=None if actions is None else actions[:, lo:hi], lang=lang, goal_proj=goal_proj)

    c0 = ctx_on(hist, 0, cond)
    z_ctx = [sample_gauss(c0.post_mu, c0.post_logvar, deterministic)[:, 1:cond]]  # transitions 0..cond-2
    if mode == "latent_action":
        gts = {k: getattr(gt, k) for k in keys}
        for n in range(cond - 1, n_total - 1):
            lo = max(0, n + 1 - T)
            c = ctx_on(gts, lo, n + 2)
            z_ctx.append(sample_gauss(c.post_mu[:, -1:], c.post_logvar[:, -1:], deterministic))
    z_ctx = torch.cat(z_ctx, 1) if z_ctx[0].shape[1] or len(z_ctx) > 1 else z_ctx[0]
    gen_idx = []
    for n in range(cond - 1, n_total - 1):
        lo = max(0, n + 1 - T)
        if mode == "policy":
            c = ctx_on(hist, lo, n + 1)
            z_new = sample_gauss(c.prior_mu[:, -1:], c.prior_logvar[:, -1:], deterministic)
            z_ctx = torch.cat([z_ctx, z_new], 1)
        d = model.dynamics(*(hist[k][:, lo:n + 1] for k in keys), z_ctx[:, lo:n + 1]).last()
        new = dict(z_pos=d.pos_mu, z_scale=d.scale_mu, z_depth=d.depth_mu, z_feat=d.feat_mu, z_bg=d.bg_mu,
                   z_transp=(d.transp_a / (d.transp_a + d.transp_b))[..., None])
        hist = {k: torch.cat([hist[k], new[k]], 1) for k in keys}
    cond_rend = model.decode_selected(*(hist[k][:, :cond] for k in ("z_pos", "z_scale", "z_feat", "z_transp", "z_depth", "z_bg")),
                                      gt.render_idx[:, :cond])
    frames = [cond_rend.rec]
    idx = WorldModel.generated_render_idx(hist["z_transp"][:, cond:], model.cfg.particles.n_render)
    if horizon > 0:
        gen = model.decode_selected(*(hist[k][:, cond:] for k in ("z_pos", "z_scale", "z_feat", "z_transp", "z_depth", "z_bg")), idx)
        frames.append(gen.rec)
    return Rollout(frames=torch.cat(frames, 1), z_context=z_ctx, render_idx_generated=idx,
                   cond_render_idx=gt.render_idx[:, :cond], goal_proj=goal_proj, **hist)


