"""Dataset generators by name, imported only when used.

Every generator module exposes::

    generate(out_dir, episodes, frames, image_size=64, seed=0, split_fracs=(0.8, 0.1, 0.1),
             overwrite=False, **options) -> dict   # a report: splits, frames, seconds, ...

writing an lpwm dataset (lpwm.data.format) with a tqdm progress bar. Where one module serves
several names, the registry passes the variant as a preset option (below); options given by the
caller override presets.

| name             | module                              | preset options     |
|------------------|-------------------------------------|--------------------|
| balls            | lpwm.data.generators.balls          |                    |
| balls-stochastic | lpwm.data.generators.balls          | stochastic=True    |
| balls-action     | lpwm.data.generators.balls          | controlled=True    |
| physics2d        | lpwm.data.generators.physics2d      |                    |
| obj3d            | lpwm.data.generators.obj3d          |                    |
| sprites          | lpwm.data.generators.sprites        |                    |
| pusher           | lpwm.data.generators.pusher         |                    |
| ogbench-scene    | lpwm.data.generators.ogbench_gen    | task="scene"       |
| ogbench-cube     | lpwm.data.generators.ogbench_gen    | task="cube"        |
"""
from __future__ import annotations

import functools
import importlib
from collections.abc import Callable

_REGISTRY: dict[str, tuple[str, dict]] = {
    "balls": ("lpwm.data.generators.balls", {}),
    "balls-stochastic": ("lpwm.data.generators.balls", {"stochastic": True}),
    "balls-action": ("lpwm.data.generators.balls", {"controlled": True}),
    "physics2d": ("lpwm.data.generators.physics2d", {}),
    "obj3d": ("lpwm.data.generators.obj3d", {}),
    "sprites": ("lpwm.data.generators.sprites", {}),
    "pusher": ("lpwm.data.generators.pusher", {}),
    "ogbench-scene": ("lpwm.data.generators.ogbench_gen", {"task": "scene"}),
    "ogbench-cube": ("lpwm.data.generators.ogbench_gen", {"task": "cube"}),
    "phyre": ("lpwm.data.generators.phyre_real", {}),
}


def names() -> list[str]:
    """All registered generator names."""
    return list(_REGISTRY)


def module_name(name: str) -> str:
    """The module that implements generator `name`; ValueError listing the names otherwise."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown generator {name!r}; choose one of: {', '.join(_REGISTRY)}")
    return _REGISTRY[name][0]


def get(name: str) -> Callable:
    """`generate` of generator `name` with its preset options bound (imports the module now)."""
    mod_name = module_name(name)
    try:
        mod = importlib.import_module(mod_name)
    except ModuleNotFoundError as e:
        if (e.name or "lpwm").split(".")[0] == "lpwm":
            raise  # a part of lpwm itself is missing: a broken installation, not a choice
        raise ValueError(f"generator {name!r} needs the package {e.name!r}, which is not installed "
                         "(the simulators come with `pip install lpwm[sim]`)") from None
    presets = _REGISTRY[name][1]
    return functools.partial(_call, mod.generate, presets) if presets else mod.generate


def _call(fn: Callable, presets: dict, *args, **kwargs):
    return fn(*args, **{**presets, **kwargs})


def generate(name: str, out_dir, episodes: int, frames: int, **kwargs) -> dict:
    """Run generator `name` (see the module docstring for the arguments)."""
    return get(name)(out_dir, episodes, frames, **kwargs)
