"""Spatial operations of DLPv3: spatial softmax, patch geometry, glimpse extraction and placement.

Coordinates are (y, x) in [-1, 1] (row first), as in the reference; `grid_sample` wants (x, y),
so every grid is flipped at the last moment. All samplers are bilinear with
align_corners=False, like the reference's `affine_grid`/`grid_sample` spatial transformer.

`run_cnn` runs the particle CNNs: on channels_last (oneDNN's convolutions on it are 25-45%
faster than on NCHW for the glimpse and patch CNNs, whose images are small and many; the golden
checks hold on it, docs/performance.md), in bf16 or float32 under autocast, and keeping for
backward only what `set_cnn_memory` says: by default the convolutions' outputs alone
(`lpwm.nn.lean_cnn`, bit-identical gradients).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from lpwm.nn.lean_cnn import lean_forward


def spatial_softmax(heatmap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Keypoint mean and (co)variance of a per-patch heatmap (docs/reference.md §2.2).

    heatmap: [..., h, w] raw scores. Returns kp [..., 2] = (E[y], E[x]) on linspace(-1, 1) and
    var [..., 3] = (Var y, Var x, Cov yx) with the variances clamped to >= 1e-6.
    """
    h, w = heatmap.shape[-2:]
    p = torch.softmax(heatmap.flatten(-2), dim=-1).unflatten(-1, (h, w))
    ys = torch.linspace(-1.0, 1.0, h, dtype=heatmap.dtype, device=heatmap.device)
    xs = torch.linspace(-1.0, 1.0, w, dtype=heatmap.dtype, device=heatmap.device)
    py, px = p.sum(-1), p.sum(-2)  # marginals [..., h], [..., w]
    ey, ex = (py * ys).sum(-1), (px * xs).sum(-1)
    var_y = ((py * ys ** 2).sum(-1) - ey ** 2).clamp_min(1e-6)
    var_x = ((px * xs ** 2).sum(-1) - ex ** 2).clamp_min(1e-6)
    cov = (p * ys[:, None] * xs[None, :]).sum((-2, -1)) - ey * ex
    return torch.stack([ey, ex], -1), torch.stack([var_y, var_x, cov], -1)


def patch_top_left(image_size: int, patch_size: int) -> torch.Tensor:
    """Top-left pixel (row, col) of each patch, row-major: [M, 2]."""
    n = image_size // patch_size
    r = torch.arange(n) * patch_size
    return torch.stack(torch.meshgrid(r, r, indexing="ij"), -1).reshape(-1, 2).float()


def patch_centers(image_size: int, patch_size: int) -> torch.Tensor:
    """Particle origins z_orig: patch centres in [-1, 1], plus a (0, 0) row for the bg: [M+1, 2]."""
    c = (patch_top_left(image_size, patch_size) + patch_size // 2) / (image_size - 1) * 2 - 1
    return torch.cat([c, torch.zeros(1, 2)], 0)


def local_to_global(kp: torch.Tensor, image_size: int, patch_size: int) -> torch.Tensor:
    """Patch-local keypoints [..., M, 2] in [-1, 1] -> global image coordinates in [-1, 1]."""
    tl = patch_top_left(image_size, patch_size).to(kp)
    px = (kp + 1) / 2 * (patch_size - 1) + tl
    return px / (image_size - 1) * 2 - 1


def channels_last(x: torch.Tensor) -> torch.Tensor:
    """x [N, C, H, W] with channels_last strides (a copy unless it already has them)."""
    return x.contiguous(memory_format=torch.channels_last)


# Under CPU bf16 autocast the particle CNNs run in bf16 (1.25x faster per step than keeping them
# in float32 with 1 thread on the benchmark machine). False keeps them in float32 on
# channels_last: on an oversubscribed machine oneDNN's multi-threaded bf16 backward kernels
# sometimes ran many times slower than float32 (docs/performance.md, "Fast mode").
CPU_BF16_CNNS = True


def run_cnn(cnn: nn.Module, x: torch.Tensor, float32: bool = False) -> torch.Tensor:
    """cnn(x) [N, C, H, W] for the particle CNNs, always returning float32.

    The input goes channels_last (a copy unless it has that layout already). Under autocast
    (fast mode) the CNN runs in bf16 except
    with `float32` (CNNs whose outputs make discrete choices) or on CPU while
    `CPU_BF16_CNNS` is False. While autograd records, the stack keeps what its
    `set_cnn_memory` mode says for backward (default "lean"); every mode gives the same
    values and gradients.
    """
    dev = x.device.type
    x = channels_last(x)
    if torch.is_autocast_enabled(dev):
        if float32 or (dev == "cpu" and not CPU_BF16_CNNS):
            with torch.autocast(dev, enabled=False):
                return _run(cnn, x.float()).float()
    return _run(cnn, x).float()


CNN_MEMORY_MODES = ("lean", "keep", "recompute")


def _run(cnn: nn.Module, x: torch.Tensor) -> torch.Tensor:
    mode = getattr(cnn, "memory", "lean")
    if not torch.is_grad_enabled() or mode == "keep":
        return cnn(x)
    if mode == "lean" and torch.is_autocast_enabled(x.device.type):
        return cnn(x)  # bf16 activations: half the memory already; lean runs float32 only
    if mode == "recompute":
        return checkpoint(cnn, x, use_reentrant=False)
    out = lean_forward(cnn, x)
    return cnn(x) if out is None else out


def set_cnn_memory(model: nn.Module, mode: str) -> int:
    """How every CNN stack (`CNNEncoder`, `CNNDecoder`) in `model` keeps its activations for
    backward; returns how many stacks were set. The gradients are bit-identical in every mode.

    - "lean" (the default): only the convolutions' outputs; GroupNorm, GELU and the paddings
      are recomputed from them in backward (`lpwm.nn.lean_cnn`; float32 plain stacks only:
      residual stacks and bf16 autocast keep everything): about 40% of the memory for one
      more pass of the element-wise work;
    - "keep": everything autograd keeps (the reference's behaviour);
    - "recompute": only each stack's input and output; the whole stack runs again in
      backward (torch.utils.checkpoint): the least memory, one more forward of the CNNs.
    """
    from lpwm.nn.cnn import CNNDecoder, CNNEncoder
    if mode not in CNN_MEMORY_MODES:
        raise ValueError(f"CNN memory mode {mode!r}: expected one of {CNN_MEMORY_MODES}")
    n = 0
    for m in model.modules():
        if isinstance(m, (CNNEncoder, CNNDecoder)):
            m.memory = mode
            n += 1
    return n


def set_cnn_recompute(model: nn.Module, on: bool = True) -> int:
    """`set_cnn_memory(model, "recompute")`, or back to the default "lean" with on=False."""
    return set_cnn_memory(model, "recompute" if on else "lean")


def extract_patches(x: torch.Tensor, patch_size: int) -> torch.Tensor:
    """[N, C, H, W] -> [N * M, C, P, P] non-overlapping patches, row-major."""
    n, c = x.shape[:2]
    p = x.unfold(2, patch_size, patch_size).unfold(3, patch_size, patch_size)
    return p.permute(0, 2, 3, 1, 4, 5).reshape(-1, c, patch_size, patch_size)


def _yx_to_grid(yx: torch.Tensor) -> torch.Tensor:
    return yx.flip(-1)


def glimpse_grid(center: torch.Tensor, scale: torch.Tensor, size: int) -> torch.Tensor:
    """Sampling grid of an S x S glimpse for each particle.

    center [..., K, 2] (y, x), scale [..., K, 2] (y, x) fractions of the image side.
    Returns the (x, y) grid [..., K, S, S, 2] equal to affine_grid(theta) with
    theta = [[s_x, 0, t_x], [0, s_y, t_y]] and align_corners=False.
    """
    base = (torch.arange(size, dtype=center.dtype, device=center.device) * 2 + 1) / size - 1
    gy = base[:, None] * scale[..., 0, None, None] + center[..., 0, None, None]  # [..., K, S, 1]
    gx = base[None, :] * scale[..., 1, None, None] + center[..., 1, None, None]  # [..., K, 1, S]
    gy, gx = torch.broadcast_tensors(gy, gx)
    return torch.stack([gx, gy], -1)


def extract_glimpses(x: torch.Tensor, center: torch.Tensor, scale: torch.Tensor, size: int,
                     padding_mode: str = "border") -> torch.Tensor:
    """S x S glimpses of K particles from each image, without copying the image per particle.

    x [N, C, H, W], center/scale [N, K, 2] -> [N, K, C, S, S]. The K grids are stacked along
    the grid's height so `grid_sample` runs once per image.
    """
    n, k = center.shape[:2]
    grid = glimpse_grid(center, scale, size)  # [N, K, S, S, 2]
    out = F.grid_sample(x, grid.reshape(n, k * size, size, 2), mode="bilinear",
                        padding_mode=padding_mode, align_corners=False)  # [N, C, K*S, S]
    return out.unflatten(2, (k, size)).permute(0, 2, 1, 3, 4)
