"""DVAE: the paper's patch-based dynamics-VAE baseline (paper Sec. 5 "Baselines" and Appendix
"Baseline Details: DVAE"; docs/reference.md §10: not in the reference code, re-created from the
paper).

"Particles" are a fixed grid of patch embeddings: a CNN encoder (VQGAN-style, `lpwm.nn.cnn`)
downsamples each frame by a factor f to an (H/f) x (W/f) = M grid, and every cell holds a
Gaussian latent z [d_p] with a larger d_p than a particle's features. A CNN decoder maps the
grid back to the image. The context module (latent inverse dynamics + latent policy, one
latent action per patch), the dynamics prior, the conditioning (global actions, language
tokens, goal image, multi-view) and the objective are LPWM's, with patch tokens in place of
particle tokens: both modules are `lpwm.context.LatentActionModule` /
`lpwm.dynamics.LatentDynamicsBase` with a token MLP of the patch latent (no background token).

Configuration (``model.kind="dvae"``; the ParticleConfig fields it reads):

- ``patch_size`` = f, a power of two, with ``len(bg_ch_mult) == log2(f) + 1`` CNN levels of
  widths ``bg_base_ch * bg_ch_mult[i]``;
- ``n_particles`` = M = (image_size / f)^2, the number of patches;
- ``feat_dim`` = d_p, the latent size per patch; ``channels``, ``image_size``, ``n_views``,
  ``pad_mode``, ``embed_init_std``;
- every `WorldConfig` field as in LPWM (``predict_delta`` adds the previous patch latent to the
  predicted mean).

Objective (`dvae_elbo`), with LPWM's scalings: reconstruction (MSE, or MSE + perceptual), the
KL of the static frames' patch latents to N(0, I) weighted ``beta_kl * kl_balance`` (the weight
LPWM gives its appearance features), and ``beta_dyn`` times the dynamics KL (posterior vs the
teacher-forced prior) plus the context KL (inverse dynamics vs latent policy).

Presets (`lpwm.presets`): "dvae-tiny" (next to "tiny") and "dvae-small" (next to
"bench-small"). `lpwm.models.build_model` builds this model for ``model.kind="dvae"``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
from torch import nn

from lpwm.config import ConfigError, LossConfig, ModelConfig, ParticleConfig
from lpwm.context import ContextOut, LatentActionModule
from lpwm.dynamics import LatentDynamicsBase
from lpwm.nn.cnn import CNNDecoder, CNNEncoder
from lpwm.nn.layers import mlp2, norm_mlp
from lpwm.nn.transformer import KVCache
from lpwm.objective import _frame_weights, dynamic_frames, kl_gauss, reconstruction_error
from lpwm.rollout import rollout_lengths
from lpwm.utils import sample_gauss
from lpwm.world_model import WorldModel


def check_dvae_config(p: ParticleConfig, prefix: str = "model.particles") -> int:
    """Validate the fields the DVAE reads (module docstring); returns the grid side H/f."""
    f = p.patch_size
    if f < 1 or f & (f - 1):
        raise ConfigError(f"{prefix}.patch_size={f}: the DVAE's downsampling factor f must be a "
                          "power of two")
    levels = int(math.log2(f)) + 1
    if len(p.bg_ch_mult) != levels:
        raise ConfigError(f"{prefix}.bg_ch_mult={list(p.bg_ch_mult)}: the DVAE's CNN needs "
                          f"log2(patch_size) + 1 = {levels} levels for patch_size={f}")
    side = p.image_size // f
    if p.n_particles != side * side:
        raise ConfigError(f"{prefix}.n_particles={p.n_particles}: the DVAE has one token per patch, "
                          f"(image_size/patch_size)^2 = {side * side}")
    return side


@dataclass
class PatchEncoding:
    """Posterior of the patch latents: mu, logvar, z (samples or means), each [B, F, M, d_p]."""

    mu: torch.Tensor
    logvar: torch.Tensor
    z: torch.Tensor


@dataclass
class PatchDynamicsOut:
    """Prior of frames 1..T from frames 0..T-1: mu, logvar [B, T, M, d_p] (index j: frame j+1)."""

    mu: torch.Tensor
    logvar: torch.Tensor


@dataclass
class DVAEOutput:
    """`DVAEWorldModel.forward`: the posterior, the reconstruction [B, F, C, H, W], the
    latent actions (`ContextOut`, [B, F, M, d_c]) and their samples `z_context`, the dynamics
    prior, and the goal conditioning used ([B, 1, M, D] or None)."""

    post: PatchEncoding
    rec: torch.Tensor
    ctx: ContextOut
    dyn: PatchDynamicsOut
    z_context: torch.Tensor
    goal_proj: Optional[torch.Tensor] = None


@dataclass
class PatchRollout:
    """A generated clip (the fields of `lpwm.rollout.Rollout` that a patch model has):
    ``frames`` [B, c+h, C, H, W] (the c conditioning frames reconstructed, then h generated),
    patch latents ``z`` [B, c+h, M, d_p], latent actions ``z_context`` [B, c+h-1, M, d_c]
    (index j: transition j -> j+1) and the goal conditioning used."""

    frames: torch.Tensor
    z: torch.Tensor
    z_context: torch.Tensor
    goal_proj: Optional[torch.Tensor] = None


class PatchTokens(nn.Module):
    """Patch latent [..., M, d_p] -> token [..., M, D]: Linear -> RMSNorm -> GELU -> Linear,
    plus one shared learned patch embedding (identity comes from the AdaLN position embedding)."""

    def __init__(self, d_p: int, dim: int, std: float):
        super().__init__()
        self.patch_projection = norm_mlp(d_p, dim, dim)
        self.patch_embedding = nn.Parameter(std * torch.randn(1, 1, 1, dim))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.patch_projection(z) + self.patch_embedding


class PatchContextModule(LatentActionModule):
    """Latent inverse dynamics + latent policy on patch tokens (`lpwm.context` docstring)."""

    def __init__(self, p: ParticleConfig, world):
        super().__init__(world, p.n_particles, p.n_views, p.embed_init_std)
        self.patch_tokens = PatchTokens(p.feat_dim, world.dim, p.embed_init_std)

    def tokens(self, z: torch.Tensor) -> torch.Tensor:
        """z [B*V, F, M, d_p] -> [B*V, F, M, D]."""
        return self.patch_tokens(z)

    def forward(self, z: torch.Tensor, actions=None, lang=None, goal_proj=None,
                cache: Optional[KVCache] = None, lang_mask=None) -> ContextOut:
        """Latent actions [B*V, F, M, d_c] (or [.., 1, d_c] with ctx_pool) for patch latents
        z [B*V, F, M, d_p]; the conditioning as in `lpwm.context.ContextModule.forward`."""
        return self.run(self.tokens(z), actions, lang, goal_proj, cache, lang_mask)


class PatchDynamicsModule(LatentDynamicsBase):
    """p(z^{t+1} | z^{<=t}, z_c^{<=t}) on patch latents: patch tokens, per-patch latent actions
    through AdaLN, the causal transformer, and a Linear -> GELU -> Linear head to (mu, logvar)."""

    def __init__(self, p: ParticleConfig, world):
        super().__init__(world, p.n_particles, p.n_views, p.embed_init_std)
        self.patch_tokens = PatchTokens(p.feat_dim, world.dim, p.embed_init_std)
        self.head = mlp2(world.dim, world.dim, 2 * p.feat_dim)
        self.predict_delta = world.predict_delta

    def forward(self, z: torch.Tensor, z_context: torch.Tensor,
                cache: Optional[KVCache] = None) -> PatchDynamicsOut:
        """z [B*V, T, M, d_p] (frames 0..T-1), z_context [B*V, T, M or 1, d_c] -> the prior of
        frames 1..T."""
        mu, logvar = self.head(self.backbone(self.patch_tokens(z), z_context, cache)).chunk(2, -1)
        return PatchDynamicsOut(z + mu if self.predict_delta else mu, logvar)


class DVAEWorldModel(nn.Module):
    """The DVAE world model (module docstring): ``forward``, ``compute_loss`` and ``rollout``
    with the signatures of `lpwm.world_model.WorldModel`."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        p, w = cfg.particles, cfg.world
        self.side = check_dvae_config(p)
        if w.horizon < 2:
            raise ConfigError("model.world.horizon must be >= 2 for the DVAE (it is a dynamics model)")
        self.cfg = cfg
        self.encoder = CNNEncoder(p.channels, p.bg_base_ch, tuple(p.bg_ch_mult), 2 * p.feat_dim,
                                  pad_mode=p.pad_mode)
        self.decoder = CNNDecoder(p.feat_dim, p.bg_base_ch, tuple(p.bg_ch_mult), p.channels)
        self.context = PatchContextModule(p, w)
        self.dynamics = PatchDynamicsModule(p, w)
        self._perceptual = None

    # ------------------------------------------------------------------ encode / decode
    def encode(self, x: torch.Tensor, deterministic: bool = False) -> PatchEncoding:
        """x [B, F, C, H, W] in [0, 1] -> patch posterior [B, F, M, d_p] (row-major grid)."""
        b, f = x.shape[:2]
        h = self.encoder(x.flatten(0, 1)).flatten(2).transpose(1, 2)  # [B*F, M, 2 d_p]
        mu, logvar = h.reshape(b, f, *h.shape[1:]).chunk(2, dim=-1)
        return PatchEncoding(mu, logvar, sample_gauss(mu, logvar, deterministic))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z [B, F, M, d_p] -> images [B, F, C, H, W] (sigmoid)."""
        b, f, m, d = z.shape
        grid = z.reshape(b * f, self.side, self.side, d).permute(0, 3, 1, 2)
        return torch.sigmoid(self.decoder(grid)).reshape(b, f, *self._image_shape())

    def _image_shape(self) -> tuple[int, int, int]:
        p = self.cfg.particles
        return p.channels, p.image_size, p.image_size

    def goal_projection(self, goal: torch.Tensor) -> torch.Tensor:
        """goal [B, C, H, W] -> goal conditioning [B, 1, M, D] (encoded with means)."""
        return self.context.project_goal(self.encode(goal[:, None], deterministic=True).mu)

    # ------------------------------------------------------------------ training
    def forward(self, x: torch.Tensor, actions: Optional[torch.Tensor] = None, lang=None,
                goal: Optional[torch.Tensor] = None, deterministic: bool = False,
                detach_dynamics: bool = False) -> DVAEOutput:
        """x [B, F, C, H, W] (views folded into B, view inner); actions [B, F, A]; lang
        [B, K, E] or `TextTokens`; goal [B, C, H, W]. detach_dynamics: the context and
        dynamics read detached patch latents (as `lpwm.world_model.WorldModel.forward`)."""
        post = self.encode(x, deterministic)
        rec = self.decode(post.z)
        goal_proj = self.goal_projection(goal) if goal is not None else None
        z = post.z.detach() if detach_dynamics else post.z
        if detach_dynamics and goal_proj is not None:
            goal_proj = goal_proj.detach()
        ctx = self.context(z, actions=actions, lang=lang, goal_proj=goal_proj)
        z_ctx = sample_gauss(ctx.post_mu, ctx.post_logvar, deterministic)
        t = x.shape[1] - 1
        dyn = self.dynamics(z[:, :t], z_ctx[:, 1:])
        return DVAEOutput(post, rec, ctx, dyn, z_ctx, goal_proj)

    def compute_loss(self, batch, loss_cfg: LossConfig, warmup: bool = False,
                     deterministic: bool = False) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss on a `lpwm.types.Batch` (frames uint8 [B, F, V, H, W, 3]); the
        conditioning the model was built with comes from the batch (instructions are embedded
        with ``model.world.text_encoder``)."""
        from lpwm.conditioning.helpers import condition_inputs

        inp = condition_inputs(self, batch)
        valid = batch.valid
        v = self.cfg.particles.n_views
        if valid is not None and v > 1:
            valid = valid.repeat_interleave(v, 0)
        out = self(inp.clip, actions=inp.actions, lang=inp.lang, goal=inp.goal,
                   deterministic=deterministic, detach_dynamics=loss_cfg.dyn_detached)
        loss, logs = dvae_elbo(out, inp.clip, loss_cfg, warmup=warmup, valid=valid,
                               perceptual=self.perceptual(loss_cfg))
        return loss, {k: float(val) for k, val in logs.items()}

    # the perceptual distance of loss.recon="vgg", loaded once (as the LPWM model does)
    perceptual = WorldModel.perceptual

    # ------------------------------------------------------------------ generation
    @torch.no_grad()
    def rollout(self, clip: torch.Tensor, cond: int, horizon: int, mode: str = "policy",
                deterministic: bool = True, actions: Optional[torch.Tensor] = None, lang=None,
                goal: Optional[torch.Tensor] = None) -> PatchRollout:
        """`lpwm.world_model.WorldModel.rollout` semantics (reference `sample_from_x`): the
        ``cond`` first frames are encoded with means, their latent actions come from the inverse
        head; later latent actions from the latent policy ("policy") or the inverse head on the
        ground truth ("latent_action", needs cond + horizon frames); generated latents are the
        dynamics means; the modules see the last <= T frames."""
        from lpwm.conditioning.model import language_input

        T = self.cfg.world.horizon
        need, n_total, actions = rollout_lengths(T, clip, cond, horizon, mode, actions)
        lang = language_input(self, lang, clip.shape[0] // self.cfg.particles.n_views, clip.device)
        goal_proj = self.goal_projection(goal) if goal is not None else None
        gt = self.encode(clip[:, :need], deterministic=True).mu

        def latent_actions(z, lo, hi):
            a = None if actions is None else actions[:, lo:hi]
            return self.context(z[:, lo:hi], actions=a, lang=lang, goal_proj=goal_proj)

        c0 = latent_actions(gt, 0, cond)
        z_ctx = sample_gauss(c0.post_mu, c0.post_logvar, deterministic)[:, 1:cond]
        if mode == "latent_action":
            for n in range(cond - 1, n_total - 1):
                c = latent_actions(gt, max(0, n + 1 - T), n + 2)
                z_new = sample_gauss(c.post_mu[:, -1:], c.post_logvar[:, -1:], deterministic)
                z_ctx = torch.cat([z_ctx, z_new], 1)
        z = gt[:, :cond]
        for n in range(cond - 1, n_total - 1):
            lo = max(0, n + 1 - T)
            if mode == "policy":
                c = latent_actions(z, lo, n + 1)
                z_new = sample_gauss(c.prior_mu[:, -1:], c.prior_logvar[:, -1:], deterministic)
                z_ctx = torch.cat([z_ctx, z_new], 1)
            z = torch.cat([z, self.dynamics(z[:, lo:n + 1], z_ctx[:, lo:n + 1]).mu[:, -1:]], 1)
        return PatchRollout(self.decode(z), z, z_ctx, goal_proj)


def dvae_elbo(out: DVAEOutput, x: torch.Tensor, cfg: LossConfig, warmup: bool = False,
              valid: Optional[torch.Tensor] = None, perceptual=None
              ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The DVAE objective (module docstring) for B clips of F frames; x [B, F, C, H, W].

    Frame split, validity weighting and scalings follow `lpwm.objective.elbo`: the first
    ``n_static_frames`` (warmup: F-2) frames are static, the rest dynamic; with ``valid``
    [B, F] and ``use_done_mask`` padded frames get zero weight; the total is multiplied by 0.1
    ('mse') or 0.01 ('vgg') and by 1/F (without a mask). With ``dyn_detached`` (the trainer's
    `train.static_dynamics`) the dynamics and context KL also run on frames 1..F-1, against
    detached posteriors, as in `lpwm.objective.elbo`.
    """
    b, f = x.shape[:2]
    n_s = min(cfg.n_static_frames if not warmup else max(f - 2, 1), f)
    use_mask = cfg.use_done_mask and valid is not None and not warmup
    fw, nu = _frame_weights(valid if use_mask else None, f, b, x.device, x.dtype)

    def frames_sum(t: torch.Tensor, sl: slice) -> torch.Tensor:  # [B, F', ...] -> scalar / B
        return (t.reshape(b, t.shape[1], -1).sum(-1) * fw[:, sl]).sum() / b

    sse = reconstruction_error(x, out.rec, cfg, perceptual)
    frame_w = torch.ones_like(sse)
    frame_w[:, n_s:] = cfg.beta_dyn_rec
    loss_rec = frames_sum(sse * frame_w, slice(0, f))
    post = out.post
    zeros = torch.zeros_like(post.mu[:, :n_s])
    kl = frames_sum(kl_gauss(post.mu[:, :n_s], post.logvar[:, :n_s], zeros, zeros), slice(0, n_s))
    kl_dyn = kl_ctx = x.new_zeros(())
    frames = dynamic_frames(n_s, f, cfg.dyn_detached)
    if frames is not None:
        sl, dl = frames
        d, ctx = out.dyn, out.ctx
        mu_q, lv_q = post.mu, post.logvar
        if cfg.dyn_detached:
            mu_q, lv_q = mu_q.detach(), lv_q.detach()
        kl_dyn = frames_sum(kl_gauss(mu_q[:, sl], lv_q[:, sl], d.mu[:, dl], d.logvar[:, dl]), sl)
        kl_ctx = frames_sum(kl_gauss(ctx.post_mu[:, sl], ctx.post_logvar[:, sl],
                                     ctx.prior_mu[:, dl], ctx.prior_logvar[:, dl]), sl)
    scale = 0.1 if cfg.recon == "mse" else 0.01
    loss = scale * nu * (cfg.beta_rec * loss_rec + cfg.beta_kl * cfg.kl_balance * kl
                         + cfg.beta_dyn * (kl_dyn + cfg.ctx_kl_scale * kl_ctx))
    with torch.no_grad():
        logs = dict(loss=loss, loss_rec=loss_rec, kl=kl, kl_dyn=kl_dyn, loss_kl_context=kl_ctx,
                    psnr=-10 * torch.log10(((out.rec - x) ** 2).mean()))
    return loss, {k: v.detach() for k, v in logs.items()}

