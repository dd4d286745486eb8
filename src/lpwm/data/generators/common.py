"""Shared by generators: split sizes, per-episode seeds, and the write loop with a progress bar."""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Optional

import numpy as np

from lpwm.data.build import build_dataset, plan_from_function
from lpwm.data.format import Episode

SPLITS = ("train", "val", "test")


def split_counts(n: int, fracs: Sequence[float]) -> dict[str, int]:
    """Episodes per split for n episodes and fractions (train, val, test), rounded half up.

    val and test get round(n * frac); train gets the rest (and keeps at least one episode when
    its fraction is > 0). Splits with 0 episodes are left out of the result.
    """
    if len(fracs) != 3 or any(f < 0 for f in fracs) or sum(fracs) <= 0:
        raise ValueError(f"split fractions must be three non-negative numbers (train, val, test), got {tuple(fracs)}")
    if n < 1:
        raise ValueError(f"episodes must be >= 1, got {n}")
    total = float(sum(fracs))
    f_train, f_val, f_test = (f / total for f in fracs)
    val = int(np.floor(n * f_val + 0.5))
    test = int(np.floor(n * f_test + 0.5))
    if f_train > 0:
        while n - val - test < 1:
            if test >= val and test > 0:
                test -= 1
            else:
                val -= 1
    else:
        val = n - test
    counts = {"train": n - val - test, "val": val, "test": test}
    return {k: v for k, v in counts.items() if v > 0}


def episode_rngs(seed: int, n: int) -> list[np.random.Generator]:
    """n independent generators from one seed: episode i is the same whatever n is."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(n)]


def parse_split(text: str) -> tuple[float, float, float]:
    """'0.8,0.1,0.1' -> (0.8, 0.1, 0.1); ValueError naming the text otherwise."""
    try:
        parts = tuple(float(x) for x in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3:
        raise ValueError(f"--split {text!r}: expected three fractions train,val,test such as 0.8,0.1,0.1")
    return parts  # type: ignore[return-value]


def write_generated(out_dir, make_episode: Callable[[int, np.random.Generator], Episode], episodes: int,
                    seed: int, split_fracs: Sequence[float], overwrite: bool, desc: str,
                    meta: Optional[dict] = None, progress: bool = True) -> dict:
    """Make `episodes` episodes with make_episode(i, rng_i), the first ones train, then val, test.

    Refuses an existing dataset unless overwrite. Returns a report: splits (= episodes, episodes
    per split), frames, seconds, frames_per_s.
    """
    counts = split_counts(episodes, split_fracs)
    rngs = episode_rngs(seed, episodes)
    plan = plan_from_function(counts, lambda i: make_episode(i, rngs[i]))
    rep = build_dataset(out_dir, plan, overwrite=overwrite, meta=meta, desc=desc, progress=progress)
    return {"out_dir": str(out_dir), "splits": rep.splits, "episodes": rep.splits, "frames": rep.frames,
            "seconds": rep.seconds,
            "frames_per_s": rep.frames_per_s}


def check_options(options: dict, allowed: dict, where: str) -> dict:
    """Merge options over defaults `allowed`; ValueError naming an unknown option. Values given as
    strings (from the command line) are converted to the default's type."""
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(f"{where}: unknown option(s) {', '.join(unknown)}; options are: "
                         + ", ".join(f"{k}={v!r}" for k, v in allowed.items()))
    out = dict(allowed)
    for k, v in options.items():
        d = allowed[k]
        if isinstance(v, str) and not isinstance(d, str) and d is not None:
            v = _from_text(v, d, f"{where}: option {k}={v!r}")
        out[k] = v
    return out


def _from_text(text: str, default, where: str):
    if isinstance(default, bool):
        low = text.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{where}: expected true or false")
    try:
        return type(default)(text)
    except ValueError:
        raise ValueError(f"{where}: expected {type(default).__name__}") from None


def visible_masks(cover: np.ndarray) -> np.ndarray:
    """bool [T, N, H, W] coverage of objects drawn in index order (later in front) -> the pixels
    where each object is visible (not covered by a later one)."""
    visible = cover.copy()
    for i in range(cover.shape[1] - 1):
        visible[:, i] &= ~cover[:, i + 1:].any(1)
    return visible


def disc_masks(states: np.ndarray, image_size: int, y: int = 0, x: int = 1, radius: int = 4,
               present: Optional[int] = None) -> np.ndarray:
    """bool [T, N, S, S]: discs from states [T, N, ·] holding centres (y, x) in [-1, 1] and the
    radius in the same units (the pixel centres within the radius); objects drawn in index order.
    With `present`, rows whose present flag is 0 are empty."""
    c = (np.arange(image_size) + 0.5) / image_size * 2 - 1
    dy = c[None, None, :, None] - states[:, :, y, None, None]
    dx = c[None, None, None, :] - states[:, :, x, None, None]
    cover = dy ** 2 + dx ** 2 <= states[:, :, radius, None, None] ** 2
    if present is not None:
        cover &= states[:, :, present, None, None] > 0.5
    return visible_masks(cover)
