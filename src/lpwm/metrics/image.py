"""Per-frame PSNR and SSIM, and the paper's mean ± std summary (docs/reference.md §6).

The reference evaluates with piqa 1.3.2 (`PSNR(reduction='none')`, `SSIM(reduction='none')`) on
predicted frames clamped to [0, 1], concatenates the per-frame values of all frames of all test
videos and reports their mean and (unbiased, torch's default) standard deviation. This module
reproduces those numbers without piqa or torchvision:

- PSNR = 10 log10(1 / (MSE + eps)) per frame, eps = 1e-8 as in piqa, so identical frames give 80 dB
  instead of inf. With eps=0 it equals `torchmetrics`' PSNR (checked in the tests).
- SSIM: an 11x11 Gaussian window with sigma 1.5, k1 = 0.01, k2 = 0.03, data range 1, computed with
  `torchmetrics`. piqa averages the SSIM map over the *valid* region only (no padding: (H-10) x (W-10)
  positions), whereas torchmetrics 1.9 pads by reflection and averages over all H x W positions.
  `border="valid"` (default) crops torchmetrics' full map to piqa's region; `border="reflect"` gives
  torchmetrics' own value. The two differ noticeably on 64x64 frames.

Frames are given as [..., C, H, W] (for example [B, T, 3, H, W]); every leading dim is flattened
into one frame axis, so the functions return [N] with N the product of the leading dims.
"""
from __future__ import annotations

from collections.abc import Iterable
from typing import Union

import torch
from torchmetrics.functional.image import structural_similarity_index_measure

SSIM_KERNEL = 11
SSIM_SIGMA = 1.5


def _frames(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Check shapes, flatten [..., C, H, W] to [N, C, H, W], clamp to [0, 1] in float32 or wider."""
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    if pred.dim() < 3:
        raise ValueError(f"expected frames [..., C, H, W], got {tuple(pred.shape)}")
    dtype = torch.promote_types(pred.dtype, torch.float32)
    c, h, w = pred.shape[-3:]
    pred = pred.detach().to(dtype).reshape(-1, c, h, w).clamp(0.0, 1.0)
    target = target.detach().to(dtype).reshape(-1, c, h, w).clamp(0.0, 1.0)
    return pred, target


@torch.no_grad()
def psnr(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """PSNR in dB of each frame: pred, target [..., C, H, W] in [0, 1] (clamped) -> [N].

    10 log10(1 / (mean((pred - target)^2) + eps)); the mean runs over C, H, W.
    """
    pred, target = _frames(pred, target)
    mse = (pred - target).pow(2).flatten(1).mean(dim=1)
    return 10.0 * torch.log10(1.0 / (mse + eps))


@torch.no_grad()
def ssim(pred: torch.Tensor, target: torch.Tensor, border: str = "valid") -> torch.Tensor:
    """SSIM of each frame: pred, target [..., C, H, W] in [0, 1] (clamped) -> [N].

    The SSIM map is averaged over channels and positions. `border="valid"` keeps only positions
    whose 11x11 window lies inside the frame (piqa, the reference); `border="reflect"` is the
    torchmetrics default (reflection padding, all positions). Frames must be at least 11x11.
    """
    if border not in ("valid", "reflect"):
        raise ValueError(f"border must be 'valid' or 'reflect', got {border!r}")
    pred, target = _frames(pred, target)
    if min(pred.shape[-2:]) < SSIM_KERNEL:
        raise ValueError(f"SSIM needs frames of at least {SSIM_KERNEL}x{SSIM_KERNEL}, got {tuple(pred.shape[-2:])}")
    mean, full = structural_similarity_index_measure(
        pred, target, gaussian_kernel=True, sigma=SSIM_SIGMA, kernel_size=SSIM_KERNEL,
        data_range=1.0, reduction="none", return_full_image=True)
    if border == "reflect":
        return mean
    r = SSIM_KERNEL // 2
    return full[..., r:-r, r:-r].flatten(1).mean(dim=1)


def summarize(values: Union[torch.Tensor, Iterable[torch.Tensor]]) -> dict[str, float]:
    """Mean and unbiased std over all frames, flat: {"mean": m, "std": s}.

    `values` is a tensor of per-frame values (any shape, flattened) or an iterable of them (for
    example one tensor per evaluation batch), concatenated first. This is the paper's protocol:
    one mean ± std over every predicted frame of every video, not an average of per-video means.
    The std of a single value is reported as 0.0 (torch would give nan).
    """
    if isinstance(values, torch.Tensor):
        flat = values.detach().flatten()
    else:
        flat = torch.cat([torch.as_tensor(v).detach().flatten() for v in values])
    if flat.numel() == 0:
        raise ValueError("summarize() needs at least one value")
    flat = flat.double()
    std = flat.std().item() if flat.numel() > 1 else 0.0
    return {"mean": flat.mean().item(), "std": std}
