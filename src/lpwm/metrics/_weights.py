"""Locating pretrained weight files on disk, and fetching one into torch hub's cache.

Every network in `lpwm.metrics` is looked up in the same order: an explicit path argument, then an
environment variable, then fixed candidate locations (a file shipped inside an installed package, the
torch hub cache). When none exists, `WeightsNotFoundError` says which file to provide and where.
A file that torchvision itself would download (the VGG16 trunk of LPIPS) is fetched with
`download_to_hub_cache` when the machine is online, exactly as torchvision fetches it; set
$LPWM_OFFLINE=1 to never try.
"""
from __future__ import annotations

import importlib.util
import os
import socket
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Optional, Union

PathLike = Union[str, os.PathLike]
OFFLINE_ENV = "LPWM_OFFLINE"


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
    """Where torch hub keeps a downloaded checkpoint: `torch.hub.get_dir()`/checkpoints/<filename>,
    i.e. $TORCH_HOME/hub/checkpoints (TORCH_HOME defaults to $XDG_CACHE_HOME/torch, ~/.cache/torch)."""
    import torch.hub
    return Path(torch.hub.get_dir()) / "checkpoints" / filename


def downloads_allowed() -> bool:
    """False when $LPWM_OFFLINE is set to anything but "", "0", "false" or "no"."""
    return os.environ.get(OFFLINE_ENV, "").strip().lower() in ("", "0", "false", "no")


def download_to_hub_cache(url: str, filename: str, timeout: float = 30.0) -> Path:
    """Fetch `url` into torch hub's checkpoint folder as `filename` and return the path.

    The same steps as torchvision's `load_state_dict_from_url`: `torch.hub.download_url_to_file`
    into `torch_hub_checkpoint(filename)`, checking that the file's SHA-256 starts with the hex
    digits after the last "-" of the name (torch hub's convention, e.g. vgg16-397923af.pth); the
    file appears only once complete and checked. A progress bar on a terminal, one line before and
    after otherwise. Network errors and a wrong hash raise (OSError, RuntimeError); `timeout` is
    the socket timeout in seconds.
    """
    import torch.hub
    match = torch.hub.HASH_REGEX.search(filename)
    if match is None or not match.group(1):
        raise ValueError(f"{filename}: no SHA-256 prefix in the name (expected name-<hex>.ext)")
    dst = torch_hub_checkpoint(filename)
    dst.parent.mkdir(parents=True, exist_ok=True)
    print(f"downloading {url} to {dst}", file=sys.stderr, flush=True)
    previous = socket.getdefaulttimeout()
    socket.setdefaulttimeout(timeout)
    try:
        torch.hub.download_url_to_file(url, str(dst), hash_prefix=match.group(1),
                                       progress=sys.stderr.isatty())
    finally:
        socket.setdefaulttimeout(previous)
    print(f"downloaded {dst.name} ({dst.stat().st_size / 2**20:.0f} MiB, SHA-256 prefix "
          f"{match.group(1)} checked)", file=sys.stderr, flush=True)
    return dst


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
