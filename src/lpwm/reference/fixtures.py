"""Loading the golden fixtures of the reference implementation (tests/golden/<case>/; what each
case holds and how it was recorded: tests/golden/README.md)."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lpwm.safety import read_json_file

REFERENCE_DIR_ENV = "LPWM_REFERENCE_DIR"


def default_reference_dir() -> Path:
    """$LPWM_REFERENCE_DIR, else the repository's own tests/golden (src/lpwm/reference/ -> repo)."""
    env = os.environ.get(REFERENCE_DIR_ENV)
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "tests" / "golden"


def reference_case_dir(name: str) -> Path:
    """The folder of fixture case `name` under `default_reference_dir()`; a missing one raises
    FileNotFoundError naming the folder and the override variable."""
    path = default_reference_dir() / name
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: golden fixture folder not found (the repository ships it "
                                f"under tests/golden/; ${REFERENCE_DIR_ENV} overrides the parent folder)")
    return path


@dataclass
class ReferenceCase:
    """One fixture folder: config, full reference state dict, inputs and recorded outputs."""

    path: Path
    config: dict
    state_dict: dict[str, torch.Tensor]
    inputs: dict[str, np.ndarray]
    outputs: dict[str, np.ndarray]
    rollout: dict[str, np.ndarray] | None

    @property
    def name(self) -> str:
        return self.path.name

    def out(self, key: str) -> torch.Tensor:
        return torch.from_numpy(np.asarray(self.outputs[key]))

    def inp(self, key: str) -> torch.Tensor:
        return torch.from_numpy(np.asarray(self.inputs[key]))


def load_state_dict_npz(folder: Path) -> dict[str, torch.Tensor]:
    """The full reference state dict (alias keys resolved to their canonical tensor)."""
    keys_file = folder / "state_dict_keys.json"
    npz_file = folder / "state_dict.npz"
    for f in (keys_file, npz_file):
        if not f.is_file():
            raise FileNotFoundError(f"{f}: missing fixture file")
    keys = read_json_file(keys_file, ValueError)
    arrays = read_npz(npz_file)
    names = {k: e.get("alias_of", k) if isinstance(e, dict) else None for k, e in keys.items()}
    missing = sorted(k for k, n in names.items() if n not in arrays)[:5]
    if missing:
        raise ValueError(f"{npz_file}: no arrays for the keys {missing} of {keys_file.name}")
    return {k: torch.from_numpy(np.array(arrays[n])) for k, n in names.items()}


def read_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of an npz fixture (no pickles); ValueError naming the file when it is missing,
    truncated or corrupt."""
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing fixture file") from None
    except Exception as e:  # BadZipFile, zlib.error, EOFError, ValueError: unreadable
        raise ValueError(f"{path}: unreadable or truncated fixture file ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from None


def load_case(path: str | Path) -> ReferenceCase:
    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{path}: not a reference case folder (no config.json)")
    config = read_json_file(path / "config.json", ValueError)
    inputs = read_npz(path / "inputs.npz")
    outputs = read_npz(path / "outputs.npz")
    rollout = read_npz(path / "rollout.npz") if (path / "rollout.npz").is_file() else None
    return ReferenceCase(path, config, load_state_dict_npz(path), inputs, outputs, rollout)
