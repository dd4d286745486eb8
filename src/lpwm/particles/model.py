"""DLPv3: frames -> particles -> frames (paper Sec. 3, Appendix "Encoder"/"Decoder").

`ParticleEncoder` turns N frames into a `ParticleEncoding` (the posterior of every particle and
the background, with the filtering scores); `ParticleDecoder` renders L of them. In single-image
mode (`keep_all=False`) the encoder keeps only the L particles with the smallest V(z); in LPWM
mode it keeps all M patch particles (the grid the context and dynamics work on) and the
decoder renders the L with the smallest V(z) (encoded frames; `model.particles.render_nms`
spreads them: lpwm.particles.selection) or 1 - z_t (generated frames).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Optional

import torch
from torch import nn

from lpwm.config import ParticleConfig
from lpwm.particles.attention import ParticleAttentionEncoder
from lpwm.particles.encoder import (
    AppearanceEncoder,
    AttributeEncoder,
    BackgroundEncoder,
    KeypointProposals,
    background_mask,
)
from lpwm.particles.selection import render_selection
from lpwm.particles.spatial import patch_centers
from lpwm.types import ParticleState
from lpwm.utils import sample_gauss


def logit(p: float) -> float:
    """The reference's logit, log(p / (1 - p + 1e-5))."""
    return math.log(p / (1 - p + 1e-5))


def beta_from_logit(y: torch.Tensor, log_min: float, log_max: float, mode: str = "reference"):
    """Beta concentrations of the transparency (docs/reference.md §2.4, paper variant in §9).

    reference: one logit, g = σ(y), a = exp((1-g) ln r_min + g ln r_max), b = exp(g ln r_min +
    (1-g) ln r_max) (so a·b is constant). paper: two logits, a = r_max σ(y_a) + r_min (1-σ(y_a)),
    b likewise from y_b. y: [..., 1] (reference) or [..., 2] (paper) -> (a, b) [..., 1].
    """
    if mode == "reference":
        g = torch.sigmoid(y)
        return torch.exp((1 - g) * log_min + g * log_max), torch.exp(g * log_min + (1 - g) * log_max)
    g = torch.sigmoid(y)
    r_min, r_max = math.exp(log_min), math.exp(log_max)
    ab = r_max * g + r_min * (1 - g)
    return ab[..., :1], ab[..., 1:2]


def gather_particles(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """t [N, M, ...], idx [N, L] -> [N, L, ...]."""
    view = idx.reshape(*idx.shape, *([1] * (t.dim() - 2))).expand(*idx.shape, *t.shape[2:])
    return torch.gather(t, 1, view)


@dataclass
class ParticleEncoding:
    """Posterior of N frames. Particle fields are [N, K, ·] (K = M in LPWM, L in single-image
    DLP), background fields [N, d_bg]; `z_*` are the values used downstream (samples, or means
    when deterministic)."""

    kp: torch.Tensor  # proposals [N, M, 2] (all M, before any filtering)
    kp_var: torch.Tensor  # [N, M, 3]
    heatmap: torch.Tensor  # [N, M, h, w]
    anchor: torch.Tensor
    offset_mu: torch.Tensor
    offset_logvar: torch.Tensor
    z_offset: torch.Tensor
    pos_mu: torch.Tensor
    z_pos: torch.Tensor
    scale_mu: torch.Tensor
    scale_logvar: torch.Tensor
    z_scale: torch.Tensor
    depth_mu: torch.Tensor
    depth_logvar: torch.Tensor
    z_depth: torch.Tensor
    transp_a: torch.Tensor
    transp_b: torch.Tensor
    z_transp: torch.Tensor
    feat_glimpse_mu: torch.Tensor
    feat_mu: torch.Tensor
    feat_logvar: torch.Tensor
    z_feat: torch.Tensor
    bg_enc_mu: torch.Tensor
    bg_mu: torch.Tensor
    bg_logvar: torch.Tensor
    z_bg: torch.Tensor
    V_parts: torch.Tensor  # [N, K, 5]
    V: torch.Tensor  # [N, K]
    bg_enc_mask: torch.Tensor  # [N, 1, H, W]
    render_idx: torch.Tensor  # [N, L] particles to render (ascending V, or descending z_t: render_by)
    enc_idx: Optional[torch.Tensor] = None  # single-image: the kept proposals [N, L]
    attr_glimpses: Optional[torch.Tensor] = None
    app_glimpses: Optional[torch.Tensor] = None

    def map(self, fn) -> ParticleEncoding:
        return ParticleEncoding(**{f.name: (fn(getattr(self, f.name)) if getattr(self, f.name) is not None
                                            else None) for f in fields(self)})

    @property
    def mean_state(self) -> ParticleState:
        """`state` with the posterior means in place of the samples (the transparency, a Beta
        variable, stays `z_transp`)."""
        return ParticleState(pos=self.pos_mu, scale=self.scale_mu, transp=self.z_transp,
                             depth=self.depth_mu, feat=self.feat_mu, bg=self.bg_mu)

    @property
    def state(self) -> ParticleState:
        """The values used downstream (`z_*`) as a `ParticleState` (fields [N, K, ·] here,
        [B, F, K, ·] from `WorldModel.encode`)."""
        return ParticleState(pos=self.z_pos, scale=self.z_scale, transp=self.z_transp,
                             depth=self.z_depth, feat=self.z_feat, bg=self.z_bg)


class ParticleEncoder(nn.Module):
    """Frames [N, C, H, W] -> ParticleEncoding (reference `DLPEncoder` minus the context)."""

    def __init__(self, cfg: ParticleConfig, keep_all: bool):
        super().__init__()
        self.cfg = cfg
        self.keep_all = keep_all
        m = cfg.n_particles
        self.prior_encoder = KeypointProposals(cfg)
        self.particle_attribute_enc = AttributeEncoder(cfg)
        self.particle_features_enc = AppearanceEncoder(cfg)
        self.bg_encoder = BackgroundEncoder(cfg)
        self.particle_inter_enc = ParticleAttentionEncoder(cfg, m, per_particle_embed=keep_all,
                                                           with_origin=keep_all)
        if keep_all:
            self.null_feature_embed = nn.Parameter(torch.randn(1, 1, cfg.feat_dim) * 0.2)
        self.register_buffer("origins", patch_centers(cfg.image_size, cfg.patch_size)[:m], persistent=False)
        self.scale_anchor = logit(cfg.anchor_s)
        self.log_min, self.log_max = math.log(cfg.obj_on_min), math.log(cfg.obj_on_max)

    def forward(self, x: torch.Tensor, deterministic: bool = False, n_frames: int = 1) -> ParticleEncoding:
        """x [N, C, H, W] -> ParticleEncoding; with V views, N = B*V*n_frames ordered (scene, view, frame)."""
        cfg = self.cfg
        n_render = cfg.n_render
        heat, kp, var = self.prior_encoder(x)
        attr = self.particle_attribute_enc(x, kp)
        v_parts = torch.cat([var, attr["offset_logvar"]], -1).detach()
        v = v_parts.sum(-1)
        a, b = beta_from_logit(attr["transp_logit"], self.log_min, self.log_max, cfg.transparency_param)
        # "variance": ascending V (the reference); "transparency": descending mean z_t, the
        # rule of generated frames (an lpwm option)
        key = v if cfg.render_by == "variance" else -(a / (a + b))[..., 0].detach()
        top = render_selection(key, kp + attr["offset_mu"], n_render,
                               2.0 * cfg.render_nms / cfg.image_size)
        per = dict(anchor=kp, offset_mu=attr["offset_mu"], offset_logvar=attr["offset_logvar"],
                   scale_mu=attr["scale_raw_mu"] + self.scale_anchor, scale_logvar=attr["scale_logvar"],
                   transp_a=a, transp_b=b, V_parts=v_parts, V=v[..., None])
        enc_idx = None
        if not self.keep_all:
            enc_idx = top
            per = {k: gather_particles(t, top) for k, t in per.items()}
            top = torch.arange(n_render, device=x.device).expand(x.shape[0], -1)
        z_offset = sample_gauss(per["offset_mu"], per["offset_logvar"], deterministic)
        z_pos = per["anchor"] + z_offset
        z_scale = sample_gauss(per["scale_mu"], per["scale_logvar"], deterministic)
        if deterministic:
            z_transp = per["transp_a"] / (per["transp_a"] + per["transp_b"])
        else:
            z_transp = torch.distributions.Beta(per["transp_a"], per["transp_b"]).rsample()
        # appearance: glimpses of the L lowest-V particles; the rest start from a learned vector
        pos_l, scale_l = gather_particles(z_pos, top), gather_particles(z_scale, top)
        app_gl, feat_l = self.particle_features_enc(x, pos_l, scale_l)
        if self.keep_all:
            feat_hat = self.null_feature_embed.expand(x.shape[0], cfg.n_particles, -1).clone()
            feat_hat = feat_hat.scatter(1, top[..., None].expand(-1, -1, cfg.feat_dim), feat_l)
        else:
            feat_hat = feat_l
        mask = background_mask(pos_l, gather_particles(z_transp, top), cfg.image_size,
                               cfg.bg_mask_side or cfg.glimpse_size, cfg.bg_mask_threshold)
        bg_enc_mu = self.bg_encoder(x, mask)
        score = per["V"] / 15.0 - 1.0
        att = self.particle_inter_enc(x, z_pos, z_scale, feat_hat, z_transp, score,
                                      self.origins if self.keep_all else None, bg_enc_mu, n_frames)
        z_depth = sample_gauss(att["depth_mu"], att["depth_logvar"], deterministic)
        feat_mu = feat_hat + att["feat_delta"]
        bg_mu = bg_enc_mu + att["bg_delta"]
        return ParticleEncoding(
            kp=kp, kp_var=var, heatmap=heat, anchor=per["anchor"], offset_mu=per["offset_mu"],
            offset_logvar=per["offset_logvar"], z_offset=z_offset, pos_mu=per["anchor"] + per["offset_mu"],
            z_pos=z_pos, scale_mu=per["scale_mu"], scale_logvar=per["scale_logvar"], z_scale=z_scale,
            depth_mu=att["depth_mu"], depth_logvar=att["depth_logvar"], z_depth=z_depth,
            transp_a=per["transp_a"], transp_b=per["transp_b"], z_transp=z_transp,
            feat_glimpse_mu=feat_hat, feat_mu=feat_mu, feat_logvar=att["feat_logvar"],
            z_feat=sample_gauss(feat_mu, att["feat_logvar"], deterministic), bg_enc_mu=bg_enc_mu,
            bg_mu=bg_mu, bg_logvar=att["bg_logvar"],
            z_bg=sample_gauss(bg_mu, att["bg_logvar"], deterministic),
            V_parts=per["V_parts"], V=per["V"][..., 0], bg_enc_mask=mask, render_idx=top,
            enc_idx=enc_idx, attr_glimpses=attr["glimpses"], app_glimpses=app_gl)
