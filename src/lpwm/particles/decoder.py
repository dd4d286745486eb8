"""DLPv3 decoder: glimpse decoder, background decoder, placement and compositing
(paper Appendix "Decoder"; reference-spec 1.7).

Compositing (the reference's, equal to the paper's): α_l <- z_t,l · α_l; importance
w_l = α_l σ(-z_d,l) / (Σ_k α_k σ(-z_d,k) + 1e-5); fg = Σ_l w_l α_l rgb_l; bg_mask = 1 - Σ_l w_l α_l;
x̂ = bg_mask · x̂_bg + fg.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
import torch.nn.functional as F

from lpwm.config import ParticleConfig
from lpwm.nn.cnn import CNNDecoder
from lpwm.nn.layers import mlp2


class GlimpseDecoder(nn.Module):
    """z_f [N, d_obj] -> RGBA glimpse [N, 4, S, S] (α, then RGB), all through a sigmoid."""

    def __init__(self, cfg: ParticleConfig):
        super().__init__()
        s, r = cfg.glimpse_size, cfg.obj_res_from_fc
        n_up = int(math.log2(s) - math.log2(r))
        if 2 ** n_up * r != s:
            raise ValueError(f"glimpse size {s} px must be obj_res_from_fc={r} times a power of 2")
        self.res = r
        self.z_ch = cfg.obj_final_cnn_ch
        self.from_latent_lin = mlp2(cfg.feat_dim, cfg.mlp_hidden_dim, self.z_ch * r * r)
        self.cnn = CNNDecoder(self.z_ch, cfg.obj_base_ch, cfg.obj_ch_mult[:n_up + 1],
                              out_ch=cfg.channels + 1, pad_mode="replicate")
        self.normalize_rgb = cfg.normalize_rgb

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = self.from_latent_lin(z).reshape(-1, self.z_ch, self.res, self.res)
        out = self.cnn(h)
        alpha = torch.sigmoid(out[:, :1])
        rgb = torch.tanh(out[:, 1:]) if self.normalize_rgb else torch.sigmoid(out[:, 1:])
        return torch.cat([alpha, rgb], 1)


class _LatentToMap(nn.Module):
    def __init__(self, d_in: int, hidden: int, ch: int, res: int):
        super().__init__()
        self.ch, self.res = ch, res
        self.from_latent_lin = mlp2(d_in, hidden, ch * res * res)

    def forward(self, z):
        return self.from_latent_lin(z).reshape(-1, self.ch, self.res, self.res)


class BackgroundDecoder(nn.Module):
    """z_bg [N, d_bg] -> background image [N, C, H, W] (sigmoid)."""

    def __init__(self, cfg: ParticleConfig):
        super().__init__()
        r = cfg.bg_res_from_fc
        n_up = int(math.log2(cfg.image_size) - math.log2(r))
        if 2 ** n_up * r != cfg.image_size:
            raise ValueError(f"image_size {cfg.image_size} must be bg_res_from_fc={r} times a power of 2")
        self.latent_to_feat_map = _LatentToMap(cfg.bg_feat_dim, cfg.mlp_hidden_dim, cfg.bg_final_cnn_ch, r)
        self.cnn = CNNDecoder(cfg.bg_final_cnn_ch, cfg.bg_base_ch, cfg.bg_ch_mult[:n_up + 1],
                              out_ch=cfg.channels, pad_mode="replicate")
        self.normalize_rgb = cfg.normalize_rgb

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        out = self.cnn(self.latent_to_feat_map(z))
        return torch.tanh(out) if self.normalize_rgb else torch.sigmoid(out)


def place_glimpses(glimpses: torch.Tensor, pos: torch.Tensor, scale_logit: torch.Tensor,
                   image_size: int) -> torch.Tensor:
    """Inverse spatial transform of glimpses onto the canvas.

    glimpses [N, L, C, S, S], pos [N, L, 2] (y, x), scale_logit [N, L, 2] -> [N, L, C, H, W].
    Canvas pixel p (normalised) samples the glimpse at (p - t) / s with zeros outside.
    """
    n, l, c = glimpses.shape[:3]
    s = torch.sigmoid(scale_logit)
    coords = (torch.arange(image_size, dtype=pos.dtype, device=pos.device) * 2 + 1) / image_size - 1
    gy = (coords[None, None, :, None] - pos[..., 0, None, None]) / s[..., 0, None, None]
    gx = (coords[None, None, None, :] - pos[..., 1, None, None]) / s[..., 1, None, None]
    gy, gx = torch.broadcast_tensors(gy, gx)
    grid = torch.stack([gx, gy], -1).reshape(n * l, image_size, image_size, 2)
    out = F.grid_sample(glimpses.reshape(n * l, c, *glimpses.shape[-2:]), grid, mode="bilinear",
                        padding_mode="zeros", align_corners=False)
    return out.reshape(n, l, c, image_size, image_size)


@dataclass
class Rendering:
    """Decoder outputs for N frames with L rendered particles."""

    rec: torch.Tensor  # [N, C, H, W]
    glimpses: torch.Tensor  # [N, L, 4, S, S]
    alpha_masks: torch.Tensor  # [N, L, 1, H, W]  w_l * α_l
    bg_mask: torch.Tensor  # [N, 1, H, W]
    fg: torch.Tensor  # [N, C, H, W]
    bg: torch.Tensor  # [N, C, H, W]


def composite(canvas: torch.Tensor, transp: torch.Tensor, depth: torch.Tensor, bg: torch.Tensor):
    """canvas [N, L, 1+C, H, W], transp/depth [N, L, 1], bg [N, C, H, W] ->
    (rec, alpha_masks, bg_mask, fg)."""
    alpha = canvas[:, :, :1] * transp[..., None, None]
    imp = alpha * torch.sigmoid(-depth)[..., None, None]
    w = imp / (imp.sum(1, keepdim=True) + 1e-5)
    masks = w * alpha
    fg = (masks * canvas[:, :, 1:]).sum(1)
    bg_mask = 1 - masks.sum(1)
    return bg_mask * bg + fg, masks, bg_mask, fg


class ParticleDecoder(nn.Module):
    """Renders frames from L particles and a background latent.

    forward(pos, scale, feat, transp, depth [N, L, ·], bg [N, d_bg]) -> Rendering.
    """

    def __init__(self, cfg: ParticleConfig):
        super().__init__()
        self.cfg = cfg
        self.particle_dec = GlimpseDecoder(cfg)
        self.bg_dec = BackgroundDecoder(cfg)

    def forward(self, pos, scale, feat, transp, depth, bg) -> Rendering:
        n, l = pos.shape[:2]
        s = self.cfg.glimpse_size
        gl = self.particle_dec(feat.reshape(n * l, -1)).reshape(n, l, -1, s, s)
        canvas = place_glimpses(gl, pos, scale, self.cfg.image_size)
        bg_img = self.bg_dec(bg)
        rec, masks, bg_mask, fg = composite(canvas, transp, depth, bg_img)
        return Rendering(rec=rec, glimpses=gl, alpha_masks=masks, bg_mask=bg_mask, fg=fg, bg=bg_img)
