"""Readers that convert the published forms of the paper's datasets to lpwm's episode format.

Each reader is ``convert_<kind>(root, out_dir, image_size=<paper size>, overwrite=False,
skip_bad=False, progress=True, **options) -> BuildReport``; its module docstring gives the layout
it expects. The dataset root comes from the command line (`lpwm data convert KIND SRC --out DIR`)
or from the environment variable LPWM_<KIND>_ROOT (for example LPWM_OBJ3D_ROOT), never from a
file in the repository. Modules are imported only when used.
"""
from __future__ import annotations

import importlib
import inspect

from lpwm.data.build import BuildReport

# kind -> (module, function, default image size or None for native, one-line description)
_READERS = {
    "obj3d": ("frames", "convert_obj3d", 128, "OBJ3D: root/{train,val,test}/<n>/test_<t>.png"),
    "phyre": ("frames", "convert_phyre", 128, "PHYRE: root/{train,valid,test}/<n>/<t>.png (cut, pad, invert)"),
    "mario": ("frames", "convert_mario", 128, "Mario: root/{train,val}/<n>/<t>.png"),
    "sketchy": ("robot", "convert_sketchy", 128, "Sketchy: root/<split>/{demos,rollouts}/<ep>/ PNG + .pt actions"),
    "bair": ("robot", "convert_bair", 128, "BAIR 128: root/<split>/<n>/<t>.png + actions/dones/rewards.pkl"),
    "bair64": ("robot", "convert_bair64", 64, "BAIR 64: root/{train,test}/traj_a_to_b/<n>/<t>.png + csv"),
    "bridge": ("language", "convert_bridge", 128,
               "Bridge: root/<split>/<ep>/frame_t.png, metadata_t.pt, instruction.pt"),
    "langtable": ("language", "convert_langtable", 128, "LanguageTable: as Bridge, 2-d actions"),
    "panda": ("robot", "convert_panda", 128, "PandaPush: root/<task>/{view1,view2}/<ep>/ PNG + metadata .pt"),
    "ogbench": ("arrays", "convert_ogbench", None, "OGBench: .npz (observations, actions, terminals)"),
    "balls-h5": ("arrays", "convert_balls_h5", None, "Balls: root/{train,val,test}.hdf5 (imgs, positions, ...)"),
}


def names() -> list[str]:
    return list(_READERS)


def _entry(kind: str):
    if kind not in _READERS:
        raise ValueError(f"unknown dataset kind {kind!r}; choose one of: {', '.join(_READERS)}")
    return _READERS[kind]


def env_var(kind: str) -> str:
    """The environment variable that may hold the root of dataset `kind`."""
    _entry(kind)
    return f"LPWM_{kind.upper().replace('-', '_')}_ROOT"


def describe(kind: str) -> str:
    return _entry(kind)[3]


def get(kind: str):
    """The convert function of `kind`."""
    mod, fn, _, _ = _entry(kind)
    return getattr(importlib.import_module(f"lpwm.data.readers.{mod}"), fn)


def convert(kind: str, src, out_dir, image_size=None, overwrite: bool = False, skip_bad: bool = False,
            progress: bool = True, **options) -> BuildReport:
    """Convert dataset `kind` at src into out_dir; image_size None = the paper's size for it.
    Unknown options raise ValueError listing the reader's options."""
    fn = get(kind)
    params = inspect.signature(fn).parameters
    fixed = {"root", "out_dir", "image_size", "overwrite", "skip_bad", "progress"}
    allowed = {k: p.default for k, p in params.items() if k not in fixed}
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        listed = ", ".join(f"{k}={v!r}" for k, v in allowed.items()) or "none"
        raise ValueError(f"{kind}: unknown option(s) {', '.join(unknown)}; options: {listed}")
    options = {k: _typed_option(kind, k, v, allowed[k]) for k, v in options.items()}
    size = _entry(kind)[2] if image_size is None else int(image_size)
    return fn(src, out_dir, image_size=size, overwrite=overwrite, skip_bad=skip_bad, progress=progress, **options)


def _typed_option(kind: str, key: str, value, default):
    """`value` as the type of the option's default (text from the command line is converted);
    ValueError naming the option when it is of another type."""
    from lpwm.data.generators.common import check_options

    value = check_options({key: value}, {key: default}, f"{kind}")[key]
    if default is None or value is None:
        return value
    want = type(default)
    ok = isinstance(value, want) and not (isinstance(value, bool) and want is not bool)
    if want is float and isinstance(value, int) and not isinstance(value, bool):
        value, ok = float(value), True
    if not ok:
        raise ValueError(f"{kind}: option {key}={value!r}: expected {want.__name__} "
                         f"(the default is {default!r})")
    return value
