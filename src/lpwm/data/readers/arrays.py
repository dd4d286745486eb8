"""Readers of array files: OGBench datasets (.npz) and the reference's Balls HDF5 files.

OGBench (the official visual datasets, e.g. visual-scene-play-v0.npz and
visual-scene-play-v0-val.npz): one npz holding all steps of all episodes back to back:
``observations`` uint8 [N, 64, 64, 3], ``actions`` float [N, A], ``terminals`` [N] (1 at the last
step of each episode; 1001-step episodes in the paper's data). SRC is one .npz (-> train, or val
when its name ends in "-val") or a folder of them. Episodes are cut at the terminals; a tail
without a terminal becomes an episode too (reported). goal = the episode's last frame; done =
True at the last frame. Observations are streamed from the zip member, so the whole array never
has to fit in memory.

Balls (G-SWM / the reference's balls_ds.py): ``root/{train,val,test}.hdf5`` with ``imgs`` uint8
[N, T, H, W, 3] and, where present, ``positions`` [N, T, K, 2], ``sizes``, ``ids``, ``in_camera``
(per object). Those per-object arrays become ``states`` [T, K, S] (concatenated in that order;
``meta["state_fields"]`` names the columns).
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from lpwm.data.build import BuildReport
from lpwm.data.format import DataError, Episode
from lpwm.data.images import resize_frames
from lpwm.data.readers.common import run

BALLS_FIELDS = ("positions", "sizes", "ids", "in_camera")


def _member(z: zipfile.ZipFile, key: str, path: Path):
    name = key + ".npy"
    if name not in z.namelist():
        raise DataError(f"{path}: no {key!r} array (arrays: {sorted(n[:-4] for n in z.namelist())})")
    return name


def _npz_small(path: Path, key: str) -> np.ndarray:
    with np.load(path, allow_pickle=False) as z:
        if key not in z.files:
            raise DataError(f"{path}: no {key!r} array (arrays: {sorted(z.files)})")
        return z[key]


def _stream_rows(path: Path, key: str, counts):
    """Yield consecutive blocks of rows of array `key` of an npz: counts[i] rows each."""
    with zipfile.ZipFile(path) as z, z.open(_member(z, key, path)) as f:
        major, _ = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(f)
        if fortran:
            raise DataError(f"{path}: {key} is stored in Fortran order; re-save it in C order")
        row = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
        for n in counts:
            buf = f.read(n * row)
            if len(buf) != n * row:
                raise DataError(f"{path}: {key} is truncated")
            yield shape, np.frombuffer(buf, dtype).reshape(n, *shape[1:])


def _ogbench_files(src: Path) -> dict:
    files = [src] if src.is_file() else sorted(src.glob("*.npz"))
    if not files:
        raise FileNotFoundError(f"{src}: no OGBench .npz file here")
    out = {"train": [], "val": []}
    for f in files:
        out["val" if f.stem.endswith("-val") else "train"].append(f)
    return {k: v for k, v in out.items() if v}


def convert_ogbench(root, out_dir, image_size=None, overwrite=False, skip_bad=False, progress=True) -> BuildReport:
    """OGBench npz file(s) -> lpwm dataset (actions, goal = last frame). Returns the BuildReport."""
    src = Path(root)
    if not src.exists():
        raise FileNotFoundError(f"{src}: OGBench .npz file or folder not found")
    rep = BuildReport(str(out_dir))
    plan = {}
    for split, files in _ogbench_files(src).items():
        items = []
        for f in files:
            term = _npz_small(f, "terminals").reshape(-1) > 0
            acts = _npz_small(f, "actions").astype(np.float32)
            ends = list(np.nonzero(term)[0] + 1)
            if not ends or ends[-1] != len(term):
                rep.notes.append(f"{f}: {len(term) - (ends[-1] if ends else 0)} steps after the last terminal "
                                 "kept as a final episode")
                ends.append(len(term))
            if len(acts) != len(term):
                raise DataError(f"{f}: {len(acts)} actions for {len(term)} terminals")
            items += _ogbench_items(f, split, np.diff([0] + ends), acts, image_size)
        plan[split] = items
    return run("ogbench", src, out_dir, plan, rep, overwrite, skip_bad, progress, {"image_size": image_size})


def _ogbench_items(f: Path, split: str, lengths, acts: np.ndarray, size):
    """Plan items for one file; observations are read in order, one episode per make()."""
    stream = _stream_rows(f, "observations", [int(n) for n in lengths])
    starts = np.concatenate([[0], np.cumsum(lengths)])
    served = [0]

    def make(k: int) -> Episode:
        if k != served[0]:
            raise RuntimeError(f"{f}: episodes must be read in order (asked for {k}, next is {served[0]})")
        served[0] += 1
        shape, obs = next(stream)
        if obs.ndim == 4 and obs.shape[1] == 3 and obs.shape[-1] != 3:  # channels first
            obs = obs.transpose(0, 2, 3, 1)
        if obs.ndim != 4 or obs.shape[-1] != 3 or obs.dtype != np.uint8:
            raise DataError(f"{f}: observations of shape {list(shape)} and dtype {obs.dtype}; expected uint8 "
                            "images [N, H, W, 3] (a visual OGBench dataset)")
        frames = resize_frames(np.ascontiguousarray(obs), size, "center", "bilinear")[:, None]
        T = len(frames)
        done = np.zeros(T, bool)
        done[-1] = True
        return Episode(frames=frames, actions=acts[starts[k]:starts[k + 1]], goal=frames[-1].copy(), done=done,
                       meta={"name": f"{f.stem}/{k:06d}", "source": str(f), "first_step": int(starts[k])})

    return [(f"{split}/{f.stem}/{k:06d}", f"{f} episode {k}", (lambda k=k: make(k))) for k in range(len(lengths))]


def convert_balls_h5(root, out_dir, image_size=None, overwrite=False, skip_bad=False, progress=True) -> BuildReport:
    """Balls HDF5 files -> lpwm dataset (frames + per-object states). Returns the BuildReport."""
    import h5py

    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: Balls root folder not found")
    files = {s: root / f"{n}.hdf5"
             for s, names in (("train", ("train",)), ("val", ("val", "valid")), ("test", ("test",)))
             for n in names if (root / f"{n}.hdf5").is_file()}
    if not files:
        raise DataError(f"{root}: no train.hdf5 / val.hdf5 / test.hdf5")
    rep = BuildReport(str(out_dir))
    plan = {}
    for split, path in files.items():
        try:
            with h5py.File(path, "r") as h:
                if "imgs" not in h:
                    raise DataError(f"{path}: no 'imgs' dataset (datasets: {sorted(h)})")
                n = h["imgs"].shape[0]
                fields = [k for k in BALLS_FIELDS if k in h]
        except OSError as e:
            raise DataError(f"{path}: cannot open HDF5 file ({e})") from None
        plan[split] = [(f"{split}/{i:06d}", f"{path}[{i}]",
                        (lambda p=path, i=i, fl=tuple(fields): _balls_episode(p, i, fl, image_size)))
                       for i in range(n)]
    return run("balls-h5", root, out_dir, plan, rep, overwrite, skip_bad, progress, {"image_size": image_size})


def _balls_episode(path: Path, i: int, fields: tuple, size) -> Episode:
    import h5py

    with h5py.File(path, "r") as h:
        imgs = np.asarray(h["imgs"][i])
        per_obj = {k: np.asarray(h[k][i], dtype=np.float32) for k in fields}
    if imgs.dtype != np.uint8:
        if imgs.dtype.kind == "f" and imgs.max() <= 1.0:
            imgs = (imgs * 255 + 0.5).astype(np.uint8)
        else:
            raise DataError(f"{path}: imgs[{i}] has dtype {imgs.dtype}; expected uint8 (or floats in [0, 1])")
    frames = resize_frames(imgs, size)[:, None]
    T = len(frames)
    cols, names = [], []
    for k, a in per_obj.items():
        if a.shape[0] != T:
            raise DataError(f"{path}: {k}[{i}] has {a.shape[0]} steps for {T} frames")
        a = a.reshape(T, a.shape[1] if a.ndim > 1 else 1, -1)
        cols.append(a)
        names += [k] if a.shape[-1] == 1 else [f"{k}_{j}" for j in range(a.shape[-1])]
    states = None
    if cols:
        if len({c.shape[1] for c in cols}) > 1:
            raise DataError(f"{path}: per-object arrays of episode {i} disagree on the object count "
                            f"({ {k: c.shape[1] for k, c in zip(per_obj, cols, strict=True)} })")
        states = np.concatenate(cols, -1)
    return Episode(frames=frames, states=states, meta={"name": f"{path.stem}/{i}", "source": str(path),
                                                      "state_fields": names})
