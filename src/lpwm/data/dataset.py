"""Training windows and whole episodes from an lpwm dataset, batched as `lpwm.types.Batch`.

All episodes of a split are loaded once into one uint8 array of frames [F, V, H, W, 3] (F = the
sum of the episode lengths), in RAM or as a memory-mapped .npy cache, so a window is a slice and a
batch is one gather. Everything stays uint8 until the model side converts it (`Batch.images()`).

Window count ("continuous indexing", as the reference): a window is T+1 = `window` frames, taken
at every offset of every episode, so an episode of L frames gives L - window + 1 = L - T windows
(the reference's ``seq_per_episode = EP_LEN - sample_length + 1`` with sample_length = T+1).
The reference used one EP_LEN for all episodes of a dataset and shifted windows that ran past a
shorter episode back into it (duplicating its last window); here each episode gives exactly its
own L - T windows.
"""
from __future__ import annotations

import json
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch.utils.data import Dataset

from lpwm.data.format import DataError, check_episode, load_episode, split_info
from lpwm.types import Batch

_SHORT_POLICIES = ("error", "skip", "pad")
SHORT_HINT = ("the window is the model's horizon + 1 frames: lower model.world.horizon, use longer "
              "episodes, or, from Python, WindowDataset(short='skip') to leave such episodes out "
              "or short='pad' to pad them")


class _SplitStore:
    """One split concatenated: frames [F, V, H, W, 3] uint8 and per-frame / per-episode arrays.

    starts: int64 [E+1], episode e holds frames starts[e]:starts[e+1].
    real_end: int64 [E], one past the last real frame of each episode (frames after the first
        done=True are padding that the episode file already carries).
    actions [F, A] float32, states [F, N, S] float32, done / valid [F] bool, goal [E, V, H, W, 3]
    uint8, text_embed: list of E arrays [K_e, E_dim], instruction: list of E str.
    """

    def __init__(self, root, split: str, views: Optional[Sequence[int]], in_memory: bool,
                 cache_dir=None, exclude_shorter_than: int = 0, error_shorter_than: int = 0):
        self.root = Path(root)
        info = split_info(root, split)
        self.header = info
        entries = list(info["episodes"])
        self.excluded: list = []
        keep = []
        if not entries:
            raise DataError(f"{self.root}: split {split!r} has no episodes")
        for e in entries:
            name = e.get("name", e["file"])
            if e["length"] < error_shorter_than:
                raise DataError(f"{self.root / e['file']} ({name}): {e['length']} frames, shorter than "
                                f"the window of {error_shorter_than} frames ({SHORT_HINT})")
            if e["length"] < exclude_shorter_than:
                self.excluded.append((name, e["length"]))
            else:
                keep.append(e)
        if not keep:
            raise DataError(f"{self.root}: split {split!r} has no usable episodes: all "
                            f"{len(self.excluded)} are shorter than the window of "
                            f"{exclude_shorter_than} frames")
        self.entries = keep
        V = info["views"]
        self.views = list(range(V)) if views is None else [int(v) for v in views]
        bad = [v for v in self.views if not 0 <= v < V]
        if bad:
            raise DataError(f"{self.root}: split {split!r} has {V} views; views {bad} do not exist")
        lengths = np.array([e["length"] for e in keep], dtype=np.int64)
        self.starts = np.concatenate([[0], np.cumsum(lengths)])
        F = int(self.starts[-1])
        cond = info["conditioning"]
        H, W = info["height"], info["width"]
        frame_shape = (F, len(self.views), H, W, 3)
        cache = None if in_memory else self._cache_path(cache_dir, split)
        cached = cache is not None and self._cache_valid(cache)
        if in_memory:
            self.frames = np.empty(frame_shape, dtype=np.uint8)
        elif cached:
            self.frames = np.load(cache[0], mmap_mode="r")
        else:  # built under a private name, then renamed: concurrent builders (DDP ranks) are safe
            cache[0].parent.mkdir(parents=True, exist_ok=True)
            building = cache[0].with_name(f"{cache[0].stem}.{os.getpid()}.tmp.npy")
            self.frames = np.lib.format.open_memmap(building, mode="w+", dtype=np.uint8, shape=frame_shape)
        A, SS = info["action_dim"], info["state_shape"]
        self.actions = np.zeros((F, A), np.float32) if cond["actions"] else None
        self.states = np.zeros((F, *SS), np.float32) if cond["states"] else None
        self.done = np.zeros(F, np.bool_)
        self.goal = np.zeros((len(keep), len(self.views), H, W, 3), np.uint8) if cond["goal"] else None
        self.text_embed = [] if cond["text_embed"] else None
        self.instruction = [] if cond["instruction"] else None
        self.names = [e.get("name", e["file"]) for e in keep]
        fields = None if (in_memory or not cached) else [k for k, v in cond.items() if v]
        for i, e in enumerate(keep):
            path = self.root / e["file"]
            ep = load_episode(path, fields)
            if fields is not None:  # frames come from the cache: check the rest against the header
                ep.frames = np.broadcast_to(np.zeros((), np.uint8), (e["length"], *ep.frames.shape[1:]))
            ep = check_episode(ep, path, e["length"], info, split)  # what `lpwm data info` checks
            s, t = self.starts[i], self.starts[i + 1]
            if fields is None:
                self.frames[s:t] = ep.frames[:, self.views]
            for name in ("actions", "states"):
                dst = getattr(self, name)
                if dst is not None:
                    dst[s:t] = getattr(ep, name)
            self.done[s:t] = ep.done if ep.done is not None else False
            self.done[t - 1] = True  # the last frame of an episode is its last real frame at the latest
            if self.goal is not None:
                self.goal[i] = ep.goal[self.views]
            if self.text_embed is not None:
                self.text_embed.append(ep.text_embed)
            if self.instruction is not None:
                self.instruction.append(ep.instruction or "")
        if cache is not None and not cached:
            self.frames.flush()
            del self.frames
            os.replace(building, cache[0])
            key_tmp = cache[1].with_name(f"{cache[1].name}.{os.getpid()}.tmp")
            key_tmp.write_text(json.dumps(self._cache_key()))
            os.replace(key_tmp, cache[1])
            self.frames = np.load(cache[0], mmap_mode="r")
        # frames after the first done of an episode are padding carried by the file
        first_done = np.array([s + int(np.argmax(self.done[s:t]))
                               for s, t in zip(self.starts[:-1], self.starts[1:], strict=True)])
        self.real_end = first_done + 1
        self.valid = np.ones(F, np.bool_)
        for e in range(len(keep)):
            self.valid[self.real_end[e]:self.starts[e + 1]] = False

    def _cache_path(self, cache_dir, split: str):
        d = Path(cache_dir) if cache_dir else self.root / ".cache"
        tag = f"{split}-views{'-'.join(map(str, self.views))}"
        return d / f"{tag}-frames.npy", d / f"{tag}-frames.json"

    def _cache_key(self) -> dict:
        files = []
        for e in self.entries:
            st = os.stat(self.root / e["file"])
            files.append([e["file"], st.st_size, st.st_mtime_ns])
        return {"files": files, "views": self.views}

    def _cache_valid(self, cache) -> bool:
        try:
            return cache[0].exists() and json.loads(cache[1].read_text()) == self._cache_key()
        except (OSError, json.JSONDecodeError):
            return False

    def gather(self, ep: np.ndarray, first: np.ndarray, length: int, goal_mode: str = "episode",
               max_goal_dist: Optional[int] = None) -> dict:
        """Stacked items: episodes ep [B] from frame offset first [B], `length` frames each.

        Frames past an episode's end repeat its last frame (actions 0, done True, valid False).
        Returns numpy arrays: frames [B, L, V, H, W, 3], actions [B, L, A], states [B, L, N, S],
        done / valid [B, L], goal [B, V, H, W, 3]; lists text_embed / instruction of B entries.
        """
        base = self.starts[ep]
        end = self.starts[ep + 1]
        idx = base[:, None] + first[:, None] + np.arange(length)[None, :]
        inside = idx < end[:, None]
        idx = np.minimum(idx, end[:, None] - 1)
        flat = idx.reshape(-1)
        out = {"frames": self.frames[flat].reshape(len(ep), length, *self.frames.shape[1:]),
               "done": self.done[idx] | ~inside, "valid": self.valid[idx] & inside,
               "episode": ep, "offset": first}
        if self.actions is not None:
            out["actions"] = np.where(inside[..., None], self.actions[idx], 0.0).astype(np.float32)
        if self.states is not None:
            out["states"] = self.states[idx]
        if goal_mode == "future":
            out["goal"] = self.frames[self._future_goal(ep, idx[:, -1] + 1, max_goal_dist)]
        elif self.goal is not None:
            out["goal"] = self.goal[ep]
        if self.text_embed is not None:
            out["text_embed"] = [self.text_embed[e] for e in ep]
        if self.instruction is not None:
            out["instruction"] = [self.instruction[e] for e in ep]
        return out

    def _future_goal(self, ep: np.ndarray, after: np.ndarray, max_dist: Optional[int]) -> np.ndarray:
        """A real frame after the window, uniform in [after, min(after + max_dist, last real)]
        (the reference's goal sampling for PandaPush / OGBench); the last real frame when the
        window reaches the end. Uses torch's RNG, so it follows torch.manual_seed and differs per
        DataLoader worker."""
        last = self.real_end[ep] - 1
        hi = last if max_dist is None else np.minimum(after + max_dist, last)
        lo = np.minimum(after, last)
        u = torch.rand(len(ep), dtype=torch.float64).numpy()
        return lo + np.floor(u * (np.maximum(hi, lo) - lo + 1)).astype(np.int64)


class WindowDataset(Dataset):
    """Training windows of `window` (= T+1) frames at every offset of every episode of a split.

    root: dataset folder; split: e.g. "train"; views: view indices to keep (None = all).
    in_memory: True loads all frames into RAM; False builds (once) and memory-maps a .npy cache in
        `cache_dir` (default root/.cache), rebuilt when the episode files change.
    short: what to do with an episode shorter than the window: "error" (default; the message
        names the episode), "skip" (excluded; `excluded` lists them and a warning gives the
        count) or "pad" (one window from frame 0, padded with its last frame, done=True and
        valid=False on the padding, as the reference pads Bridge/LanguageTable/PandaPush clips).
    goal: "episode" (the stored goal image) or "future" (a random real frame after the window, at
        most `max_goal_dist` frames after it, the reference's training goals for PandaPush and
        OGBench).

    Item i is a dict of numpy arrays: frames uint8 [window, V, H, W, 3], done / valid bool
    [window], and where present actions float32 [window, A], states [window, N, S], goal uint8
    [V, H, W, 3], text_embed [K, E], instruction str; plus episode / offset. Use `collate`
    (`__getitems__` gathers a whole batch at once; any other collate_fn still sees item dicts).
    """

    def __init__(self, root, split: str, window: int, views: Optional[Sequence[int]] = None,
                 in_memory: bool = True, short: str = "error", goal: str = "episode",
                 max_goal_dist: Optional[int] = None, cache_dir=None):
        if int(window) < 1:
            raise ValueError(f"window must be >= 1 frames, got {window}")
        if short not in _SHORT_POLICIES:
            raise ValueError(f"short must be one of {_SHORT_POLICIES}, got {short!r}")
        if goal not in ("episode", "future"):
            raise ValueError(f"goal must be 'episode' or 'future', got {goal!r}")
        self.window = int(window)
        self.goal_mode, self.max_goal_dist = goal, max_goal_dist
        self.store = _SplitStore(root, split, views, in_memory, cache_dir,
                                 exclude_shorter_than=self.window if short == "skip" else 0,
                                 error_shorter_than=self.window if short == "error" else 0)
        self.excluded = self.store.excluded
        if self.excluded:
            warnings.warn(f"{root} split {split!r}: {len(self.excluded)} episodes shorter than the window of "
                          f"{self.window} frames were excluded (see WindowDataset.excluded)", stacklevel=2)
        lengths = np.diff(self.store.starts)
        per_ep = np.maximum(lengths - self.window + 1, 1)  # a short (padded) episode gives one window
        self.windows_per_episode = per_ep
        self._ep = np.repeat(np.arange(len(lengths)), per_ep)
        self._offset = np.arange(len(self._ep)) - np.repeat(np.cumsum(per_ep) - per_ep, per_ep)

    def __len__(self) -> int:
        return len(self._ep)

    def __getitems__(self, indices) -> StackedItems:
        """Many windows in one gather (the DataLoader calls this for each batch)."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size and (idx.min() < -len(self) or idx.max() >= len(self)):
            raise IndexError(f"window index out of range for {len(self)} windows")
        return StackedItems(self.store.gather(self._ep[idx], self._offset[idx], self.window, self.goal_mode,
                                              self.max_goal_dist))

    def __getitem__(self, i: int) -> dict:
        return self.__getitems__([i])[0]


class EpisodeDataset(Dataset):
    """Whole episodes of a split (for val/test): item e holds all L_e frames of episode e, with the
    same keys as `WindowDataset` items; `collate` pads episodes of different length."""

    def __init__(self, root, split: str, views: Optional[Sequence[int]] = None, in_memory: bool = True,
                 cache_dir=None):
        self.store = _SplitStore(root, split, views, in_memory, cache_dir)
        self.lengths = np.diff(self.store.starts)

    def __len__(self) -> int:
        return len(self.lengths)

    def __getitem__(self, e: int) -> dict:
        if not -len(self) <= e < len(self):
            raise IndexError(f"episode index {e} out of range for {len(self)} episodes")
        e = e % len(self)
        ep = np.array([e])
        return StackedItems(self.store.gather(ep, np.zeros(1, np.int64), int(self.lengths[e])))[0]


class StackedItems(Sequence):
    """Items gathered at once: behaves as a list of item dicts (made on access, so any collate_fn
    works), while `collate` uses the stacked arrays in `.stacked` directly."""

    def __init__(self, stacked: dict):
        self.stacked = stacked

    def __len__(self) -> int:
        return len(self.stacked["frames"])

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        return {k: v[i] for k, v in self.stacked.items()}


def _pad_time(items: list, key: str, L: int, fill) -> np.ndarray:
    out = []
    for it in items:
        x = it[key]
        if len(x) < L:
            tail = (np.repeat(x[-1:], L - len(x), axis=0) if fill is None
                    else np.full((L - len(x), *x.shape[1:]), fill, x.dtype))
            x = np.concatenate([x, tail])
        out.append(x)
    return np.stack(out)


def _stack_items(items: list) -> dict:
    """List of item dicts (possibly of different lengths) -> one stacked dict, time-padded."""
    keys = set(items[0])
    for i, it in enumerate(items):
        if set(it) != keys:
            raise DataError(f"collate: item {i} has fields {sorted(set(it))}, item 0 has {sorted(keys)}")
    L = max(len(it["frames"]) for it in items)
    out = {"frames": _pad_time(items, "frames", L, None), "done": _pad_time(items, "done", L, True),
           "valid": _pad_time(items, "valid", L, False)}
    for key in ("actions", "states"):
        if key in keys:
            out[key] = _pad_time(items, key, L, 0.0 if key == "actions" else None)
    if "goal" in keys:
        out["goal"] = np.stack([it["goal"] for it in items])
    for key in ("text_embed", "instruction"):
        if key in keys:
            out[key] = [it[key] for it in items]
    return out


def collate(items) -> Batch:
    """Items (a list of item dicts, or the `StackedItems` of `WindowDataset.__getitems__`) -> Batch.

    frames uint8 [B, T, V, H, W, 3]; actions float32 [B, T, A]; text_embed float32 [B, K, E] padded
    with zeros to the longest K in the batch, text_mask bool [B, K] (True = real token);
    instruction list of B str; goal uint8 [B, V, H, W, 3]; done / valid bool [B, T]; states float32
    [B, T, N, S]. Absent fields are None.
    """
    b = items.stacked if isinstance(items, StackedItems) else _stack_items(list(items))
    t = torch.from_numpy
    text = mask = None
    if b.get("text_embed") is not None:
        embs = b["text_embed"]
        K = max(e.shape[0] for e in embs)
        text = torch.zeros(len(embs), K, embs[0].shape[1])
        mask = torch.zeros(len(embs), K, dtype=torch.bool)
        for i, e in enumerate(embs):
            text[i, : e.shape[0]] = t(e)
            mask[i, : e.shape[0]] = True
    return Batch(
        frames=t(np.ascontiguousarray(b["frames"])),
        actions=t(b["actions"]) if "actions" in b else None,
        text_embed=text, text_mask=mask,
        instruction=list(b["instruction"]) if "instruction" in b else None,
        goal=t(np.ascontiguousarray(b["goal"])) if "goal" in b else None,
        done=t(b["done"]), valid=t(b["valid"]),
        states=t(b["states"]) if "states" in b else None,
    )
