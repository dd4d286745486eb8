"""Context module: latent inverse dynamics and latent policy on one shared causal backbone
(paper Sec. 4.2 "Latent actions"; reference-spec 1.8, reference `DLPContext`).

One causal spatio-temporal pass over the particle tokens of F frames gives an output token h_t
per particle (and for the background) that has seen frames 0..t. Two linear heads read it:

- posterior (inverse dynamics): ``post[:, t]`` = q(z_c^{t-1}), the latent action of the
  transition t-1 -> t (index 0 is produced but unused);
- prior (latent policy): ``prior[:, t]`` = p(z_c^t), the latent action of t -> t+1.

Tokens per frame: M particle tokens (`ParticleTokenProjection`, "attributes" order, with
transparency, depth and origin), plus one background token, plus (language) K text tokens.
A single shared embedding is added to all particle tokens and another to the background token;
the per-token identity enters through AdaLN instead. The AdaLN condition of a token is

    c = pos_p_embeddings[token] (+ action_proj(a_t)) (+ goal_proj(goal token)) (+ temporal emb.)

Multi-view (V views, model batch folded as b*V + v): the V token sets of a frame are
concatenated on the token axis, each with its view embedding, so attention spans all views.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import nn

from lpwm.config import ParticleConfig, WorldConfig
from lpwm.nn.layers import RMSNorm
from lpwm.nn.tokens import ParticleTokenProjection, patch_origins
from lpwm.nn.transformer import KVCache, SpatioTemporalTransformer


@dataclass
class ContextOut:
    """Latent actions, each [B, F, M+1, d_c] (background last). Means are the deterministic
    latent actions. ``goal_proj`` [B, 1, M+1, D] is the goal conditioning that was used."""

    post_mu: torch.Tensor
    post_logvar: torch.Tensor
    prior_mu: torch.Tensor
    prior_logvar: torch.Tensor
    goal_proj: Optional[torch.Tensor] = None


def merge_views(x: torch.Tensor, n_views: int,
                view_embed: Optional[torch.Tensor] = None) -> torch.Tensor:
    """[B*V, T, N, D] (view inner) -> [B, T, V*N, D] (view-major token axis), adding the view
    embedding (broadcastable to [B, T, V, N, D]) when given."""
    bv, t, n, d = x.shape
    x = x.view(bv // n_views, n_views, t, n, d).transpose(1, 2)
    if view_embed is not None:
        x = x + view_embed
    return x.reshape(bv // n_views, t, n_views * n, d)


def split_views(x: torch.Tensor, n_views: int) -> torch.Tensor:
    """Inverse of `merge_views`: [B, T, V*N, D] -> [B*V, T, N, D]."""
    b, t, vn, d = x.shape
    return x.view(b, t, n_views, vn // n_views, d).transpose(1, 2).reshape(
        b * n_views, t, vn // n_views, d)


class ContextModule(nn.Module):
    """Latent inverse dynamics + latent policy (module docstring).

    Built from `ParticleConfig` (M, d_obj, d_bg, views, patch geometry) and `WorldConfig`
    (D = ``dim``, d_c, ``ctx_layers``/``ctx_heads``, ``horizon`` T: the backbone takes up to
    T+1 frames; ``action_dim``, ``language_dim``/``language_max_len``, ``goal_condition``).
    """

    def __init__(self, particles: ParticleConfig, world: WorldConfig):
        super().__init__()
        if world.ctx_pool != "none" or world.pos_embed != "adaln":
            raise NotImplementedError("only per-particle latent actions (ctx_pool='none') with "
                                      "AdaLN position embeddings (pos_embed='adaln') are built")
        d, m, v = world.dim, particles.n_particles, particles.n_views
        self.n_particles, self.n_views, self.context_dim = m, v, world.context_dim
        self.language_max_len = world.language_max_len if world.language_dim > 0 else 0
        std = particles.embed_init_std
        self.register_buffer("particles_anchor",
                             patch_origins(particles.image_size, particles.patch_size)[None, :m],
                             persistent=False)  # [1, M, 2]
        self.basic_particle_proj = ParticleTokenProjection(
            particles.feat_dim, particles.bg_feat_dim, d, d, depth=True, obj_on=True,
            origin=True, order="attributes", mask_init_std=0.2)
        self.particle_embeddings = nn.Parameter(std * torch.randn(1, 1, 1, d))
        self.bg_embeddings = nn.Parameter(std * torch.randn(1, 1, 1, d))
        n_tokens = v * (m + 1) + self.language_max_len
        self.pos_p_embeddings = nn.Parameter(std * torch.randn(1, 1, n_tokens, d))
        self.view_embeddings = nn.Parameter(std * torch.randn(1, 1, v, 1, d)) if v > 1 else None
        self.action_proj = (nn.Sequential(nn.Linear(world.action_dim, d), RMSNorm(d), nn.GELU())
                            if world.action_dim > 0 else None)
        if world.language_dim > 0:
            self.lang_proj = nn.Linear(world.language_dim, d)
            self.lang_pos_embed = nn.Parameter(std * torch.randn(1, 1, 1, d))
        else:
            self.lang_proj = self.lang_pos_embed = None
        self.goal_proj = (nn.Sequential(nn.Linear(d, d), RMSNorm(d), nn.GELU())
                          if world.goal_condition else None)
        self.pte = SpatioTemporalTransformer(d, world.ctx_heads, world.ctx_layers,
                                             world.horizon + 1, d, world.dropout, causal=True,
                                             init_std=std)
        self.posterior_head = nn.Linear(d, 2 * world.context_dim)
        self.prior_head = nn.Linear(d, 2 * world.context_dim)

    def tokens(self, pos: torch.Tensor, scale: torch.Tensor, transp: torch.Tensor,
               depth: torch.Tensor, feat: torch.Tensor, bg: torch.Tensor) -> torch.Tensor:
        """Per-view tokens with their type embeddings: [B, F, M+1, D] (background last).

        pos, scale: [B, F, M, 2]; transp, depth: [B, F, M, 1]; feat: [B, F, M, d_obj];
        bg: [B, F, d_bg].
        """
        fg = self.basic_particle_proj(pos, scale, feat, transp=transp, depth=depth,
                                      origin=self.particles_anchor)
        bgt = self.basic_particle_proj.project_bg(bg).unsqueeze(-2)
        return torch.cat([fg + self.particle_embeddings, bgt + self.bg_embeddings], dim=-2)

    def project_goal(self, pos: torch.Tensor, scale: torch.Tensor, transp: torch.Tensor,
                     depth: torch.Tensor, feat: torch.Tensor, bg: torch.Tensor) -> torch.Tensor:
        """Goal conditioning from the goal frame's particles ([B, 1, M, ·], bg [B, 1, d_bg],
        encoded with means): [B, 1, M+1, D], reused at every step of a rollout."""
        if self.goal_proj is None:
            raise ValueError("built without goal conditioning (WorldConfig.goal_condition)")
        return self.goal_proj(self.tokens(pos, scale, transp, depth, feat, bg))

    def inputs(self, pos: torch.Tensor, scale: torch.Tensor, transp: torch.Tensor,
               depth: torch.Tensor, feat: torch.Tensor, bg: torch.Tensor,
               actions: Optional[torch.Tensor] = None, lang: Optional[torch.Tensor] = None,
               goal_proj: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Transformer tokens and AdaLN condition, both [B, F, V*(M+1) (+K), D] (views merged,
        text tokens last; the temporal embedding is added by the transformer)."""
        x = self.tokens(pos, scale, transp, depth, feat, bg)  # [B*V, F, M+1, D]
        c = goal_proj
        if self.action_proj is not None and actions is not None:
            c_a = self.action_proj(actions).unsqueeze(-2)  # [B*V, F, 1, D]
            c = c_a if c is None else c + c_a
        if self.n_views > 1:
            if c is not None:
                c = merge_views(c.expand_as(x), self.n_views)
            x = merge_views(x, self.n_views, self.view_embeddings)
        n_particle_tokens = x.shape[2]
        if self.lang_proj is not None and lang is not None:
            k = min(lang.shape[1], self.language_max_len)
            # the reference keeps the first B rows when views are folded into the batch
            lt = self.lang_proj(lang[:x.shape[0], :k]).unsqueeze(1) + self.lang_pos_embed
            x = torch.cat([x, lt.expand(-1, x.shape[1], -1, -1)], dim=2)
            if c is not None:  # text tokens get no action/goal condition
                c = c.expand(x.shape[0], x.shape[1], n_particle_tokens, -1)
                c = torch.cat([c, c.new_zeros(*c.shape[:2], k, c.shape[-1])], dim=2)
        c_pe = self.pos_p_embeddings[:, :, :x.shape[2]]
        return x, (c_pe if c is None else c + c_pe)

    def decode(self, h: torch.Tensor, goal_proj: Optional[torch.Tensor] = None) -> ContextOut:
        """Heads on transformer outputs h [B, F, V*(M+1) (+K), D] -> `ContextOut`."""
        h = h[:, :, :self.n_views * (self.n_particles + 1)]  # drop text tokens
        if self.n_views > 1:
            h = split_views(h, self.n_views)
        post_mu, post_logvar = self.posterior_head(h).chunk(2, dim=-1)
        prior_mu, prior_logvar = self.prior_head(h).chunk(2, dim=-1)
        return ContextOut(post_mu, post_logvar, prior_mu, prior_logvar, goal_proj)

    def forward(self, pos: torch.Tensor, scale: torch.Tensor, transp: torch.Tensor,
                depth: torch.Tensor, feat: torch.Tensor, bg: torch.Tensor,
                actions: Optional[torch.Tensor] = None, lang: Optional[torch.Tensor] = None,
                goal_proj: Optional[torch.Tensor] = None,
                cache: Optional[KVCache] = None) -> ContextOut:
        """Latent actions for F <= T+1 frames (one causal pass).

        Particles as in `tokens` ([B*V, F, ...], views inner). actions: [B*V, F, action_dim]
        (a_t acts on t -> t+1). lang: [B, K, language_dim] token embeddings, the same at every
        frame (only the first ``language_max_len`` tokens are used). goal_proj: [B*V, 1, M+1, D]
        from `project_goal`. cache: an empty `KVCache` to fill for `step`.
        Returns `ContextOut` with [B*V, F, M+1, d_c] fields.
        """
        x, c = self.inputs(pos, scale, transp, depth, feat, bg, actions, lang, goal_proj)
        return self.decode(self.pte(x, c, cache), goal_proj)

    def step(self, pos: torch.Tensor, scale: torch.Tensor, transp: torch.Tensor,
             depth: torch.Tensor, feat: torch.Tensor, bg: torch.Tensor, cache: KVCache,
             actions: Optional[torch.Tensor] = None, lang: Optional[torch.Tensor] = None,
             goal_proj: Optional[torch.Tensor] = None) -> ContextOut:
        """`forward` for one new frame ([B*V, 1, ...]) after the frames held in `cache`
        (a `KVCache()` to start); equals the last frame of `forward` over all frames.
        The frame index is cache.length, so rebuild the cache when a window slides."""
        x, c = self.inputs(pos, scale, transp, depth, feat, bg, actions, lang, goal_proj)
        return self.decode(self.pte.step(x, c, cache), goal_proj)
