"""Convolutional encoder/decoder stacks of DLPv3 (docs/reference.md §2.1).

VQGAN-style stacks without attention. Two block types:

- plain (every official configuration): conv3x3 -> GroupNorm(4) -> GELU;
- residual (``residual=True``, the reference's ``use_resblock``): GroupNorm(4) -> GELU ->
  conv3x3 -> GroupNorm(4) -> GELU -> conv3x3, added to the input (through a 1x1 conv when the
  channel count changes). A residual stack also applies GroupNorm(4) -> GELU before `conv_out`.

Each level holds ``num_res_blocks`` blocks in the encoder and ``num_res_blocks + 1`` in the
decoder. With ``mid_blocks=True`` (the reference's ``cnn_mid_blocks``) two more blocks of the
same type run at the lowest resolution: after the last level of the encoder, and right after
`conv_in` in the decoder. The encoder halves the resolution between levels with a stride-2 conv
after an asymmetric (0, 1, 0, 1) pad; the decoder doubles it with nearest upsampling followed
by a conv. Submodule names (`conv_in`, `down.i.block.j`, `mid.block_1`, `up.i.upsample`,
`norm_out`, `conv_out`) follow the reference so its weights load by name.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _group_norm(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(4, c, eps=1e-5)


class ConvBlock(nn.Module):
    """conv3x3 -> GroupNorm(4 groups) -> GELU, [N, C_in, h, w] -> [N, C_out, h, w]."""

    def __init__(self, c_in: int, c_out: int, pad_mode: str = "zeros"):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, 1, 1, padding_mode=pad_mode)
        self.norm = _group_norm(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(self.norm(self.conv(x)))


class ResBlock(nn.Module):
    """Pre-activation residual block, [N, C_in, h, w] -> [N, C_out, h, w]:
    x' + conv2(GELU(GN(conv1(GELU(GN(x)))))), with x' = x, or a 1x1 conv of x when C_in != C_out."""

    def __init__(self, c_in: int, c_out: int, pad_mode: str = "zeros"):
        super().__init__()
        self.norm1 = _group_norm(c_in)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, 1, 1, padding_mode=pad_mode)
        self.norm2 = _group_norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, padding_mode=pad_mode)
        self.nin_shortcut = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.gelu(self.norm1(x)))
        h = self.conv2(F.gelu(self.norm2(h)))
        return (x if self.nin_shortcut is None else self.nin_shortcut(x)) + h


def make_block(c_in: int, c_out: int, pad_mode: str, residual: bool) -> nn.Module:
    return ResBlock(c_in, c_out, pad_mode) if residual else ConvBlock(c_in, c_out, pad_mode)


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


class _Middle(nn.Module):
    """Two blocks at the lowest resolution (`block_1`, `block_2`), channels unchanged."""

    def __init__(self, c: int, pad_mode: str, residual: bool):
        super().__init__()
        self.block_1 = make_block(c, c, pad_mode, residual)
        self.block_2 = make_block(c, c, pad_mode, residual)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block_2(self.block_1(x))


class _Stack(nn.Module):
    """What encoder and decoder share: the optional middle blocks and the output head
    (GroupNorm -> GELU before `conv_out` in residual stacks)."""

    def _init_common(self, mid_c: int, head_c: int, out_ch: int, pad_mode: str, residual: bool,
                     mid_blocks: bool) -> None:
        """Middle blocks on mid_c channels (when mid_blocks); head from head_c to out_ch."""
        self.mid = _Middle(mid_c, pad_mode, residual) if mid_blocks else None
        self.norm_out = _group_norm(head_c) if residual else None
        self.conv_out = nn.Conv2d(head_c, out_ch, 3, 1, 1, padding_mode=pad_mode)

    def _middle(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.mid is None else self.mid(x)

    def _head(self, x: torch.Tensor) -> torch.Tensor:
        if self.norm_out is not None:
            x = F.gelu(self.norm_out(x))
        return self.conv_out(x)


class CNNEncoder(_Stack):
    """[N, C_in, H, W] -> [N, z_channels, H / 2^(len(ch_mult)-1), W / 2^(len(ch_mult)-1)].

    num_res_blocks blocks per level; residual / mid_blocks select the block type and the
    middle blocks (module docstring).
    """

    def __init__(self, in_ch: int, ch: int, ch_mult: tuple[int, ...], z_channels: int,
                 num_res_blocks: int = 1, pad_mode: str = "zeros", residual: bool = False,
                 mid_blocks: bool = False):
        super().__init__()
        self.conv_in = nn.Conv2d(in_ch, ch, 3, 1, 1, padding_mode=pad_mode)
        in_mult = (1,) + tuple(ch_mult)
        levels = []
        block_out = ch
        for i, mult in enumerate(ch_mult):
            block_in, block_out = ch * in_mult[i], ch * mult
            blocks = []
            for _ in range(num_res_blocks):
                blocks.append(make_block(block_in, block_out, pad_mode, residual))
                block_in = block_out
            down = Downsample(block_out, pad_mode) if i != len(ch_mult) - 1 else None
            levels.append(_Level(blocks, down, "downsample"))
        self.down = nn.ModuleList(levels)
        self._init_common(block_out, block_out, z_channels, pad_mode, residual, mid_blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv_in(x)
        for level in self.down:
            x = level(x)
        return self._head(self._middle(x))


class CNNDecoder(_Stack):
    """[N, z_channels, r, r] -> [N, out_ch, r * 2^(len(ch_mult)-1), ...] (no output activation).

    num_res_blocks + 1 blocks per level; residual / mid_blocks as in `CNNEncoder`.
    """

    def __init__(self, z_channels: int, ch: int, ch_mult: tuple[int, ...], out_ch: int,
                 num_res_blocks: int = 1, pad_mode: str = "replicate", residual: bool = False,
                 mid_blocks: bool = False):
        super().__init__()
        block_in = mid_c = ch * ch_mult[-1]
        self.conv_in = nn.Conv2d(z_channels, block_in, 3, 1, 1, padding_mode=pad_mode)
        levels: list[nn.Module] = [None] * len(ch_mult)  # type: ignore[list-item]
        for i in reversed(range(len(ch_mult))):
            block_out = ch * ch_mult[i]
            blocks = []
            for _ in range(num_res_blocks + 1):
                blocks.append(make_block(block_in, block_out, pad_mode, residual))
                block_in = block_out
            up = Upsample(block_in, pad_mode) if i != 0 else None
            levels[i] = _Level(blocks, up, "upsample")
        self.up = nn.ModuleList(levels)
        self._init_common(mid_c, block_in, out_ch, pad_mode, residual, mid_blocks)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = self._middle(self.conv_in(z))
        for level in reversed(self.up):
            x = level(x)
        return self._head(x)
