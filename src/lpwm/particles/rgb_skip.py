"""Linear colour paths around the glimpse and background CNNs (`ParticleConfig.rgb_skip`, an
lpwm option; not in the paper or the reference).

Every block of the DLPv3 CNNs is conv -> GroupNorm -> GELU, and GroupNorm divides each group of
channels by its own spread over the image: a uniform patch of colour c and one of colour 2c give
the same normalised features. The encoders therefore see a colour's level only through the
borders' zero padding and the biases, and the decoders (replicate padding) render a uniform
latent map with the same colour whatever its scale. Learning to route absolute colour around
the normalisation takes the CNNs thousands of steps; before that the backgrounds and glimpses
come out in shifted colours (on the sprites world at 710 steps the mean colour error of each
reconstructed frame was 41% of its squared error).

Both paths are linear. With `rgb_skip="zero"` they start at zero, so a model starts where it
would without them; with "identity" a background map latent (at least 3 values per cell)
starts as the cells' colours, encoded by `PooledColour` and decoded by `ColourOut` (the glimpse
paths still start at zero):

- `PooledColour` (encoders): the average colour of each cell of the CNN's output grid
  ([N, C, h, w] by average pooling), through a 1x1 conv (a latent that is a map of cells) or a
  linear layer (a latent vector), added to the CNN's latent. The background encoder pools
  the masked image and divides by the pooled mask (the mean colour of the cell's unmasked
  pixels, `masked_cell_colour`), and adds the pooled mask as a channel.
- `ColourOut` (decoders): a 1x1 conv of the decoder's input map to its output channels,
  resized bilinearly to the output's size and added to the CNN's output before the final
  sigmoid / tanh.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn


class PooledColour(nn.Module):
    """x [N, C, H, W] -> a latent [N, d] from x's average over each of side x side cells.

    map_cells: True when the latent is a map of side x side cells with d / side^2 channels each
    (a 1x1 conv per cell, flattened channel-major like the CNN path's); False: a linear layer
    on the flattened cells.
    """

    def __init__(self, in_ch: int, side: int, latent_dim: int, map_cells: bool,
                 identity: Optional[tuple[float, float]] = None):
        super().__init__()
        self.side = side
        if map_cells:
            self.proj: nn.Module = nn.Conv2d(in_ch, latent_dim // (side * side), 1)
        else:
            self.proj = nn.Linear(in_ch * side * side, latent_dim)
        self.map_cells = map_cells
        self.identity = identity if map_cells else None
        self.reset()

    def reset(self) -> None:
        """Zero, or with `identity` = (gain, offset) on a map latent: latent channel c of each
        cell = gain * (input channel c) + offset, for the first min(in, out) channels."""
        reset_zero(self)
        if self.identity is not None:
            gain, offset = self.identity
            w = self.proj.weight
            n = min(w.shape[0], w.shape[1])
            with torch.no_grad():
                w[range(n), range(n), 0, 0] = gain
                self.proj.bias[:n] = offset

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.project(F.adaptive_avg_pool2d(x.float(), self.side))

    def project(self, cells: torch.Tensor) -> torch.Tensor:
        """cells [N, in_ch, side, side] (already pooled) -> [N, d]."""
        return self.proj(cells).flatten(1) if self.map_cells else self.proj(cells.flatten(1))


def masked_cell_colour(masked: torch.Tensor, mask: torch.Tensor, side: int) -> torch.Tensor:
    """The mean colour of each cell's unmasked pixels and the cell's unmasked share:
    masked = x * mask [N, C, H, W], mask [N, 1, H, W] in [0, 1] -> [N, C + 1, side, side] (a
    fully masked cell has colour 0)."""
    cover = F.adaptive_avg_pool2d(mask.float(), side)
    colour = F.adaptive_avg_pool2d(masked.float(), side) / cover.clamp_min(1e-3)
    return torch.cat([colour, cover], 1)


class ColourOut(nn.Module):
    """A decoder's input map [N, c, r, r] -> [N, out_ch, H, W]: a 1x1 conv resized bilinearly
    (align_corners=False), added to the decoder CNN's output before its activation."""

    def __init__(self, in_ch: int, out_ch: int, identity: bool = False):
        super().__init__()
        self.proj = nn.Conv2d(in_ch, out_ch, 1)
        self.identity = identity
        self.reset()

    def reset(self) -> None:
        """Zero, or with `identity` output channel c = input channel c (the first min(in, out))."""
        reset_zero(self)
        if self.identity:
            w = self.proj.weight
            n = min(w.shape[0], w.shape[1])
            with torch.no_grad():
                w[range(n), range(n), 0, 0] = 1.0

    def forward(self, h: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        y = self.proj(h.float())
        if tuple(y.shape[-2:]) != tuple(size):
            y = F.interpolate(y, size=size, mode="bilinear", align_corners=False)
        return y


def background_identity(normalize_rgb: bool) -> tuple[float, float]:
    """(gain, offset) of `PooledColour` in "identity" mode: the latent is about the logit
    (sigmoid output, pixels in [0, 1]: 4 * (colour - 0.5)) or the value (tanh, [-1, 1]) that
    the decoder's identity `ColourOut` turns back into that colour."""
    return (1.0, 0.0) if normalize_rgb else (4.0, -2.0)


def reset_zero(module: nn.Module) -> None:
    """Zero every weight and bias of a colour path (it then starts as no path at all)."""
    for p in module.parameters():
        nn.init.zeros_(p)
