"""LPWM: particles + latent actions + dynamics (paper Sec. 4; docs/reference.md §1, 3, 5).

One module owns each part once: `encoder` (DLPv3 posterior), `decoder`, `context` (latent
inverse dynamics + latent policy) and `dynamics`. With `horizon == 1` it is single-image DLPv3.

    model = WorldModel(cfg.model)        # any model.kind: lpwm.models.build_model
    out = model(x)                       # x [B, F, C, H, W] in [0, 1]

Frames enter in [0, 1]. With ``model.particles.normalize_rgb`` the model works in [-1, 1]:
`encode` maps its input there, and the decoder's outputs (`WorldOutput.rec`, `render`) stay
there (the objective compares them with 2x - 1); rollout frames come back in [0, 1]
(`WorldModel.to_rgb`).
    loss, logs = model.compute_loss(batch, cfg.loss)
    roll = model.rollout(clip, cond=2, horizon=10, mode="policy")
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Optional

import torch
from torch import nn

from lpwm.config import LossConfig, ModelConfig
from lpwm.context import ContextModule, ContextOut
from lpwm.dynamics import DynamicsModule, DynamicsOut
from lpwm.objective import chamfer, elbo
from lpwm.particles.decoder import ParticleDecoder, Rendering, to_model_pixels, to_rgb
from lpwm.particles.init import reference_conv_init
from lpwm.particles.model import ParticleEncoder, ParticleEncoding, gather_particles
from lpwm.rollout import rollout as generate_rollout
from lpwm.types import ParticleState
from lpwm.utils import sample_gauss


@dataclass
class WorldOutput:
    """Everything the objective and the diagnostics read. Particle fields of `post` are
    [B, F, K, ·]; `rec` [B, F, C, H, W] and `render` fields [B, F, L, ...] in the model's pixel
    range ([-1, 1] with ``normalize_rgb``, else [0, 1]); `ctx` fields
    [B, F, M+1, d_c]; `dyn` fields [B, T, M, ·] (index j = prior of frame j+1)."""

    post: ParticleEncoding
    rec: torch.Tensor
    render: Rendering
    ctx: Optional[ContextOut] = None
    dyn: Optional[DynamicsOut] = None
    z_context: Optional[torch.Tensor] = None
    chamfer_kp: Optional[torch.Tensor] = None
    goal_proj: Optional[torch.Tensor] = None


def _unfold(t: torch.Tensor, b: int) -> torch.Tensor:
    return t.reshape(b, t.shape[0] // b, *t.shape[1:])


def particle_health(out: WorldOutput, x: torch.Tensor) -> dict[str, torch.Tensor]:
    """Whether the particles carry the scene (shown while training; lpwm.train.monitor):
    rendered_on, the rendered particles per frame with z_t > 0.5 (of L); fg_area, the share of
    the canvas their masks cover (mean of 1 - background mask); fg_gain, the share of the
    background-only squared error that the particles remove (0: the background explains the
    frames alone). x [B, F, C, H, W] is the target of `out.rec`."""
    r = out.render
    on = torch.gather(out.post.z_transp[..., 0], -1, out.post.render_idx) > 0.5
    err_bg = (r.bg - x).square().sum()
    err = (out.rec.float() - x).square().sum()
    return {"rendered_on": on.float().sum(-1).mean(), "fg_area": 1 - r.bg_mask.float().mean(),
            "fg_gain": 1 - err / err_bg.clamp_min(1e-8)}


class WorldModel(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        p, w = cfg.particles, cfg.world
        self.dynamic = w.horizon > 1
        self.encoder = ParticleEncoder(p, keep_all=self.dynamic)
        self.decoder = ParticleDecoder(p)
        if self.dynamic:
            self.context = ContextModule(p, w)
            self.dynamics = DynamicsModule(p, w)
        if p.init == "reference":
            reference_conv_init(self.encoder, self.decoder)
        self._perceptual = None

    # ------------------------------------------------------------------ encode / decode
    def encode(self, x: torch.Tensor, deterministic: bool = False) -> ParticleEncoding:
        """x [B, F, C, H, W] in [0, 1] -> ParticleEncoding with [B, F, K, ·] fields (the glimpse
        fields in the model's pixel range)."""
        b = x.shape[0]
        x = to_model_pixels(x, self.cfg.particles.normalize_rgb)
        enc = self.encoder(x.flatten(0, 1), deterministic, n_frames=x.shape[1])
        return enc.map(lambda t: _unfold(t, b))

    def to_rgb(self, pixels: torch.Tensor) -> torch.Tensor:
        """Decoded pixels (model range) -> [0, 1] (clamped from [-1, 1] with ``normalize_rgb``)."""
        return to_rgb(pixels, self.cfg.particles.normalize_rgb)

    def decode(self, state: ParticleState) -> Rendering:
        """Render a state of [B, F, L, ·] particles (bg [B, F, d_bg]) -> Rendering with
        [B, F, ...] fields in the model's pixel range (`to_rgb` maps it to [0, 1])."""
        b = state.pos.shape[0]
        r = self.decoder(state.map(lambda t: t.flatten(0, 1)))
        return Rendering(**{f.name: _unfold(getattr(r, f.name), b) for f in fields(r)})

    def decode_selected(self, state: ParticleState, idx: torch.Tensor) -> Rendering:
        """Render the particles `idx` [B, F, L] of a state of [B, F, M, ·] particles."""
        def g(t):
            return gather_particles(t.flatten(0, 1), idx.flatten(0, 1)).reshape(*idx.shape, t.shape[-1])
        return self.decode(replace(state, **{f: g(getattr(state, f))
                                             for f in state.PARTICLE_FIELDS}))

    @staticmethod
    def generated_render_idx(transp: torch.Tensor, n_render: int) -> torch.Tensor:
        """Generated frames render the L most opaque particles: topk(1 - z_t, smallest)."""
        return torch.topk(1 - transp[..., 0], n_render, dim=-1, largest=False).indices

    # ------------------------------------------------------------------ training forward
    def goal_projection(self, goal: torch.Tensor) -> torch.Tensor:
        """goal [B, C, H, W] -> goal conditioning [B, 1, M+1, D] (encoded with means)."""
        return self.context.project_goal(self.encode(goal[:, None], deterministic=True).state)

    def forward(self, x: torch.Tensor, actions: Optional[torch.Tensor] = None,
                lang: Optional[torch.Tensor] = None, goal: Optional[torch.Tensor] = None,
                deterministic: bool = False, detach_dynamics: bool = False,
                clip_background: bool = False) -> WorldOutput:
        """x [B, F, C, H, W] (views folded into B, view inner); actions [B, F, A];
        lang [B, K, E]; goal [B, C, H, W]. detach_dynamics: the context and dynamics modules
        read detached particles (no gradient from them into the particle encoder).
        clip_background: every frame of a clip is rendered on the mean of the clip's background
        latents [B, 1, d_bg] (`train.static_background`; the context and dynamics modules still
        read each frame's own)."""
        post = self.encode(x, deterministic)
        state = post.state
        base = post.mean_state if self.cfg.world.prior_base == "mean" else state
        shown = state
        if clip_background:
            shown = replace(state, bg=state.bg.mean(1, keepdim=True).expand_as(state.bg))
        rend = self.decode_selected(shown, post.render_idx)
        if not self.dynamic:
            ch = chamfer(post.anchor.flatten(0, 1), post.kp.flatten(0, 1)).reshape(x.shape[:2])
            return WorldOutput(post=post, rec=rend.rec, render=rend, chamfer_kp=ch)
        goal_proj = self.goal_projection(goal) if goal is not None else None
        if detach_dynamics:
            state, base = state.detach(), base.detach()
            goal_proj = goal_proj.detach() if goal_proj is not None else None
        ctx = self.context(state, actions=actions, lang=lang, goal_proj=goal_proj)
        z_ctx = sample_gauss(ctx.post_mu, ctx.post_logvar, deterministic)
        dyn = self.dynamics(state[:, :-1], z_ctx[:, 1:], base=base[:, :-1])
        return WorldOutput(post=post, rec=rend.rec, render=rend, ctx=ctx, dyn=dyn, z_context=z_ctx,
                           goal_proj=goal_proj)

    def compute_loss(self, batch, loss_cfg: LossConfig, warmup: bool = False,
                     deterministic: bool = False) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss on a `lpwm.types.Batch` (frames uint8 [B, F, V, H, W, 3])."""
        x = batch.images()  # [B, F, V, 3, H, W]
        b, f, v = x.shape[:3]
        x = x.transpose(1, 2).flatten(0, 1)  # [B*V, F, 3, H, W], view inner
        actions = batch.actions.float() if batch.actions is not None else None
        if actions is not None and v > 1:
            actions = actions.repeat_interleave(v, 0)
        goal = batch.goal_images()
        if goal is not None:
            goal = goal.flatten(0, 1)
        lang = batch.text_embed.float() if batch.text_embed is not None else None
        valid = batch.valid
        if valid is not None and v > 1:
            valid = valid.repeat_interleave(v, 0)
        out = self(x, actions=actions if self.cfg.world.action_dim else None,
                   lang=lang if self.cfg.world.language_dim else None,
                   goal=goal if self.cfg.world.goal_condition else None, deterministic=deterministic,
                   detach_dynamics=loss_cfg.dyn_detached, clip_background=loss_cfg.bg_clip_mean)
        loss, logs = elbo(out, x, self.cfg.particles, loss_cfg, warmup=warmup, valid=valid,
                          perceptual=self.perceptual(loss_cfg))
        with torch.no_grad():
            logs["active_particles"] = (out.post.z_transp > 0.2).float().sum(-2).mean()
            logs["beta_a"] = out.post.transp_a.mean()
            logs["beta_b"] = out.post.transp_b.mean()
            logs["mean_scale"] = torch.sigmoid(out.post.z_scale).mean()
            logs.update(particle_health(out, x))
        return loss, {k: float(val) for k, val in logs.items()}

    @torch.no_grad()
    def rollout(self, clip: torch.Tensor, cond: int, horizon: int, mode: str = "policy",
                deterministic: bool = True, actions: Optional[torch.Tensor] = None,
                lang: Optional[torch.Tensor] = None, goal: Optional[torch.Tensor] = None):
        """Generate `horizon` frames after `cond` conditioning frames of `clip` [B, F, C, H, W].

        mode "policy": latent actions sampled from the latent policy (means when deterministic);
        mode "latent_action": latent actions inferred by the inverse head from the ground-truth
        clip (needs cond + horizon frames). Generated particles are the dynamics means, as the
        reference. actions [B, >=cond+horizon, A]; lang [B, K, E]; goal [B, C, H, W].
        """
        if not self.dynamic:
            raise ValueError("rollouts need a dynamics model (model.world.horizon > 1)")
        if mode not in ("policy", "latent_action"):
            raise ValueError(f"mode={mode!r}: expected 'policy' or 'latent_action'")
        return generate_rollout(self, clip, cond, horizon, mode, deterministic, actions, lang, goal)

    @torch.no_grad()
    def sample_images(self, batch, rows: int = 4) -> torch.Tensor:
        """Training-time pictures: per clip (first view), the ground truth, the reconstruction
        and (LPWM) a latent-action-conditioned prediction of the last frame, for the first and
        last frame of the window. Returns [R, C, H, W, 3] floats in [0, 1] for the trainer."""
        was = self.training
        self.eval()
        x = batch.images()[:rows, :, 0]  # [R, F, 3, H, W]
        out = self(x, deterministic=True) if not self.cfg.world.action_dim and not self.cfg.world.goal_condition \
            and not self.cfg.world.language_dim else None
        cols = [x[:, 0]]
        if out is not None:
            rec = self.to_rgb(out.rec)
            cols.append(rec[:, 0])
            if self.dynamic and x.shape[1] > 1:
                cols += [x[:, -1], rec[:, -1]]
                roll = self.rollout(x, cond=1, horizon=x.shape[1] - 1, mode="latent_action")
                cols.append(roll.frames[:, -1])
        self.train(was)
        return torch.stack(cols, 1).permute(0, 1, 3, 4, 2).clamp(0, 1)

    def perceptual(self, loss_cfg: LossConfig):
        if loss_cfg.recon != "vgg":
            return None
        if self._perceptual is None:
            from lpwm.metrics.lpips import PerceptualLoss
            self._perceptual = PerceptualLoss(trunk_path=loss_cfg.vgg_weights or None)
            self._perceptual.to(next(self.parameters()).device)
        return self._perceptual

