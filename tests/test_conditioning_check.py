"""The agent metrics of scripts/conditioning_check.py on ground-truth and displaced frames."""
import importlib.util
from pathlib import Path

import pytest
import torch

from lpwm.data import generators

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "conditioning_check.py"


@pytest.fixture(scope="module")
def check():
    spec = importlib.util.spec_from_file_location("conditioning_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def clips(check, tmp_path_factory):
    out = tmp_path_factory.mktemp("ba") / "data"
    generators.generate("balls-action", out, episodes=20, frames=12, image_size=32, seed=3,
                        n_balls=2, agent_speed=0.1, action_change_prob=1.0, radius_min=0.1,
                        radius_max=0.13)
    return check.test_clips(out, 8, 8)


def test_agent_metrics_on_truth_and_displaced_frames(check, clips):
    cond = 2
    gt = clips.images()[:, :, 0]  # [B, F, 3, H, W]
    truth = check.agent_cover(gt[:, cond:], clips, cond)
    # the ground truth fills the agent's disc and matches its own object pixels exactly
    assert truth["cover"].min() > 0.9
    assert truth["iou"].min() == pytest.approx(1.0)
    assert check.agent_error(gt[:, cond:], clips, cond).max() < 1.0
    # the same frames moved by 8 pixels put the agent elsewhere: every metric must see it
    moved = torch.roll(gt[:, cond:], shifts=(8, 8), dims=(3, 4))
    off = check.agent_cover(moved, clips, cond)
    assert off["cover"].mean() < 0.5 * truth["cover"].mean()
    assert off["iou"].mean() < 0.5
    assert check.agent_error(moved, clips, cond).mean() > 5.0
    # an empty (background) prediction covers nothing
    blank = gt[:, cond - 1:cond].expand_as(gt[:, cond:]).clone()
    blank[:] = gt[:, cond - 1].flatten(2).median(dim=2).values[:, None, :, None, None]
    assert check.agent_cover(blank, clips, cond)["cover"].max() == 0.0
