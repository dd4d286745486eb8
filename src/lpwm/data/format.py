"""The on-disk episode format of lpwm.

A dataset is a folder::

    DIR/index.json              the dataset index (see `read_index`)
    DIR/<split>/ep_000000.npz   one episode per file, an npz as np.savez_compressed writes it

Each episode file holds the arrays of one `Episode` under the field names (only those that are
present): ``frames``, ``actions``, ``text_embed``, ``goal``, ``done``, ``states``, plus
``instruction`` (a 0-d unicode array) and ``meta`` (a 0-d unicode array holding JSON). Files are
read with ``allow_pickle=False``.

Shapes: T frames, V views, H x W pixels, A action dims, K text tokens of E dims, N objects with S
state values each. Conventions: frames are channel-last uint8 as stored; action t acts on the
transition t -> t+1; ``done[t]`` is True at and after the last real frame of an episode (frames
after the first True are padding).
"""
from __future__ import annotations

import json
import os
import re
import shutil
import zipfile
from collections.abc import Iterable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from lpwm.safety import cleanup_on_error, path_inside

FORMAT_NAME = "lpwm-episodes"
FORMAT_VERSION = 1
INDEX_FILE = "index.json"
COMPRESS_LEVEL = 1  # zlib level of episode files (see save_episode)
OPTIONAL_FIELDS = ("actions", "instruction", "text_embed", "goal", "done", "states")
_SPLIT_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_EP_RE = re.compile(r"^ep_\d{6,}\.npz$")


class DataError(ValueError):
    """Bad data or a bad dataset; the message names the file and/or the field."""


@dataclass
class Episode:
    """One episode.

    frames: uint8 [T, V, H, W, 3].
    actions: float32 [T, A] or None; action t acts on the transition t -> t+1.
    instruction: str or None.
    text_embed: float32 [K, E] token embeddings of the instruction, or None.
    goal: uint8 [V, H, W, 3] or None.
    done: bool [T] or None; True at and after the last real frame (later frames are padding).
    states: float32 [T, N, S] ground-truth object states, or None (fields named in
        ``meta["state_fields"]`` where known).
    meta: JSON-able dict (source, name, generator options, ...).
    """

    frames: np.ndarray
    actions: Optional[np.ndarray] = None
    instruction: Optional[str] = None
    text_embed: Optional[np.ndarray] = None
    goal: Optional[np.ndarray] = None
    done: Optional[np.ndarray] = None
    states: Optional[np.ndarray] = None
    meta: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.frames.shape[0])

    def checked(self, where: str = "episode") -> Episode:
        """Return a copy with normalised dtypes, or raise DataError naming `where` and the field.

        Float fields accept any real dtype and are cast to float32 (non-finite values are
        rejected); ``done`` accepts bool or 0/1 integers. ``frames`` and ``goal`` must be uint8:
        converting floats would silently quantise, so that is left to the caller.
        """
        fr = self.frames
        if not isinstance(fr, np.ndarray):
            raise DataError(f"{where}: frames: expected a numpy array, got {type(fr).__name__}")
        if fr.dtype != np.uint8:
            raise DataError(f"{where}: frames: expected dtype uint8, got {fr.dtype}")
        if fr.ndim != 5 or fr.shape[-1] != 3 or min(fr.shape) < 1:
            raise DataError(f"{where}: frames: expected shape [T, V, H, W, 3] with T, V, H, W >= 1, "
                            f"got {list(fr.shape)}")
        T = fr.shape[0]
        actions = _float_array(self.actions, where, "actions", 2, T)
        text_embed = _float_array(self.text_embed, where, "text_embed", 2, None)
        states = _float_array(self.states, where, "states", 3, T)
        if self.instruction is not None and not isinstance(self.instruction, str):
            raise DataError(f"{where}: instruction: expected str, got {type(self.instruction).__name__}")
        goal = self.goal
        if goal is not None:
            if not isinstance(goal, np.ndarray) or goal.dtype != np.uint8:
                raise DataError(f"{where}: goal: expected a uint8 array, got "
                                f"{getattr(goal, 'dtype', type(goal).__name__)}")
            if goal.shape != fr.shape[1:]:
                raise DataError(f"{where}: goal: expected shape {list(fr.shape[1:])} ([V, H, W, 3] like "
                                f"one frame), got {list(goal.shape)}")
        done = self.done
        if done is not None:
            done = np.asarray(done)
            if done.dtype != np.bool_:
                if done.dtype.kind not in "iu" or not np.isin(done, (0, 1)).all():
                    raise DataError(f"{where}: done: expected bool (or 0/1), got dtype {done.dtype}")
                done = done.astype(np.bool_)
            if done.shape != (T,):
                raise DataError(f"{where}: done: expected shape [{T}] (one per frame), got {list(done.shape)}")
            if (np.diff(done.astype(np.int8)) < 0).any():
                raise DataError(f"{where}: done: must stay True once True (True at and after the last "
                                "real frame)")
        if not isinstance(self.meta, dict):
            raise DataError(f"{where}: meta: expected a dict, got {type(self.meta).__name__}")
        try:
            json.dumps(self.meta)
        except (TypeError, ValueError) as e:
            raise DataError(f"{where}: meta: not JSON-serialisable ({e})") from None
        return Episode(fr, actions, self.instruction, text_embed, goal, done, states, dict(self.meta))


def _float_array(x, where: str, name: str, ndim: int, length: Optional[int]):
    if x is None:
        return None
    x = np.asarray(x)
    if x.dtype.kind not in "fiu":
        raise DataError(f"{where}: {name}: expected a real-valued array, got dtype {x.dtype}")
    if x.ndim != ndim or min(x.shape, default=0) < 1:
        raise DataError(f"{where}: {name}: expected {ndim} non-empty dimensions, got shape {list(x.shape)}")
    if length is not None and x.shape[0] != length:
        raise DataError(f"{where}: {name}: expected {length} rows (one per frame), got {x.shape[0]}")
    x = x.astype(np.float32, copy=False)
    if not np.isfinite(x).all():
        raise DataError(f"{where}: {name}: contains NaN or inf")
    return x


def as_views(frames: np.ndarray) -> np.ndarray:
    """uint8 [T, H, W, 3] -> [T, 1, H, W, 3]; [T, V, H, W, 3] is returned unchanged."""
    return frames[:, None] if frames.ndim == 4 else frames


def done_from_length(total: int, real: int) -> np.ndarray:
    """bool [total]: True from the last real frame (index real-1) on."""
    done = np.zeros(total, dtype=np.bool_)
    done[max(real - 1, 0):] = True
    return done


# --------------------------------------------------------------------------------------------
# Reading and writing single episodes
# --------------------------------------------------------------------------------------------

def save_episode(path: str | os.PathLike, ep: Episode, compresslevel: int = COMPRESS_LEVEL) -> None:
    """Write one (already checked) episode atomically: a temporary file, then a rename.

    The file is what np.savez_compressed writes (a zip of deflated .npy members, read by np.load),
    at zlib level `compresslevel`: level 1 is about 2.5x faster to write than savez_compressed's
    level 6 and 15-25% larger on rendered frames; reading speed is the same.
    """
    arrays = {k: getattr(ep, k) for k in ("frames", "actions", "text_embed", "goal", "done", "states")
              if getattr(ep, k) is not None}
    if ep.instruction is not None:
        arrays["instruction"] = np.array(ep.instruction)
    arrays["meta"] = np.array(json.dumps(ep.meta))
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with cleanup_on_error(tmp):  # a full disk must not leave half a file behind
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=compresslevel) as z:
            for key, arr in arrays.items():
                with z.open(key + ".npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
        os.replace(tmp, path)


def load_episode(path: str | os.PathLike, fields: Optional[Iterable[str]] = None) -> Episode:
    """Read one episode file; `fields` limits which arrays are decompressed (frames included).

    With `fields` not naming "frames", the returned frames are an empty uint8 [0, V, H, W, 3]
    placeholder. Raises DataError naming the file when it is missing, truncated, corrupt or
    malformed.
    """
    path = Path(path)
    wanted = set(("frames",) + OPTIONAL_FIELDS if fields is None else fields)
    try:
        with np.load(path, allow_pickle=False) as z:
            names = set(z.files)
            if "frames" not in names:
                raise DataError(f"{path}: no 'frames' array (keys: {sorted(names)})")
            arrays = {k: z[k] for k in names & (wanted | {"meta"})}
            if "frames" not in arrays:
                hdr = _npz_header(z, "frames")
                arrays["frames"] = np.zeros((0, *hdr[1:]), dtype=np.uint8)
    except DataError:
        raise
    except FileNotFoundError:
        raise DataError(f"{path}: episode file is missing") from None
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, zipfile.LargeZipFile) as e:
        raise DataError(f"{path}: unreadable or truncated episode file ({type(e).__name__}: {e})") from None
    except Exception as e:  # zlib.error, CRC errors: the file is corrupt
        raise DataError(f"{path}: corrupt episode file ({type(e).__name__}: {e})") from None
    try:
        meta = json.loads(str(arrays.pop("meta"))) if "meta" in arrays else {}
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: meta: not valid JSON ({e})") from None
    instr = arrays.pop("instruction", None)
    return Episode(meta=meta, instruction=None if instr is None else str(instr), **arrays)


def _npz_header(z, key: str) -> tuple:
    """Shape of one array of an open npz without decompressing its data."""
    with z.zip.open(key + ".npy") as f:
        major, _ = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
        shape, _, _ = read(f)
    return shape


# --------------------------------------------------------------------------------------------
# The dataset index
# --------------------------------------------------------------------------------------------

def _index_path(path: str | os.PathLike) -> Path:
    p = Path(path)
    return p if p.name == INDEX_FILE or p.suffix == ".json" else p / INDEX_FILE


def read_index(path: str | os.PathLike) -> dict:
    """Read a dataset index. `path` is the dataset folder or its index.json.

    Returns ``{"format", "version", "meta", "splits": {split: {"episodes": [{"file", "length",
    "name"}], "num_episodes", "num_frames", "views", "height", "width", "action_dim",
    "text_embed_dim", "state_shape", "conditioning": {field: bool}}}}``; ``file`` is relative to
    the dataset folder.
    """
    ip = _index_path(path)
    if not ip.exists():
        hint = "" if ip.parent.exists() else " (the folder does not exist)"
        raise FileNotFoundError(f"{ip}: no dataset index here{hint}; make one with `lpwm data make`, "
                                "`lpwm data import` or `lpwm data convert`")
    try:
        index = json.loads(ip.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{ip}: not valid JSON ({e})") from None
    if not isinstance(index, dict) or index.get("format") != FORMAT_NAME:
        raise DataError(f"{ip}: not an lpwm dataset index (missing \"format\": \"{FORMAT_NAME}\")")
    if index.get("version") != FORMAT_VERSION:
        raise DataError(f"{ip}: format version {index.get('version')!r} is not supported "
                        f"(this lpwm reads version {FORMAT_VERSION})")
    if not isinstance(index.get("splits"), dict):
        raise DataError(f"{ip}: \"splits\" is missing or not an object")
    for split, info in index["splits"].items():
        if not _SPLIT_RE.match(split):
            raise DataError(f"{ip}: split name {split!r}: use letters, digits, '_', '-' or '.' "
                            "(a split is a folder inside the dataset)")
        if not isinstance(info, dict):
            raise DataError(f"{ip}: split {split!r}: expected an object, got {type(info).__name__}")
    if not isinstance(index.get("meta", {}), dict):
        raise DataError(f"{ip}: \"meta\" is not an object")
    return index


def split_info(root: str | os.PathLike, split: str) -> dict:
    """The index entry of one split, checked (`check_split`); DataError naming the available
    splits when it is absent."""
    index = read_index(root)
    if split not in index["splits"]:
        raise DataError(f"{_index_path(root)}: no split {split!r} (splits: {sorted(index['splits'])})")
    return check_split(_index_path(root).parent, split, index["splits"][split])


_HEADER_INTS = ("views", "height", "width")


def check_split(root: Path, split: str, info: dict) -> dict:
    """A split's index entry with every field a reader uses checked: the episode list (each
    entry a "file" inside the dataset folder, a "length" >= 1 and a "name"), the frame shape, the
    conditioning flags and the sizes they imply. Returns `info`; DataError naming index.json, the
    split and the field otherwise."""
    where = f"{root / INDEX_FILE}: split {split!r}"
    eps = info.get("episodes")
    if not isinstance(eps, list):
        raise DataError(f"{where}: \"episodes\" is missing or not a list")
    for k, e in enumerate(eps):
        at = f"{where}: episode {k}"
        if not isinstance(e, dict):
            raise DataError(f"{at}: expected an object with file, length and name")
        path_inside(root, e.get("file"), f"{at}: file", DataError)
        n = e.get("length")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise DataError(f"{at}: length: expected an integer >= 1, got {n!r}")
        if not isinstance(e.get("name", ""), str):
            raise DataError(f"{at}: name: expected a string, got {e.get('name')!r}")
    if not eps:
        return info
    for key in _HEADER_INTS:
        v = info.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise DataError(f"{where}: {key}: expected an integer >= 1, got {v!r}")
    cond = info.get("conditioning")
    if not isinstance(cond, dict) or any(not isinstance(cond.get(k), bool) for k in OPTIONAL_FIELDS):
        raise DataError(f"{where}: conditioning: expected an object with true/false for each of "
                        f"{', '.join(OPTIONAL_FIELDS)}, got {cond!r:.200}")
    for key, flag in (("action_dim", "actions"), ("text_embed_dim", "text_embed")):
        v = info.get(key)
        if cond[flag] and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise DataError(f"{where}: {key}: expected an integer >= 1 (the split has {flag}), "
                            f"got {v!r}")
    shape = info.get("state_shape")
    if cond["states"] and (not isinstance(shape, list) or len(shape) != 2 or any(
            isinstance(d, bool) or not isinstance(d, int) or d < 1 for d in shape)):
        raise DataError(f"{where}: state_shape: expected [N, S] (the split has states), got {shape!r}")
    return info


def check_episode(ep: Episode, path: Path, length: int, header: dict, split: str) -> Episode:
    """What `lpwm data info` and the loaders check of one episode read from `path`: dtypes and
    shapes (`Episode.checked`), the length the index gives, and the views, image size,
    conditioning and sizes of its split's header. Returns the checked episode; DataError naming
    the file otherwise."""
    ep = ep.checked(str(path))
    if ep.length != length:
        raise DataError(f"{path}: has {ep.length} frames but the index says {length}")
    diff = [f"{key} is {val} but split {split!r} has {header.get(key)}"
            for key, val in _signature(ep).items() if val != header.get(key)]
    if diff:
        raise DataError(f"{path}: " + "; ".join(diff))
    return ep


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with cleanup_on_error(tmp):
        tmp.write_text(json.dumps(obj, indent=1))
        os.replace(tmp, path)


def _signature(ep: Episode) -> dict:
    """What every episode of a split must share (K, the token count, may vary)."""
    return {
        "views": int(ep.frames.shape[1]), "height": int(ep.frames.shape[2]), "width": int(ep.frames.shape[3]),
        "action_dim": None if ep.actions is None else int(ep.actions.shape[1]),
        "text_embed_dim": None if ep.text_embed is None else int(ep.text_embed.shape[1]),
        "state_shape": None if ep.states is None else [int(s) for s in ep.states.shape[1:]],
        "conditioning": {k: getattr(ep, k) is not None for k in OPTIONAL_FIELDS},
    }


class DatasetWriter:
    """Write one split of a dataset: ``out_dir/<split>/ep_000000.npz`` ... and ``out_dir/index.json``.

    Several writers (one per split) may build the same dataset one after the other; each merges its
    split into index.json on `close`. A split that already exists (in the index, or as episode
    files on disk) is refused unless ``overwrite=True``, which deletes that split's episode files
    first. Every episode is checked on `add`; all episodes of a split must share views, image size,
    the conditioning present, the action, embedding and state sizes.
    """

    def __init__(self, out_dir: str | os.PathLike, split: str, overwrite: bool = False,
                 meta: Optional[dict] = None):
        if not _SPLIT_RE.match(split):
            raise DataError(f"split name {split!r}: use letters, digits, '_', '-' or '.'")
        self.out_dir = Path(out_dir)
        self.split = split
        self.meta = dict(meta or {})
        self._dir = self.out_dir / split
        ip = self.out_dir / INDEX_FILE
        existing = read_index(self.out_dir)["splits"].get(split) if ip.exists() else None
        files = sorted(p for p in self._dir.glob("ep_*.npz")) if self._dir.is_dir() else []
        if existing is not None or files:
            n = len(existing["episodes"]) if existing else len(files)
            if not overwrite:
                raise FileExistsError(f"{self._dir}: split {split!r} already exists ({n} episodes); "
                                      "pass overwrite=True (--overwrite) to replace it")
            for p in files:
                p.unlink()
        self._dir.mkdir(parents=True, exist_ok=True)
        self._episodes: list[dict] = []
        self._sig: Optional[dict] = None
        self._written: list[Path] = []
        self._closed = False

    def __len__(self) -> int:
        return len(self._episodes)

    def add(self, episode: Episode, name: Optional[str] = None) -> Path:
        """Check and write one episode; returns its path. `name` (or meta["name"]) labels it."""
        if self._closed:
            raise RuntimeError(f"DatasetWriter({self._dir}) is closed")
        i = len(self._episodes)
        name = name or episode.meta.get("name") or f"{self.split}/{i}"
        where = f"{self.split} episode {i} ({name})"
        ep = episode.checked(where)
        sig = _signature(ep)
        if self._sig is None:
            self._sig = sig
        else:
            for key, val in sig.items():
                if val != self._sig[key]:
                    raise DataError(f"{where}: {key} is {val} but earlier episodes of split {self.split!r} "
                                    f"have {self._sig[key]}")
        fname = f"ep_{i:06d}.npz"
        self._written.append(self._dir / fname)
        save_episode(self._dir / fname, ep)
        self._episodes.append({"file": f"{self.split}/{fname}", "length": ep.length, "name": str(name)})
        return self._dir / fname

    def close(self) -> None:
        """Merge this split into index.json (re-read, so that other splits written meanwhile stay)."""
        if self._closed:
            return
        self._closed = True
        ip = self.out_dir / INDEX_FILE
        index = read_index(self.out_dir) if ip.exists() else {
            "format": FORMAT_NAME, "version": FORMAT_VERSION, "meta": {}, "splits": {}}
        index["meta"].update(self.meta)
        sig = self._sig or {"views": None, "height": None, "width": None, "action_dim": None,
                            "text_embed_dim": None, "state_shape": None,
                            "conditioning": {k: False for k in OPTIONAL_FIELDS}}
        index["splits"][self.split] = {
            "episodes": self._episodes,
            "num_episodes": len(self._episodes),
            "num_frames": int(sum(e["length"] for e in self._episodes)),
            **sig,
        }
        _write_json_atomic(ip, index)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:  # leave the index as it was and remove what this writer wrote
            self._closed = True
            for p in self._written:
                p.unlink(missing_ok=True)


def prepare_output(out_dir: str | os.PathLike, overwrite: bool) -> None:
    """Before writing a whole dataset: refuse an existing one, or (overwrite) remove its splits.

    Only lpwm's own files are removed (index.json and <split>/ep_*.npz); the rest stays.
    """
    out = Path(out_dir)
    ip = out / INDEX_FILE
    if not ip.exists():
        return
    if not overwrite:
        raise FileExistsError(f"{out}: a dataset already exists here; pass --overwrite "
                              "(overwrite=True) to replace it")
    try:
        splits = list(read_index(out)["splits"])
    except DataError:
        splits = []
    for split in splits:
        d = out / split
        if d.is_dir():
            for p in d.glob("ep_*.npz"):
                p.unlink()
    ip.unlink()
    cache = out / ".cache"
    if cache.is_dir():
        shutil.rmtree(cache)


@contextmanager
def building(out_dir: str | os.PathLike, overwrite: bool):
    """Context for writing a whole dataset: `prepare_output` first; if the body fails, everything
    it wrote (index.json and the indexed episode files) is removed, so a rerun starts clean."""
    prepare_output(out_dir, overwrite)
    try:
        yield Path(out_dir)
    except BaseException:
        ip = Path(out_dir) / INDEX_FILE
        if ip.exists():
            try:
                root = Path(out_dir)
                for split, info in read_index(out_dir)["splits"].items():
                    for e in check_split(root, split, info)["episodes"]:
                        (root / e["file"]).unlink(missing_ok=True)
            finally:
                ip.unlink(missing_ok=True)
        raise


def write_dataset(out_dir: str | os.PathLike, splits: dict[str, list[Episode]], overwrite: bool = False,
                  meta: Optional[dict] = None) -> Path:
    """Write in-memory episodes, ``{split: [Episode, ...]}``, as a dataset; returns out_dir."""
    with building(out_dir, overwrite):
        for split, episodes in splits.items():
            with DatasetWriter(out_dir, split, overwrite=overwrite, meta=meta) as w:
                for ep in episodes:
                    w.add(ep)
    return Path(out_dir)


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------

@dataclass
class ValidationReport:
    """Outcome of `validate_dataset`: errors and warnings (each names the file), per-split stats."""

    root: str
    errors: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    splits: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.errors

    def raise_if_invalid(self) -> ValidationReport:
        if self.errors:
            more = f" (+{len(self.errors) - 10} more)" if len(self.errors) > 10 else ""
            raise DataError(f"{self.root}: invalid dataset:\n  " + "\n  ".join(self.errors[:10]) + more)
        return self

    def format(self) -> str:
        lines = [f"dataset {self.root}"]
        for split, s in self.splits.items():
            cond = [k for k, v in (s.get("conditioning") or {}).items() if v] or ["none"]
            lens = s.get("lengths") or [0]
            lines.append(f"  {split}: {s['num_episodes']} episodes, {s['num_frames']} frames "
                         f"(length {min(lens)}-{max(lens)}), views {s.get('views')}, "
                         f"{s.get('height')}x{s.get('width')}, conditioning: {', '.join(cond)}")
            for key in ("action_dim", "text_embed_dim", "state_shape"):
                if s.get(key) is not None:
                    lines.append(f"    {key}: {s[key]}")
        lines += [f"  warning: {w}" for w in self.warnings]
        lines += [f"  error: {e}" for e in self.errors]
        lines.append("  valid" if self.ok else f"  INVALID ({len(self.errors)} errors)")
        return "\n".join(lines)


def validate_dataset(path: str | os.PathLike, check_files: bool = True) -> ValidationReport:
    """Check a dataset; returns a report (never raises for bad data: see `.raise_if_invalid()`).

    Checks the index, then (check_files) opens every episode file fully: present, readable, not
    truncated or corrupt, dtypes and shapes right, frames/actions/done/states of equal length,
    length as indexed, and the same shapes and conditioning as the split's header. Empty splits are
    errors; episode files on disk that the index does not list are warnings.
    """
    root = Path(path)
    if root.name == INDEX_FILE:
        root = root.parent
    rep = ValidationReport(str(root))
    try:
        index = read_index(root)
    except (DataError, FileNotFoundError) as e:
        rep.errors.append(str(e))
        return rep
    rep.meta = index.get("meta", {})
    if not index["splits"]:
        rep.errors.append(f"{root / INDEX_FILE}: the index lists no splits")
    for split, info in index["splits"].items():
        _validate_split(root, split, info, rep, check_files)
    return rep


def _validate_split(root: Path, split: str, info: dict, rep: ValidationReport, check_files: bool) -> None:
    try:
        check_split(root, split, info)
    except DataError as e:
        rep.errors.append(str(e))
        return
    eps = info["episodes"]
    header = {k: info.get(k) for k in ("views", "height", "width", "action_dim", "text_embed_dim",
                                        "state_shape", "conditioning")}
    rep.splits[split] = {"num_episodes": len(eps), "num_frames": int(sum(e["length"] for e in eps)),
                         "lengths": [e["length"] for e in eps], **header}
    if not eps:
        rep.errors.append(f"{root / split}: split {split!r} has no episodes")
    listed = set()
    for entry in eps:
        f = root / entry["file"]
        listed.add(f.name)
        if not check_files:
            if not f.is_file():
                rep.errors.append(f"{f}: episode file is missing")
            continue
        try:
            check_episode(load_episode(f), f, entry["length"], header, split)
        except DataError as e:
            rep.errors.append(str(e))
    d = root / split
    if d.is_dir():
        orphans = sorted(p.name for p in d.iterdir() if _EP_RE.match(p.name) and p.name not in listed)
        if orphans:
            rep.warnings.append(f"{d}: {len(orphans)} episode files not in the index "
                                f"(e.g. {orphans[0]}); they are ignored")
