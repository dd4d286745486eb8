"""The latent policy's goal path (`lpwm.nn.goal_attention`, `world.policy_goal_layers`,
`lpwm policy ground --goal-attention`): it starts as the identity, it makes the prior (and only
the prior) depend on where the goal's particles are, the grounding pairs see the same head as
the world model's own pass, and a grounded folder loads and plans. Tiny untrained models."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_micro import SIZE, micro_world, write_micro_dataset

from lpwm.config import ConfigError
from lpwm.nn.goal_attention import GoalAttention, GoalAttentionStack
from lpwm.policy.config import GroundingConfig, MappingTrainConfig
from lpwm.policy.controller import ControllerConfig, LPWMController
from lpwm.policy.grounding import PriorHead, PriorObjective, batch_of, ground_latent_policy
from lpwm.policy.mapping import load_lpwm_policy, train_mapping
from lpwm.policy.pairs import encode_states, latent_action_pairs

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_micro_dataset(tmp_path_factory.mktemp("goalattn") / "data")


def _randomise(module: torch.nn.Module, seed: int = 3) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=g))


def _context_out(world, seed: int = 1, goal_seed: int = 2):
    torch.manual_seed(seed)
    st = encode_states(world, torch.rand(2, 4, 3, SIZE, SIZE))
    torch.manual_seed(goal_seed)
    gp = world.goal_projection(torch.rand(2, 3, SIZE, SIZE))
    return world.context(st, goal_proj=gp)


def test_goal_attention_starts_as_the_identity():
    torch.manual_seed(0)
    m = GoalAttention(32, 4)
    h, g = torch.randn(3, 2, 5, 32), torch.randn(3, 1, 6, 32)
    assert torch.equal(m(h, g), h) and torch.equal(m(h, None), h)
    stack = GoalAttentionStack(32, 4, 2)
    assert torch.equal(stack(h, g, torch.randn(3, 2, 5, 3)), h)
    with pytest.raises(ValueError, match="goal tokens"):
        m(h, torch.randn(2, 1, 6, 32))


def test_the_switch_leaves_a_trained_model_unchanged_until_trained():
    plain, _ = micro_world()
    switched, _ = micro_world(extra=["model.world.policy_goal_layers=1"])
    missing, unexpected = switched.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("context.prior_goal_attn.") for k in missing)
    a, b = _context_out(plain), _context_out(switched)
    for f in ("post_mu", "post_logvar", "prior_mu", "prior_logvar"):
        torch.testing.assert_close(getattr(b, f), getattr(a, f))
    with pytest.raises(ConfigError, match="policy_goal_layers"):
        micro_world(goal=False, extra=["model.world.policy_goal_layers=1"])


def _switched_copy(plain):
    """The switched world model with `plain`'s weights and a random (trained-like) goal path."""
    world, _ = micro_world(extra=["model.world.policy_goal_layers=1"])
    world.load_state_dict(plain.state_dict(), strict=False)
    _randomise(world.context.prior_goal_attn)
    return world


def test_a_trained_goal_path_moves_the_prior_with_the_goal_only():
    plain, _ = micro_world()
    world = _switched_copy(plain)
    same, other = _context_out(world, goal_seed=2), _context_out(world, goal_seed=5)
    base_same, base_other = _context_out(plain, goal_seed=2), _context_out(plain, goal_seed=5)
    # the posterior is the reference's either way; the prior gains a goal dependence of its own
    torch.testing.assert_close(same.post_mu, base_same.post_mu)
    moved = (same.prior_mu - other.prior_mu).abs().mean()
    moved_plain = (base_same.prior_mu - base_other.prior_mu).abs().mean()
    assert not torch.allclose(same.prior_mu, base_same.prior_mu)
    assert moved > 0 and not torch.isclose(moved, moved_plain)


def test_grounding_pairs_see_the_world_models_own_head(dataset):
    """PriorHead on the view-major pairs (h, each episode's goal tokens) gives the latent
    policy's means that the switched world model computes in its own pass."""
    world, _ = micro_world(extra=["model.world.policy_goal_layers=1"])
    _randomise(world.context.prior_goal_attn)
    pairs = latent_action_pairs(world, dataset, "train", progress=False, latents="both",
                                prior_inputs=True, state=True)
    assert pairs.goal_proj.shape == (3, 17, world.cfg.world.dim)  # 3 episodes
    assert pairs.episode.shape == (len(pairs.z),) and set(pairs.episode.tolist()) == {0, 1, 2}
    ctx = world.context
    head = PriorHead(ctx.prior_head, ctx.prior_goal_attn)
    b = batch_of(pairs, torch.arange(len(pairs.z)), "cpu")
    mu, _ = PriorObjective(head, None, 0.1).proposals(b.h, b.goal, b.state)
    torch.testing.assert_close(mu, pairs.z_policy)
    # the particle state is read: without it the means differ
    assert not torch.allclose(PriorObjective(head, None, 0.1).proposals(b.h, b.goal)[0], mu)
    # with no goal path the pairs' goals are not used, as before
    plain, _ = micro_world()
    p2 = latent_action_pairs(plain, dataset, "train", progress=False, latents="both", prior_inputs=True)
    torch.testing.assert_close(PriorHead(plain.context.prior_head)(p2.h).chunk(2, -1)[0], p2.z_policy)


def _state_policy(dataset, folder, steps: int):
    """A state-aware policy folder on the untrained goal-conditioned micro world: (world, folder)."""
    world, cfg = micro_world()
    train_mapping(world, cfg, dataset, folder, MappingTrainConfig(
        steps=steps, batch_size=8, ckpt_every=steps, with_state=True, dim=32, heads=2,
        progress=False))
    return world, folder


def test_ground_with_goal_attention_writes_a_policy_that_plans(dataset, tmp_path):
    world, pol = _state_policy(dataset, tmp_path / "pol", 4)
    out = tmp_path / "g"
    r = ground_latent_policy(pol, dataset, out, GroundingConfig(
        steps=40, batch_size=16, lr=3e-3, ckpt_every=20, window_stride=1, progress=False,
        goal_attention=2))
    assert r.extra["val_means"] != r.extra["before_means"]
    w2, m2, meta = load_lpwm_policy(out)
    assert meta["grounding"]["goal_attention"] == 2
    assert w2.cfg.world.policy_goal_layers == 2 and len(w2.context.prior_goal_attn.blocks) == 2
    old, new = world.state_dict(), w2.state_dict()
    added = set(new) - set(old)
    assert added and all(k.startswith("context.prior_goal_attn.") for k in added)
    changed = {k for k in old if not torch.equal(old[k], new[k])}
    assert changed <= {"context.prior_head.weight", "context.prior_head.bias"}
    assert any(not torch.equal(new[k], torch.zeros_like(new[k])) for k in added
               if k.endswith("cross_out.weight"))  # the goal branch was trained off zero
    # grounding the grounded folder again keeps its module
    ground_latent_policy(out, dataset, tmp_path / "g2", GroundingConfig(
        steps=2, batch_size=4, ckpt_every=2, window_stride=1, progress=False))
    w3, _, _ = load_lpwm_policy(tmp_path / "g2")
    assert w3.context.prior_goal_attn is not None
    ctrl = LPWMController(w2, m2, ControllerConfig(history=2, sample=False, latent="policy"))
    rng = np.random.default_rng(0)
    ctrl.reset(rng.integers(0, 256, (1, SIZE, SIZE, 3), dtype=np.uint8))
    a = ctrl.act(rng.integers(0, 256, (1, SIZE, SIZE, 3), dtype=np.uint8))
    assert a.shape == (2,) and np.isfinite(a).all()
    plain, plain_cfg = micro_world(goal=False)
    p2 = tmp_path / "pol-nogoal"
    train_mapping(plain, plain_cfg, dataset, p2,
                  MappingTrainConfig(steps=1, batch_size=4, ckpt_every=1, progress=False))
    with pytest.raises(ValueError, match="goal-conditioned"):
        ground_latent_policy(p2, dataset, tmp_path / "g3",
                             GroundingConfig(steps=1, progress=False, goal_attention=2))


def test_a_world_model_trains_with_the_switch_on():
    """Trained from the start (`--set model.world.policy_goal_layers=2`): the ELBO's
    context KL reaches the goal path, and a rollout in policy mode runs with the KV cache."""
    from test_conditioning import random_batch, small_model_config, train_steps

    from lpwm.config import LossConfig
    from lpwm.models import build_model

    torch.manual_seed(0)
    model = build_model(small_model_config(goal_condition=True, policy_goal_layers=2))
    batch = random_batch(2, 4, goal=True)
    loss, _ = model.compute_loss(batch, LossConfig())
    loss.backward()
    grads = [p.grad for p in model.context.prior_goal_attn.parameters()]
    assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)
    model.zero_grad()
    losses = train_steps(model, batch, steps=4)
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]
    from lpwm.rollout import rollout

    model.eval()
    _randomise(model.context.prior_goal_attn, seed=4)
    clip, goal = batch.images()[:, :, 0], batch.goal_images()[:, 0]
    with torch.no_grad():
        args = (model, clip, 2, 4, "policy", True, None, None, goal)
        cached, plain = rollout(*args, use_cache=True), rollout(*args, use_cache=False)
    torch.testing.assert_close(cached.z_context, plain.z_context)
    torch.testing.assert_close(cached.frames, plain.frames)


def test_cli_ground_goal_attention(dataset, tmp_path):
    from lpwm.cli import main as lpwm_main

    _, pol = _state_policy(dataset, tmp_path / "pol", 2)
    out = tmp_path / "g"
    assert lpwm_main(["policy", "ground", str(pol), "--data", str(dataset), "--out", str(out),
                      "--steps", "2", "--batch-size", "4", "--window-stride", "1",
                      "--goal-attention", "2", "--no-progress"]) == 0
    w2, _, meta = load_lpwm_policy(out)
    assert meta["world"]["config"]["model"]["world"]["policy_goal_layers"] == 2
    assert len(w2.context.prior_goal_attn.blocks) == 2
    # a folder with two blocks refuses another number
    assert lpwm_main(["policy", "ground", str(out), "--data", str(dataset), "--out",
                      str(tmp_path / "g3"), "--steps", "1", "--goal-attention", "3",
                      "--no-progress"]) != 0
