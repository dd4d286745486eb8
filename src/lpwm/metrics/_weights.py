"""Locating pretrained weight files on disk; nothing here downloads.

Every network in `lpwm.metrics` is looked up in the same order: an explicit path argument, then an
environment variable, then fixed candidate locations (a file shipped inside an installed package, the
torch hub cache). When none exists, `WeightsNotFoundError` says which file to provide and where.
"""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Iterable, Optional, Union

PathLike = Union[str, os.PathLike]


class WeightsNotFoundError(FileNotFoundError):
    """A pretrained weight file is missing. The message names the file and where to put it."""


def package_file(package: str, relpath: str) -> Optional[Path]:
    """Path of `relpath` inside an installed package, or None; the package is never imported.

    `importlib.util.find_spec` only reads the import system's metadata, so packages whose
    `__init__` pulls heavy dependencies (jax, TensorFlow) can still serve their data files.
    """
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    for root in spec.submodule_search_locations:
        candidate = Path(root) / relpath
        if candidate.is_file():
            return candidate
    return None


def torch_hub_checkpoint(filename: str) -> Path:
    """Where torch hub keeps a downloaded checkpoint: $TORCH_HOME/hub/checkpoints/<filename>.

    TORCH_HOME defaults to $XDG_CACHE_HOME/torch, i.e. ~/.cache/torch.
    """
    cache = os.environ.get("XDG_CACHE_HOME", os.path.join(os.path.expanduser("~"), ".cache"))
    torch_home = os.environ.get("TORCH_HOME", os.path.join(cache, "torch"))
    return Path(torch_home) / "hub" / "checkpoints" / filename


def resolve_file(
    explicit: Optional[PathLike],
    env_var: Optional[str],
    candidates: Iterable[Optional[Path]],
    what: str,
    how_to_get: str,
) -> Path:
    """Return the first existing file among `explicit`, `$env_var` and `candidates`.

    An explicit path or a set environment variable that points nowhere is an error (it is never
    silently replaced by a default). `what` names the file, `how_to_get` says where it comes from;
    both go into the error message.
    """
    if explicit is not None and str(explicit) != "":
        path = Path(explicit).expanduser()
        if not path.is_file():
            raise WeightsNotFoundError(f"{what}: no file at {path} (given as an argument). {how_to_get}")
        return path
    if env_var and os.environ.get(env_var):
        path = Path(os.environ[env_var]).expanduser()
        if not path.is_file():
            raise WeightsNotFoundError(f"{what}: no file at {path} (from ${env_var}). {how_to_get}")
        return path
    tried = []
    for candidate in candidates:
        if candidate is None:
            continue
        if candidate.is_file():
            return candidate
        tried.append(str(candidate))
    where = f" Looked in: {', '.join(tried)}." if tried else ""
    via_env = f" or set ${env_var}" if env_var else ""
    raise WeightsNotFoundError(
        f"{what} not found. Pass its path as an argument{via_env}. {how_to_get}{where}"
    )
