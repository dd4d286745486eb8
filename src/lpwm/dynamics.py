"""Dynamics module: p(z^{t+1} | z^{<=t}, z_c^{<=t}) (paper Sec. 4.1; docs/reference.md §3.2,
reference `DLPDynamics` and `ParticleFeatureDecoderDyn`).

Tokens per frame: M particle tokens (`ParticleTokenProjection`, "features" order) plus a shared
particle embedding, and one background token plus a background embedding. Every token is
conditioned (AdaLN) on its own latent action:

    c = GELU(context_proj(z_c)) + pos_p_embeddings[token] (+ temporal embedding)

(with ``pos_embed="additive"`` the token and frame embeddings are added to the tokens instead,
and with ``ctx_pool`` one global latent action per frame conditions every token; paper Appendix
"Ablation Analysis"), and the causal spatio-temporal transformer turns frame t into the prior of frame t+1. Output
parameterisation (all absolute, not deltas):

- position  mu = patch centre + max_delta * tanh(raw), with its logvar;
- scale     mu = raw + scale_anchor (a logit; the anchor is 0 in the reference models, the head's
  bias carries logit(0.75 * anchor_s) at init), with its logvar;
- transparency: one logit y, g = sigmoid(y), a = exp((1-g) ln r_min + g ln r_max),
  b = exp(g ln r_min + (1-g) ln r_max);
- depth, features, background: (mu, logvar).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from lpwm.config import ParticleConfig, WorldConfig
from lpwm.context import additive_frame_embedding, merge_views, split_views
from lpwm.nn.layers import mlp2
from lpwm.nn.tokens import ParticleTokenProjection, patch_origins
from lpwm.nn.transformer import KVCache, Modulations, SpatioTemporalTransformer
from lpwm.particles.model import beta_from_logit
from lpwm.types import ParticleState


@dataclass
class DynamicsOut:
    """Prior of frames 1..T from frames 0..T-1: particle fields [B, T, M, d], Beta parameters
    transp_a, transp_b [B, T, M] (no trailing axis, as the reference), bg [B, T, d_bg]."""

    pos_mu: torch.Tensor
    pos_logvar: torch.Tensor
    scale_mu: torch.Tensor
    scale_logvar: torch.Tensor
    depth_mu: torch.Tensor
    depth_logvar: torch.Tensor
    transp_a: torch.Tensor
    transp_b: torch.Tensor
    feat_mu: torch.Tensor
    feat_logvar: torch.Tensor
    bg_mu: torch.Tensor
    bg_logvar: torch.Tensor

    def last(self) -> DynamicsOut:
        """The prediction from the last input frame only (time axis kept, length 1)."""
        return DynamicsOut(*(getattr(self, f)[:, -1:] for f in self.__dataclass_fields__))

    def mean(self) -> ParticleState:
        """The predicted frames as a state [B, T, M, ·]: the Gaussian means, and the Beta mean
        a / (a + b) as the transparency (what rollouts generate; docs/reference.md §5)."""
        return ParticleState(pos=self.pos_mu, scale=self.scale_mu,
                             transp=(self.transp_a / (self.transp_a + self.transp_b))[..., None],
                             depth=self.depth_mu, feat=self.feat_mu, bg=self.bg_mu)


class DynamicsHeads(nn.Module):
    """Output heads (reference `ParticleFeatureDecoderDyn`), each Linear -> GELU -> Linear.

    fg: [..., M, D] -> position raw (2 mu + 2 logvar), scale (2 + 2), transparency logit (1),
    depth (1 + 1), features (d_obj + d_obj); bg: [..., D] -> bg_backbone (Linear, GELU) ->
    bg_features_head (d_bg + d_bg).
    """

    def __init__(self, dim: int, hidden: int, feat_dim: int, bg_feat_dim: int, anchor_s: float):
        super().__init__()
        self.offset_xy_head = mlp2(dim, hidden, 4)
        self.scale_xy_head = mlp2(dim, hidden, 4)
        self.obj_on_head = mlp2(dim, hidden, 1)
        self.depth_head = mlp2(dim, hidden, 2)
        self.features_head = mlp2(dim, hidden, 2 * feat_dim)
        self.bg_backbone = nn.Sequential(nn.Linear(dim, hidden), nn.GELU())
        self.bg_features_head = nn.Linear(hidden, 2 * bg_feat_dim)
        # the reference's init: start near the prior's mean. Its scale bias is the plain logit of
        # q = 0.75 * anchor_s + 1e-5 (not `lpwm.particles.model.logit`, whose 1e-5 sits in the
        # denominator instead).
        q = 0.75 * anchor_s + 1e-5
        with torch.no_grad():
            for head, mu_bias, lv_bias in ((self.offset_xy_head, 0.0, math.log(0.1 ** 2)),
                                           (self.scale_xy_head, math.log(q / (1 - q)),
                                            math.log(0.2 ** 2))):
                head[-1].weight.zero_()
                head[-1].bias[:2].fill_(mu_bias)
                head[-1].bias[2:].fill_(lv_bias)

    @torch.no_grad()
    def zero_changes(self) -> None:
        """Zero the mean outputs of the attribute heads (``prior_residual``: the untrained prior
        then predicts no change); the log-variances and the transparency head keep their
        initialisation."""
        for last in (self.offset_xy_head[-1], self.scale_xy_head[-1], self.depth_head[-1],
                     self.features_head[-1], self.bg_features_head):
            n_mu = last.out_features // 2
            last.weight[:n_mu].zero_()
            last.bias[:n_mu].zero_()


class LatentDynamicsBase(nn.Module):
    """The dynamics backbone on any per-view tokens: AdaLN condition from the latent actions,
    token (and view) embeddings and the causal spatio-temporal transformer (module docstring).

    Args:
        world: D = ``dim``, d_c = ``context_dim``, ``dyn_layers``/``dyn_heads``, block size =
            ``horizon``, ``dropout``, ``pos_embed``.
        n_tokens: tokens per view and frame (M+1 for particles and background, M for patches).
        n_views: V. std: init std of the learned embeddings.

    Latent actions z_context [B*V, T, n, d_c] are per token; [B*V, T, 1, d_c] (``ctx_pool``) is
    one global latent action per frame, broadcast to every token.
    """

    def __init__(self, world: WorldConfig, n_tokens: int, n_views: int, std: float):
        super().__init__()
        d, v = world.dim, n_views
        self.n_tokens, self.n_views = n_tokens, v
        self.additive = world.pos_embed == "additive"
        self.context_proj = nn.Linear(world.context_dim, d)
        self.pos_p_embeddings = nn.Parameter(std * torch.randn(1, v * n_tokens, 1, d))
        self.view_embeddings = nn.Parameter(std * torch.randn(1, v, 1, 1, d)) if v > 1 else None
        self.transformer = SpatioTemporalTransformer(d, world.dyn_heads, world.dyn_layers,
                                                     world.horizon, d, world.dropout,
                                                     causal=True, init_std=std)
        self.frame_embeddings = (additive_frame_embedding(self.transformer, world.horizon, d, std)
                                 if self.additive else None)

    def condition(self, x: torch.Tensor, z_context: torch.Tensor, start: int = 0
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-view tokens x [B*V, T, n, D] and latent actions [B*V, T, n or 1, d_c] -> tokens
        and AdaLN condition, both [B, T, V*n, D] (views merged; the AdaLN frame embedding is
        added by the transformer). ``start``: index of the first frame (additive mode)."""
        c = F.gelu(self.context_proj(z_context))
        if c.shape[-2] != x.shape[-2]:  # a global latent action: the same for every token
            c = c.expand(-1, -1, x.shape[-2], -1)
        if self.n_views > 1:
            x = merge_views(x, self.n_views, self.view_embeddings.transpose(1, 2))
            c = merge_views(c, self.n_views)
        pe = self.pos_p_embeddings.transpose(1, 2)
        if self.additive:
            return x + pe + self.frame_embeddings[:, start:start + x.shape[1]], c
        return x, c + pe

    def backbone(self, x: torch.Tensor, z_context: torch.Tensor,
                 cache: Optional[KVCache] = None, last_only: bool = False) -> torch.Tensor:
        """Teacher-forced pass: [B*V, T, n, D] tokens -> [B*V, T, n, D] outputs (views split);
        last_only: only the last frame's outputs [B*V, 1, n, D]
        (`SpatioTemporalTransformer.forward`)."""
        h = self.transformer(*self.condition(x, z_context), cache, last_only=last_only)
        return split_views(h, self.n_views) if self.n_views > 1 else h

    def backbone_mods(self, x: torch.Tensor, mods: Modulations,
                      cache: Optional[KVCache] = None, last_only: bool = False) -> torch.Tensor:
        """`backbone` (or `backbone_step` with a filled cache) on tokens and modulations already
        conditioned (`condition`, then the transformer's `frame_modulations` +
        `position_modulations`): x [B, T, V*n, D] -> [B*V, T or 1, n, D]."""
        h = self.transformer.run(x, mods, cache, last_only=last_only)
        return split_views(h, self.n_views) if self.n_views > 1 else h

    def backbone_step(self, x: torch.Tensor, z_context: torch.Tensor,
                      cache: KVCache) -> torch.Tensor:
        """`backbone` for one new frame [B*V, 1, n, D] after the frames held in `cache`."""
        h = self.transformer.step(*self.condition(x, z_context, start=cache.length), cache)
        return split_views(h, self.n_views) if self.n_views > 1 else h


class DynamicsModule(LatentDynamicsBase):
    """Particle dynamics prior (module docstring).

    Built from `ParticleConfig` (M, d_obj, d_bg, views, patch geometry, r_min/r_max) and
    `WorldConfig` (see `LatentDynamicsBase`, plus ``predict_delta``).
    """

    def __init__(self, particles: ParticleConfig, world: WorldConfig, max_delta: float = 1.0):
        m, std = particles.n_particles, particles.embed_init_std
        super().__init__(world, m + 1, particles.n_views, std)
        d = world.dim
        self.n_particles, self.max_delta = m, max_delta
        self.predict_delta = world.predict_delta
        self.prior_residual = world.prior_residual
        self.log_r_min = math.log(particles.obj_on_min)
        self.log_r_max = math.log(particles.obj_on_max)
        self.register_buffer("particles_anchor",
                             patch_origins(particles.image_size, particles.patch_size)[None, :m],
                             persistent=False)  # [1, M, 2]
        self.register_buffer("scale_anchor", torch.tensor(0.0))
        self.tokens = ParticleTokenProjection(particles.feat_dim, particles.bg_feat_dim, d, d,
                                              depth=True, obj_on=True, origin=True,
                                              order="features", mask_init_std=std)
        self.particle_embedding = nn.Parameter(std * torch.randn(1, 1, d))
        self.bg_embedding = nn.Parameter(std * torch.randn(1, d))
        self.heads = DynamicsHeads(d, d, particles.feat_dim, particles.bg_feat_dim,
                                   particles.anchor_s)
        if self.prior_residual:
            self.heads.zero_changes()

    def particle_tokens(self, state: ParticleState) -> torch.Tensor:
        """Per-view tokens [B*V, T, M+1, D] (background last); shapes as in `forward`."""
        fg = self.tokens(state.pos, state.scale, state.feat, transp=state.transp,
                         depth=state.depth, origin=self.particles_anchor) + self.particle_embedding
        bgt = self.tokens.project_bg(state.bg) + self.bg_embedding
        return torch.cat([fg, bgt.unsqueeze(-2)], dim=-2)

    def inputs(self, state: ParticleState, z_context: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens and AdaLN condition, both [B, T, V*(M+1), D] (views merged; the temporal
        embedding is added by the transformer). Shapes as in `forward`."""
        return self.condition(self.particle_tokens(state), z_context)

    def decode(self, h: torch.Tensor, prev: Optional[ParticleState] = None) -> DynamicsOut:
        """Heads on transformer outputs h [B*V, T, M+1, D] (views split). ``prev``, the input
        frames' particles (state [B*V, T, ...] aligned with h), is needed only with
        ``predict_delta`` (its positions) or ``prior_residual`` (every attribute)."""
        fg, bgt = h[:, :, :self.n_particles], h[:, :, self.n_particles]
        hd = self.heads
        pos_mu, pos_logvar = hd.offset_xy_head(fg).chunk(2, dim=-1)
        scale_mu, scale_logvar = hd.scale_xy_head(fg).chunk(2, dim=-1)
        on_logit = hd.obj_on_head(fg).squeeze(-1)
        depth_mu, depth_logvar = hd.depth_head(fg).chunk(2, dim=-1)
        feat_mu, feat_logvar = hd.features_head(fg).chunk(2, dim=-1)
        bg_mu, bg_logvar = hd.bg_features_head(hd.bg_backbone(bgt)).chunk(2, dim=-1)
        if self.prior_residual:
            # each attribute is the previous frame's plus a change (the heads start at zero);
            # the transparency stays absolute: a Beta prior as confident as the previous frame
            # makes the dynamics KL explode early in training (measured)
            pos_mu = prev.pos + self.max_delta * torch.tanh(pos_mu)
            scale_mu, depth_mu = prev.scale + scale_mu, prev.depth + depth_mu
            feat_mu, bg_mu = prev.feat + feat_mu, prev.bg + bg_mu
        else:
            pos_mu = self.particles_anchor + self.max_delta * torch.tanh(pos_mu)
            if self.predict_delta:
                pos_mu = prev.pos + pos_mu
            scale_mu = scale_mu + self.scale_anchor
        a, b = beta_from_logit(on_logit, self.log_r_min, self.log_r_max)
        return DynamicsOut(pos_mu, pos_logvar, scale_mu, scale_logvar,
                           depth_mu, depth_logvar, a, b, feat_mu, feat_logvar, bg_mu, bg_logvar)

    def forward(self, state: ParticleState, z_context: torch.Tensor,
                cache: Optional[KVCache] = None, last_only: bool = False,
                base: Optional[ParticleState] = None) -> DynamicsOut:
        """Teacher-forced prior: frames 0..T-1 in, predictions for frames 1..T out.

        state: [B*V, T, M, ·] particles, bg [B*V, T, d_bg] (`lpwm.types.ParticleState`);
        z_context: [B*V, T, M+1, d_c] (or [B*V, T, 1, d_c], a global latent action), index
        j = the latent action j -> j+1. T <= horizon. cache: an empty `KVCache`
        to fill for `step`. Returns `DynamicsOut` whose index j is the prior of frame j+1;
        with last_only only the prior after the last frame (time axis of length 1, equal to
        ``forward(...).last()``; rollouts past the window). base: what the residual prior's
        changes are added to (`WorldConfig.prior_base`), shaped as state; default state.
        """
        h = self.backbone(self.particle_tokens(state), z_context, cache, last_only)
        base = state if base is None else base
        return self.decode(h, base[:, -1:] if last_only else base)

    def step(self, state: ParticleState, z_context: torch.Tensor, cache: KVCache) -> DynamicsOut:
        """`forward` for one new frame (state [B*V, 1, ...]) after the frames held in `cache`
        (a `KVCache()` to start): the prior of the following frame, equal to the last index of
        `forward` over all frames. When the window slides, rebuild the cache with
        `forward(..., cache=KVCache())` on the new window (the temporal embedding is absolute)."""
        return self.decode(self.backbone_step(self.particle_tokens(state), z_context, cache),
                           state)
