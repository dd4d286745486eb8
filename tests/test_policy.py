"""Policy learning with a pre-trained LPWM: the mapping network (shapes, overfitting, training on
a frozen LPWM), the controller loop in the pusher environment, the GCBC baseline, closed-loop
evaluation with JSON reports, the policy folder format and the `lpwm policy` commands.

World models here are tiny and untrained (16x16 images): the tests check plumbing, not skill."""
from __future__ import annotations

import importlib.util
import json
import re

import numpy as np
import pytest
import torch
from policy_micro import SIZE, micro_world, write_micro_dataset

from lpwm.cli import main as lpwm_main
from lpwm.policy.config import GCBCTrainConfig, MappingTrainConfig
from lpwm.policy.controller import ControllerConfig, LPWMController, particle_goal_distance
from lpwm.policy.gcbc import GCBCPolicy, train_gcbc
from lpwm.policy.mapping import (
    MappingConfig,
    MappingNetwork,
    load_lpwm_policy,
    load_particle_mapping,
    train_mapping,
)
from lpwm.policy.pairs import (
    check_world_model,
    encode_states,
    goal_images_of,
    images_of,
    inverse_latent_actions,
    latent_action_pairs,
    particle_changes,
    particle_state,
)
from lpwm.policy.store import PolicyError, load_policy, save_policy

torch.set_num_threads(1)


def has_sim() -> bool:
    if any(importlib.util.find_spec(m) is None for m in ("mujoco", "gymnasium")):
        return False
    from lpwm.envs.render import RenderError, choose_gl_backend

    try:
        choose_gl_backend()
    except RenderError:
        return False
    return True


needs_sim = pytest.mark.skipif(not has_sim(), reason="needs mujoco + gymnasium with offscreen rendering")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_micro_dataset(tmp_path_factory.mktemp("policy") / "data")


# ----------------------------------------------------------------------------- mapping network


def test_mapping_shapes_and_act_token():
    cfg = MappingConfig(context_dim=7, n_tokens=17, action_dim=2, dim=32, heads=2)
    net = MappingNetwork(cfg)
    z = torch.randn(3, 5, 17, 7)
    assert net.tokens(z).shape == (3, 5, 17 + 1, 32)  # [B, T, M+2, D]: M+1 latent actions + [ACT]
    assert net(z).shape == (3, 5, 2)
    # timesteps are pooled independently
    torch.testing.assert_close(net(z[:, 2:3]), net(z)[:, 2:3])
    with pytest.raises(ValueError, match="17 latent actions of 7 values"):
        net(torch.randn(1, 1, 16, 7))
    assert MappingNetwork(MappingConfig(7, 17, 2, dim=32, heads=2, token_embed=False)).token_embed is None


def test_mapping_overfits_a_tiny_set():
    torch.manual_seed(0)
    z, a = torch.randn(16, 1, 9, 7), torch.rand(16, 1, 2) * 2 - 1
    net = MappingNetwork(MappingConfig(context_dim=7, n_tokens=9, action_dim=2, dim=32, heads=2))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(300):
        loss = (net(z) - a).abs().sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.1


def test_inverse_latents_slide_like_the_reference_window():
    world, _ = micro_world()
    x = torch.rand(2, 6, 3, SIZE, SIZE)  # F = 6 > T+1 = 4 frames: sliding windows
    states = encode_states(world, x)
    full = inverse_latent_actions(world, states, first=0)
    assert full.shape == (2, 5, 17, 7)
    head = inverse_latent_actions(world, states[:, :4])  # one pass
    torch.testing.assert_close(full[:, :3], head, atol=1e-5, rtol=1e-5)
    last = world.context(states[:, 2:6]).post_mu[:, -1]
    torch.testing.assert_close(full[:, -1], last, atol=1e-5, rtol=1e-5)


def test_world_model_checks():
    world, _ = micro_world(extra=["model.world.action_dim=2"])
    with pytest.raises(ValueError, match="action-conditioned"):
        check_world_model(world)
    dlp, _ = micro_world(extra=["model.world.horizon=1"])
    with pytest.raises(ValueError, match="no latent actions"):
        check_world_model(dlp)


def test_latent_action_pairs_and_train_mapping(dataset, tmp_path):
    world, cfg = micro_world()
    pairs = latent_action_pairs(world, dataset, "train", progress=False)
    assert pairs.z.shape[1:] == (17, 7) and pairs.actions.shape[1] == 2
    assert len(pairs.z) == len(pairs.actions)
    out = tmp_path / "pol"
    r = train_mapping(world, cfg, dataset, out, MappingTrainConfig(
        steps=6, batch_size=8, ckpt_every=3, dim=32, heads=2, progress=False))
    assert r.steps == 6 and r.val_loss is not None and len(r.history) == 2
    w2, net, meta = load_lpwm_policy(out)
    assert meta["kind"] == "lpwm" and meta["train"]["step"] == 6 and meta["mapping"]["n_tokens"] == 17
    # offline reference points of the validation loss: the constant action and the latent policy
    assert set(r.extra) == {"val_const_loss", "val_policy_loss"}
    for k, v in r.extra.items():
        assert meta["train"][k] == pytest.approx(v) and np.isfinite(v) and v > 0
    for k, v in world.state_dict().items():
        torch.testing.assert_close(w2.state_dict()[k], v)
    with pytest.raises(PolicyError, match="already holds a policy"):
        train_mapping(world, cfg, dataset, out, MappingTrainConfig(steps=1, progress=False))


def test_policy_latent_pairs_are_the_priors_of_the_same_transitions(dataset):
    """latents="policy": the same transitions and actions as the inverse pairs, with the latent
    policy's means, which do not see the frame the transition leads to."""
    world, _ = micro_world()
    inv = latent_action_pairs(world, dataset, "val", progress=False)
    pol = latent_action_pairs(world, dataset, "val", progress=False, latents="policy")
    assert pol.z.shape == inv.z.shape
    torch.testing.assert_close(pol.actions, inv.actions)
    assert not torch.allclose(pol.z, inv.z)
    both = latent_action_pairs(world, dataset, "val", progress=False, latents="both")
    torch.testing.assert_close(both.z, inv.z)
    torch.testing.assert_close(both.z_policy, pol.z)
    with pytest.raises(ValueError, match="latents"):
        latent_action_pairs(world, dataset, "val", progress=False, latents="prior")


def test_particle_changes_follow_the_pairs(dataset):
    """particles=True: per pair, each particle's (position, change, transparency at t and t+1)
    from the encoder, for the same transitions; the latent pairs are unchanged."""
    world, _ = micro_world()
    plain = latent_action_pairs(world, dataset, "val", progress=False, latents="both")
    pairs = latent_action_pairs(world, dataset, "val", progress=False, latents="both", particles=True)
    for k in ("z", "z_policy", "actions"):
        torch.testing.assert_close(getattr(pairs, k), getattr(plain, k))
    assert pairs.particles.shape == (len(plain.z), 16, 6)
    # the val episode's first window starts at frame 0: its pairs are the transitions 0->1, 1->2, 2->3
    from lpwm.data.dataset import EpisodeDataset

    item = EpisodeDataset(dataset, "val")[0]
    st = encode_states(world, images_of(item["frames"][None], "cpu"))
    want = particle_changes(st.pos[:, :4], st.transp[:, :4])[0]  # [3, M, 6]
    torch.testing.assert_close(pairs.particles[:3], want)
    torch.testing.assert_close(want[1, :, 2:4], st.pos[0, 2] - st.pos[0, 1])


def test_pair_memory_estimate_counts_what_is_returned(dataset):
    """The memory guard counts the particle changes too (train split: 57 pairs of 17 latent
    actions x 7 values, plus 16 particles x 6 values with particles=True: 27 kB vs 49 kB)."""
    world, _ = micro_world()
    latent_action_pairs(world, dataset, "train", progress=False, max_gb=4e-5)
    with pytest.raises(ValueError, match="window-stride"):
        latent_action_pairs(world, dataset, "train", progress=False, max_gb=4e-5, particles=True)


def test_particle_probe_reports_without_changing_the_mapping(dataset, tmp_path):
    world, cfg = micro_world()
    kw = dict(steps=4, batch_size=8, ckpt_every=4, dim=32, heads=2, progress=False)
    r0 = train_mapping(world, cfg, dataset, tmp_path / "a", MappingTrainConfig(**kw))
    r1 = train_mapping(world, cfg, dataset, tmp_path / "b",
                       MappingTrainConfig(probe_particles=True, **kw))
    assert "val_particle_loss" not in r0.extra
    v = r1.extra["val_particle_loss"]
    assert np.isfinite(v) and v > 0
    _, net0, _ = load_lpwm_policy(tmp_path / "a")
    _, net1, meta = load_lpwm_policy(tmp_path / "b")
    assert meta["train"]["val_particle_loss"] == pytest.approx(v) and meta["data"]["probe_particles"]
    for k, t in net0.state_dict().items():  # the probe draws from its own RNG stream
        torch.testing.assert_close(net1.state_dict()[k], t)
    with pytest.raises(ValueError, match="validation split"):
        train_mapping(world, cfg, dataset, tmp_path / "c",
                      MappingTrainConfig(probe_particles=True, val_split=None, **kw))
    probe = load_particle_mapping(tmp_path / "b")
    assert probe.cfg.n_tokens == 16 and probe.cfg.context_dim == 6
    with pytest.raises(PolicyError, match="--probe-particles"):
        load_particle_mapping(tmp_path / "a")


def test_state_aware_mapping_reads_particle_states_at_t(dataset, tmp_path):
    """state=True: per pair, each particle's (position, transparency) at t and zeros for the
    background token; a mapping network with state_dim=3 needs them, trains on them and
    keeps reading them after loading."""
    world, cfg = micro_world()
    pairs = latent_action_pairs(world, dataset, "val", progress=False, latents="both", state=True)
    assert pairs.state.shape == (len(pairs.z), 17, 3)
    from lpwm.data.dataset import EpisodeDataset

    item = EpisodeDataset(dataset, "val")[0]
    st = encode_states(world, images_of(item["frames"][None], "cpu"))
    want = particle_state(st.pos[:, :3], st.transp[:, :3])[0]  # transitions 0->1..2->3
    torch.testing.assert_close(pairs.state[:3], want)
    torch.testing.assert_close(want[2, :16, :2], st.pos[0, 2])
    assert not pairs.state[:, 16].any()  # the background token

    net = MappingNetwork(MappingConfig(7, 17, 2, dim=32, heads=2, state_dim=3)).eval()
    z, s = pairs.z[:4, None], pairs.state[:4, None]
    with pytest.raises(ValueError, match="state_dim=3"):
        net(z)
    with pytest.raises(ValueError, match="state_dim=0"):
        MappingNetwork(MappingConfig(7, 17, 2, dim=32, heads=2))(z, s)

    kw = dict(steps=4, batch_size=8, ckpt_every=4, dim=32, heads=2, progress=False)
    r = train_mapping(world, cfg, dataset, tmp_path / "s",
                      MappingTrainConfig(with_state=True, probe_particles=True, **kw))
    assert np.isfinite(r.val_loss) and np.isfinite(r.extra["val_policy_loss"])
    _, loaded, meta = load_lpwm_policy(tmp_path / "s")
    assert loaded.cfg.state_dim == 3 and meta["data"]["with_state"]
    assert load_particle_mapping(tmp_path / "s").cfg.state_dim == 0
    moved = s.clone()
    moved[..., :2] += 0.5
    assert not torch.allclose(loaded(z, s), loaded(z, moved))


def test_controller_gives_a_state_aware_mapping_the_imagined_states():
    """rollout_actions: a mapping with state_dim > 0 gets the particle states at the start of
    each mapped transition, from the last real frame on."""
    from lpwm.policy.controller import rollout_actions

    world, _ = micro_world()
    net = MappingNetwork(MappingConfig(7, 17, 2, dim=32, heads=2, state_dim=3)).eval()
    rng = np.random.default_rng(2)
    clip = images_of(rng.integers(0, 255, (1, 2, 1, SIZE, SIZE, 3), dtype=np.uint8), "cpu")
    goal = goal_images_of(rng.integers(0, 255, (1, 1, SIZE, SIZE, 3), dtype=np.uint8), "cpu")
    with torch.no_grad():
        roll = world.rollout(clip, cond=2, horizon=2, mode="policy", deterministic=True, goal=goal)
        got = rollout_actions(world, roll, 2, "inverse", net)
        z = inverse_latent_actions(world, roll.state, roll.goal_proj, first=1)
        state = particle_state(roll.state.pos[:, 1:3], roll.state.transp[:, 1:3])
        want = net(z, state)
    assert got.shape == (1, 2, 2)
    torch.testing.assert_close(got, want)
    wrong = particle_state(roll.state.pos[:, 2:4], roll.state.transp[:, 2:4])
    assert not torch.allclose(got, net(z, wrong))


def test_controller_maps_imagined_particle_changes():
    """latent="particles": the particle probe maps the imagined transitions' particle changes,
    from the last real frame on; the controller refuses the option without a probe."""
    world, _ = micro_world()
    net = MappingNetwork(MappingConfig(7, 17, 2, dim=32, heads=2)).eval()
    probe = MappingNetwork(MappingConfig(6, 16, 2, dim=32, heads=2)).eval()
    cfg = ControllerConfig(history=2, horizon=2, latent="particles", sample=False)
    with pytest.raises(ValueError, match="particle mapping"):
        LPWMController(world, net, cfg)
    ctrl = LPWMController(world, net, cfg, particle_mapping=probe)
    rng = np.random.default_rng(1)
    ctrl.reset(rng.integers(0, 255, (1, SIZE, SIZE, 3), dtype=np.uint8), seed=0)
    obs = [rng.integers(0, 255, (1, SIZE, SIZE, 3), dtype=np.uint8) for _ in range(2)]
    ctrl.act(obs[0])
    ctrl.act(obs[0])
    ctrl.act(obs[1])  # replans with two real frames
    plan = ctrl.last_plan
    # the same rollout by hand: the world model's means, seeded like the controller
    gen = torch.Generator().manual_seed(0)
    for _ in range(ctrl.plans):
        seed = int(torch.randint(0, 2**62, (1,), generator=gen))
    clip = images_of(np.stack([obs[0], obs[1]])[None], "cpu")
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        roll = world.rollout(clip, cond=2, horizon=2, mode="policy", deterministic=True,
                             goal=ctrl.goal)
    want = probe(particle_changes(roll.state.pos[:, 1:], roll.state.transp[:, 1:]))[0]
    torch.testing.assert_close(torch.from_numpy(plan.actions), want)
    assert not torch.allclose(torch.from_numpy(plan.actions), net(roll.z_context[:, 1:])[0])


def test_latent_action_pair_count(dataset):
    world, _ = micro_world()
    pairs = latent_action_pairs(world, dataset, "train", progress=False)
    # one pair per transition t -> t+1 of every window of T+1 = 4 frames whose frame t+1 is
    # real (windows start before the last real frame)
    def count(L, real, W=4):
        return sum(sum(1 for j in range(W - 1) if o + j + 1 < real) for o in range(0, L - W + 1) if o < real - 1)
    assert len(pairs.z) == count(10, 10) + count(10, 6) + count(8, 8)


# ----------------------------------------------------------------------------- store


def test_policy_store_is_content_addressed_and_verified(tmp_path):
    a = {"w": torch.ones(3)}
    fields = {"gcbc": {}, "image_size": 8, "n_views": 1, "action_dim": 2, "train": {},
              "optim": {"loss": "mse"}}  # what the readers of a gcbc policy use
    save_policy(tmp_path, "gcbc", {"gcbc": a}, {"note": 1, **fields})
    save_policy(tmp_path, "gcbc", {"gcbc": {"w": torch.zeros(3)}}, {"note": 2, **fields})
    assert len(list(tmp_path.glob("*.safetensors"))) == 1  # the old weights were removed
    meta, w = load_policy(tmp_path, kind="gcbc")
    assert meta["note"] == 2 and torch.equal(w["gcbc"]["w"], torch.zeros(3))
    with pytest.raises(PolicyError, match="expected a 'lpwm' policy"):
        load_policy(tmp_path, kind="lpwm")
    f = next(tmp_path.glob("*.safetensors"))
    f.write_bytes(f.read_bytes()[:-1] + b"\x01")
    with pytest.raises(PolicyError, match="SHA-256"):
        load_policy(tmp_path)
    with pytest.raises(PolicyError, match="not a policy folder"):
        load_policy(tmp_path / "nothing")


# ----------------------------------------------------------------------------- controller


def test_particle_goal_distance_prefers_the_goal():
    pos = torch.rand(1, 5, 2)
    feat = torch.randn(1, 5, 4)
    on = torch.ones(1, 5, 1)
    near = particle_goal_distance(torch.cat([pos, pos + 0.5]), feat.repeat(2, 1, 1), on.repeat(2, 1, 1),
                                  pos, feat, on)
    assert near[0] < 1e-6 < near[1]


def test_controller_plans_in_batch_without_env():
    world, _ = micro_world()
    net = MappingNetwork(MappingConfig(7, 17, 2, dim=32, heads=2)).eval()
    ctrl = LPWMController(world, net, ControllerConfig(history=2, candidates=3, execute=2))
    assert ctrl.cfg.horizon == 2  # T+1-history
    rng = np.random.default_rng(0)
    ctrl.reset(rng.integers(0, 255, (1, SIZE, SIZE, 3), dtype=np.uint8), seed=0)
    obs = rng.integers(0, 255, (1, SIZE, SIZE, 3), dtype=np.uint8)
    a0 = ctrl.act(obs)
    assert a0.shape == (2,) and ctrl.plans == 1 and ctrl.last_plan.scores.shape == (3,)
    assert ctrl.last_plan.frames.shape == (1, 1 + 2, 3, SIZE, SIZE)
    ctrl.act(obs)
    ctrl.act(obs)  # the third step replans (execute=2), now with two history frames
    assert ctrl.plans == 2 and ctrl.last_plan.frames.shape[1] == 2 + 2
    ctrl.reset(ctrl_goal := rng.integers(0, 255, (1, SIZE, SIZE, 3), dtype=np.uint8), seed=0)
    first = ctrl.act(obs)
    ctrl.reset(ctrl_goal, seed=0)
    torch.testing.assert_close(torch.from_numpy(ctrl.act(obs)), torch.from_numpy(first))  # seeded
    with pytest.raises(ValueError, match="expected uint8"):
        ctrl.act(np.zeros((1, 8, 8, 3), np.uint8))


@needs_sim
def test_controller_loop_runs_in_the_pusher(tmp_path):
    from lpwm.policy.evaluate import evaluate

    world, _ = micro_world()
    net = MappingNetwork(MappingConfig(7, 17, 2, dim=32, heads=2)).eval()
    ctrl = LPWMController(world, net, ControllerConfig(candidates=2))
    report = evaluate(ctrl, "pusher", episodes=1, max_steps=5, progress=False,
                      env_kwargs={"num_objects": 1})
    assert report["env_kwargs"]["image_size"] == SIZE and report["env_kwargs"]["views"] == 1
    assert report["records"][0]["steps"] == 5 and ctrl.plans == 3  # horizon 2: plans at 0, 2, 4
    assert set(report["tasks"]) == {"objects=1"}


# ----------------------------------------------------------------------------- gcbc, baselines


def test_gcbc_trains_and_acts(dataset, tmp_path):
    out = tmp_path / "gcbc"
    r = train_gcbc(dataset, out, GCBCTrainConfig(steps=4, batch_size=8, ckpt_every=2, progress=False))
    assert r.steps == 4 and r.val_loss is not None
    pol = GCBCPolicy.load(out)
    assert (pol.image_size, pol.n_views) == (SIZE, 1)
    pol.reset(np.zeros((1, SIZE, SIZE, 3), np.uint8))
    assert pol.act(np.zeros((1, SIZE, SIZE, 3), np.uint8)).shape == (2,)
    train_gcbc(dataset, out, GCBCTrainConfig(steps=1, goal="future", progress=False, overwrite=True))


@needs_sim
def test_random_baseline_eval_writes_json(tmp_path):
    out = tmp_path / "random.json"
    rc = lpwm_main(["policy", "eval", "--baseline", "random", "--env", "pusher", "--episodes", "2",
                    "--seeds", "0", "1", "--max-steps", "3", "--env-opt", "image_size=16",
                    "--env-opt", "views=1", "--no-progress", "--out", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())
    assert rep["format"] == "lpwm-policy-eval" and rep["seeds"] == [0, 1]
    assert set(rep["tasks"]) == {"objects=2", "objects=3"}
    for t in rep["tasks"].values():
        assert t["episodes"] == 4 and 0.0 <= t["success_rate"] <= 1.0 and set(t["per_seed"]) == {"0", "1"}
    assert rep["overall"]["episodes"] == 8 and len(rep["records"]) == 8
    assert len({r["env_seed"] for r in rep["records"]}) == 8
    for name, t in rep["tasks"].items():  # the mean final distance of the task's episodes
        d = [r["final_distance"] for r in rep["records"] if r["task"] == name]
        assert t["mean_final_distance"] == pytest.approx(float(np.mean(d))) and min(d) > 0
    from lpwm.policy.evaluate import format_report

    assert f"final distance {rep['overall']['mean_final_distance']:.3f} m" in format_report(rep)


@needs_sim
def test_cli_train_and_eval_lpwm_policy(dataset, tmp_path, capsys):
    from lpwm.train.checkpoint import CheckpointManager

    world, cfg = micro_world()
    CheckpointManager(tmp_path / "run" / "checkpoints").save(
        1, world.state_dict(), None, {"config": cfg.to_dict()})
    pol = tmp_path / "pol"
    assert lpwm_main(["policy", "train", str(tmp_path / "run"), "--data", str(dataset), "--out", str(pol),
                      "--steps", "2", "--batch-size", "4", "--dim", "32", "--heads", "2",
                      "--no-progress", "--probe-particles"]) == 0
    said = capsys.readouterr().out
    probe = json.loads((pol / "policy.json").read_text())["train"]["val_particle_loss"]
    assert f"particle probe {probe:.4f}" in said and "best constant action" in said
    out = tmp_path / "eval.json"
    assert lpwm_main(["policy", "eval", str(pol), "--env", "pusher", "--episodes", "1", "--max-steps", "2",
                      "--env-opt", "num_objects=1", "--no-progress", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["policy"]["kind"] == "lpwm" and rep["policy"]["controller"]["horizon"] == 2
    assert lpwm_main(["policy", "eval", str(pol), "--env", "pusher", "--episodes", "1", "--max-steps", "2",
                      "--env-opt", "num_objects=1", "--no-progress", "--latent", "particles",
                      "--out", str(out)]) == 0
    assert json.loads(out.read_text())["policy"]["controller"]["latent"] == "particles"
    diag = tmp_path / "diag.json"
    assert lpwm_main(["policy", "diagnose", str(pol), "--data", str(dataset), "--every", "2",
                      "--no-progress", "--out", str(diag)]) == 0
    rows = json.loads(diag.read_text())["rows"]
    said = capsys.readouterr().out
    assert re.search(rf"real \(particle probe\) +{rows['real (particle probe)']:.4f}\n", said)
    assert list(rows)[:2] == ["constant", "previous action"]
    spol = tmp_path / "spol"  # the state-aware mapping, through training, closed loop and diagnosis
    assert lpwm_main(["policy", "train", str(tmp_path / "run"), "--data", str(dataset), "--out", str(spol),
                      "--steps", "2", "--batch-size", "4", "--dim", "32", "--heads", "2",
                      "--no-progress", "--with-state"]) == 0
    assert json.loads((spol / "policy.json").read_text())["mapping"]["state_dim"] == 3
    assert lpwm_main(["policy", "eval", str(spol), "--env", "pusher", "--episodes", "1", "--max-steps", "2",
                      "--env-opt", "num_objects=1", "--no-progress", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["policy"]["kind"] == "lpwm"
    assert lpwm_main(["policy", "diagnose", str(spol), "--data", str(dataset), "--every", "4",
                      "--no-progress", "--out", str(diag)]) == 0
    assert np.isfinite(json.loads(diag.read_text())["rows"]["imagined, latent policy means"])
    gpol = tmp_path / "gpol"
    assert lpwm_main(["policy", "train-gcbc", "--data", str(dataset), "--out", str(gpol), "--steps", "2",
                      "--batch-size", "4", "--no-progress"]) == 0
    assert lpwm_main(["policy", "diagnose", str(spol), "--data", str(dataset), "--every", "4",
                      "--gcbc", str(gpol), "--no-progress", "--out", str(diag)]) == 0
    assert list(json.loads(diag.read_text())["rows"])[:3] == ["constant", "previous action", "GCBC"]
    assert lpwm_main(["policy", "eval", str(pol), "--baseline", "gcbc", "--env", "pusher",
                      "--episodes", "1"]) == 2  # a clear error: not a GCBC policy


def test_goal_and_observation_layouts():
    from lpwm.policy.evaluate import as_views, episode_seed, goal_of

    img = np.zeros((8, 8, 3), np.uint8)
    assert as_views(img).shape == (1, 8, 8, 3)  # OGBench: one view
    assert goal_of({"goal": img}).shape == (1, 8, 8, 3)
    assert goal_of({"goal_image": np.zeros((2, 8, 8, 3), np.uint8)}).shape == (2, 8, 8, 3)
    with pytest.raises(ValueError, match="no goal image"):
        goal_of({"goal": np.zeros(10)})  # a state-based OGBench goal
    assert episode_seed(0, 0, 0) != episode_seed(0, 0, 1) != episode_seed(1, 0, 0)


def test_baseline_env_gets_the_policys_image_size_on_ogbench_too():
    from lpwm.policy.cli import baseline_env_kwargs

    desc = {"kind": "random", "image_size": 32, "n_views": 1}
    # OGBench used to get no image size here, so a random row rendered at 64x64 while the policies
    # it is compared with saw 32x32
    assert baseline_env_kwargs({"decimate": 32}, desc) == {"decimate": 32, "image_size": 32, "views": 1}
    assert baseline_env_kwargs({"image_size": 64}, desc)["image_size"] == 64  # --env-opt wins
    assert baseline_env_kwargs({}, {"kind": "random"}) == {}
