"""What a DLP / LPWM model sees in a frame, as the reference's training images show it.

    dec = decompose(model, x)                 # x [B, F, C, H, W] in [0, 1]
    grid = decomposition_grid(dec)            # uint8 picture, one column per frame
    save_batch_grid(model, batch, "viz.png")  # the same from a Batch, written as PNG

Rows of the grid: the input; the keypoint proposals (all M, rings); the rendered particles'
positions (filled when z_t >= 0.2, rings otherwise); the reconstruction; boxes from the
particles' scales (pos ± sigmoid(z_s), the glimpse footprint, paper Appendix "Decoder"); boxes
from the particles' decoded masks; the per-pixel segmentation (argmax over the background mask
and the L particle masks); the foreground (the composited glimpses, sum_l m_l rgb_l) and the
decoded background. Boxes are drawn for the `topk` most opaque active particles after a
non-maximum suppression at IoU `iou` (the reference plots with topk and iou_thresh = 0.2).
Particles have the colour of their index among the M proposals in every row, so a particle that
keeps its proposal keeps its colour from frame to frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from lpwm.particles.model import gather_particles
from lpwm.viz.draw import (
    display_factor,
    draw_boxes,
    draw_points,
    palette,
    save_png,
    tile,
    to_uint8,
    upscale,
)

ACTIVE = 0.2  # z_t threshold below which a particle counts as off (as the model's logs)


@dataclass
class Decomposition:
    """N frames taken apart. Images float [N, C, H, W]; particles are the L rendered ones."""

    images: torch.Tensor
    rec: torch.Tensor
    fg: torch.Tensor
    bg: torch.Tensor
    bg_mask: torch.Tensor  # [N, 1, H, W]
    masks: torch.Tensor  # [N, L, 1, H, W] w_l * alpha_l
    proposals: torch.Tensor  # [N, M, 2] keypoint proposals
    pos: torch.Tensor  # [N, L, 2] (y, x) in [-1, 1]
    scale: torch.Tensor  # [N, L, 2] logit; the glimpse half-side is sigmoid(scale)
    transp: torch.Tensor  # [N, L]
    depth: torch.Tensor  # [N, L]
    ids: torch.Tensor  # [N, L] long: each rendered particle's index among the M proposals


@torch.no_grad()
def decompose(model, x: torch.Tensor) -> Decomposition:
    """Encode x [B, F, C, H, W] (or [B, C, H, W]) with means and render it -> N = B*F frames."""
    if x.dim() == 4:
        x = x[:, None]
    was_training = model.training
    model.eval()
    try:
        post = model.encode(x, deterministic=True)
        idx = post.render_idx
        rend = model.decode_selected(post.state, idx)
    finally:
        model.train(was_training)

    def sel(t):  # [B, F, K, d] -> [N, L, d]
        return gather_particles(t.flatten(0, 1), idx.flatten(0, 1))

    def flat(t):
        return t.flatten(0, 1).float().cpu()

    # which of the M proposals each rendered particle is (colours follow it, not its V rank)
    ids = idx if post.enc_idx is None else torch.gather(post.enc_idx, -1, idx)

    return Decomposition(
        images=flat(x), rec=flat(model.to_rgb(rend.rec)), fg=flat(model.to_rgb(rend.fg)),
        bg=flat(model.to_rgb(rend.bg)),
        bg_mask=flat(rend.bg_mask), masks=flat(rend.alpha_masks), proposals=flat(post.kp),
        pos=sel(post.z_pos).float().cpu(), scale=sel(post.z_scale).float().cpu(),
        transp=sel(post.z_transp)[..., 0].float().cpu(), depth=sel(post.z_depth)[..., 0].float().cpu(),
        ids=ids.flatten(0, 1).cpu())


# ------------------------------------------------------------------------------- boxes


def boxes_from_scales(pos: torch.Tensor, scale: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Glimpse footprints: pos [..., 2] (y, x) in [-1, 1], scale logits [..., 2] ->
    boxes [..., 4] (y0, x0, y1, x1) in pixels. A glimpse covers pos ± sigmoid(scale)."""
    s = torch.sigmoid(scale)
    lo, hi = pos - s, pos + s
    size = torch.tensor([height, width], dtype=pos.dtype)
    lo, hi = (lo + 1) / 2 * size, (hi + 1) / 2 * size
    return torch.cat([lo, hi], -1)


def boxes_from_masks(masks: torch.Tensor, threshold: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounding boxes of masks [..., H, W] above `threshold` -> (boxes [..., 4] (y0, x0, y1, x1)
    in pixels, one past the last row/column; nonempty bool [...]). Empty masks give zeros."""
    on = masks > threshold
    rows, cols = on.any(-1), on.any(-2)  # [..., H], [..., W]

    def span(a):
        n = a.shape[-1]
        ar = torch.arange(n)
        first = torch.where(a, ar, n).min(-1).values
        last = torch.where(a, ar, -1).max(-1).values + 1
        return first, last

    y0, y1 = span(rows)
    x0, x1 = span(cols)
    nonempty = rows.any(-1)
    boxes = torch.stack([y0, x0, y1, x1], -1).float() * nonempty[..., None]
    return boxes, nonempty


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of boxes a [N, 4] and b [K, 4] (y0, x0, y1, x1) -> [N, K]."""
    tl = torch.maximum(a[:, None, :2], b[None, :, :2])
    br = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (br - tl).clamp(min=0).prod(-1)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(-1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(-1)
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp(min=1e-9)


def nms(boxes: torch.Tensor, scores: torch.Tensor, iou: float) -> torch.Tensor:
    """Greedy non-maximum suppression: indices of kept boxes [N, 4], highest score first."""
    order = torch.argsort(scores, descending=True)
    keep = []
    for i in order.tolist():
        if not keep or box_iou(boxes[i:i + 1], boxes[keep]).max() <= iou:
            keep.append(i)
    return torch.tensor(keep, dtype=torch.long)


def select_particles(transp: torch.Tensor, boxes: torch.Tensor, topk: int, iou: float,
                     valid: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Indices of one frame's particles to box: active (z_t >= 0.2, and `valid`), the `topk`
    most opaque, then NMS at `iou`. transp [L], boxes [L, 4]."""
    ok = transp >= ACTIVE
    if valid is not None:
        ok = ok & valid
    cand = torch.nonzero(ok).flatten()
    if cand.numel() == 0:
        return cand
    cand = cand[torch.argsort(transp[cand], descending=True)][:topk]
    return cand[nms(boxes[cand], transp[cand], iou)]


# ------------------------------------------------------------------------------- pictures


def segmentation(masks: torch.Tensor, bg_mask: torch.Tensor, colors: np.ndarray,
                 bg_color=(30, 30, 30)) -> np.ndarray:
    """Per-pixel owner: masks [L, 1, H, W], bg_mask [1, H, W] -> uint8 [H, W, 3] (the
    background, or the particle with the largest mask, in its colour)."""
    owner = torch.cat([bg_mask, masks[:, 0]], 0).argmax(0).numpy()  # 0 = background
    table = np.concatenate([np.array([bg_color], np.uint8), colors[:masks.shape[0]]], 0)
    return table[owner]


def decomposition_rows(dec: Decomposition, factor: Optional[int] = None, topk: int = 10,
                       iou: float = 0.2) -> list[tuple[str, list[np.ndarray]]]:
    """The grid's rows as (label, [one uint8 image per frame]); images upscaled by `factor`
    (default: to about 128 pixels)."""
    n, _, h, w = dec.images.shape
    f = factor or display_factor(max(h, w))
    M = dec.proposals.shape[1]
    table = palette(M)
    ring = np.array([[0, 230, 255]], np.uint8)
    names = ["input", "proposals", "particles", "reconstruction", "boxes (scales)",
             "boxes (masks)", "segmentation", "foreground", "background"]
    rows = {k: [] for k in names}
    scale_boxes = boxes_from_scales(dec.pos, dec.scale, h, w)
    mask_boxes, nonempty = boxes_from_masks(dec.masks[:, :, 0])
    for i in range(n):
        img = upscale(to_uint8(dec.images[i]), f)
        t = dec.transp[i]
        colors = table[dec.ids[i].numpy() % M]  # [L, 3], the colour of each rendered particle
        rows["input"].append(img)
        rows["proposals"].append(draw_points(img, dec.proposals[i].numpy(), ring, radius=1.5 * f ** 0.5,
                                             filled=[False] * dec.proposals.shape[1]))
        rows["particles"].append(draw_points(img, dec.pos[i].numpy(), colors, radius=1.2 * f ** 0.5 + 1,
                                             filled=(t >= ACTIVE).tolist()))
        rows["reconstruction"].append(upscale(to_uint8(dec.rec[i]), f))
        keep = select_particles(t, scale_boxes[i], topk, iou)
        rows["boxes (scales)"].append(draw_boxes(img, scale_boxes[i][keep].numpy() * f, colors[keep.numpy()]))
        keep = select_particles(t, mask_boxes[i], topk, iou, valid=nonempty[i])
        rows["boxes (masks)"].append(draw_boxes(img, mask_boxes[i][keep].numpy() * f, colors[keep.numpy()]))
        rows["segmentation"].append(upscale(segmentation(dec.masks[i], dec.bg_mask[i], colors), f))
        rows["foreground"].append(upscale(to_uint8(dec.fg[i]), f))
        rows["background"].append(upscale(to_uint8(dec.bg[i]), f))
    return [(k, rows[k]) for k in names]


def decomposition_grid(dec: Decomposition, **kwargs) -> np.ndarray:
    """One uint8 picture: a labelled row per diagnostic, a column per frame."""
    rows = decomposition_rows(dec, **kwargs)
    return tile([r for _, r in rows], labels=[k for k, _ in rows])


def batch_frames(batch, max_images: int = 8) -> torch.Tensor:
    """The frames of a `Batch` (or a float tensor) as x [B, F, C, H, W] for `decompose`, views
    folded into B (view inner), cut to at most `max_images` frames in all (whole clips first)."""
    if hasattr(batch, "images"):
        x = batch.images()  # [B, F, V, 3, H, W]
        x = x.transpose(1, 2).flatten(0, 1)
    else:
        x = batch if batch.dim() == 5 else batch[:, None]
    per = x.shape[1]
    if per >= max_images:
        return x[:1, :max_images]
    return x[:max(1, max_images // per)]


def save_batch_grid(model, batch, path, max_images: int = 8, **kwargs) -> np.ndarray:
    """Decompose a batch (`Batch`, or float [B, (F,) C, H, W]) and write the grid as PNG."""
    x = batch_frames(batch, max_images).to(next(model.parameters()).device)
    grid = decomposition_grid(decompose(model, x), **kwargs)
    save_png(grid, path)
    return grid
