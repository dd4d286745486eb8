"""Loading the golden fixtures of the reference implementation (tests/golden/<case>/; what each
case holds and how it was recorded: tests/golden/README.md)."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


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
    keys = json.loads(keys_file.read_text())
    with np.load(npz_file) as sd:
        arrays = {k: sd[k] for k in sd.files}
    return {k: torch.from_numpy(np.array(arrays[e.get("alias_of", k)])) for k, e in keys.items()}


def load_case(path: str | Path) -> ReferenceCase:
    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{path}: not a reference case folder (no config.json)")
    config = json.loads((path / "config.json").read_text())
    with np.load(path / "inputs.npz") as f:
        inputs = {k: f[k] for k in f.files}
    with np.load(path / "outputs.npz") as f:
        outputs = {k: f[k] for k in f.files}
    rollout = None
    if (path / "rollout.npz").is_file():
        with np.load(path / "rollout.npz") as f:
            rollout = {k: f[k] for k in f.files}
    return ReferenceCase(path, config, load_state_dict_npz(path), inputs, outputs, rollout)
