"""DLPv3 encoder parts: keypoint proposals, attribute, appearance and background encoders
(paper Appendix "Encoder"; docs/reference.md §2.2-2.5). The particle attention is in attention.py.

Shapes: N images (frames folded into the batch), M proposals (one per patch), K particles
given to a glimpse encoder, S glimpse side in pixels.

Under bf16 autocast (fast mode) the CNNs and linear layers run in bf16 and every encoder returns
float32 (`.float()` is a no-op in float32), so the posterior statistics stay in float32. The
keypoint proposals and the attribute encoder stay in float32 even then: their outputs make the
discrete choices (the top-L filter on V(z), the z_t > 0.2 gates of the background mask and of
the token projections), and bf16 rounding would flip them, so fast mode follows the same
particles as float32.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from lpwm.config import ParticleConfig
from lpwm.nn.cnn import CNNEncoder
from lpwm.nn.layers import mlp2
from lpwm.particles.rgb_skip import PooledColour, background_identity, masked_cell_colour
from lpwm.particles.spatial import (
    extract_glimpses,
    extract_patches,
    local_to_global,
    run_cnn,
    spatial_softmax,
)


def _glimpse_cnn(cfg: ParticleConfig) -> tuple[CNNEncoder, int]:
    """The CNN shared by the attribute and appearance encoders, and its output's cells h*w."""
    cnn = CNNEncoder(cfg.channels, cfg.obj_base_ch, cfg.obj_ch_mult, cfg.obj_final_cnn_ch,
                     pad_mode=cfg.pad_mode, **cfg.cnn_blocks())
    return cnn, cfg.glimpse_map_side ** 2


def build_map_to_latent(owner: nn.Module, cfg: ParticleConfig, channels: int, cells: int,
                        latent_dim: int, background: bool = False) -> None:
    """Give `owner` the projection of a CNN feature map [N, C, h, w] to a latent [N, d]
    (docs/reference.md §2.1; the reference's names, so that weights load by name).

    With `ParticleConfig.map_projection` (d a multiple of the h*w cells): a 1x1 conv
    `owner.to_latent` to d/(h*w) channels, flattened channel-major. Otherwise `owner.to_mu`, a
    two-layer GELU MLP (hidden `mlp_hidden_dim`) on the flattened map.
    """
    if cfg.map_projection(latent_dim, cells, background):
        owner.to_latent = nn.Conv2d(channels, latent_dim // cells, 1)
        owner.to_mu = None
    else:
        owner.to_latent = None
        owner.to_mu = mlp2(channels * cells, cfg.mlp_hidden_dim, latent_dim)


def map_to_latent(owner: nn.Module, f: torch.Tensor) -> torch.Tensor:
    """Apply the projection `build_map_to_latent` gave `owner`: f [N, C, h, w] -> [N, d]."""
    if owner.to_latent is not None:
        return owner.to_latent(f).flatten(1)
    return owner.to_mu(f.flatten(1))


class KeypointProposals(nn.Module):
    """One keypoint per P x P patch from a small CNN and a spatial softmax (reference `DLPPrior`).

    forward(x [N, C, H, W]) -> heatmap [N, M, h, w], kp [N, M, 2] global (y, x),
    var [N, M, 3] (Var y, Var x, Cov yx in the patch's local coordinates).
    The reference pads every conv of this CNN with 'replicate' (whatever `pad_mode` says).
    """

    def __init__(self, cfg: ParticleConfig):
        super().__init__()
        self.cfg = cfg
        self.enc = CNNEncoder(cfg.channels, cfg.obj_base_ch, cfg.obj_ch_mult_prior, 1,
                              pad_mode="replicate", **cfg.cnn_blocks())

    def forward(self, x: torch.Tensor):
        n = x.shape[0]
        p = self.cfg.patch_size
        heat = run_cnn(self.enc, extract_patches(x, p), float32=True)  # [N*M_all, 1, h, w], feeds V
        heat = heat.reshape(n, -1, *heat.shape[-2:])
        kp_local, var = spatial_softmax(heat)
        kp = local_to_global(kp_local, self.cfg.image_size, p)
        return heat, kp, var


class AttributeEncoder(nn.Module):
    """Offset, scale and transparency of each proposal from a fixed-size glimpse (Sec. 1.3).

    forward(x [N, C, H, W], anchor [N, M, 2]) -> dict with glimpses [N, M, C, S, S],
    offset_mu (tanh-bounded) and offset_logvar [N, M, 2], scale_raw_mu (residual logit) and
    scale_logvar [N, M, 2], transp_logit [N, M, 1].
    """

    def __init__(self, cfg: ParticleConfig):
        super().__init__()
        self.cfg = cfg
        self.cnn, cells = _glimpse_cnn(cfg)
        flat = cfg.obj_final_cnn_ch * cells
        hid = cfg.mlp_hidden_dim
        self.xy_head = mlp2(flat, hid, 4)
        self.scale_xy_head = mlp2(flat, hid, 4)
        n_logits = 2 if cfg.transparency_param == "paper" else 1
        self.obj_on_head = mlp2(flat, hid, n_logits, bias_out=False)
        self.reset_heads()

    def reset_heads(self) -> None:
        """The reference's initialisation: zero weights, offset logvar log(0.01^2), scale logvar
        log(0.1^2), transparency weights zero (so z_t starts at Beta(0.1, 0.1))."""
        for head, lv in ((self.xy_head, math.log(0.01 ** 2)), (self.scale_xy_head, math.log(0.1 ** 2))):
            nn.init.zeros_(head[2].weight)
            nn.init.zeros_(head[2].bias)
            with torch.no_grad():
                head[2].bias[2:] = lv
        nn.init.zeros_(self.obj_on_head[2].weight)

    def forward(self, x: torch.Tensor, anchor: torch.Tensor) -> dict[str, torch.Tensor]:
        n, m = anchor.shape[:2]
        s = self.cfg.glimpse_size
        fixed = torch.full_like(anchor, s / self.cfg.image_size)
        gl = extract_glimpses(x, anchor, fixed, s, padding_mode="border")
        f = run_cnn(self.cnn, gl.reshape(n * m, *gl.shape[2:]), float32=True).flatten(1)
        with torch.autocast(x.device.type, enabled=False):  # float32: the heads feed V(z), z_t
            xy = self.xy_head(f).reshape(n, m, 4)
            sc = self.scale_xy_head(f).reshape(n, m, 4)
            y = self.obj_on_head(f).reshape(n, m, -1)
        return dict(glimpses=gl, offset_mu=torch.tanh(xy[..., :2]), offset_logvar=xy[..., 2:],
                    scale_raw_mu=sc[..., :2], scale_logvar=sc[..., 2:], transp_logit=y)


class AppearanceEncoder(nn.Module):
    """Appearance ẑ_f from a glimpse at the particle's position and scale (Sec. 1.5).

    forward(x [N, C, H, W], pos [N, K, 2], scale_logit [N, K, 2]) -> (glimpses [N, K, C, S, S],
    feat [N, K, d_obj]).
    """

    def __init__(self, cfg: ParticleConfig):
        super().__init__()
        self.cfg = cfg
        self.cnn, cells = _glimpse_cnn(cfg)
        build_map_to_latent(self, cfg, cfg.obj_final_cnn_ch, cells, cfg.feat_dim)
        self.rgb_skip = (PooledColour(cfg.channels, cfg.glimpse_map_side, cfg.feat_dim,
                                      self.to_latent is not None) if cfg.rgb_skip != "none" else None)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, scale_logit: torch.Tensor):
        n, k = pos.shape[:2]
        gl = extract_glimpses(x, pos, torch.sigmoid(scale_logit), self.cfg.glimpse_size, "border")
        flat = gl.reshape(n * k, *gl.shape[2:])
        feat = map_to_latent(self, run_cnn(self.cnn, flat)).float()
        if self.rgb_skip is not None:
            feat = feat + self.rgb_skip(flat)
        return gl, feat.reshape(n, k, -1)


class BackgroundEncoder(nn.Module):
    """μ_bg from the image with the particles' squares masked out (Sec. 1.5).

    forward(x [N, C, H, W], mask [N, 1, H, W]) -> [N, d_bg].
    """

    def __init__(self, cfg: ParticleConfig):
        super().__init__()
        self.bg_cnn_enc = CNNEncoder(cfg.channels, cfg.bg_base_ch, cfg.bg_ch_mult,
                                     cfg.bg_final_cnn_ch, pad_mode=cfg.pad_mode, **cfg.cnn_blocks())
        cells = cfg.bg_map_side ** 2
        build_map_to_latent(self, cfg, cfg.bg_final_cnn_ch, cells, cfg.bg_feat_dim,
                            background=True)
        self.side = cfg.bg_map_side
        self.skip_side = cfg.rgb_skip_bg_side or self.side
        ident = background_identity(cfg.normalize_rgb) if cfg.rgb_skip == "identity" else None
        self.rgb_skip = (PooledColour(cfg.channels + 1, self.side, cfg.bg_feat_dim,
                                      self.to_latent is not None, identity=ident)
                         if cfg.rgb_skip != "none" else None)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        masked = x * mask
        mu = map_to_latent(self, run_cnn(self.bg_cnn_enc, masked)).float()
        if self.rgb_skip is not None:
            cells = masked_cell_colour(masked, mask, self.skip_side)
            if self.skip_side != self.side:
                cells = F.interpolate(cells, size=self.side, mode="nearest")
            mu = mu + self.rgb_skip.project(cells)
        return mu


@torch.no_grad()
def background_mask(pos: torch.Tensor, transp: torch.Tensor, image_size: int, glimpse: int,
                    threshold: float = 0.2) -> torch.Tensor:
    """1 minus the union of S x S squares at the particles with z_t > threshold (Sec. 1.5);
    S = `glimpse` (the glimpse side, or `ParticleConfig.bg_mask_side`).

    pos [N, K, 2], transp [N, K, 1] -> [N, 1, H, W] with values in {0, 1}. Equal to placing a
    glimpse of ones with a nearest-neighbour inverse transform at a fixed scale S/H, done here
    with integer pixel ranges instead of K full-canvas grids.
    """
    n, k = pos.shape[:2]
    h = image_size
    s = glimpse / h
    # canvas pixel centre c (normalised, align_corners=False) is inside when
    # nearest(((c - t)/s + 1) * S/2 - 0.5) lies in [0, S-1]
    coords = (torch.arange(h, device=pos.device, dtype=pos.dtype) * 2 + 1) / h - 1
    u = ((coords[None, None, :, None] - pos[..., None, :]) / s + 1) * glimpse / 2 - 0.5  # [N,K,H,2]
    idx = torch.round(u)  # nearest, ties to even as grid_sample
    inside = (idx >= 0) & (idx <= glimpse - 1)
    on = (transp[..., 0] > threshold)
    cover = inside[..., 0][..., :, None] & inside[..., 1][..., None, :] & on[..., None, None]
    return 1.0 - cover.any(1, keepdim=True).to(pos.dtype)
