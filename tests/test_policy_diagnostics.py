"""Offline diagnostics of LPWM policies: `lpwm policy diagnose` (each controller stage against a
window-by-window computation) and the scripts that measure what the latent actions carry
(scripts/latent_action_use.py, scripts/latent_policy_probe.py). Tiny untrained models: the
tests check the computations, not skill."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_micro import SIZE, load_script, micro_world, write_micro_dataset

from lpwm.data.dataset import EpisodeDataset, WindowDataset, collate
from lpwm.policy.controller import rollout_actions
from lpwm.policy.diagnose import diagnose
from lpwm.policy.gcbc import GCBCConfig, GCBCNet
from lpwm.policy.loop import action_loss
from lpwm.policy.mapping import MappingConfig, MappingNetwork
from lpwm.policy.pairs import (
    encode_states,
    images_of,
    inverse_latent_actions,
    latent_action_pairs,
    particle_changes,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_micro_dataset(tmp_path_factory.mktemp("policy") / "data")


def test_diagnose_scores_each_stage_like_a_window_by_window_computation(dataset):
    """`diagnose` batches windows and samples; each row equals the same stage computed one
    window at a time with the public functions."""
    world, _ = micro_world()
    torch.manual_seed(3)
    with torch.no_grad():  # AdaLN-Zero starts at identity: make the latent actions matter
        for p in list(world.dynamics.parameters()) + list(world.context.parameters()):
            p.add_(0.05 * torch.randn_like(p))
    net = MappingNetwork(MappingConfig(7, 17, 2, dim=32, heads=2)).eval()
    probe = MappingNetwork(MappingConfig(6, 16, 2, dim=32, heads=2)).eval()
    gcbc = GCBCNet(GCBCConfig(image_size=SIZE, n_views=1, action_dim=2)).eval()
    d = diagnose(world, net, dataset, "val", particle_mapping=probe, gcbc=gcbc, every=1, samples=3,
                 progress=False)
    item = EpisodeDataset(dataset, "val")[0]  # 10 frames, 9 real; T = 3, history 2 -> k = 2
    frames, acts = item["frames"], torch.from_numpy(item["actions"]).float()
    starts = list(range(1, 9 - 2))
    assert d.windows == len(starts) and d.settings["horizon"] == 2
    goal = torch.from_numpy(item["goal"]).permute(0, 3, 1, 2).float() / 255.0
    want = {k: [] for k in ("previous action", "GCBC", "real", "imagined, true latent actions",
                            "real (particle probe)", "imagined, latent policy means")}
    with torch.no_grad():
        for t in starts:
            truth = acts[t:t + 2]
            want["previous action"].append((acts[t - 1] - truth).abs().sum(-1).mean())
            obs = torch.from_numpy(frames[t:t + 2]).permute(0, 1, 4, 2, 3).float() / 255.0  # [2, V, 3, H, W]
            a_gcbc = gcbc(obs, goal[None].expand_as(obs))
            want["GCBC"].append((a_gcbc - truth).abs().sum(-1).mean())
            clip = images_of(frames[t - 1:t + 3][None], "cpu")
            states = encode_states(world, clip)
            gp = world.goal_projection(goal)
            z = inverse_latent_actions(world, states, gp, first=1)
            want["real"].append((net(z)[0] - truth).abs().sum(-1).mean())
            ch = particle_changes(states.pos[:, 1:], states.transp[:, 1:])
            want["real (particle probe)"].append((probe(ch)[0] - truth).abs().sum(-1).mean())
            roll = world.rollout(clip, cond=2, horizon=2, mode="latent_action", deterministic=True, goal=goal)
            want["imagined, true latent actions"].append(
                (rollout_actions(world, roll, 2, "inverse", net)[0] - truth).abs().sum(-1).mean())
            roll = world.rollout(clip[:, :2], cond=2, horizon=2, mode="policy", deterministic=True, goal=goal)
            want["imagined, latent policy means"].append(
                (rollout_actions(world, roll, 2, "inverse", net)[0] - truth).abs().sum(-1).mean())
    for name, vals in want.items():
        assert d.rows[name] == pytest.approx(float(torch.stack(vals).mean()), rel=1e-4, abs=1e-5), name
    median = acts[:8].median(0).values
    truths = torch.stack([acts[t:t + 2] for t in starts])
    assert d.rows["constant"] == pytest.approx(float((truths - median).abs().sum(-1).mean()), rel=1e-5)
    pool = acts[:8]  # the random plans: 3 draws of k actions from the split's actions per window
    idx = torch.randint(0, len(pool), (3, len(starts), 2), generator=torch.Generator().manual_seed(0))
    errs = (pool[idx] - truths).abs().sum(-1).mean(-1)  # [3, W]
    assert d.rows["random plans (oracle best)"] == pytest.approx(float(errs.min(0).values.mean()), rel=1e-5)
    assert "imagined, latent policy samples (particle probe)" in d.rows
    assert all(np.isfinite(v) for v in d.rows.values())
    again = diagnose(world, net, dataset, "val", particle_mapping=probe, gcbc=gcbc, every=1, samples=3,
                     progress=False)
    assert again.rows == d.rows  # seeded: the samples repeat
    best = "imagined, latent policy samples (oracle best)"
    assert d.rows[best] < d.rows["imagined, latent policy samples"]  # 3 samples differ per window
    one = diagnose(world, net, dataset, "val", every=1, samples=1, progress=False)
    assert one.rows[best] == pytest.approx(one.rows["imagined, latent policy samples"], rel=1e-6)
    other = diagnose(world, net, dataset, "val", every=1, samples=3, seed=1, progress=False)
    assert other.rows["imagined, latent policy samples"] != d.rows["imagined, latent policy samples"]
    assert "real (particle probe)" not in other.rows
    with pytest.raises(ValueError, match="no window"):
        diagnose(world, net, dataset, "val", horizon=9, progress=False)
    with pytest.raises(ValueError, match="history"):
        diagnose(world, net, dataset, "val", history=5, progress=False)


def test_latent_action_use_script_reproduces_the_objective(dataset):
    """scripts/latent_action_use.py: fed the inverse head's samples, its dynamics KL and context
    KL are the training objective's (same seed); other feeds change the dynamics KL only."""
    mod = load_script("latent_action_use")
    world, cfg = micro_world()
    with torch.no_grad():
        for p in list(world.dynamics.parameters()) + list(world.context.parameters()):
            p.add_(0.05 * torch.randn_like(p))
    data = WindowDataset(dataset, "train", window=4, short="skip")
    batch = collate([data[i] for i in range(3)])
    torch.manual_seed(5)
    _, logs = world.compute_loss(batch, cfg.loss)
    torch.manual_seed(5)
    res = mod.measure(world, cfg, batch)
    assert res["inverse"]["total"] == pytest.approx(logs["kl_dyn"], rel=1e-5)
    assert res["inverse"]["positions"] == pytest.approx(logs["loss_kl_kp_dyn"], rel=1e-5)
    assert res["zeros"]["context KL"] == pytest.approx(logs["loss_kl_context"], rel=1e-5)
    assert res["zeros"]["total"] != pytest.approx(res["inverse"]["total"], rel=1e-4)


def test_latent_policy_probe_script_matches_the_training_pairs(dataset):
    """scripts/latent_policy_probe.py: its inverse latents, latent policy means and states of an
    episode's first transitions are those of `latent_action_pairs` (one causal window), later
    ones those of the sliding windows; the probe trains and reports finite errors."""
    mod = load_script("latent_policy_probe")
    world, _ = micro_world()
    torch.manual_seed(3)
    with torch.no_grad():
        for p in world.context.parameters():
            p.add_(0.05 * torch.randn_like(p))
    got = mod.transitions(world, dataset, "val", progress=False)
    pairs = latent_action_pairs(world, dataset, "val", progress=False, latents="both", state=True)
    d = 9 + 2 * world.cfg.particles.feat_dim
    assert len(got["z"]) == 8 and got["x"].shape == (8, 16, d)  # the val episode: 9 real frames
    for k_got, k_pairs in (("z", "z"), ("z_policy", "z_policy"), ("state", "state"), ("actions", "actions")):
        torch.testing.assert_close(got[k_got][:3], getattr(pairs, k_pairs)[:3])  # window 0..3 (T = 3)
    # transition 5 -> 6: the pairs' window starting at frame 3 holds it at its third transition
    # (inverse: frames 3..6) and its prior at frame 5 sees frames 3..5 (T frames)
    torch.testing.assert_close(got["z"][5], pairs.z[3 * 3 + 2])
    torch.testing.assert_close(got["z_policy"][5], pairs.z_policy[3 * 3 + 2])
    net = MappingNetwork(MappingConfig(7, 17, 2, dim=32, heads=2, state_dim=3)).eval()
    with torch.no_grad():
        want = (net(got["z"][:, None], got["state"][:, None])[:, 0] - got["actions"]).abs().sum(-1).mean()
    assert mod.decoded_error(net, got["z"], got, "l1") == pytest.approx(float(want), rel=1e-5)
    said = []
    recs = mod.run_probe(net, got, got, steps=4, every=2, log=said.append)
    assert [r["step"] for r in recs] == [2, 4] and all(np.isfinite(r["action_error"]) for r in recs)
    assert "inverse latents" in said[0] and len(said) == 3
    # --target actions: behaviour cloning from the same input, scored on the actions themselves
    said = []
    recs = mod.run_probe(net, got, got, steps=300, every=300, log=said.append, target="actions")
    const = float(action_loss(got["actions"].median(0).values.expand_as(got["actions"]), got["actions"]))
    assert set(recs[0]) == {"step", "action_error"} and "to the actions" in said[-1]
    assert recs[0]["action_error"] < 0.5 * const  # 8 transitions: the MLP fits them
    with pytest.raises(ValueError, match="target"):
        mod.run_probe(net, got, got, steps=1, target="z")


def test_latent_policy_probe_state_target_histogram_and_cache(dataset, tmp_path, monkeypatch):
    """--target state regresses the data's ground-truth states (those of the episode, at t); the
    particle histogram counts transparencies; --cache reloads the same transitions and refuses
    a file made with other settings."""
    mod = load_script("latent_policy_probe")
    world, _ = micro_world()
    got = mod.transitions(world, dataset, "val", progress=False)
    item = EpisodeDataset(dataset, "val")[0]
    torch.testing.assert_close(got["sim_state"], torch.from_numpy(item["states"][:8]).flatten(1))
    said = []
    recs = mod.run_probe(None, got, got, steps=300, every=300, log=said.append, target="state")
    spread = (got["sim_state"] - got["sim_state"].median(0).values).abs().mean(0)
    assert recs[0]["columns"] == [0, 1] and recs[0]["spread"] == pytest.approx(spread.tolist(), rel=1e-5)
    assert all(e < 0.5 * s for e, s in zip(recs[0]["state_error"], recs[0]["spread"], strict=True))  # it fits 8
    assert "state error" in said[-1]
    with pytest.raises(ValueError, match="ground-truth states"):
        mod.run_probe(None, {k: v for k, v in got.items() if k != "sim_state"}, got, steps=1, target="state")

    x = torch.zeros(4, 5, got["x"].shape[-1])
    x[0, :2, 2] = 0.9
    x[1, :2, 2] = 0.7
    x[2, 0, 2] = 0.6
    assert mod.active_histogram(x) == {0: 0.25, 1: 0.25, 2: 0.5}

    cache = tmp_path / "trans.pt"
    policy = tmp_path / "policy"
    policy.mkdir()
    monkeypatch.setattr(mod, "transitions", lambda *a, **k: got)
    first = mod.cached_transitions(world, policy, dataset, 2, None, str(cache))
    assert cache.exists() and first[0] is got

    def fail(*a, **k):
        raise AssertionError("the cache should have been read")

    monkeypatch.setattr(mod, "transitions", fail)
    train, val = mod.cached_transitions(world, policy, dataset, 2, None, str(cache))
    for k in got:
        torch.testing.assert_close(train[k], got[k])
        torch.testing.assert_close(val[k], got[k])
    with pytest.raises(ValueError, match="stride=2"):
        mod.cached_transitions(world, policy, dataset, 1, None, str(cache))


def test_latent_policy_probe_goal_swap(dataset):
    """The probe's goal-swap check: the latent policy's means with the next episode's goal, and
    the report decoding both through the mapping."""
    mod = load_script("latent_policy_probe")
    world, _ = micro_world()
    torch.manual_seed(4)
    with torch.no_grad():  # make the goal matter
        for p in world.context.parameters():
            p.add_(0.05 * torch.randn_like(p))
    got = mod.transitions(world, dataset, "train", progress=False)
    eps = EpisodeDataset(dataset, "train")
    st = encode_states(world, images_of(eps[0]["frames"][None], "cpu"))
    goal1 = torch.from_numpy(eps[1]["goal"]).permute(0, 3, 1, 2).float() / 255.0
    want = mod.policy_means(world, st, world.goal_projection(goal1), 9)
    torch.testing.assert_close(got["z_policy_swapped"][:9], want)
    assert not torch.allclose(got["z_policy_swapped"], got["z_policy"])
    net = MappingNetwork(MappingConfig(7, 17, 2, dim=32, heads=2, state_dim=3)).eval()
    rep = mod.goal_swap_report(net, got, "l1")
    with torch.no_grad():
        a = net(got["z_policy"][:, None], got["state"][:, None])[:, 0]
        b = net(got["z_policy_swapped"][:, None], got["state"][:, None])[:, 0]
    assert rep["true"] == pytest.approx(float((a - got["actions"]).abs().sum(-1).mean()), rel=1e-5)
    assert rep["swapped"] == pytest.approx(float((b - got["actions"]).abs().sum(-1).mean()), rel=1e-5)
    assert rep["moved"] == pytest.approx(float((a - b).abs().sum(-1).mean()), rel=1e-5)
    one = mod.transitions(world, dataset, "val", progress=False)  # a single episode: nothing to swap
    assert "z_policy_swapped" not in one and mod.goal_swap_report(net, one, "l1") is None
