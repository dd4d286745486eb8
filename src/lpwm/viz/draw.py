"""Drawing on uint8 images: conversion, upscaling, points, boxes, labels and tiling.

Images are numpy uint8 [H, W, 3]. Particle coordinates are (y, x) in [-1, 1], the convention of
the model (`align_corners=False`: -1 and 1 are the outer edges of the border pixels), so a
coordinate p maps to the continuous pixel position (p + 1) / 2 * size.
"""
from __future__ import annotations

import colorsys
from collections.abc import Sequence
from typing import Optional

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """Float [..., 3, H, W] in [0, 1] (clamped) or uint8 [..., H, W, 3] -> uint8 [..., H, W, 3]."""
    x = images.detach().cpu()
    if x.dtype == torch.uint8:
        return x.numpy()
    if x.shape[-3] in (1, 3) and x.shape[-1] not in (1, 3):
        x = x.movedim(-3, -1)
    if x.shape[-1] == 1:
        x = x.expand(*x.shape[:-1], 3)
    return (x.float().clamp(0, 1) * 255).round().to(torch.uint8).numpy()


def upscale(img: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour upscaling of [H, W, 3] by an integer factor (pixels stay crisp)."""
    if factor == 1:
        return img
    return np.repeat(np.repeat(img, factor, axis=0), factor, axis=1)


def display_factor(size: int, target: int = 128) -> int:
    """The integer factor that brings a `size`-pixel image to at least about `target` pixels."""
    return max(1, int(round(target / size)))


def palette(n: int, saturation: float = 0.85, value: float = 1.0) -> np.ndarray:
    """n well-separated colours, uint8 [n, 3] (golden-ratio hues, so colour i never changes
    with n)."""
    hues = (np.arange(n) * 0.618033988749895) % 1.0
    return np.array([[round(255 * c) for c in colorsys.hsv_to_rgb(h, saturation, value)] for h in hues],
                    dtype=np.uint8).reshape(n, 3)


def to_pixels(yx: np.ndarray, height: int, width: int) -> np.ndarray:
    """(y, x) in [-1, 1] [..., 2] -> continuous (y, x) pixel positions [..., 2]."""
    yx = np.asarray(yx, dtype=np.float64)
    return np.stack([(yx[..., 0] + 1) / 2 * height, (yx[..., 1] + 1) / 2 * width], -1)


def draw_points(img: np.ndarray, yx: np.ndarray, colors: np.ndarray, radius: float = 2.5,
                filled: Optional[Sequence[bool]] = None, outline: bool = True) -> np.ndarray:
    """Copy of img with a dot at each (y, x) in [-1, 1] ([N, 2]); colors uint8 [N, 3].

    filled: per point, a filled dot (True) or a ring (False); default all filled.
    """
    out = Image.fromarray(np.ascontiguousarray(img))
    d = ImageDraw.Draw(out)
    px = to_pixels(yx, img.shape[0], img.shape[1])
    for i, (y, x) in enumerate(px):
        c = tuple(int(v) for v in colors[i % len(colors)])
        box = [x - radius, y - radius, x + radius, y + radius]
        if filled is None or filled[i]:
            d.ellipse(box, fill=c, outline=(0, 0, 0) if outline else None)
        else:
            d.ellipse(box, outline=c, width=1)
    return np.asarray(out)


def draw_boxes(img: np.ndarray, boxes: np.ndarray, colors: np.ndarray, width: int = 1) -> np.ndarray:
    """Copy of img with rectangles; boxes [N, 4] as (y0, x0, y1, x1) in pixels of img."""
    out = Image.fromarray(np.ascontiguousarray(img))
    d = ImageDraw.Draw(out)
    for i, (y0, x0, y1, x1) in enumerate(np.asarray(boxes, dtype=np.float64)):
        c = tuple(int(v) for v in colors[i % len(colors)])
        d.rectangle([x0, y0, max(x0, x1 - 1), max(y0, y1 - 1)], outline=c, width=width)
    return np.asarray(out)


def _font(size: int = 11):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one fixed-size bitmap font
        return ImageFont.load_default()


def text_strip(text: str, width: int, height: int = 16, bg=(255, 255, 255), fg=(0, 0, 0)) -> np.ndarray:
    """A uint8 [height, width, 3] strip with `text` on it (cut to fit)."""
    strip = Image.new("RGB", (width, height), bg)
    d = ImageDraw.Draw(strip)
    font = _font(max(8, height - 5))
    while text and d.textlength(text, font=font) > width - 4:
        text = text[:-1]
    d.text((2, (height - font.size) // 2 if hasattr(font, "size") else 2), text, fill=fg, font=font)
    return np.asarray(strip)


def tile(rows: Sequence[Sequence[np.ndarray]], labels: Optional[Sequence[str]] = None,
         pad: int = 2, label_width: int = 110, bg: int = 255) -> np.ndarray:
    """Tile images (each row a list of equal-size [h, w, 3]) into one uint8 picture, with an
    optional label at the left of each row."""
    h, w = rows[0][0].shape[:2]
    ncol = max(len(r) for r in rows)
    lw = label_width if labels else 0
    grid = np.full((len(rows) * (h + pad) + pad, lw + ncol * (w + pad) + pad, 3), bg, np.uint8)
    for i, row in enumerate(rows):
        y0 = pad + i * (h + pad)
        if labels:
            grid[y0:y0 + min(h, 16), :lw] = text_strip(labels[i], lw, min(h, 16))
        for j, im in enumerate(row):
            x0 = lw + pad + j * (w + pad)
            grid[y0:y0 + h, x0:x0 + w] = im
    return grid


def save_png(img: np.ndarray, path) -> None:
    """Write a uint8 [H, W, 3] image as PNG (parent folders created)."""
    from pathlib import Path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(path)
