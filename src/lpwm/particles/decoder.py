"""DLPv3 decoder: glimpse decoder, background decoder, placement and compositing
(paper Appendix "Decoder"; docs/reference.md §2.6).

Compositing (the reference's, equal to the paper's): α_l <- z_t,l · α_l; importance
w_l = α_l σ(-z_d,l) / (Σ_k α_k σ(-z_d,k) + 1e-5); fg = Σ_l w_l α_l rgb_l; bg_mask = 1 - Σ_l w_l α_l;
x̂ = bg_mask · x̂_bg + fg.

Rendering (`render_boxes`, the default): a glimpse placed by the inverse affine transform with
zero padding is zero outside the box centre ± s·(1 + 1/S) (normalised coordinates), so each
particle is sampled only on a W_b x W_b pixel box around it (W_b from the largest scale in the
batch) and the compositing sums are accumulated box by box with scatter_add. Nothing of size
[N, L, ·, H, W] is kept for backward; the per-particle masks are still returned (scattered onto
the canvas, differentiable) for the diagnostics. `place_glimpses` + `composite` is the plain
full-canvas version (``ParticleDecoder.render_mode = "canvas"``), kept as the test oracle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from lpwm.config import ParticleConfig
from lpwm.nn.cnn import CNNDecoder
from lpwm.nn.layers import mlp2
from lpwm.particles.rgb_skip import ColourOut
from lpwm.particles.spatial import run_cnn
from lpwm.types import ParticleState


class _LatentToMap(nn.Module):
    """A latent [N, d] -> a feature map [N, c, r, r] (docs/reference.md §2.1).

    With `ParticleConfig.map_projection` (d a multiple of r*r) the latent is reshaped to
    c = d/(r*r) channels, without parameters; otherwise `from_latent_lin`, a two-layer GELU MLP
    (hidden `mlp_hidden_dim`), gives `ch` channels. `channels` is the c the CNN receives.
    """

    def __init__(self, cfg: ParticleConfig, d_in: int, ch: int, res: int, background: bool = False):
        super().__init__()
        self.res = res
        if cfg.map_projection(d_in, res * res, background):
            self.channels = d_in // (res * res)
            self.from_latent_lin = None
        else:
            self.channels = ch
            self.from_latent_lin = mlp2(d_in, cfg.mlp_hidden_dim, ch * res * res)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if self.from_latent_lin is not None:
            z = self.from_latent_lin(z)
        return z.reshape(-1, self.channels, self.res, self.res)


class GlimpseDecoder(_LatentToMap):
    """z_f [N, d_obj] -> RGBA glimpse [N, 4, S', S'] (S' = `ParticleConfig.glimpse_decode_size`:
    S * `glimpse_decode_scale`, or less where obj_ch_mult has fewer levels; the glimpse's window
    stays S px): α through a sigmoid, RGB through a sigmoid (in [0, 1]) or, with
    ``normalize_rgb``, a tanh (in [-1, 1]).

    With a scale k > 1 and `glimpse_upsample="conv"` the CNN has log2(k) more upsampling levels;
    with "shuffle" it stays the S-px CNN, whose last convolution gives k x k values per pixel
    and channel, rearranged into k x k sub-pixels (`F.pixel_shuffle`)."""

    def __init__(self, cfg: ParticleConfig):
        s, r = cfg.glimpse_size, cfg.obj_res_from_fc
        if 2 ** int(math.log2(s) - math.log2(r)) * r != s:
            raise ValueError(f"glimpse size {s} px must be obj_res_from_fc={r} times a power of 2")
        self.shuffle = cfg.glimpse_decode_scale if cfg.glimpse_upsample == "shuffle" else 1
        n_up = int(math.log2(cfg.glimpse_cnn_side // r))  # r * 2^n_up by construction
        s = cfg.glimpse_decode_size
        super().__init__(cfg, cfg.feat_dim, cfg.obj_final_cnn_ch, r)
        out_ch = (cfg.channels + 1) * self.shuffle ** 2
        self.cnn = CNNDecoder(self.channels, cfg.obj_base_ch, cfg.obj_ch_mult[:n_up + 1],
                              out_ch=out_ch, pad_mode="replicate", **cfg.cnn_blocks())
        self.normalize_rgb = cfg.normalize_rgb
        self.rgb_skip = ColourOut(self.channels, cfg.channels + 1) if cfg.rgb_skip != "none" else None
        self.size = (s, s)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = super().forward(z)
        out = _decoder_cnn(self.cnn, h)
        if self.shuffle > 1:
            out = F.pixel_shuffle(out, self.shuffle)
        if self.rgb_skip is not None:
            out = out + self.rgb_skip(h, self.size)
        alpha = torch.sigmoid(out[:, :1])
        rgb = torch.tanh(out[:, 1:]) if self.normalize_rgb else torch.sigmoid(out[:, 1:])
        return torch.cat([alpha, rgb], 1)


class BackgroundDecoder(nn.Module):
    """z_bg [N, d_bg] -> background image [N, C, H, W] (sigmoid; tanh with ``normalize_rgb``)."""

    def __init__(self, cfg: ParticleConfig):
        super().__init__()
        r = cfg.bg_res_from_fc
        n_up = int(math.log2(cfg.image_size) - math.log2(r))
        if 2 ** n_up * r != cfg.image_size:
            raise ValueError(f"image_size {cfg.image_size} must be bg_res_from_fc={r} times a power of 2")
        self.latent_to_feat_map = _LatentToMap(cfg, cfg.bg_feat_dim, cfg.bg_final_cnn_ch, r,
                                               background=True)
        self.cnn = CNNDecoder(self.latent_to_feat_map.channels, cfg.bg_base_ch,
                              cfg.bg_ch_mult[:n_up + 1], out_ch=cfg.channels, pad_mode="replicate",
                              **cfg.cnn_blocks())
        self.normalize_rgb = cfg.normalize_rgb
        ident = cfg.rgb_skip == "identity" and self.latent_to_feat_map.from_latent_lin is None
        self.rgb_skip = (ColourOut(self.latent_to_feat_map.channels, cfg.channels, identity=ident)
                         if cfg.rgb_skip != "none" else None)
        self.size = (cfg.image_size, cfg.image_size)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = self.latent_to_feat_map(z)
        out = _decoder_cnn(self.cnn, h)
        if self.rgb_skip is not None:
            out = out + self.rgb_skip(h, self.size)
        return torch.tanh(out) if self.normalize_rgb else torch.sigmoid(out)


def to_model_pixels(x: torch.Tensor, normalize_rgb: bool) -> torch.Tensor:
    """Frames in [0, 1] -> the model's pixel range: 2x - 1 with ``normalize_rgb``, else x."""
    return 2.0 * x - 1.0 if normalize_rgb else x


def to_rgb(x: torch.Tensor, normalize_rgb: bool) -> torch.Tensor:
    """The model's pixels -> [0, 1]: (clamp(x, -1, 1) + 1) / 2 with ``normalize_rgb``, else x."""
    return (x.clamp(-1.0, 1.0) + 1.0) / 2.0 if normalize_rgb else x


def _decoder_cnn(cnn: nn.Module, h: torch.Tensor) -> torch.Tensor:
    """A decoder CNN (`run_cnn`: channels_last, float32 output)."""
    return run_cnn(cnn, h)


def _pixel_centres(size: int, like: torch.Tensor) -> torch.Tensor:
    """Normalised centres of `size` pixels (align_corners=False): [size]."""
    return (torch.arange(size, dtype=like.dtype, device=like.device) * 2 + 1) / size - 1


def place_glimpses(glimpses: torch.Tensor, pos: torch.Tensor, scale_logit: torch.Tensor,
                   image_size: int) -> torch.Tensor:
    """Inverse spatial transform of glimpses onto the canvas.

    glimpses [N, L, C, S, S], pos [N, L, 2] (y, x), scale_logit [N, L, 2] -> [N, L, C, H, W].
    Canvas pixel p (normalised) samples the glimpse at (p - t) / s with zeros outside.
    """
    n, l, c = glimpses.shape[:3]
    s = torch.sigmoid(scale_logit)
    coords = _pixel_centres(image_size, pos)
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


def box_side(scale_logit: torch.Tensor, glimpse: int, image_size: int) -> int:
    """Side W_b in pixels of a box that holds the support of every placed glimpse.

    The support of a glimpse of normalised scale s is |p - t| < s (1 + 1/S), i.e. fewer than
    s (1 + 1/S) H + 1 pixel centres per axis; two more pixels absorb the rounding of the box's
    integer start. Reads the largest scale on the host (one synchronisation per call).
    """
    s_max = float(torch.sigmoid(scale_logit.detach().max()))
    if not math.isfinite(s_max):
        return image_size
    return min(image_size, math.ceil(s_max * (1 + 1 / glimpse) * image_size) + 3)


def box_origins(pos: torch.Tensor, scale_logit: torch.Tensor, glimpse: int, image_size: int,
                side: int) -> torch.Tensor:
    """First pixel (row, col) of each particle's box: pos, scale_logit [N, L, 2] -> long [N, L, 2].

    The first pixel whose centre can lie in the support, floor((t + 1) H/2 - 1/2 - r H/2) with
    r = s (1 + 1/S), clamped so that the box stays on the canvas (it then still covers the
    support's part on the canvas).
    """
    with torch.no_grad():
        r = torch.sigmoid(scale_logit) * (1 + 1 / glimpse)
        first = torch.floor((pos + 1) * (image_size / 2) - 0.5 - r * (image_size / 2))
        first = torch.nan_to_num(first, nan=0.0, posinf=0.0, neginf=0.0)
        return first.clamp(0, image_size - side).long()


def render_boxes(glimpses: torch.Tensor, pos: torch.Tensor, scale_logit: torch.Tensor,
                 transp: torch.Tensor, depth: torch.Tensor, bg: torch.Tensor,
                 side: int | None = None):
    """Placement and compositing on per-particle boxes; equal to
    ``composite(place_glimpses(glimpses, pos, scale_logit, H), transp, depth, bg)``.

    glimpses [N, L, 1+C, S, S] (α, then RGB), pos/scale_logit [N, L, 2], transp/depth [N, L, 1],
    bg [N, C, H, W]; side: box side W_b (default `box_side`). Returns (rec [N, C, H, W],
    alpha_masks [N, L, 1, H, W], bg_mask [N, 1, H, W], fg [N, C, H, W]).

    Inside a box the sampling grid is the plain version's (the same canvas coordinates, the
    same arithmetic), so the placed values are identical; the sums over particles are
    scatter_adds over the boxes in particle order. Memory kept for backward is O(N L W_b^2).
    """
    n, l, c1 = glimpses.shape[:3]
    hw = bg.shape[-1]
    s_gl = glimpses.shape[-1]
    if side is None:
        side = box_side(scale_logit, s_gl, hw)
    org = box_origins(pos, scale_logit, s_gl, hw, side)  # [N, L, 2]
    ar = torch.arange(side, device=pos.device)
    rows, cols = org[..., 0, None] + ar, org[..., 1, None] + ar  # [N, L, W_b]
    coords = _pixel_centres(hw, pos)
    s = torch.sigmoid(scale_logit)
    gy = (coords[rows][..., :, None] - pos[..., 0, None, None]) / s[..., 0, None, None]
    gx = (coords[cols][..., None, :] - pos[..., 1, None, None]) / s[..., 1, None, None]
    gy, gx = torch.broadcast_tensors(gy, gx)
    grid = torch.stack([gx, gy], -1).reshape(n * l, side, side, 2)
    box = F.grid_sample(glimpses.reshape(n * l, c1, s_gl, s_gl), grid, mode="bilinear",
                        padding_mode="zeros", align_corners=False).reshape(n, l, c1, side * side)
    # flat canvas index of every box pixel, particle-major: [N, L * W_b^2]
    idx = (rows[..., :, None] * hw + cols[..., None, :]).reshape(n, l * side * side)
    alpha = box[:, :, 0] * transp  # [N, L, W_b^2]
    imp = alpha * torch.sigmoid(-depth)
    flat = imp.new_zeros(n, hw * hw)
    imp_sum = flat.scatter_add(1, idx, imp.reshape(n, -1))
    w = imp / (imp_sum.gather(1, idx).reshape(n, l, -1) + 1e-5)
    masks = w * alpha  # [N, L, W_b^2]
    c = c1 - 1
    fg_box = (masks[:, :, None] * box[:, :, 1:]).transpose(1, 2).reshape(n, c, -1)
    fg = bg.new_zeros(n, c, hw * hw).scatter_add(2, idx[:, None].expand(-1, c, -1), fg_box)
    bg_mask = 1 - flat.scatter_add(1, idx, masks.reshape(n, -1))
    alpha_masks = masks.new_zeros(n, l, hw * hw).scatter(2, idx.view(n, l, -1), masks)
    fg = fg.view(n, c, hw, hw)
    bg_mask = bg_mask.view(n, 1, hw, hw)
    return bg_mask * bg + fg, alpha_masks.view(n, l, 1, hw, hw), bg_mask, fg


class ParticleDecoder(nn.Module):
    """Renders frames from L particles and a background latent.

    forward(state) -> Rendering, for a `ParticleState` of N frames folded into one axis: fields
    [N, L, ·], bg [N, d_bg].

    render_mode: "box" (`render_boxes`, default) or "canvas" (`place_glimpses` + `composite`);
    both give the same Rendering up to float rounding.
    """

    def __init__(self, cfg: ParticleConfig, render_mode: str = "box"):
        super().__init__()
        self.cfg = cfg
        self.particle_dec = GlimpseDecoder(cfg)
        self.bg_dec = BackgroundDecoder(cfg)
        if render_mode not in ("box", "canvas"):
            raise ValueError(f"render_mode={render_mode!r}: expected 'box' or 'canvas'")
        self.render_mode = render_mode

    def forward(self, z: ParticleState) -> Rendering:
        n, l = z.pos.shape[:2]
        s = self.cfg.glimpse_decode_size
        gl = self.particle_dec(z.feat.reshape(n * l, -1)).reshape(n, l, -1, s, s)
        bg_img = self.bg_dec(z.bg)
        if self.render_mode == "canvas":
            canvas = place_glimpses(gl, z.pos, z.scale, self.cfg.image_size)
            rec, masks, bg_mask, fg = composite(canvas, z.transp, z.depth, bg_img)
        else:
            rec, masks, bg_mask, fg = render_boxes(gl, z.pos, z.scale, z.transp, z.depth, bg_img)
        return Rendering(rec=rec, glimpses=gl, alpha_masks=masks, bg_mask=bg_mask, fg=fg, bg=bg_img)
