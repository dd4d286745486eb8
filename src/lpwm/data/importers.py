"""`lpwm data import`: a folder of videos or of frame folders -> an lpwm dataset.

Sources (the direct children of SRC, naturally sorted; the episode name is the file stem or the
folder name):
- video files: .mp4 .webm .avi .mov .mkv (imageio-ffmpeg) and .gif (pillow);
- folders of frame images (.png .jpg .jpeg), ordered by natural sort of the file names.
Anything else in SRC is listed in the report as ignored.

Side data, optional:
- actions: a folder with <name>.npy or <name>.csv per episode, float [T, A] (one per frame) or
  [T-1, A] (one per transition; a zero row is appended, as the reference pads the last action);
- instructions: a JSON file {"<name>": "text", ...} or a CSV file with columns name,instruction
  (a header row naming them, or exactly two columns).

Frames are resized to size x size (crop "center": shorter side then centre crop; "none":
stretch). Episodes are shuffled with `seed` and split by `split_fracs`. An unreadable source or
missing side data raises DataError naming the file; with skip_bad=True the episode is excluded
and listed in the report instead.
"""
from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

import numpy as np

from lpwm.data.build import BuildReport, build_dataset
from lpwm.data.format import DataError, Episode
from lpwm.data.generators.common import split_counts
from lpwm.data.images import (
    IMAGE_EXTS,
    VIDEO_EXTS,
    list_images,
    load_images,
    natural_key,
    read_video,
    resize_frames,
)


def find_sources(src) -> tuple[list[tuple[str, Path, str]], list[str]]:
    """([(name, path, "video" | "frames")], ignored entries) for the children of src."""
    src = Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"{src}: not a folder of videos or frame folders")
    sources, ignored, seen = [], [], {}
    for p in sorted(src.iterdir(), key=lambda p: natural_key(p.name)):
        if p.name.startswith("."):
            continue
        if p.is_file() and p.suffix.lower() in VIDEO_EXTS:
            kind = "video"
        elif p.is_dir() and any(c.suffix.lower() in IMAGE_EXTS for c in p.iterdir()):
            kind = "frames"
        else:
            ignored.append(p.name)
            continue
        name = p.stem if kind == "video" else p.name
        if name in seen:
            raise DataError(f"{src}: two sources for episode {name!r}: {seen[name].name} and {p.name}")
        seen[name] = p
        sources.append((name, p, kind))
    if not sources:
        raise DataError(f"{src}: no videos ({', '.join(VIDEO_EXTS)}) or folders of frames "
                        f"({', '.join(IMAGE_EXTS)}) found")
    return sources, ignored


def read_instructions(path) -> dict[str, str]:
    """{episode name: instruction} from a JSON object or a CSV file (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: instructions file not found")
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DataError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
            raise DataError(f"{path}: expected a JSON object mapping episode name -> instruction text")
        return {str(k): v for k, v in data.items()}
    if path.suffix.lower() != ".csv":
        raise DataError(f"{path}: instructions must be a .json or .csv file")
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f) if r]
    if rows and {"name", "instruction"} <= {c.strip().lower() for c in rows[0]}:
        head = [c.strip().lower() for c in rows[0]]
        ni, ti = head.index("name"), head.index("instruction")
        rows = rows[1:]
    elif rows and all(len(r) == 2 for r in rows):
        ni, ti = 0, 1
    else:
        raise DataError(f"{path}: expected columns name,instruction (a header row) or two columns per row")
    out = {}
    for k, r in enumerate(rows):
        if len(r) <= max(ni, ti):
            raise DataError(f"{path}: row {k + 2}: expected at least {max(ni, ti) + 1} columns")
        out[r[ni].strip()] = r[ti]
    return out


def read_actions(folder, name: str, T: int) -> tuple[np.ndarray, bool]:
    """float32 [T, A] for episode `name` from folder/<name>.npy or .csv; (actions, padded)."""
    folder = Path(folder)
    cands = [folder / f"{name}.npy", folder / f"{name}.csv"]
    path = next((p for p in cands if p.is_file()), None)
    if path is None:
        raise DataError(f"{folder}: no actions file for episode {name!r} ({name}.npy or {name}.csv)")
    try:
        a = np.load(path, allow_pickle=False) if path.suffix == ".npy" else np.loadtxt(path, delimiter=",", ndmin=2)
    except Exception as e:
        raise DataError(f"{path}: cannot read actions ({type(e).__name__}: {e})") from None
    a = np.asarray(a, dtype=np.float32)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] not in (T, T - 1):
        raise DataError(f"{path}: actions of shape {list(a.shape)}; expected [{T}, A] or [{T - 1}, A] "
                        f"for the {T} frames of episode {name!r}")
    if a.shape[0] == T - 1:
        return np.concatenate([a, np.zeros((1, a.shape[1]), np.float32)]), True
    return a, False


def _read_frames(path: Path, kind: str, size: int, crop: str) -> np.ndarray:
    if kind == "video":
        return resize_frames(read_video(path), size, crop)
    return load_images(list_images(path), size, crop)


def import_folder(src, out_dir, size: int = 64, split_fracs: Sequence[float] = (0.8, 0.1, 0.1), seed: int = 0,
                  actions=None, instructions=None, overwrite: bool = False, crop: str = "center",
                  every: int = 1, max_frames: Optional[int] = None, min_frames: int = 2,
                  skip_bad: bool = False, progress: bool = True) -> BuildReport:
    """Import videos / frame folders from src into the dataset out_dir; returns a BuildReport.

    every: keep every k-th frame; max_frames: cut episodes to at most this many frames (after
    `every`); episodes with fewer than min_frames frames are excluded (reported).
    """
    if every < 1 or (max_frames is not None and max_frames < 1) or min_frames < 1:
        raise ValueError(f"every, max_frames and min_frames must be >= 1 (got {every}, {max_frames}, {min_frames})")
    if actions is not None and every > 1:
        raise ValueError("actions with every > 1: the actions of skipped transitions cannot be combined; "
                         "subsample the actions yourself or use every=1")
    if actions is not None and not Path(actions).is_dir():
        raise FileNotFoundError(f"{actions}: actions folder not found")
    sources, ignored = find_sources(src)
    texts = read_instructions(instructions) if instructions is not None else None
    rep = BuildReport(str(out_dir))
    if ignored:
        rep.notes.append(f"ignored {len(ignored)} entries of {src} that are neither videos nor frame folders: "
                         + ", ".join(ignored[:10]) + (" ..." if len(ignored) > 10 else ""))
    if texts is not None:
        unused = sorted(set(texts) - {n for n, _, _ in sources}, key=natural_key)
        if unused:
            rep.notes.append(f"{len(unused)} instructions name no episode: " + ", ".join(unused[:10]))
    order = np.random.default_rng(seed).permutation(len(sources))
    plan, k = {}, 0
    for split, count in split_counts(len(sources), split_fracs).items():
        plan[split] = [(sources[j][0], str(sources[j][1]),
                        (lambda s=sources[j]: _make_episode(*s, size, crop, every, max_frames, min_frames,
                                                            actions, texts)))
                       for j in order[k:k + count]]
        k += count
    meta = {"source": "import", "src": str(src), "size": size, "crop": crop, "every": every, "seed": seed}
    return build_dataset(out_dir, plan, overwrite, meta, skip_bad, desc="import", progress=progress, report=rep)


def _make_episode(name, path, kind, size, crop, every, max_frames, min_frames, actions, texts) -> Episode:
    raw = _read_frames(path, kind, size, crop)
    frames = raw[::every][:max_frames]
    if len(frames) < min_frames:
        raise DataError(f"{path}: {len(frames)} frames, fewer than min_frames={min_frames}")
    meta = {"name": name, "source": str(path)}
    ep = Episode(frames=np.ascontiguousarray(frames[:, None]), meta=meta)
    if actions is not None:  # every == 1 here: actions line up with the raw frames
        a, meta["actions_padded"] = read_actions(actions, name, len(raw))
        ep.actions = a[: len(frames)]
    if texts is not None:
        if name not in texts:
            raise DataError(f"{path}: no instruction for episode {name!r} in the instructions file")
        ep.instruction = texts[name]
    return ep
