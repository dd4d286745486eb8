"""Readers of the robot datasets with actions: Sketchy, BAIR (128 and 64), PandaPush.

Layouts assumed (read from the reference loaders; datasets.md does not spell them out):

- Sketchy (stack_green_on_red, preprocessed 128x128 release):
  ``root/{train,valid,test}/{demos,rollouts}/<xx><int>/`` with one PNG and one .pt per frame, both
  numbered by the second '_'-separated part of the name without its first letter
  (``<prefix>_t<k>...``); each .pt holds {"actions": float [7]}. Episodes with fewer than
  ep_len = 70 frames are excluded (reported; the reference skipped them), longer ones are cut.
- BAIR 128 (the reference's "bair_256_ours" release): ``root/{train,val,test}/<int>/<t>.png`` with
  actions.pkl, dones.pkl, rewards.pkl (pickled sequences) beside the frames. done = the pickled
  dones made cumulative; rewards go to the episode meta. The pickles are read with an unpickler
  that builds numpy arrays and plain lists only (a pickle that calls anything else is refused,
  never run); actions.npy, dones.npy, rewards.npy beside them are preferred when present.
- BAIR 64: ``root/{train,test}/traj_<a>_to_<b>/<int>/<t>.png`` with endeffector_positions.csv
  (one row per frame). The reference returned those positions in the action slot; they are
  stored here as ground-truth states [T, 1, D]. Its val split is test.
- PandaPush (IsaacGym, 2 views): ``root/<task>/{view1,view2}/<episode ending in 4 digits>/`` with
  frames ``*<4 digits>.png`` (names containing "goal" left out) and ``metadata*<4 digits>.pt``
  holding {"action": float [3], "is_terminal": bool}. Tasks 1C 2C 3C 3C_rand 1T 2T 3T (those
  present; `tasks` selects "C" and/or "T"); frames are cut to the reference's per-task limits
  (1C 25, 2C 35, 3C 50, 1T 20, 2T 45, 3T 50) and to ep_len = 50. Per task, the last
  int(valid_ratio * n) episodes (valid_ratio 0.01) are val, the rest train (with fewer than 100
  episodes a task has no val episodes; the reference's slicing would then have put all of them in
  val). Views are stacked (V = 2) and paired by episode name; goal = the last real frame of both
  views; done = cumulative is_terminal.

Frames are resized with PIL bicubic (Sketchy, BAIR: `Image.resize` as in the reference) or shorter
side + centre crop, bilinear (PandaPush: torchvision Resize + CenterCrop in the reference).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from lpwm.data.build import BuildReport
from lpwm.data.format import DataError, Episode, as_views
from lpwm.data.readers.common import (
    cumulative_done,
    episode_dirs,
    frames_of,
    load_pt,
    pt_field,
    require_dir,
    run,
    sorted_files,
    split_dirs,
    stack_field,
)
from lpwm.safety import restricted_unpickle

PANDA_TASKS = ("1C", "2C", "3C", "3C_rand", "1T", "2T", "3T")
PANDA_FRAMES = {"1C": 25, "2C": 35, "3C": 50, "1T": 20, "2T": 45, "3T": 50}


def _sketchy_key(p: Path) -> int:
    return int(p.stem.split("_")[1][1:])


def convert_sketchy(root, out_dir, image_size=128, overwrite=False, skip_bad=False, progress=True,
                    ep_len: int = 70) -> BuildReport:
    """Sketchy -> lpwm dataset with 7-d actions. Returns the BuildReport."""
    root = require_dir(root, "Sketchy")
    rep = BuildReport(str(out_dir))

    def make(d: Path) -> Episode:
        frames = sorted_files(d, "*.png", _sketchy_key)
        acts = sorted_files(d, "*.pt", _sketchy_key)
        if len(frames) < ep_len:
            raise DataError(f"{d}: {len(frames)} frames, fewer than ep_len={ep_len} (the reference "
                            "skips such episodes)")
        if len(acts) < ep_len:
            raise DataError(f"{d}: {len(acts)} action files for {len(frames)} frames")
        return Episode(frames=frames_of(frames[:ep_len], image_size, "none", "bicubic", d),
                       actions=stack_field(acts[:ep_len], "actions"), meta={"name": d.name, "source": str(d)})

    plan = {}
    for split, folder in split_dirs(root).items():
        items = []
        for group in ("demos", "rollouts"):
            if not (folder / group).is_dir():
                rep.notes.append(f"{folder}: no {group} folder")
                continue
            for d in episode_dirs(folder / group, lambda n: int(n[2:]), rep):
                items.append((f"{split}/{group}/{d.name}", str(d), (lambda d=d: make(d))))
        plan[split] = items
    return run("sketchy", root, out_dir, plan, rep, overwrite, skip_bad, progress,
               {"image_size": image_size, "ep_len": ep_len})


_PICKLE_HINT = ("if you trust the file, convert it once to .npy (numpy.save(\"{npy}\", "
                "numpy.asarray(obj)) of the unpickled object) and place it beside the frames: "
                "the reader prefers {npy} to {pkl}")


def _side_array(d: Path, stem: str):
    """The per-episode sequence `stem` of a BAIR episode folder: <stem>.npy (read without
    pickles) or, failing that, <stem>.pkl read with an unpickler that builds numpy arrays and
    plain lists only (anything else in the pickle is refused, not run). Returns (array, the file
    read), or (None, None) when neither exists."""
    npy, pkl = d / f"{stem}.npy", d / f"{stem}.pkl"
    if npy.is_file():
        try:
            return np.load(npy, allow_pickle=False), npy
        except (OSError, ValueError) as e:
            raise DataError(f"{npy}: cannot read a .npy array ({e})") from None
    if not pkl.is_file():
        return None, None
    try:
        data = pkl.read_bytes()
    except OSError as e:
        raise DataError(f"{pkl}: cannot read ({e})") from None
    hint = _PICKLE_HINT.format(npy=npy.name, pkl=pkl.name)
    obj = restricted_unpickle(data, str(pkl), hint=hint, error=DataError)
    try:
        return np.asarray(obj, dtype=float if stem != "dones" else None), pkl
    except (TypeError, ValueError) as e:
        raise DataError(f"{pkl}: expected a sequence of numbers or arrays ({e})") from None


def _per_frame(x, T: int, path: Path, fill=0.0) -> np.ndarray:
    """[T, ...] from a per-frame ([T]) or per-transition ([T-1], padded with `fill`) sequence."""
    a = np.asarray(x)
    if a.shape[:1] == (T - 1,):
        a = np.concatenate([a, np.full((1, *a.shape[1:]), fill, a.dtype)])
    if a.shape[:1] != (T,):
        raise DataError(f"{path}: {a.shape[0] if a.ndim else 'no'} entries for {T} frames")
    return a


def convert_bair(root, out_dir, image_size=128, overwrite=False, skip_bad=False, progress=True) -> BuildReport:
    """BAIR 128 (frames + actions.pkl / dones.pkl / rewards.pkl) -> lpwm dataset. Returns the BuildReport."""
    root = require_dir(root, "BAIR")
    rep = BuildReport(str(out_dir))

    def make(d: Path) -> Episode:
        frames = frames_of(sorted_files(d, "*.png", lambda p: int(p.stem)), image_size, "none", "bicubic", d)
        T = len(frames)
        ep = Episode(frames=frames, meta={"name": d.name, "source": str(d)})
        (actions, a_file), (dones, d_file), (rewards, _) = (
            _side_array(d, s) for s in ("actions", "dones", "rewards"))
        if actions is not None:
            ep.actions = _per_frame(actions, T, a_file).astype(np.float32).reshape(T, -1)
        if dones is not None:
            ep.done = cumulative_done(_per_frame(dones, T, d_file, fill=True))
        if rewards is not None:
            ep.meta["rewards"] = rewards.reshape(-1).tolist()
        return ep

    plan = {s: [(f"{s}/{d.name}", str(d), (lambda d=d: make(d))) for d in episode_dirs(f, int, rep)]
            for s, f in split_dirs(root).items()}
    return run("bair", root, out_dir, plan, rep, overwrite, skip_bad, progress, {"image_size": image_size})


def convert_bair64(root, out_dir, image_size=64, overwrite=False, skip_bad=False, progress=True) -> BuildReport:
    """BAIR 64 (traj_<a>_to_<b>/<n>/ folders) -> lpwm dataset, end-effector positions as states."""
    root = require_dir(root, "BAIR64")
    rep = BuildReport(str(out_dir))

    def make(d: Path) -> Episode:
        frames = frames_of(sorted_files(d, "*.png", lambda p: int(p.stem)), image_size, "none", "bicubic", d)
        ep = Episode(frames=frames, meta={"name": f"{d.parent.name}/{d.name}", "source": str(d)})
        csv = d / "endeffector_positions.csv"
        if csv.exists():
            try:
                pos = np.loadtxt(csv, delimiter=",", ndmin=2)
            except ValueError as e:
                raise DataError(f"{csv}: cannot read ({e})") from None
            ep.states = _per_frame(pos, len(frames), csv)[:, None, :].astype(np.float32)
            ep.meta["state_fields"] = ["endeffector_position"]
        return ep

    plan = {}
    for split, folder in split_dirs(root).items():
        items = []
        for group in episode_dirs(folder, lambda n: int(n.split("_")[1]), rep):
            for d in episode_dirs(group, int, rep):
                items.append((f"{split}/{group.name}/{d.name}", str(d), (lambda d=d: make(d))))
        plan[split] = items
    return run("bair64", root, out_dir, plan, rep, overwrite, skip_bad, progress, {"image_size": image_size})


def _last4(p: Path) -> int:
    return int(p.stem[-4:])


def _panda_view(d: Path, limit: int, size: int):
    """frames uint8 [T, H, W, 3], actions [T, 3], done [T] of one view folder."""
    frames = [p for p in sorted_files(d, "*.png", _last4) if "goal" not in p.name][:limit]
    metas = sorted_files(d, "metadata*.pt", _last4)[:limit]
    if len(metas) < len(frames):
        raise DataError(f"{d}: {len(metas)} metadata files for {len(frames)} frames")
    meta = [load_pt(p) for p in metas[: len(frames)]]
    actions = np.stack([np.asarray(pt_field(m, "action", p), np.float32).reshape(-1)
                        for m, p in zip(meta, metas, strict=True)])
    term = [bool(np.asarray(m.get("is_terminal", False)).reshape(-1)[0]) for m in meta]
    return frames_of(frames, size, "center", "bilinear", d)[:, 0], actions, cumulative_done(term)


def convert_panda(root, out_dir, image_size=128, overwrite=False, skip_bad=False, progress=True,
                  ep_len: int = 50, valid_ratio: float = 0.01, tasks: str = "C,T", views: int = 2) -> BuildReport:
    """PandaPush task folders -> lpwm dataset (2 views, 3-d actions, goal image). Returns the BuildReport."""
    root = require_dir(root, "PandaPush")
    if views not in (1, 2):
        raise ValueError(f"panda: views must be 1 or 2, got {views}")
    kinds = {t.strip() for t in str(tasks).split(",")}
    rep = BuildReport(str(out_dir))
    plan = {"train": [], "val": []}
    present = [t for t in PANDA_TASKS if t[1] in kinds and (root / t / "view1").is_dir()]
    if not present:
        raise DataError(f"{root}: no task folders ({', '.join(PANDA_TASKS)}) with a view1 folder")
    for task in present:
        v1 = episode_dirs(root / task / "view1", _last4_name, rep)
        if views == 2:
            v2 = {d.name for d in episode_dirs(root / task / "view2", _last4_name, rep)} \
                if (root / task / "view2").is_dir() else set()
            missing = [d.name for d in v1 if d.name not in v2]
            if missing:
                raise DataError(f"{root / task / 'view2'}: no view2 folder for {len(missing)} view1 episodes "
                                f"(e.g. {missing[0]}); pass --opt views=1 to convert view1 only")
        n_val = int(valid_ratio * len(v1))
        limit = min(PANDA_FRAMES[task[:2]], ep_len)
        for k, d in enumerate(v1):
            split = "train" if k < len(v1) - n_val else "val"
            plan[split].append((f"{task}/{d.name}", str(d),
                                (lambda d=d, task=task, limit=limit:
                                 _panda_episode(d, task, limit, image_size, views, rep))))
    meta = {"image_size": image_size, "ep_len": ep_len, "valid_ratio": valid_ratio, "tasks": present, "views": views}
    return run("panda", root, out_dir, plan, rep, overwrite, skip_bad, progress, meta)


def _last4_name(name: str) -> int:
    return int(name[-4:])


def _panda_episode(d: Path, task: str, limit: int, size: int, views: int, rep: BuildReport) -> Episode:
    f1, a1, done1 = _panda_view(d, limit, size)
    frames, T = [f1], len(f1)
    if views == 2:
        f2, _, _ = _panda_view(d.parent.parent / "view2" / d.name, limit, size)
        if len(f2) != T:
            rep.notes.append(f"{task}/{d.name}: view1 has {T} frames, view2 {len(f2)}; kept {min(T, len(f2))}")
            T = min(T, len(f2))
        frames = [f1[:T], f2[:T]]
    fr = np.ascontiguousarray(np.stack(frames, 1)) if views == 2 else as_views(f1)
    done = done1[:T]
    last = int(np.argmax(done)) if done.any() else T - 1
    return Episode(frames=fr, actions=a1[:T], done=done, goal=fr[last].copy(),
                   meta={"name": f"{task}/{d.name}", "task": task, "source": str(d)})
