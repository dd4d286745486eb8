"""The action-grounded latent policy (`lpwm.policy.grounding`, `lpwm policy ground`): the context
backbone's tokens that the prior head reads, the pairs that carry them, the KL, and fine-tuning
that changes the prior head only. Tiny untrained models: plumbing, not skill."""
from __future__ import annotations

import json

import pytest
import torch
from policy_micro import micro_world, write_micro_dataset

from lpwm.cli import main as lpwm_main
from lpwm.policy.config import GroundingConfig, MappingTrainConfig
from lpwm.policy.grounding import PriorObjective, batch_of, gaussian_kl, ground_latent_policy
from lpwm.policy.mapping import load_lpwm_policy, train_mapping
from lpwm.policy.pairs import encode_states, goal_images_of, images_of, latent_action_pairs
from lpwm.policy.store import load_policy

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_micro_dataset(tmp_path_factory.mktemp("grounding") / "data")


@pytest.fixture(scope="module")
def policy(dataset, tmp_path_factory):
    world, cfg = micro_world()
    out = tmp_path_factory.mktemp("grounding") / "pol"
    train_mapping(world, cfg, dataset, out, MappingTrainConfig(
        steps=4, batch_size=8, ckpt_every=4, with_state=True, dim=32, heads=2, progress=False))
    return out


def test_context_features_are_what_both_heads_read():
    world, _ = micro_world()
    torch.manual_seed(1)
    st = encode_states(world, torch.rand(2, 4, 3, 16, 16))
    gp = world.goal_projection(torch.rand(2, 3, 16, 16))
    ctx = world.context
    want = ctx(st, goal_proj=gp)
    h = ctx.features(ctx.tokens(st), goal_proj=gp)
    assert h.shape == (2, 4, 17, world.cfg.world.dim)
    mu, logvar = ctx.prior_head(h).chunk(2, -1)
    torch.testing.assert_close(mu, want.prior_mu)
    torch.testing.assert_close(logvar, want.prior_logvar)
    torch.testing.assert_close(ctx.posterior_head(h).chunk(2, -1)[0], want.post_mu)


def test_prior_input_pairs_match_a_direct_pass(dataset):
    """prior_inputs: h at t gives the latent policy's means of the same pairs; z_logvar is the
    inverse head's log-variance of t -> t+1 (checked on the first window of the val episode)."""
    world, _ = micro_world()
    pairs = latent_action_pairs(world, dataset, "val", progress=False, latents="both", prior_inputs=True)
    assert pairs.h.shape == (len(pairs.z), 17, world.cfg.world.dim)
    torch.testing.assert_close(world.context.prior_head(pairs.h).chunk(2, -1)[0], pairs.z_policy)
    from lpwm.data.dataset import EpisodeDataset

    item = EpisodeDataset(dataset, "val")[0]
    st = encode_states(world, images_of(item["frames"][None, :4], "cpu"))  # the first T+1 frames
    gp = world.goal_projection(goal_images_of(item["goal"][None], "cpu"))
    c = world.context(st, goal_proj=gp)
    torch.testing.assert_close(pairs.z_logvar[:3], c.post_logvar[0, 1:])
    torch.testing.assert_close(pairs.z[:3], c.post_mu[0, 1:])
    with pytest.raises(ValueError, match="prior_inputs"):
        latent_action_pairs(world, dataset, "val", progress=False, latents="policy", prior_inputs=True)


def test_gaussian_kl_matches_torch_distributions():
    torch.manual_seed(0)
    mq, lq, mp, lp = (torch.randn(5, 3, 7) for _ in range(4))
    D = torch.distributions
    want = D.kl_divergence(D.Normal(mq, (0.5 * lq).exp()), D.Normal(mp, (0.5 * lp).exp())).sum(-1)
    torch.testing.assert_close(gaussian_kl(mq, lq, mp, lp), want)
    assert gaussian_kl(mq, lq, mq, lq).abs().max() < 1e-5


def test_grounding_changes_the_prior_head_only_and_lowers_its_loss(dataset, policy, tmp_path):
    world, mapping, _ = load_lpwm_policy(policy)
    pairs = latent_action_pairs(world, dataset, "train", progress=False, state=True, prior_inputs=True)
    every = batch_of(pairs, torch.arange(len(pairs)), "cpu")
    before = PriorObjective(world.context.prior_head, mapping, 0.1)(every, sample=False)[0].item()
    out = tmp_path / "g"
    r = ground_latent_policy(policy, dataset, out, GroundingConfig(
        steps=30, batch_size=16, lr=1e-2, ckpt_every=15, window_stride=1, progress=False))
    assert {"before_means", "val_means", "val_samples", "val_kl"} <= set(r.extra)
    w2, m2, meta = load_lpwm_policy(out)
    assert meta["grounding"]["steps"] == 30 and meta["grounding"]["kl_weight"] == 0.1
    after = PriorObjective(w2.context.prior_head, m2, 0.1)(every, sample=False)[0].item()
    assert after < before
    old, new = world.state_dict(), w2.state_dict()
    changed = {k for k in old if not torch.equal(old[k], new[k])}
    assert changed and all(k.startswith("context.prior_head.") for k in changed)
    _, w_old = load_policy(policy)
    _, w_new = load_policy(out)
    for k, v in w_old["mapping"].items():
        torch.testing.assert_close(w_new["mapping"][k], v)
    with pytest.raises(ValueError, match="input policy"):
        ground_latent_policy(policy, dataset, policy, GroundingConfig(steps=1, progress=False))


def test_cli_ground(dataset, policy, tmp_path, capsys):
    out = tmp_path / "g"
    assert lpwm_main(["policy", "ground", str(policy), "--data", str(dataset), "--out", str(out),
                      "--steps", "2", "--batch-size", "4", "--window-stride", "1", "--no-progress"]) == 0
    said = capsys.readouterr().out
    rec = json.loads((out / "policy.json").read_text())["grounding_train"]
    assert f"means {rec['before_means']:.4f} -> {rec['val_means']:.4f}" in said
    assert lpwm_main(["policy", "ground", str(policy), "--data", str(dataset), "--out", str(out),
                      "--steps", "2", "--no-progress"]) == 2  # a policy already there
