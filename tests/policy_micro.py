"""Shared by the policy tests: a tiny untrained LPWM for 16x16 frames, a tiny dataset of a square
moved by its actions, and loading the diagnostic scripts of scripts/ as modules."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import torch

from lpwm.config import apply_overrides
from lpwm.data.format import Episode, done_from_length, write_dataset
from lpwm.models import build_model
from lpwm.presets import get_preset

SIZE = 16
MICRO = ["model.particles.image_size=16", "model.particles.patch_size=4",
         "model.particles.n_particles=16", "model.particles.n_render=4",
         "model.particles.obj_base_ch=8", "model.particles.obj_final_cnn_ch=8",
         "model.particles.bg_base_ch=8", "model.particles.bg_final_cnn_ch=8",
         "model.particles.mlp_hidden_dim=32", "model.particles.bg_ch_mult=[1,2,2]",
         "model.particles.obj_ch_mult=[1,2]", "model.particles.obj_ch_mult_prior=[1]",
         "model.world.dim=32", "model.world.horizon=3", "model.world.dyn_layers=1"]


def micro_world(goal: bool = True, extra=()):
    """A tiny untrained LPWM for 16x16 single-view frames (T = 3, M = 16, d_c = 7)."""
    torch.manual_seed(0)
    cfg = apply_overrides(get_preset("tiny-v1"), MICRO + [f"model.world.goal_condition={str(goal).lower()}",
                                                       *extra])
    return build_model(cfg.model).eval(), cfg


def write_micro_dataset(root: Path) -> Path:
    """A tiny dataset in `root`: 16x16 frames of a square moved by the actions, its position as
    ground-truth state, goals, one short episode (train: 10, 10 (6 real) and 8 frames; val: 10
    frames, 9 real)."""
    rng = np.random.default_rng(0)

    def episode(L, real):
        frames = np.zeros((L, 1, SIZE, SIZE, 3), np.uint8)
        states = np.zeros((L, 1, 2), np.float32)  # the square's corner (y, x), as simulator state
        actions = rng.uniform(-1, 1, (L, 2)).astype(np.float32)
        actions[real - 1:] = 0
        y, x = 6, 6
        for t in range(L):
            frames[t, 0, y:y + 4, x:x + 4] = (255, 60, 60)
            states[t, 0] = (y, x)
            if t < real - 1:
                y = int(np.clip(y + round(2 * actions[t, 1]), 0, SIZE - 4))
                x = int(np.clip(x + round(2 * actions[t, 0]), 0, SIZE - 4))
        for t in range(real, L):
            frames[t] = frames[real - 1]
        return Episode(frames=frames, actions=actions, goal=frames[real - 1].copy(),
                       done=done_from_length(L, real), states=states)

    write_dataset(root, {"train": [episode(10, 10), episode(10, 6), episode(8, 8)],
                         "val": [episode(10, 9)]})
    return root


def load_script(name: str, folder: str = "scripts"):
    """FOLDER/NAME.py of the repository (scripts/, benchmarks/) as a module."""
    path = Path(__file__).resolve().parents[1] / folder / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
