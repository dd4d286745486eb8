"""A folder cache for the (latent action, action) pairs of `latent_action_pairs`.

Encoding every episode of a split with the frozen LPWM is the slow part of `lpwm policy train`
and `lpwm policy ground` on a CPU (minutes to tens of minutes); the training after it is quick.
With a cache folder the pairs are computed once per (world model, data, split, settings) and
read back by later runs, for example to train a mapping network longer, or to ground the latent
policy on the same pairs:

    CACHE/pairs-<sha12>.safetensors    the tensors of one call, and its key as metadata

The key holds the SHA-256 of the world model's weights and of its config (the fields that
differ from their defaults, `non_default_fields`), the data folder's resolved path and the
SHA-256 of its `index.json`, the split, the settings that change the pairs (window stride,
latents, particles, state, prior inputs, device type) and the version of the pairs' contents
(`PAIRS_FORMAT`). A file whose stored key differs from the one asked for is never used. Files
are written atomically (a temporary file, then a rename) and read without executing code (safetensors).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Optional

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from lpwm.policy.pairs import LatentActionPairs, latent_action_pairs
from lpwm.policy.store import state_bytes

CONTENT_ARGS = ("latents", "particles", "state", "prior_inputs")  # kwargs that change the pairs
# what `latent_action_pairs` returns for those kwargs; 2: prior inputs carry the goal tokens
PAIRS_FORMAT = 2


def non_default_fields(cfg) -> dict:
    """The fields of a (nested) config dataclass that differ from their defaults, as a nested
    dict. The cache key hashes this, so that a config field added to lpwm later, at a default
    that keeps the old behaviour, does not invalidate the cache files of earlier runs."""
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            sub = non_default_fields(value)
            if sub:
                out[f.name] = sub
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = dataclasses.MISSING
        if value != default:
            out[f.name] = value
    return out


def world_sha256(model) -> str:
    """SHA-256 of the world model's weights as a policy folder stores them (`state_bytes`)."""
    return hashlib.sha256(state_bytes(model.state_dict())).hexdigest()


def pairs_key(model, data_dir, split: str, window_stride: int, device="cpu", **kwargs) -> dict:
    """The cache key of `latent_action_pairs(model, data_dir, split, window_stride, **kwargs)`."""
    index = Path(data_dir) / "index.json"
    if not index.is_file():
        raise FileNotFoundError(f"{data_dir}: no index.json (not an lpwm dataset folder)")
    cfg = json.dumps(non_default_fields(model.cfg), sort_keys=True, default=str)
    return {
        "world": world_sha256(model),
        "world_config": hashlib.sha256(cfg.encode()).hexdigest(),
        "data": str(Path(data_dir).resolve()),
        "data_index": hashlib.sha256(index.read_bytes()).hexdigest(),
        "split": split,
        "window_stride": int(window_stride),
        "device": torch.device(device).type,
        **{k: kwargs[k] for k in CONTENT_ARGS if k in kwargs},
        "format": PAIRS_FORMAT,
    }


def cached_pairs(cache_dir: Optional[str | Path], model, data_dir, split: str = "train",
                 window_stride: int = 1, log=print, **kwargs) -> LatentActionPairs:
    """`latent_action_pairs(model, data_dir, split, window_stride, **kwargs)`, read from
    `cache_dir` when an earlier call with the same key wrote it there, else computed and
    written there; without `cache_dir`, computed. Returns the same pairs (CPU tensors)."""
    if cache_dir is None:
        return latent_action_pairs(model, data_dir, split, window_stride, **kwargs)
    key = pairs_key(model, data_dir, split, window_stride, **kwargs)
    text = json.dumps(key, sort_keys=True)
    folder = Path(cache_dir)
    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(f"pairs cache {folder}: exists and is not a folder")
    path = folder / f"pairs-{hashlib.sha256(text.encode()).hexdigest()[:12]}.safetensors"
    if path.is_file():
        with safe_open(str(path), framework="pt") as f:
            stored = (f.metadata() or {}).get("key")
        if stored == text:
            log(f"latent actions ({split}): read from the cache {path}")
            return LatentActionPairs.from_tensors(load_file(str(path)), str(path))
        log(f"pairs cache {path}: made for another key; recomputing and replacing it")
    out = latent_action_pairs(model, data_dir, split, window_stride, **kwargs)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    save_file({k: v.contiguous() for k, v in out.tensors().items()}, str(tmp),
              metadata={"key": text})
    os.replace(tmp, path)
    log(f"latent actions ({split}): cached in {path}")
    return out
