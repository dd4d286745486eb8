"""Checkpoints that survive a crash at any instant and load without executing code.

A checkpoint is a folder `RUN/checkpoints/step_00000200-<id>/` holding

    model.safetensors   the model's state_dict (weights and buffers)
    optim.safetensors   every tensor of the optimizer's state_dict
    state.json          step, resolved config, the optimizer state's structure (tensors replaced
                        by references into optim.safetensors), the RNG states of every process
                        (python, numpy, torch CPU and CUDA), the data-stream position, metrics,
                        and the SHA-256 of both tensor files

The folder is written under a temporary name in the same directory, each file fsync'ed, then
renamed into place; `checkpoints/index.json` (replaced atomically: temporary file, fsync,
os.replace) names the folders that are `last`, `best_elbo` (lowest validation loss) and
`best_lpips`. The index is the commit point: a crash before it is replaced leaves the previous
checkpoints in force, and folders it does not name are removed on the next save.

Reading uses safetensors and json only; nothing is unpickled.
"""
from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import random
import secrets
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import save_file

from lpwm.safety import get_field, load_safetensors, os_error_message, path_inside, read_json_file
from lpwm.utils import atomic_write_json, fsync_dir

FORMAT = 1
MODEL_FILE = "model.safetensors"
OPTIM_FILE = "optim.safetensors"
STATE_FILE = "state.json"
INDEX_FILE = "index.json"
SLOTS = ("last", "best_elbo", "best_lpips", "good")


class CheckpointError(ValueError):
    """A checkpoint is missing, incomplete, corrupt or of an unknown format."""


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (disk full, read-only folder); nothing was committed."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "cannot write the checkpoint"


# ---------------------------------------------------------------------------------------------
# atomic files


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# nested state (optimizer state_dict) <-> JSON structure + flat tensors


def flatten_state(obj: Any) -> tuple[Any, dict[str, torch.Tensor]]:
    """Split a nested state (dicts, lists, tuples, scalars, tensors) into a JSON-able structure
    and a flat {name: tensor} dict; tensors become {"__tensor__": name} in the structure."""
    tensors: dict[str, torch.Tensor] = {}

    def enc(x: Any, where: str) -> Any:
        if isinstance(x, torch.Tensor):
            name = f"t{len(tensors)}"
            tensors[name] = x.detach().to("cpu", copy=True).contiguous()
            return {"__tensor__": name}
        if isinstance(x, tuple):
            return {"__tuple__": [enc(v, f"{where}[{i}]") for i, v in enumerate(x)]}
        if isinstance(x, list):
            return [enc(v, f"{where}[{i}]") for i, v in enumerate(x)]
        if isinstance(x, dict):
            if all(isinstance(k, str) and not k.startswith("__") for k in x):
                return {k: enc(v, f"{where}.{k}") for k, v in x.items()}
            return {"__items__": [[enc(k, where), enc(v, f"{where}[{k!r}]")] for k, v in x.items()]}
        if x is None or isinstance(x, (bool, int, float, str)):
            return x
        raise TypeError(f"cannot store a {type(x).__name__} at {where or 'top level'} in a "
                        "checkpoint (only tensors, numbers, strings, lists, tuples and dicts)")

    return enc(obj, ""), tensors


def unflatten_state(structure: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """Inverse of `flatten_state`; CheckpointError when the structure is malformed."""
    try:
        return _unflatten(structure, tensors)
    except (TypeError, ValueError, KeyError) as e:
        if isinstance(e, CheckpointError):
            raise
        raise CheckpointError(f"malformed optimizer structure in state.json ({e})") from None


def _unflatten(structure: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(structure, list):
        return [_unflatten(v, tensors) for v in structure]
    if isinstance(structure, dict):
        if "__tensor__" in structure:
            name = structure["__tensor__"]
            if name not in tensors:
                raise CheckpointError(f"optimizer state refers to a missing tensor {name!r}")
            return tensors[name]
        if "__tuple__" in structure:
            return tuple(_unflatten(v, tensors) for v in structure["__tuple__"])
        if "__items__" in structure:
            return {_unflatten(k, tensors): _unflatten(v, tensors)
                    for k, v in structure["__items__"]}
        return {k: _unflatten(v, tensors) for k, v in structure.items()}
    return structure


# ---------------------------------------------------------------------------------------------
# RNG states


def _b64(t: torch.Tensor) -> str:
    return base64.b64encode(t.cpu().numpy().tobytes()).decode("ascii")


def _unb64(s: str) -> torch.Tensor:
    return torch.frombuffer(bytearray(base64.b64decode(s)), dtype=torch.uint8).clone()


def capture_rng(device: torch.device | None = None) -> dict[str, Any]:
    """The generator states of python, numpy, torch CPU and (if used) torch CUDA, as JSON."""
    py = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "python": [py[0], list(py[1]), py[2]],
        "numpy": {"kind": kind, "keys": [int(k) for k in keys], "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "torch": _b64(torch.get_rng_state()),
    }
    if device is not None and device.type == "cuda":
        state["cuda"] = _b64(torch.cuda.get_rng_state(device))
    return state


def restore_rng(state: dict[str, Any], device: torch.device | None = None) -> None:
    """Set the generators back to a state from `capture_rng`."""
    try:
        v, internal, gauss = state["python"]
        random.setstate((v, tuple(internal), gauss))
        n = state["numpy"]
        np.random.set_state((n["kind"], np.asarray(n["keys"], dtype=np.uint32), n["pos"],
                             n["has_gauss"], n["cached_gaussian"]))
        torch.set_rng_state(_unb64(state["torch"]))
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"bad RNG state in checkpoint ({e})") from e
    if device is not None and device.type == "cuda":
        if "cuda" not in state:
            raise CheckpointError("the checkpoint was written without a CUDA RNG state; "
                                  "it cannot continue exactly on a GPU")
        torch.cuda.set_rng_state(_unb64(state["cuda"]), device)


# ---------------------------------------------------------------------------------------------
# one checkpoint folder


@dataclass
class Checkpoint:
    """A checkpoint read back from disk. `optim_state` is None when it was not loaded."""

    path: Path
    step: int
    config: dict[str, Any]
    model_state: dict[str, torch.Tensor]
    optim_state: dict[str, Any] | None
    meta: dict[str, Any] = field(default_factory=dict)


def _cpu_state(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    # A copy per tensor: safetensors refuses tensors that share memory (tied weights).
    return {k: v.detach().to("cpu", copy=True).contiguous() for k, v in state.items()}


def write_checkpoint(path: str | Path, model_state: dict[str, torch.Tensor],
                     optim_state: dict[str, Any] | None, meta: dict[str, Any]) -> Path:
    """Write a new checkpoint folder `path` atomically (it must not exist yet).

    meta must be JSON-able and hold at least "step" and "config".
    """
    path = Path(path)
    if path.exists():
        raise CheckpointError(f"{path} already exists; checkpoints are never overwritten")
    for key in ("step", "config"):
        if key not in meta:
            raise CheckpointError(f"checkpoint meta lacks {key!r}")
    tmp = path.parent / f".tmp-{path.name}-{secrets.token_hex(4)}"
    try:
        tmp.mkdir(parents=True)
    except OSError as e:
        raise CheckpointWriteError(f"cannot write the checkpoint {path} "
                                   f"({os_error_message(e)})") from None
    try:
        _save_tensors(_cpu_state(model_state), tmp / MODEL_FILE, path)
        structure, tensors = flatten_state(optim_state) if optim_state is not None else (None, {})
        _save_tensors(tensors, tmp / OPTIM_FILE, path)
        files = {}
        for name in (MODEL_FILE, OPTIM_FILE):
            _fsync_file(tmp / name)
            files[name] = {"sha256": _sha256(tmp / name), "bytes": (tmp / name).stat().st_size}
        state = dict(meta, format=FORMAT, optim_structure=structure, files=files,
                     written=time.strftime("%Y-%m-%dT%H:%M:%S"))
        with open(tmp / STATE_FILE, "w") as f:
            f.write(json.dumps(state, indent=1) + "\n")
            f.flush()
            os.fsync(f.fileno())
        fsync_dir(tmp)
        _publish(tmp, path)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, CheckpointWriteError):
            raise
        raise CheckpointWriteError(f"cannot write the checkpoint {path} "
                                   f"({e.strerror or e})") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _save_tensors(tensors: dict[str, torch.Tensor], file: Path, final: Path) -> None:
    """safetensors' save_file, with its I/O errors (raised as its own type) as OSError."""
    try:
        save_file(tensors, str(file), metadata={"format": "pt"})
    except OSError:
        raise
    except Exception as e:  # SafetensorError wraps the operating system's error
        raise CheckpointWriteError(f"cannot write the checkpoint {final} ({e})") from None


def _publish(tmp: Path, final: Path) -> None:
    """Rename a finished temporary folder to its final name (one atomic rename)."""
    os.replace(tmp, final)
    fsync_dir(final.parent)


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                    load_optimizer: bool = True, verify: bool = True) -> Checkpoint:
    """Read a checkpoint folder (safetensors and json only). `verify` checks the SHA-256 sums."""
    path = Path(path)
    state_path = path / STATE_FILE
    if not state_path.is_file():
        raise CheckpointError(f"{path} is not a checkpoint folder (no {STATE_FILE})")
    state = read_state(state_path)
    where = str(state_path)
    names = [MODEL_FILE] + ([OPTIM_FILE] if load_optimizer else [])
    for name in names:
        f = path / name
        if not f.is_file():
            raise CheckpointError(f"{path}: {name} is missing")
        if verify and _sha256(f) != get_field(state, ("files", name, "sha256"), str, where,
                                              CheckpointError):
            raise CheckpointError(f"{f}: SHA-256 does not match state.json (corrupt file)")
    device = str(map_location)
    model_state = load_safetensors(path / MODEL_FILE, device, CheckpointError)
    optim_state = None
    if load_optimizer and state.get("optim_structure") is not None:
        tensors = load_safetensors(path / OPTIM_FILE, device, CheckpointError)
        try:
            optim_state = unflatten_state(state["optim_structure"], tensors)
        except CheckpointError as e:
            raise CheckpointError(f"{state_path}: {e}") from None
    meta = {k: v for k, v in state.items() if k not in ("optim_structure",)}
    return Checkpoint(path=path, step=state["step"], config=state["config"],
                      model_state=model_state, optim_state=optim_state, meta=meta)


def read_state(state_path: Path) -> dict[str, Any]:
    """A checkpoint's state.json with the fields every reader uses checked: format, step (an
    integer >= 0), config (an object), files (an object). CheckpointError naming the file and the
    field otherwise. The fields a resume needs are checked by `resume_fields`."""
    state = read_json_file(state_path, CheckpointError)
    where = str(state_path)
    if state.get("format") != FORMAT:
        raise CheckpointError(f"{state_path.parent}: checkpoint format {state.get('format')!r}, "
                              f"this lpwm reads format {FORMAT}")
    if get_field(state, "step", int, where, CheckpointError) < 0:
        raise CheckpointError(f"{where}: field 'step': expected an integer >= 0, got {state['step']}")
    get_field(state, "config", dict, where, CheckpointError)
    get_field(state, "files", dict, where, CheckpointError)
    return state


def resume_fields(ckpt: Checkpoint) -> tuple[dict[str, Any], int, list, float, int | None]:
    """(data position, world size, RNG states, elapsed seconds, the step at which a
    `train.static_share` stage ended or None) of a checkpoint's state.json, checked;
    CheckpointError naming the file and the field otherwise."""
    where = str(ckpt.path / STATE_FILE)
    data = get_field(ckpt.meta, "data", dict, where, CheckpointError)
    for key in ("epoch", "index"):
        get_field(data, key, int, f"{where}: data", CheckpointError)
    world = get_field(ckpt.meta, "world_size", int, where, CheckpointError, default=1)
    rngs = get_field(ckpt.meta, "rng", list, where, CheckpointError, default=[])
    if not all(isinstance(r, dict) for r in rngs):
        raise CheckpointError(f"{where}: field 'rng': expected a list of objects")
    elapsed = get_field(ckpt.meta, "elapsed_s", float, where, CheckpointError, default=0.0)
    static_ended = get_field(ckpt.meta, "static_ended_at", (int, type(None)), where,
                             CheckpointError, default=None)
    if static_ended is not None and static_ended < 0:
        raise CheckpointError(f"{where}: field 'static_ended_at': expected a step >= 0 or null, "
                              f"got {static_ended}")
    return data, world, rngs, float(elapsed), static_ended


# ---------------------------------------------------------------------------------------------
# the checkpoints of a run


class CheckpointManager:
    """The `checkpoints/` folder of a run: saves new checkpoints and keeps last / best ones.

    Slots of the index: `last` (the newest checkpoint), `best_elbo` and `best_lpips` (the lowest
    validation loss and LPIPS) and `good` (the newest checkpoint whose weights were finite and
    sane when it was written: see `Trainer`). Every "dir" of the index must name a folder inside
    `checkpoints/`. When index.json is lost, `index()` rebuilds it from the checkpoint folders
    (`rebuilt` is then True; the next save writes it). Only one process (global rank 0) may save.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.rebuilt = False

    @property
    def index_path(self) -> Path:
        return self.root / INDEX_FILE

    def index(self) -> dict[str, Any]:
        """{"last": {"dir", "step"}, "best_elbo": {"dir", "step", "value"}, ...} (slots present)."""
        if not self.index_path.is_file():
            return self._rebuilt_index()
        index = read_json_file(self.index_path, CheckpointError)
        out = {}
        where = str(self.index_path)
        for slot in SLOTS:
            if slot not in index:
                continue
            entry = get_field(index, slot, dict, where, CheckpointError)
            path_inside(self.root, entry.get("dir"), f"{where}: {slot}.dir", CheckpointError)
            if "/" in entry["dir"].strip("/") or "\\" in entry["dir"]:
                raise CheckpointError(f"{where}: {slot}.dir: {entry['dir']!r} is not a checkpoint "
                                      "folder name (one folder inside checkpoints/)")
            get_field(entry, "step", int, f"{where}: {slot}", CheckpointError)
            if slot.startswith("best_"):
                get_field(entry, "value", float, f"{where}: {slot}", CheckpointError)
            out[slot] = entry
        return out

    def _rebuilt_index(self) -> dict[str, Any]:
        """The index that the checkpoint folders imply (empty when there are none): the newest
        complete folder is `last`, the best metrics recorded in the folders are best_*. Folders
        whose state.json cannot be read are left out."""
        found = []
        for child in sorted(self.root.glob("step_*")) if self.root.is_dir() else []:
            try:
                state = read_state(child / STATE_FILE)
            except CheckpointError:
                continue
            if all((child / name).is_file() for name in (MODEL_FILE, OPTIM_FILE)):
                found.append((state["step"], child.name, state.get("metrics") or {},
                              state.get("health") or {}))
        if not found:
            return {}
        self.rebuilt = True
        found.sort()
        step, name, _, _ = found[-1]
        index: dict[str, Any] = {"last": {"dir": name, "step": step}}
        good = [f for f in found if f[3].get("good", True) is True]
        if good:
            index["good"] = {"dir": good[-1][1], "step": good[-1][0]}
        for slot, key in (("best_elbo", "val_loss"), ("best_lpips", "lpips")):
            scored = [(m[key], st, n) for st, n, m, _ in found
                      if isinstance(m.get(key), (int, float)) and math.isfinite(m[key])]
            if scored:
                value, st, n = min(scored)
                index[slot] = {"dir": n, "step": st, "value": float(value)}
        return index

    def path(self, which: str = "last") -> Path | None:
        """The folder in slot `which`, or None if the run has none there."""
        if which not in SLOTS:
            raise CheckpointError(f"unknown checkpoint slot {which!r}; expected one of {SLOTS}")
        entry = self.index().get(which)
        return self.root / entry["dir"] if entry else None

    def load(self, which: str = "last", map_location: str | torch.device = "cpu",
             load_optimizer: bool = True) -> Checkpoint:
        path = self.path(which)
        if path is None:
            have = ", ".join(self.index()) or "none"
            raise CheckpointError(f"{self.root}: no {which!r} checkpoint (slots present: {have})")
        return read_checkpoint(path, map_location, load_optimizer=load_optimizer)

    def save(self, step: int, model_state: dict[str, torch.Tensor],
             optim_state: dict[str, Any] | None, meta: dict[str, Any],
             val_loss: float | None = None, lpips: float | None = None,
             good: bool = True) -> Path:
        """Write a checkpoint for `step`, make it `last` (and best_* when it improves, and `good`
        when `good`), commit the index, then remove folders that no slot names any more."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise CheckpointWriteError(f"cannot write checkpoints in {self.root} "
                                       f"({os_error_message(e)})") from None
        name = f"step_{step:08d}-{secrets.token_hex(3)}"
        meta = dict(meta, step=step, metrics={"val_loss": val_loss, "lpips": lpips})
        path = write_checkpoint(self.root / name, model_state, optim_state, meta)
        index = self.index()
        index["last"] = {"dir": name, "step": step}
        if good:
            index["good"] = {"dir": name, "step": step}
        for slot, value in (("best_elbo", val_loss), ("best_lpips", lpips)):
            if value is not None and (slot not in index or value < index[slot]["value"]):
                index[slot] = {"dir": name, "step": step, "value": float(value)}
        self._commit(index, path)
        self.cleanup()
        return path

    def _commit(self, index: dict[str, Any], written: Path | None = None) -> None:
        try:
            atomic_write_json(self.index_path, dict(index, format=FORMAT))
        except OSError as e:
            if written is not None:
                shutil.rmtree(written, ignore_errors=True)  # not committed: the old index holds
            raise CheckpointWriteError(f"cannot write {self.index_path} "
                                       f"({os_error_message(e)})") from None
        self.rebuilt = False

    def fall_back_to_good(self) -> dict[str, Any] | None:
        """Make the `good` checkpoint `last` again (after training diverged), so that a resume
        starts from it; without a good checkpoint, drop `last`. Returns the new `last` entry."""
        index = self.index()
        last = index.get("last")
        if last is None or last == index.get("good"):
            return last
        if "good" in index:
            index["last"] = dict(index["good"])
        elif self._judged_good(last):  # written before checkpoints were judged: keep it
            return last
        else:
            index.pop("last")
        self._commit(index)
        return index.get("last")

    def _judged_good(self, entry: dict[str, Any]) -> bool:
        try:
            health = read_state(self.root / entry["dir"] / STATE_FILE).get("health")
        except CheckpointError:
            return True
        return not (isinstance(health, dict) and health.get("good") is False)

    def cleanup(self) -> None:
        """Remove temporary folders and checkpoint folders that no slot of the index names."""
        if not self.root.is_dir():
            return
        keep = {entry["dir"] for entry in self.index().values()}
        for child in self.root.iterdir():
            stale = child.name.startswith(".tmp-") or (
                child.name.startswith("step_") and child.name not in keep)
            if child.is_dir() and stale:
                shutil.rmtree(child, ignore_errors=True)


def find_checkpoint(path: str | Path, which: str = "last") -> Path:
    """A checkpoint folder from a run folder (slot `which`) or from a checkpoint folder itself."""
    path = Path(path)
    if (path / STATE_FILE).is_file():
        return path
    for root in (path / "checkpoints", path):
        manager = CheckpointManager(root)
        if manager.index_path.is_file() or any(root.glob("step_*")):
            found = manager.path(which)
            if found is None:
                raise CheckpointError(f"{path}: the run has no {which!r} checkpoint")
            return found
    raise CheckpointError(f"{path}: neither a run folder nor a checkpoint folder")


def load_weights(path: str | Path, which: str = "last") -> dict[str, torch.Tensor]:
    """A model state dict (CPU tensors) from a run folder (slot `which`), a checkpoint folder
    or a `.safetensors` file; read without executing code."""
    path = Path(path)
    if path.suffix == ".safetensors":
        if not path.is_file():
            raise CheckpointError(f"{path}: no such weights file")
        return load_safetensors(path, "cpu", CheckpointError)
    if not path.exists():
        raise CheckpointError(f"{path}: no such run folder, checkpoint folder or .safetensors file")
    return read_checkpoint(find_checkpoint(path, which), load_optimizer=False).model_state


def load_model(path: str | Path, which: str = "last", device: str | torch.device = "cpu"):
    """Build the model a checkpoint was trained with and load its weights (eval mode).

    path: a run folder or a checkpoint folder. Returns (model, LpwmConfig).
    """
    from lpwm.config import LpwmConfig
    from lpwm.models import build_model

    ckpt = read_checkpoint(find_checkpoint(path, which), map_location=device, load_optimizer=False)
    try:
        cfg = LpwmConfig.from_dict(ckpt.config)
    except ValueError as e:  # ConfigError
        raise CheckpointError(f"{ckpt.path / STATE_FILE}: config: {e}") from None
    model = build_model(cfg.model)
    model.load_state_dict(ckpt.model_state)
    return model.to(device).eval(), cfg
