"""Convolutional encoder/decoder stacks of DLPv3 (docs/reference.md §2.1).

VQGAN-style stacks without attention, residual blocks or middle blocks: each block is
conv3x3 -> GroupNorm(4) -> GELU. The encoder halves the resolution between levels with a
stride-2 conv after an asymmetric (0, 1, 0, 1) zero pad; the decoder doubles it with nearest
upsampling followed by a conv. Submodule names (`conv_in`, `down.i.block.j`, `up.i.upsample`,
`conv_out`) follow the reference so its weights load by name.
"""
from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F


class ConvBlock(nn.Module):
    """conv3x3 -> GroupNorm(4 groups) -> GELU, [N, C_in, h, w] -> [N, C_out, h, w]."""

    def __init__(self, c_in: int, c_out: int, pad_mode: str = "zeros"):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, 1, 1, padding_mode=pad_mode)
        self.norm = nn.GroupNorm(4, c_out, eps=1e-5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(self.norm(self.conv(x)))


class Downsample(nn.Module):
    """Asymmetric pad (0, 1, 0, 1) then a stride-2 conv3x3: [N, C, h, w] -> [N, C, h/2, w/2].

    The pad uses the stack's padding mode (the reference's proposal CNN pads with 'replicate'
    everywhere, its downsampling pad included).
    """

    def __init__(self, c: int, pad_mode: str = "zeros"):
        super().__init__()
        self.conv = nn.Conv2d(c, c, 3, 2, 0)
        self.mode = "constant" if pad_mode == "zeros" else pad_mode

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, (0, 1, 0, 1), mode=self.mode))


class Upsample(nn.Module):
    """Nearest x2 upsampling then conv3x3: [N, C, h, w] -> [N, C, 2h, 2w]."""

    def __init__(self, c: int, pad_mode: str = "zeros"):
        super().__init__()
        self.conv = nn.Conv2d(c, c, 3, 1, 1, padding_mode=pad_mode)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


class _Level(nn.Module):
    def __init__(self, blocks: list[nn.Module], resample: nn.Module | None, name: str):
        super().__init__()
        self.block = nn.ModuleList(blocks)
        if resample is not None:
            self.add_module(name, resample)
        self._resample_name = name if resample is not None else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for b in self.block:
            x = b(x)
        if self._resample_name is not None:
            x = getattr(self, self._resample_name)(x)
        return x


class CNNEncoder(nn.Module):
    """[N, C_in, H, W] -> [N, z_channels, H / 2^(len(ch_mult)-1), W / 2^(len(ch_mult)-1)]."""

    def __init__(self, in_ch: int, ch: int, ch_mult: tuple[int, ...], z_channels: int,
                 num_res_blocks: int = 1, pad_mode: str = "zeros"):
        super().__init__()
        self.conv_in = nn.Conv2d(in_ch, ch, 3, 1, 1, padding_mode=pad_mode)
        in_mult = (1,) + tuple(ch_mult)
        levels = []
        block_out = ch
        for i, mult in enumerate(ch_mult):
            block_in, block_out = ch * in_mult[i], ch * mult
            blocks = []
            for _ in range(num_res_blocks):
                blocks.append(ConvBlock(block_in, block_out, pad_mode))
                block_in = block_out
            down = Downsample(block_out, pad_mode) if i != len(ch_mult) - 1 else None
            levels.append(_Level(blocks, down, "downsample"))
        self.down = nn.ModuleList(levels)
        self.conv_out = nn.Conv2d(block_out, z_channels, 3, 1, 1, padding_mode=pad_mode)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv_in(x)
        for level in self.down:
            x = level(x)
        return self.conv_out(x)


class CNNDecoder(nn.Module):
    """[N, z_channels, r, r] -> [N, out_ch, r * 2^(len(ch_mult)-1), ...] (no output activation)."""

    def __init__(self, z_channels: int, ch: int, ch_mult: tuple[int, ...], out_ch: int,
                 num_res_blocks: int = 1, pad_mode: str = "replicate"):
        super().__init__()
        block_in = ch * ch_mult[-1]
        self.conv_in = nn.Conv2d(z_channels, block_in, 3, 1, 1, padding_mode=pad_mode)
        levels: list[nn.Module] = [None] * len(ch_mult)  # type: ignore[list-item]
        for i in reversed(range(len(ch_mult))):
            block_out = ch * ch_mult[i]
            blocks = []
            for _ in range(num_res_blocks + 1):
                blocks.append(ConvBlock(block_in, block_out, pad_mode))
                block_in = block_out
            up = Upsample(block_in, pad_mode) if i != 0 else None
            levels[i] = _Level(blocks, up, "upsample")
        self.up = nn.ModuleList(levels)
        self.conv_out = nn.Conv2d(block_in, out_ch, 3, 1, 1, padding_mode=pad_mode)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = self.conv_in(z)
        for level in reversed(self.up):
            x = level(x)
        return self.conv_out(x)
