"""Context module: latent inverse dynamics and latent policy on one shared causal backbone
(paper Sec. 4.2 "Latent actions" and Appendix "Context"; docs/reference.md §3.1, reference
`DLPContext`).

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

Conditioning (paper Appendix "Action/Language/Goal image conditioning"):

- global actions a_t [A]: Linear -> RMSNorm -> GELU, the same vector added to the condition of
  every particle token of frame t;
- language: K token embeddings -> Linear(E, D) + one shared language embedding, appended to the
  token axis of every frame and dropped after the transformer. With
  ``WorldConfig.language_padding_mask`` (default) padded tokens are removed from the spatial
  attention's keys, so they cannot change any other token (the temporal attention runs per
  token); False reproduces the reference, which has no mask (docs/reference.md §9, item 16);
- goal image: the goal frame's tokens -> Linear -> RMSNorm -> GELU, added per particle to the
  condition at every frame. With ``WorldConfig.policy_goal_layers`` > 0 (not in the reference)
  the prior head also reads the goal tokens, through `lpwm.nn.goal_attention`.

Multi-view (V views, model batch folded as b*V + v): the V token sets of a frame are
concatenated on the token axis, each with its view embedding, so attention spans all views.

Ablations (paper Appendix "Ablation Analysis"): ``ctx_pool`` "mean"/"attn" pools the output
tokens of a frame (all views) to one global latent action [.., 1, d_c] before the heads;
``pos_embed="additive"`` adds the token and frame embeddings to the tokens instead of feeding
them to AdaLN (the transformer's own AdaLN frame embedding is then frozen at zero).

`LatentActionModule` holds everything above except the particle tokens, so the DVAE baseline
(`lpwm.baselines.dvae`) reuses it with patch tokens.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import nn

from lpwm.config import ParticleConfig, WorldConfig
from lpwm.nn.goal_attention import GoalAttentionStack, particle_state
from lpwm.nn.layers import RMSNorm
from lpwm.nn.tokens import ParticleTokenProjection, TokenPool, patch_origins, split_text
from lpwm.nn.transformer import KVCache, ModulationCache, SpatioTemporalTransformer
from lpwm.types import ParticleState


@dataclass
class ContextOut:
    """Latent actions, each [B, F, N_a, d_c]: N_a = M+1 per-particle latent actions (background
    last), or 1 with ``ctx_pool`` (a global latent action per frame). Means are the
    deterministic latent actions. ``goal_proj`` [B, 1, M+1, D] is the goal conditioning used."""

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


def additive_frame_embedding(transformer: SpatioTemporalTransformer, block_size: int, dim: int,
                             std: float) -> nn.Parameter:
    """For ``pos_embed="additive"``: freeze the transformer's AdaLN frame embedding at zero and
    return a learned additive one [1, block_size, 1, D] to add to the tokens instead."""
    with torch.no_grad():
        transformer.pos_embed_t_embedding.zero_()
    transformer.pos_embed_t_embedding.requires_grad_(False)
    return nn.Parameter(std * torch.randn(1, block_size, 1, dim))


class LatentActionModule(nn.Module):
    """Conditioning, causal backbone and heads of the context module, on any per-view tokens.

    Args:
        world: D = ``dim``, d_c = ``context_dim``, ``ctx_layers``/``ctx_heads``, ``horizon`` T
            (the backbone takes up to T+1 frames), ``action_dim``, ``language_dim``/
            ``language_max_len``, ``language_padding_mask``, ``goal_condition``,
            ``ctx_pool``, ``pos_embed``.
        n_tokens: tokens per view and frame (M+1 for particles and background, M for patches).
        n_views: V.
        std: init std of the learned embeddings.

    Subclasses define ``tokens(latents) -> [B*V, F, n_tokens, D]`` for their latents (a
    `lpwm.types.ParticleState`, or the DVAE's patch latents).
    """

    def __init__(self, world: WorldConfig, n_tokens: int, n_views: int, std: float):
        super().__init__()
        d, v = world.dim, n_views
        self.n_tokens, self.n_views, self.context_dim = n_tokens, v, world.context_dim
        self.language_max_len = world.language_max_len if world.language_dim > 0 else 0
        self.use_padding_mask = world.language_padding_mask
        self.additive = world.pos_embed == "additive"
        self.pos_p_embeddings = nn.Parameter(
            std * torch.randn(1, 1, v * n_tokens + self.language_max_len, d))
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
        self.frame_embeddings = (additive_frame_embedding(self.pte, world.horizon + 1, d, std)
                                 if self.additive else None)
        if world.ctx_pool != "none":
            self.posterior_pool = TokenPool(world.ctx_pool, d, std)
            self.prior_pool = TokenPool(world.ctx_pool, d, std)
        else:
            self.posterior_pool = self.prior_pool = None
        self.posterior_head = nn.Linear(d, 2 * world.context_dim)
        self.prior_head = nn.Linear(d, 2 * world.context_dim)
        self.prior_goal_attn = (GoalAttentionStack(d, world.ctx_heads, world.policy_goal_layers)
                                if world.policy_goal_layers else None)

    def prior(self, h: torch.Tensor, goal_proj: Optional[torch.Tensor] = None,
              state: Optional[torch.Tensor] = None) -> torch.Tensor:
        """The latent policy's head on per-view tokens h [B*V, F, n, D]: [B*V, F, n, 2 d_c]
        (mean and log-variance), through the `GoalAttentionStack` with the goal tokens and the
        particle state [B*V, F, n, 3] when built with ``policy_goal_layers`` > 0."""
        if self.prior_goal_attn is not None:
            h = self.prior_goal_attn(h, goal_proj, state)
        return self.prior_head(h)

    def tokens(self, latents) -> torch.Tensor:
        raise NotImplementedError

    def project_goal(self, latents) -> torch.Tensor:
        """Goal conditioning from the goal frame's latents (time axis of length 1, encoded with
        means; [B*V, 1, ...] fields): [B*V, 1, n_tokens, D], reused at every step of a rollout."""
        if self.goal_proj is None:
            raise ValueError("built without goal conditioning (model.world.goal_condition=false)")
        return self.goal_proj(self.tokens(latents))

    def condition(self, x: torch.Tensor, actions: Optional[torch.Tensor] = None,
                  lang=None, goal_proj: Optional[torch.Tensor] = None,
                  lang_mask: Optional[torch.Tensor] = None, start: int = 0
                  ) -> tuple[torch.Tensor, Optional[torch.Tensor], Optional[torch.Tensor]]:
        """Per-view tokens x [B*V, F, n, D] -> (tokens, AdaLN condition, key mask) for the
        transformer: tokens and condition [B, F, V*n (+K), D] (views merged, text tokens last;
        the AdaLN frame embedding is added by the transformer), key mask bool [B, V*n+K] or
        None. ``start`` is the index of the first frame (for the additive frame embedding)."""
        c = goal_proj
        if self.action_proj is not None and actions is not None:
            c_a = self.action_proj(actions).unsqueeze(-2)  # [B*V, F, 1, D]
            c = c_a if c is None else c + c_a
        if self.n_views > 1:
            if c is not None:
                c = merge_views(c.expand_as(x), self.n_views)
            x = merge_views(x, self.n_views, self.view_embeddings)
        b, f, n_particle_tokens, d = x.shape
        key_mask = None
        embed, mask = split_text(lang, lang_mask)
        if self.lang_proj is not None and embed is not None:
            k = min(embed.shape[1], self.language_max_len)
            # the reference keeps the first B rows when views are folded into the batch
            lt = self.lang_proj(embed[:b, :k]).unsqueeze(1) + self.lang_pos_embed
            x = torch.cat([x, lt.expand(-1, f, -1, -1)], dim=2)
            if c is not None:  # text tokens get no action/goal condition
                c = c.expand(b, f, n_particle_tokens, d)
                c = torch.cat([c, c.new_zeros(b, f, k, d)], dim=2)
            if mask is not None and self.use_padding_mask:
                key_mask = torch.cat([mask.new_ones(b, n_particle_tokens, dtype=torch.bool),
                                      mask[:b, :k].bool()], dim=1)
        pe = self.pos_p_embeddings[:, :, :x.shape[2]]
        if self.additive:
            return x + pe + self.frame_embeddings[:, start:start + f], c, key_mask
        return x, (pe if c is None else c + pe), key_mask

    def decode(self, h: torch.Tensor, goal_proj: Optional[torch.Tensor] = None,
               state: Optional[torch.Tensor] = None) -> ContextOut:
        """Heads on transformer outputs h [B, F, V*n (+K), D] -> `ContextOut` with
        [B*V, F, n, d_c] fields ([B*V, F, 1, d_c] with ``ctx_pool``). state: per-view particle
        states [B*V, F, n, 3] for the goal-attention head (`prior`)."""
        h = h[:, :, :self.n_views * self.n_tokens]  # drop text tokens
        if self.posterior_pool is not None:  # one global latent action per frame, all views
            post = self.posterior_head(self.posterior_pool(h))
            prior = self.prior_head(self.prior_pool(h))
            if self.n_views > 1:
                post = post.repeat_interleave(self.n_views, 0)
                prior = prior.repeat_interleave(self.n_views, 0)
        else:
            if self.n_views > 1:
                h = split_views(h, self.n_views)
            post, prior = self.posterior_head(h), self.prior(h, goal_proj, state)
        post_mu, post_logvar = post.chunk(2, dim=-1)
        prior_mu, prior_logvar = prior.chunk(2, dim=-1)
        return ContextOut(post_mu, post_logvar, prior_mu, prior_logvar, goal_proj)

    def features(self, x: torch.Tensor, actions: Optional[torch.Tensor] = None, lang=None,
                 goal_proj: Optional[torch.Tensor] = None, cache: Optional[KVCache] = None,
                 lang_mask: Optional[torch.Tensor] = None, last_only: bool = False,
                 mod_cache: Optional[ModulationCache] = None) -> torch.Tensor:
        """The shared backbone's output tokens h [B, F, V*n (+K), D] for per-view tokens
        x [B*V, F, n, D], which both heads read (`decode`). last_only: only the last frame's
        [B, 1, V*n (+K), D]; mod_cache: AdaLN modulations kept across calls whose condition
        (goal, language, no actions) stays the same (`lpwm.nn.transformer.ModulationCache`)."""
        x, c, key_mask = self.condition(x, actions, lang, goal_proj, lang_mask)
        return self.pte(x, c, cache, key_mask=key_mask, last_only=last_only,
                        mod_cache=self._mod_cache(mod_cache, actions))

    def _mod_cache(self, mod_cache: Optional[ModulationCache], actions) -> Optional[ModulationCache]:
        """The cache only holds while the condition does not depend on the frames: not with
        action conditioning, whose projection enters it per frame."""
        return mod_cache if actions is None or self.action_proj is None else None

    def run(self, x: torch.Tensor, actions: Optional[torch.Tensor] = None, lang=None,
            goal_proj: Optional[torch.Tensor] = None, cache: Optional[KVCache] = None,
            lang_mask: Optional[torch.Tensor] = None,
            state: Optional[torch.Tensor] = None, last_only: bool = False,
            mod_cache: Optional[ModulationCache] = None) -> ContextOut:
        """One causal pass over per-view tokens x [B*V, F, n, D] (`forward` of the subclasses);
        with last_only the heads read only the last frame (fields [B*V, 1, ...])."""
        h = self.features(x, actions, lang, goal_proj, cache, lang_mask, last_only, mod_cache)
        if last_only and state is not None:
            state = state[:, -1:]
        return self.decode(h, goal_proj, state)

    def run_step(self, x: torch.Tensor, cache: KVCache, actions: Optional[torch.Tensor] = None,
                 lang=None, goal_proj: Optional[torch.Tensor] = None,
                 lang_mask: Optional[torch.Tensor] = None,
                 state: Optional[torch.Tensor] = None,
                 mod_cache: Optional[ModulationCache] = None) -> ContextOut:
        """`run` for one new frame x [B*V, 1, n, D] after the frames held in `cache`."""
        x, c, key_mask = self.condition(x, actions, lang, goal_proj, lang_mask, start=cache.length)
        h = self.pte.step(x, c, cache, key_mask=key_mask,
                          mod_cache=self._mod_cache(mod_cache, actions))
        return self.decode(h, goal_proj, state)


class ContextModule(LatentActionModule):
    """Latent inverse dynamics + latent policy on particle tokens (module docstring).

    Built from `ParticleConfig` (M, d_obj, d_bg, views, patch geometry) and `WorldConfig`
    (see `LatentActionModule`).
    """

    def __init__(self, particles: ParticleConfig, world: WorldConfig):
        super().__init__(world, particles.n_particles + 1, particles.n_views,
                         particles.embed_init_std)
        d, m = world.dim, particles.n_particles
        std = particles.embed_init_std
        self.n_particles = m
        self.register_buffer("particles_anchor",
                             patch_origins(particles.image_size, particles.patch_size)[None, :m],
                             persistent=False)  # [1, M, 2]
        self.basic_particle_proj = ParticleTokenProjection(
            particles.feat_dim, particles.bg_feat_dim, d, d, depth=True, obj_on=True,
            origin=True, order="attributes", mask_init_std=0.2)
        self.particle_embeddings = nn.Parameter(std * torch.randn(1, 1, 1, d))
        self.bg_embeddings = nn.Parameter(std * torch.randn(1, 1, 1, d))

    def tokens(self, state: ParticleState) -> torch.Tensor:
        """Per-view tokens with their type embeddings: [B, F, M+1, D] (background last) for a
        state of [B, F, M, ·] particles (bg [B, F, d_bg]). `project_goal` takes the same state
        of the goal frame ([B, 1, ...]) and returns its goal conditioning [B, 1, M+1, D]."""
        fg = self.basic_particle_proj(state.pos, state.scale, state.feat, transp=state.transp,
                                      depth=state.depth, origin=self.particles_anchor)
        bgt = self.basic_particle_proj.project_bg(state.bg).unsqueeze(-2)
        return torch.cat([fg + self.particle_embeddings, bgt + self.bg_embeddings], dim=-2)

    def forward(self, state: ParticleState, actions: Optional[torch.Tensor] = None, lang=None,
                goal_proj: Optional[torch.Tensor] = None, cache: Optional[KVCache] = None,
                lang_mask: Optional[torch.Tensor] = None, last_only: bool = False,
                mod_cache: Optional[ModulationCache] = None) -> ContextOut:
        """Latent actions for F <= T+1 frames (one causal pass).

        state: the particles as in `tokens` ([B*V, F, ...], views inner). actions:
        [B*V, F, action_dim] (a_t acts on t -> t+1). lang: [B, K, language_dim] token
        embeddings or a `lpwm.nn.tokens.TextTokens` (embeddings + padding mask), the same at
        every frame (only
        the first ``language_max_len`` tokens are used); lang_mask: bool [B, K], True = a real
        token (overrides the TextTokens mask). goal_proj: [B*V, 1, M+1, D] from
        `project_goal`. cache: an empty `KVCache` to fill for `step`. last_only: only the last
        frame's latent actions (fields [B*V, 1, ...]; rollouts past the window); mod_cache: see
        `features`.
        Returns `ContextOut` with [B*V, F, M+1, d_c] fields ([B*V, F, 1, d_c] with ctx_pool).
        """
        return self.run(self.tokens(state), actions, lang, goal_proj, cache, lang_mask,
                        self.head_state(state), last_only, mod_cache)

    def step(self, state: ParticleState, cache: KVCache, actions: Optional[torch.Tensor] = None,
             lang=None, goal_proj: Optional[torch.Tensor] = None,
             lang_mask: Optional[torch.Tensor] = None,
             mod_cache: Optional[ModulationCache] = None) -> ContextOut:
        """`forward` for one new frame (state [B*V, 1, ...]) after the frames held in `cache`
        (a `KVCache()` to start); equals the last frame of `forward` over all frames.
        The frame index is cache.length, so rebuild the cache when a window slides."""
        return self.run_step(self.tokens(state), cache, actions, lang, goal_proj, lang_mask,
                             self.head_state(state), mod_cache)

    def head_state(self, state: ParticleState) -> Optional[torch.Tensor]:
        """The particle state [B*V, F, M+1, 3] that the goal-attention head reads, from the
        positions and transparencies of `state` (None without that head)."""
        return None if self.prior_goal_attn is None else particle_state(state.pos, state.transp)
