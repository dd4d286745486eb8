"""Helpers shared by the readers of published datasets."""
from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Optional

import numpy as np

from lpwm.data.build import BuildReport, build_dataset
from lpwm.data.format import DataError, Episode, as_views, done_from_length
from lpwm.data.images import load_images
from lpwm.safety import load_torch_state_dict

# the folder names published datasets use for each of our splits
SPLIT_ALIASES = {"train": ("train",), "val": ("val", "valid", "validation"), "test": ("test",)}


def require_dir(root, what: str) -> Path:
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: {what} root folder not found")
    return root


def split_dirs(root: Path, splits=("train", "val", "test")) -> dict[str, Path]:
    """{our split: folder} for the splits present under root (aliases: val = valid = validation)."""
    out = {}
    for split in splits:
        for alias in SPLIT_ALIASES[split]:
            if (root / alias).is_dir():
                out[split] = root / alias
                break
    if not out:
        names = sorted({a for s in splits for a in SPLIT_ALIASES[s]})
        raise DataError(f"{root}: none of the split folders {names} found")
    return out


def episode_dirs(folder: Path, key: Callable[[str], object], rep: BuildReport) -> list[Path]:
    """Sub-folders of `folder` sorted by key(name); names for which key raises ValueError (or
    IndexError) are left out and reported, as the reference loaders skip them."""
    good, bad = [], []
    for d in folder.iterdir():
        if not d.is_dir():
            continue
        try:
            good.append((key(d.name), d))
        except (ValueError, IndexError):
            bad.append(d.name)
    if bad:
        rep.notes.append(f"{folder}: {len(bad)} folders with unexpected names ignored: {', '.join(sorted(bad)[:5])}")
    return [d for _, d in sorted(good, key=lambda kd: kd[0])]


def sorted_files(folder: Path, pattern: str, key: Callable[[Path], object], where: str = "") -> list[Path]:
    """Files matching pattern, sorted by key(path); DataError naming the file whose name does not
    fit the numbering."""
    files = list(folder.glob(pattern))
    try:
        return sorted(files, key=key)
    except (ValueError, IndexError):
        for f in files:
            try:
                key(f)
            except (ValueError, IndexError):
                raise DataError(f"{f}: file name does not follow the numbering of {where or folder}") from None
        raise


def frames_of(paths: list[Path], size: Optional[int], crop: str = "none", resample: str = "bicubic",
              folder: Optional[Path] = None) -> np.ndarray:
    """uint8 [T, 1, size, size, 3] from image files; DataError when there are none."""
    if not paths:
        raise DataError(f"{folder}: no frame images")
    return as_views(load_images(paths, size, crop, resample))


def pad_to(ep: Episode, length: int) -> Episode:
    """Cut or pad an episode to `length` frames: padding repeats the last frame, actions 0, and
    done is True from the last real frame on (the reference pads PHYRE episodes this way)."""
    real = min(ep.length, length)
    idx = np.minimum(np.arange(length), real - 1)
    ep.frames = ep.frames[idx]
    if ep.actions is not None:
        ep.actions = np.where((np.arange(length) < real)[:, None], ep.actions[idx], 0).astype(np.float32)
    if ep.states is not None:
        ep.states = ep.states[idx]
    done = done_from_length(length, real)
    ep.done = done if ep.done is None else (ep.done[idx] | done)
    ep.meta["real_length"] = int(real)
    return ep


def load_pt(path: Path) -> dict:
    """A torch-saved dict (the .pt metadata files of the preprocessed releases) as numpy values."""
    import torch

    obj = load_torch_state_dict(path, "metadata", DataError)
    return {k: (v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v) for k, v in obj.items()}


def pt_field(d: dict, key: str, path: Path):
    if key not in d:
        raise DataError(f"{path}: no {key!r} (keys: {sorted(d)})")
    return d[key]


def stack_field(paths: Iterable[Path], key: str) -> np.ndarray:
    """np.stack of field `key` of each .pt file: [T, ...]."""
    return np.stack([np.asarray(pt_field(load_pt(p), key, p), dtype=np.float32).reshape(-1) for p in paths])


def cumulative_done(flags) -> np.ndarray:
    """bool [T]: True from the first True flag on (our done convention)."""
    return np.maximum.accumulate(np.asarray(flags, dtype=bool).reshape(-1))


def run(kind: str, root, out_dir, plan: dict, rep: BuildReport, overwrite: bool, skip_bad: bool,
        progress: bool, meta: Optional[dict] = None) -> BuildReport:
    """Write a reader's plan with the dataset meta {"source": kind, "src": root, ...}."""
    if not any(plan.values()):
        raise DataError(f"{root}: no {kind} episodes found")
    meta = {"source": kind, "src": str(root), **(meta or {})}
    return build_dataset(out_dir, plan, overwrite, meta, skip_bad, desc=kind, progress=progress, report=rep)


def frame_folder_plan(dirs: dict, pattern: str, key, size, crop: str, resample: str,
                      post: Optional[Callable[[Episode], Episode]] = None, exclude: Optional[str] = None) -> dict:
    """{split: [(name, folder, make)]} for datasets whose episodes are folders of frames only."""
    def make(d: Path) -> Episode:
        paths = [p for p in sorted_files(d, pattern, key) if not (exclude and exclude in p.name)]
        ep = Episode(frames=frames_of(paths, size, crop, resample, d), meta={"name": d.name, "source": str(d)})
        return post(ep) if post else ep

    return {split: [(f"{split}/{d.name}", str(d), (lambda d=d: make(d))) for d in ds] for split, ds in dirs.items()}

