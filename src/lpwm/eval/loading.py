"""Load a trained model for evaluation: a run folder or a checkpoint folder -> (model, config).

A thin layer over `lpwm.train.checkpoint.load_model` that resolves the device and turns every
way a path can be wrong into one `ValueError` whose message names the path (the CLI prints it).
"""
from __future__ import annotations

from pathlib import Path

import torch

from lpwm.config import LpwmConfig
from lpwm.utils import resolve_device


def load_checkpoint_model(path, which: str = "last", device: str | torch.device = "cpu"
                          ) -> tuple[torch.nn.Module, LpwmConfig]:
    """The model of a checkpoint in eval mode, and its resolved config.

    path: a run folder (its `which` checkpoint: "last", "best_elbo" or "best_lpips") or one
    checkpoint folder. Raises ValueError (CheckpointError) naming the path when it is neither,
    when a file is missing or corrupt, or when the weights do not fit the saved config.
    """
    from lpwm.train.checkpoint import CheckpointError, load_model

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such run or checkpoint folder")
    device = device if isinstance(device, torch.device) else resolve_device(device)
    try:
        model, cfg = load_model(path, which=which, device=device)
    except RuntimeError as e:  # load_state_dict: missing / unexpected keys, shape mismatch
        raise CheckpointError(f"{path}: the weights do not fit the model its config describes: "
                              f"{str(e).splitlines()[0]}") from e
    return model, cfg


def checkpoint_info(path, which: str = "last") -> dict:
    """{"checkpoint": folder, "step": step} of the checkpoint `load_checkpoint_model` reads."""
    from lpwm.train.checkpoint import STATE_FILE, find_checkpoint, read_state

    folder = find_checkpoint(path, which)
    return {"checkpoint": str(folder), "step": read_state(folder / STATE_FILE)["step"]}
