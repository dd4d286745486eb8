"""The on-disk form of a trained policy: a folder of safetensors files and one JSON file.

    POLICY/policy.json                   format, kind ("lpwm" or "gcbc"), configs, training
                                         record, and the weight files with their SHA-256
    POLICY/<name>-<sha12>.safetensors    one file per weight set ("mapping", "world", "gcbc"),
                                         named by its content

Saving is crash-safe without a temporary folder: weight files are content-addressed, so a new
checkpoint writes new files beside the old ones (each atomically); `policy.json` is then
replaced atomically (the commit point) and only afterwards are files it no longer names
removed. A crash at any instant leaves the previous policy.json and the files it names intact.
Reading uses json and safetensors only; nothing is unpickled.
"""
from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save as save_safetensors

from lpwm.safety import get_field, path_inside, read_json_file, safetensors_from_bytes
from lpwm.utils import atomic_write_bytes, atomic_write_json

FORMAT = "lpwm-policy"
VERSION = 1
META_FILE = "policy.json"
KINDS = ("lpwm", "gcbc")


# the fields of policy.json that the readers of each kind use (besides the common ones)
_KIND_FIELDS = {"lpwm": (("mapping", dict), ("world", dict), ("world.config", dict)),
                "gcbc": (("gcbc", dict),)}


class PolicyError(ValueError):
    """A policy folder is missing, incomplete, corrupt, or of another kind than expected."""


def state_bytes(state: dict[str, torch.Tensor]) -> bytes:
    """A state dict as safetensors bytes: what a policy folder stores, and what its SHA-256 is
    taken of (also the world-model key of `lpwm.policy.pairs_cache`)."""
    # Copies: safetensors refuses tensors that share memory, and needs contiguous CPU tensors.
    return save_safetensors({k: v.detach().to("cpu", copy=True).contiguous() for k, v in state.items()},
                            metadata={"format": "pt"})


def check_new_folder(folder: str | Path, overwrite: bool) -> Path:
    """Refuse to train into a folder that already holds something other than a policy, or a
    policy when `overwrite` is off. Returns the folder as a Path."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise PolicyError(f"{folder} exists and is not a folder")
    if folder.is_dir() and any(folder.iterdir()):
        if not (folder / META_FILE).is_file():
            raise PolicyError(f"{folder} exists, is not empty and holds no {META_FILE}; "
                              "choose another --out")
        if not overwrite:
            raise PolicyError(f"{folder} already holds a policy; pass --overwrite to replace it")
    return folder


def save_policy(folder: str | Path, kind: str, weights: dict[str, dict[str, torch.Tensor]],
                meta: dict[str, Any]) -> Path:
    """Write (or update) the policy in `folder`; returns the path of policy.json.

    kind: "lpwm" or "gcbc"; weights: {name: state_dict}; meta: JSON-able (configs, training
    record). Files of earlier saves that the new policy.json does not name are removed last.
    """
    if kind not in KINDS:
        raise PolicyError(f"unknown policy kind {kind!r}; expected one of {KINDS}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    files = {}
    for name, state in weights.items():
        data = state_bytes(state)
        sha = hashlib.sha256(data).hexdigest()
        fname = f"{name}-{sha[:12]}.safetensors"
        if not (folder / fname).is_file():
            atomic_write_bytes(folder / fname, data)
        files[name] = {"file": fname, "sha256": sha, "bytes": len(data)}
    record = dict(meta, format=FORMAT, version=VERSION, kind=kind, files=files,
                  written=time.strftime("%Y-%m-%dT%H:%M:%S"))
    atomic_write_json(folder / META_FILE, record)
    keep = {f["file"] for f in files.values()}
    for child in folder.glob("*.safetensors"):
        if child.name not in keep:
            child.unlink(missing_ok=True)
    return folder / META_FILE


def read_policy_meta(folder: str | Path) -> dict[str, Any]:
    """policy.json of a policy folder, checked for format and version."""
    folder = Path(folder)
    path = folder / META_FILE
    if not path.is_file():
        raise PolicyError(f"{folder} is not a policy folder (no {META_FILE}); train one with "
                          "`lpwm policy train` or `lpwm policy train-gcbc`")
    meta = read_json_file(path, PolicyError)
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise PolicyError(f"{path}: format {meta.get('format')!r} version {meta.get('version')!r}; "
                          f"this lpwm reads {FORMAT!r} version {VERSION}")
    if meta.get("kind") not in KINDS:
        raise PolicyError(f"{path}: unknown policy kind {meta.get('kind')!r}")
    where = str(path)
    for key, tp in (("image_size", int), ("n_views", int), ("action_dim", int), ("train", dict),
                    ("optim", dict), ("optim.loss", str), *_KIND_FIELDS[meta["kind"]]):
        get_field(meta, key, tp, where, PolicyError)
    if "particle_mapping" in meta:
        get_field(meta, "particle_mapping", dict, where, PolicyError)
    files = get_field(meta, "files", dict, where, PolicyError)
    for name, entry in files.items():
        at = f"{path}: files.{name}"
        get_field(entry, "sha256", str, at, PolicyError)
        file = path_inside(folder, get_field(entry, "file", str, at, PolicyError), f"{at}.file",
                           PolicyError)
        if file.parent != folder:
            raise PolicyError(f"{at}.file: {entry['file']!r} is not a file name of {folder}")
    return meta


def load_policy(folder: str | Path, kind: str | None = None, device: str | torch.device = "cpu",
                verify: bool = True) -> tuple[dict[str, Any], dict[str, dict[str, torch.Tensor]]]:
    """(policy.json, {name: state_dict}) of a policy folder; `kind` checks the policy's kind;
    `verify` checks every file's SHA-256 against policy.json."""
    folder = Path(folder)
    meta = read_policy_meta(folder)
    if kind is not None and meta["kind"] != kind:
        raise PolicyError(f"{folder} holds a {meta['kind']!r} policy, expected a {kind!r} policy")
    weights = {}
    for name, entry in meta["files"].items():
        path = folder / entry["file"]
        if not path.is_file():
            raise PolicyError(f"{folder}: {entry['file']} ({name} weights) is missing")
        data = path.read_bytes()
        if verify and hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise PolicyError(f"{path}: SHA-256 does not match {META_FILE} (corrupt file)")
        tensors = safetensors_from_bytes(data, str(path), PolicyError)
        weights[name] = {k: v.to(device) for k, v in tensors.items()}
    return meta, weights
