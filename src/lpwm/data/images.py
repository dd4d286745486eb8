"""Reading and resizing images and videos for importers and readers (uint8, channel-last)."""
from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import numpy as np
from PIL import Image

from lpwm.data.format import DataError

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
VIDEO_EXTS = (".mp4", ".gif", ".webm", ".avi", ".mov", ".mkv")
_RESAMPLE = {"bicubic": Image.BICUBIC, "bilinear": Image.BILINEAR, "nearest": Image.NEAREST,
             "lanczos": Image.LANCZOS}
_NUM = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key that orders 'f2' before 'f10'."""
    return tuple(int(p) if p.isdigit() else p.lower() for p in _NUM.split(str(name)))


def last_int(name: str, where: str = "") -> int:
    """The last integer in a file name's stem ('frame_0012.png' -> 12); DataError if none."""
    nums = _NUM.findall(Path(name).stem)
    if not nums:
        raise DataError(f"{where or name}: no frame number in the file name {Path(name).name!r}")
    return int(nums[-1])


def list_images(folder: Path, exclude: Optional[str] = None) -> list[Path]:
    """Image files of a folder (png/jpg), naturally sorted; names containing `exclude` left out."""
    return sorted((p for p in Path(folder).iterdir()
                   if p.suffix.lower() in IMAGE_EXTS and not (exclude and exclude in p.name)),
                  key=lambda p: natural_key(p.name))


def to_rgb(img: Image.Image, where: str = "image") -> Image.Image:
    """Any PIL mode (L, P, RGBA, I;16, ...) -> RGB; alpha is dropped as the reference's [:3] did.

    16-bit images are scaled by the range of their format (0..65535 -> 0..255), never by their
    own maximum, so that grey levels keep their values across frames. Modes whose range the file
    does not state (32-bit integers other than 16-bit PNG, floats) raise DataError naming `where`.
    """
    if img.mode == "RGB":
        return img
    if img.mode in ("P", "PA"):  # palette (maybe with transparency): through RGBA
        return img.convert("RGBA").convert("RGB")
    if img.mode in ("RGBA", "LA", "L", "1", "CMYK", "YCbCr", "RGBX"):
        return img.convert("RGB")
    sixteen = img.mode.startswith("I;16") or (img.mode == "I" and img.format == "PNG")
    if not sixteen:
        raise DataError(f"{where}: {img.mode} images ({'floats' if img.mode == 'F' else '32-bit integers'})"
                        " have no fixed range to scale to 8 bits; convert them to 8-bit RGB first")
    arr = np.asarray(img).astype(np.float64)
    grey = np.clip(arr / 65535.0 * 255.0, 0, 255).round().astype(np.uint8)
    return Image.fromarray(grey).convert("RGB")


def resize_image(img: Image.Image, size: Optional[int], crop: str = "none",
                 resample: str = "bicubic") -> Image.Image:
    """Resize to size x size. crop "none": stretch (PIL's resize, as most reference loaders);
    "center": shorter side to `size`, then a centre crop (torchvision Resize + CenterCrop)."""
    if size is None:
        return img
    if crop not in ("none", "center"):
        raise ValueError(f"crop must be 'none' or 'center', got {crop!r}")
    if resample not in _RESAMPLE:
        raise ValueError(f"resample must be one of {sorted(_RESAMPLE)}, got {resample!r}")
    w, h = img.size
    if (w, h) == (size, size):
        return img
    if crop == "center" and w != h:
        scale = size / min(w, h)
        nw, nh = max(size, round(w * scale)), max(size, round(h * scale))
        img = img.resize((nw, nh), _RESAMPLE[resample])
        left, top = (nw - size) // 2, (nh - size) // 2
        return img.crop((left, top, left + size, top + size))
    return img.resize((size, size), _RESAMPLE[resample])


def load_image(path, size: Optional[int] = None, crop: str = "none", resample: str = "bicubic") -> np.ndarray:
    """uint8 [H, W, 3] (size x size when size is given); DataError naming the file if unreadable."""
    try:
        with Image.open(path) as im:
            im.load()
            img = to_rgb(im, str(path))
    except FileNotFoundError:
        raise DataError(f"{path}: image file is missing") from None
    except DataError:
        raise
    except Exception as e:  # PIL raises many types for bad files
        raise DataError(f"{path}: cannot read image ({type(e).__name__}: {e})") from None
    return np.asarray(resize_image(img, size, crop, resample), dtype=np.uint8)


def load_images(paths, size: Optional[int] = None, crop: str = "none", resample: str = "bicubic") -> np.ndarray:
    """uint8 [T, H, W, 3] from image files; all must have the same size after resizing."""
    frames = [load_image(p, size, crop, resample) for p in paths]
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        raise DataError(f"{Path(paths[0]).parent}: frames have different sizes {sorted(shapes)}; pass a size "
                        "to resize them")
    return np.stack(frames)


def resize_frames(frames: np.ndarray, size: Optional[int], crop: str = "none",
                  resample: str = "bicubic") -> np.ndarray:
    """uint8 [T, H, W, 3] -> [T, size, size, 3]."""
    if size is None or frames.shape[1:3] == (size, size):
        return frames
    return np.stack([np.asarray(resize_image(Image.fromarray(f), size, crop, resample)) for f in frames])


def read_video(path) -> np.ndarray:
    """All frames of a video file (mp4/webm via imageio-ffmpeg, gif via pillow) as uint8
    [T, H, W, 3]; DataError naming the file when it cannot be decoded."""
    import imageio.v3 as iio

    path = Path(path)
    try:
        arr = np.asarray(iio.imread(path, index=None))
    except Exception as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DataError(f"{path}: cannot read video ({type(e).__name__}: {msg})") from None
    if arr.ndim == 3:  # greyscale frames [T, H, W]
        arr = arr[..., None]
    if arr.ndim != 4 or arr.shape[0] < 1:
        raise DataError(f"{path}: unexpected video array of shape {list(arr.shape)}")
    if arr.shape[-1] == 1:
        arr = np.repeat(arr, 3, -1)
    if arr.dtype != np.uint8:
        arr = np.clip(arr, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(arr[..., :3])
