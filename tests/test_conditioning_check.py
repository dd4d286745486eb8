"""The agent metrics of scripts/conditioning_check.py on ground-truth and displaced frames."""
from pathlib import Path

import pytest
import torch
from policy_micro import load_script

from lpwm.data import generators


@pytest.fixture(scope="module")
def check():
    return load_script("conditioning_check")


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


# Two tiny LPWMs trained by this script for 1500 steps on one-agent balls-action (the commands,
# numbers and hashes are in tests/assets/balls-action-one/README.md), stored in float16.
ASSET = Path(__file__).resolve().parent / "assets" / "balls-action-one"
ONE_AGENT = dict(n_balls=1, agent_speed=0.1, action_change_prob=1.0, radius_min=0.1,
                 radius_max=0.13)


@pytest.fixture(scope="module")
def one_agent_clips(check, tmp_path_factory):
    """32 held-out test clips of 8 frames of the data the asset models were trained on."""
    out = tmp_path_factory.mktemp("one") / "data"
    generators.generate("balls-action", out, episodes=400, frames=24, image_size=32, seed=0,
                        **ONE_AGENT)
    return check.test_clips(out, 8, 32)


def trained(check, variant: str):
    from safetensors.torch import load_file

    model, _ = check.build_variant(variant, "tiny-v1")
    weights = load_file(str(ASSET / f"{variant}.safetensors"))
    model.load_state_dict({k: v.float() for k, v in weights.items()}, strict=True)
    return model.eval()


def test_trained_model_follows_its_actions(check, one_agent_clips):
    """Paper Sec. 4 (action conditioning): a rollout with the clip's own actions puts the agent
    where it really goes, far better than another clip's actions or the unconditioned model."""
    from lpwm.conditioning import conditioned_rollout

    clips, cond, horizon = one_agent_clips, 2, 6
    gt = clips.images()[:, cond:, 0]  # [B, h, 3, H, W]
    actions, none = trained(check, "actions"), trained(check, "none")
    with torch.no_grad():
        own = conditioned_rollout(actions, clips, cond, horizon).frames[:, cond:]
        other = conditioned_rollout(actions, clips, cond, horizon,
                                    **check.shuffled(clips, "actions")).frames[:, cond:]
        uncond = conditioned_rollout(none, clips, cond, horizon).frames[:, cond:]

    def mse(frames):
        return float(((frames - gt) ** 2).mean())

    def cover(frames):
        return float(check.agent_cover(frames, clips, cond)["cover"].mean())

    assert float((own - other).abs().mean()) > 0.01  # other actions, another rollout
    assert mse(own) < 0.8 * min(mse(other), mse(uncond))
    assert cover(own) > max(cover(other), cover(uncond)) + 0.15
