"""Small helpers of the simulator-based generators (physics2d, obj3d, pusher, ogbench_gen).

Splits, per-episode generators and the write loop are `lpwm.data.generators.common`'s; this adds
the argument checks those generators share and the per-episode seed they hand to simulators.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Optional

import numpy as np

from lpwm.data.generators.common import check_options, write_generated


def check_sizes(generator: str, frames: int, image_size: int, min_frames: int = 2) -> None:
    """ValueError naming the argument when frames or image_size is out of range."""
    if int(frames) < min_frames:
        raise ValueError(f"{generator}: frames must be >= {min_frames}, got {frames}")
    if not 8 <= int(image_size) <= 1024:
        raise ValueError(f"{generator}: image_size must be in [8, 1024], got {image_size}")


def int_range(generator: str, name: str, value, lo: int, hi: int) -> tuple[int, int]:
    """An option given as an int or an inclusive [min, max] pair, checked to lie in [lo, hi]."""
    pair = (value, value) if np.isscalar(value) else tuple(value)
    if len(pair) != 2 or not all(isinstance(v, (int, float, np.number)) and float(v).is_integer() for v in pair):
        raise ValueError(f"{generator}: option {name!r} must be an int or a [min, max] pair, got {value!r}")
    a, b = int(pair[0]), int(pair[1])
    if not lo <= a <= b <= hi:
        raise ValueError(f"{generator}: option {name!r} must satisfy {lo} <= min <= max <= {hi}, got {value!r}")
    return a, b


def float_range(generator: str, name: str, value) -> tuple[float, float]:
    """A positive option given as a number or a [min, max] pair."""
    pair = (value, value) if np.isscalar(value) else tuple(value)
    if len(pair) != 2 or not all(isinstance(v, (int, float, np.number)) for v in pair) \
            or not 0 < pair[0] <= pair[1]:
        raise ValueError(f"{generator}: option {name!r} must be > 0 or a [min, max] pair with "
                         f"0 < min <= max, got {value!r}")
    return float(pair[0]), float(pair[1])


def resolve(generator: str, options: dict, defaults: dict) -> dict:
    """Options over defaults (unknown names refused, command-line strings converted; a range
    option also reads "min,max")."""
    opts = dict(options)
    for key, value in options.items():
        if isinstance(value, str) and isinstance(defaults.get(key), (list, tuple)):
            try:
                opts[key] = [float(v) if "." in v else int(v) for v in value.split(",")]
            except ValueError:
                raise ValueError(f"{generator}: option {key}={value!r}: expected min,max numbers") from None
    return check_options(opts, defaults, generator)


def public_options(opts: dict, defaults: dict) -> dict:
    """The user-facing options as JSON-able values, for the dataset's meta."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in opts.items() if k in defaults}


def run(generator: str, out_dir, episodes: int, seed: int, split_fracs: Sequence[float],
        overwrite: bool, make: Callable[[int], object], meta: Optional[dict] = None) -> dict:
    """Write the dataset; make(episode_seed) -> Episode. Episode i's seed is drawn from its own
    generator (`common.episode_rngs`), so it does not depend on the number of episodes."""
    def make_episode(i: int, rng: np.random.Generator):
        ep_seed = int(rng.integers(2**31 - 1))
        ep = make(ep_seed)
        ep.meta.update(generator=generator, index=i, seed=ep_seed)
        return ep

    return write_generated(out_dir, make_episode, int(episodes), int(seed), split_fracs, overwrite,
                           desc=generator, meta={"generator": generator, "seed": int(seed), **(meta or {})})
