"""Readers of the video-only datasets published as folders of PNG frames: OBJ3D, PHYRE, Mario.

Layouts (as the reference loaders read them; folder names that are not integers are ignored and
reported, frames are resized with PIL's default bicubic filter, as `Image.resize` in the reference):

- OBJ3D (G-SWM release): ``root/{train,val,test}/<int>/test_<t>.png``, 100 frames per episode.
- PHYRE (the reference's preprocessing): ``root/{train,valid,test}/<int>/<t>.png``. The reference
  loader cuts the last 30 frames (3 s at 10 fps of idle "task solved" frames; `cutoff`), starts at
  `start_idx`, keeps at most `ep_len` = 100 frames, pads shorter episodes with their last frame
  (done=True from the last real frame; `real_length` in the episode meta), and inverts the
  colours (1 - img, here 255 - img, after resizing).
- Mario: ``root/{train,val}/<int>/<int>.png`` (100-frame episodes; the reference uses val also
  as its test split; a ``test`` folder is converted when present).
"""
from __future__ import annotations

from pathlib import Path

from lpwm.data.build import BuildReport
from lpwm.data.format import DataError, Episode
from lpwm.data.readers.common import (
    episode_dirs,
    frame_folder_plan,
    frames_of,
    pad_to,
    require_dir,
    run,
    sorted_files,
    split_dirs,
)


def _stem_int(p: Path) -> int:
    return int(p.stem)


def _obj3d_key(p: Path) -> int:
    return int(p.stem.partition("_")[-1])


def convert_obj3d(root, out_dir, image_size=128, overwrite=False, skip_bad=False, progress=True) -> BuildReport:
    """OBJ3D -> lpwm dataset (frames only). Returns the BuildReport."""
    root = require_dir(root, "OBJ3D")
    rep = BuildReport(str(out_dir))
    dirs = {s: episode_dirs(d, int, rep) for s, d in split_dirs(root).items()}
    plan = frame_folder_plan(dirs, "test_*.png", _obj3d_key, image_size, "none", "bicubic")
    return run("obj3d", root, out_dir, plan, rep, overwrite, skip_bad, progress, {"image_size": image_size})


def convert_phyre(root, out_dir, image_size=128, overwrite=False, skip_bad=False, progress=True,
                  ep_len: int = 100, cutoff: int = 30, start_idx: int = 0, invert: bool = True) -> BuildReport:
    """PHYRE (the reference's per-episode PNG folders) -> lpwm dataset, with the reference loader's
    cut / pad / colour inversion (see the module docstring). Returns the BuildReport."""
    root = require_dir(root, "PHYRE")
    if ep_len < 1 or cutoff < 0 or start_idx < 0:
        raise ValueError(f"phyre: need ep_len >= 1, cutoff >= 0, start_idx >= 0 (got {ep_len}, {cutoff}, {start_idx})")
    rep = BuildReport(str(out_dir))

    def make(d: Path) -> Episode:
        paths = sorted_files(d, "*.png", _stem_int)
        kept = paths[start_idx: max(len(paths) - cutoff, 0)]
        if not kept:
            raise DataError(f"{d}: {len(paths)} frames, none left after start_idx={start_idx} and cutting the "
                            f"last {cutoff}")
        frames = frames_of(kept[:ep_len], image_size, "none", "bicubic", d)
        if invert:
            frames = 255 - frames
        ep = Episode(frames=frames, meta={"name": d.name, "source": str(d), "frames_on_disk": len(paths)})
        return pad_to(ep, ep_len)

    plan = {split: [(f"{split}/{d.name}", str(d), (lambda d=d: make(d))) for d in episode_dirs(folder, int, rep)]
            for split, folder in split_dirs(root).items()}
    meta = {"image_size": image_size, "ep_len": ep_len, "cutoff": cutoff, "start_idx": start_idx, "inverted": invert}
    return run("phyre", root, out_dir, plan, rep, overwrite, skip_bad, progress, meta)


def convert_mario(root, out_dir, image_size=128, overwrite=False, skip_bad=False, progress=True) -> BuildReport:
    """Mario (per-episode PNG folders) -> lpwm dataset (frames only). Returns the BuildReport."""
    root = require_dir(root, "Mario")
    rep = BuildReport(str(out_dir))
    found = split_dirs(root)
    if "test" not in found:
        rep.notes.append("no test folder: the reference evaluates Mario on val")
    dirs = {s: episode_dirs(d, int, rep) for s, d in found.items()}
    plan = frame_folder_plan(dirs, "*.png", _stem_int, image_size, "none", "bicubic")
    return run("mario", root, out_dir, plan, rep, overwrite, skip_bad, progress, {"image_size": image_size})
