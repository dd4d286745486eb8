"""Generator registry (lazy), the balls generator (determinism, physics, options), `lpwm data make/info`."""
import subprocess
import sys

import numpy as np
import pytest

from lpwm.cli import main
from lpwm.data import generators
from lpwm.data.format import read_index, validate_dataset
from lpwm.data.generators import balls
from lpwm.data.generators.common import check_options, episode_rngs, split_counts


def test_registry_names_and_lazy_imports():
    assert generators.names() == ["balls", "balls-stochastic", "balls-action", "physics2d", "obj3d", "sprites",
                                  "pusher", "ogbench-scene", "ogbench-cube", "phyre"]
    assert generators.module_name("ogbench-cube") == "lpwm.data.generators.ogbench_gen"
    with pytest.raises(ValueError, match="unknown generator"):
        generators.module_name("nope")
    code = ("import sys, lpwm.data.generators as g; g.names(); "
            "print(any(m.startswith('lpwm.data.generators.') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"



def test_missing_simulator_is_named_and_a_missing_lpwm_module_is_not_hidden(monkeypatch):
    def fails_with(name):
        def import_module(mod):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return import_module

    monkeypatch.setattr(generators.importlib, "import_module", fails_with("mujoco"))
    with pytest.raises(ValueError, match=r"generator 'obj3d' needs the package 'mujoco'"):
        generators.get("obj3d")
    monkeypatch.setattr(generators.importlib, "import_module",
                        fails_with("lpwm.data.generators.obj3d"))
    with pytest.raises(ModuleNotFoundError, match="lpwm.data.generators.obj3d"):
        generators.get("obj3d")

def test_balls_deterministic_by_seed():
    a = balls.tiny_episodes(3, 10, 32, seed=5)
    b = balls.tiny_episodes(4, 10, 32, seed=5)  # episode i does not depend on how many are made
    c = balls.tiny_episodes(3, 10, 32, seed=6)
    assert all(np.array_equal(x.frames, y.frames) and np.array_equal(x.states, y.states)
               for x, y in zip(a, b[:3], strict=True))  # b holds one more
    assert not np.array_equal(a[0].frames, c[0].frames)
    s = balls.tiny_episodes(2, 10, 32, seed=5, stochastic=True)
    assert np.array_equal(s[0].frames, balls.tiny_episodes(1, 10, 32, seed=5, stochastic=True)[0].frames)


@pytest.mark.parametrize("size", [64, 128])
def test_balls_frames_and_states(size):
    ep = balls.make_episode(np.random.default_rng(0), 20, size, n_balls=4, shapes="mixed")
    assert ep.frames.shape == (20, 1, size, size, 3) and ep.frames.dtype == np.uint8
    assert ep.states.shape == (20, 4, 5) and np.abs(ep.states[..., :2]).max() < 1
    assert ep.meta["state_fields"] == ["y", "x", "vy", "vx", "radius"] and ep.frames.max() > 100
    # the object centre pixel carries its colour (object 3 is drawn last, never covered)
    y, x = ((ep.states[0, 3, :2] + 1) * size / 2).astype(int)
    assert np.abs(ep.frames[0, 0, y, x] / 255.0 - ep.meta["colors"][3]).max() < 0.02


def test_elastic_collisions_conserve_energy_and_stochastic_kicks():
    o = check_options({"n_balls": 6, "speed": 0.06}, balls.DEFAULTS, "balls")
    pos, vel, r = balls.simulate(np.random.default_rng(0), 300, 64, o)
    energy = ((r ** 2)[None] * (vel ** 2).sum(-1)).sum(-1)
    assert np.ptp(energy) / energy.mean() < 1e-9
    assert (pos >= r[:, None] - 1e-9).all() and (pos <= 64 - r[:, None] + 1e-9).all()
    o["stochastic"] = True
    _, vel_s, _ = balls.simulate(np.random.default_rng(0), 300, 64, o)
    energy_s = ((r ** 2)[None] * (vel_s ** 2).sum(-1)).sum(-1)
    assert np.ptp(energy_s) / energy_s.mean() > 0.01  # kicks change the energy
    assert np.linalg.norm(vel_s, axis=-1).max() < 2 * 0.08 * 64  # capped at kicks; collisions may exceed a bit


def test_options_are_checked():
    with pytest.raises(ValueError, match="unknown option.*n_bals"):
        balls.make_episode(np.random.default_rng(0), 4, 32, n_bals=3)
    with pytest.raises(ValueError, match="shapes"):
        balls.make_episode(np.random.default_rng(0), 4, 32, shapes="star")
    assert check_options({"stochastic": "true", "n_balls": "5"}, balls.DEFAULTS, "b")["n_balls"] == 5
    with pytest.raises(ValueError, match="true or false"):
        check_options({"stochastic": "maybe"}, balls.DEFAULTS, "b")
    with pytest.raises(ValueError, match="cannot place"):
        balls.make_episode(np.random.default_rng(0), 4, 32, n_balls=8, radius_min=0.3, radius_max=0.3)


def test_balls_action_stores_actions_and_goal():
    eps = balls.tiny_episodes(3, 30, 32, seed=2, controlled=True)
    again = balls.tiny_episodes(3, 30, 32, seed=2, controlled=True)
    for ep, ep2 in zip(eps, again, strict=True):  # deterministic given the seed
        assert np.array_equal(ep.frames, ep2.frames) and np.array_equal(ep.actions, ep2.actions)
        assert ep.actions.shape == (30, 2) and ep.actions.dtype == np.float32
        assert np.abs(ep.actions).max() <= 1.0 and np.abs(ep.actions).max() > 0.1
        assert ep.goal.shape == (1, 32, 32, 3) and np.array_equal(ep.goal, ep.frames[-1])
        assert ep.meta["generator"] == "balls-action" and ep.meta["agent"] == 0
        ep.checked()
    acts = np.concatenate([ep.actions for ep in eps])
    changes = (np.abs(np.diff(acts, axis=0)).sum(-1) > 0).mean()
    assert 0.1 < changes < 0.45  # piecewise constant, resampled with probability 0.25
    assert balls.tiny_episodes(1, 8, 32, seed=2)[0].actions is None  # plain balls: none


def test_balls_action_agent_follows_its_action():
    size, speed = 64, 0.05
    ep = balls.make_episode(np.random.default_rng(3), 400, size, controlled=True, n_balls=3,
                            agent_speed=speed, action_change_prob=0.3)
    st = ep.states  # [T, N, 5]: y, x (in [-1, 1]), vy, vx, radius
    pos, r = st[..., :2], st[0, :, 4]
    step = pos[1:, 0] - pos[:-1, 0]
    margin = 1.5 * speed * 2  # more than a frame of the fastest motion, in [-1, 1] units
    free_wall = ((np.abs(pos[:-1, 0]) < 1 - r[0] - margin) & (np.abs(pos[1:, 0]) < 1 - r[0] - margin)).all(-1)
    gap = np.linalg.norm(pos[:, 1:] - pos[:, :1], axis=-1) - r[1:] - r[0]  # [T, N-1]
    free_hit = (gap[:-1] > margin).all(-1) & (gap[1:] > margin).all(-1)
    free = free_wall & free_hit
    assert free.sum() > 40
    np.testing.assert_allclose(step[free], ep.actions[:-1][free] * speed * 2, atol=1e-5)
    # at a wall the agent stops rather than bounces: it never leaves the image
    assert (np.abs(pos[:, 0]) <= 1 - r[0] + 1e-5).all()
    # the other balls get no kicks: their speed changes only when they meet the agent
    sp = np.linalg.norm(st[:, 1:, 2:4], axis=-1)
    o = check_options({"n_balls": 2, "controlled": True}, balls.DEFAULTS, "balls")
    ep2 = balls.make_episode(np.random.default_rng(4), 300, size, **o)
    sp2, g2 = np.linalg.norm(ep2.states[:, 1, 2:4], axis=-1), (
        np.linalg.norm(ep2.states[:, 1, :2] - ep2.states[:, 0, :2], axis=-1) - ep2.states[0, :2, 4].sum())
    near = (g2[:-1] < 0.3) | (g2[1:] < 0.3)
    assert np.allclose(np.diff(sp2)[~near], 0, atol=1e-5) and (~near).sum() > 100
    assert sp.min() > 0


def test_balls_action_options_are_checked(tmp_path):
    with pytest.raises(ValueError, match="controlled=True needs stochastic=False"):
        balls.make_episode(np.random.default_rng(0), 4, 32, controlled=True, stochastic=True)
    with pytest.raises(ValueError, match="agent_speed"):
        balls.make_episode(np.random.default_rng(0), 4, 32, controlled=True, agent_speed=0.0)
    with pytest.raises(ValueError, match="action_change_prob"):
        balls.generate(tmp_path / "x", 2, 4, 32, controlled=True, action_change_prob=1.5, progress=False)
    assert not (tmp_path / "x").exists()  # refused before anything was written
    with pytest.raises(ValueError, match="controlled=True needs stochastic=False"):
        generators.generate("balls-action", tmp_path / "y", 2, 4, stochastic=True, progress=False)


def test_split_counts_and_rngs():
    assert split_counts(10, (0.8, 0.1, 0.1)) == {"train": 8, "val": 1, "test": 1}
    assert split_counts(2, (0.8, 0.1, 0.1)) == {"train": 2}
    assert split_counts(3, (0.0, 0.5, 0.5)) == {"val": 1, "test": 2}
    with pytest.raises(ValueError):
        split_counts(5, (1, -1, 0))
    r1, r2 = episode_rngs(0, 2)
    assert r1.integers(1 << 30) != r2.integers(1 << 30)


def test_cli_make_and_info(tmp_path, capsys):
    out = tmp_path / "balls"
    assert main(["data", "make", "balls-stochastic", "--out", str(out), "--episodes", "10", "--frames", "8",
                 "--size", "32", "--opt", "n_balls=2", "--opt", "shapes=square"]) == 0
    idx = read_index(out)
    assert {k: v["num_episodes"] for k, v in idx["splits"].items()} == {"train": 8, "val": 1, "test": 1}
    assert idx["meta"]["options"]["stochastic"] is True and idx["meta"]["options"]["shapes"] == "square"
    assert main(["data", "make", "balls", "--out", str(out), "--episodes", "2", "--frames", "4"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["data", "info", str(out)]) == 0
    assert "train: 8 episodes, 64 frames" in capsys.readouterr().out
    (out / "test" / "ep_000000.npz").write_bytes(b"broken")
    assert main(["data", "info", str(out)]) == 1
    assert "test/ep_000000.npz: unreadable" in capsys.readouterr().out
    assert main(["data", "make", "balls", "--out", str(out), "--episodes", "2", "--frames", "4", "--overwrite"]) == 0
    assert validate_dataset(out).ok
    act = tmp_path / "balls-action"
    assert main(["data", "make", "balls-action", "--out", str(act), "--episodes", "4", "--frames", "6",
                 "--size", "32", "--opt", "action_change_prob=0.5"]) == 0
    idx = read_index(act)
    assert idx["meta"]["generator"] == "balls-action" and idx["meta"]["options"]["controlled"] is True
    assert idx["splits"]["train"]["action_dim"] == 2
    assert {"actions", "goal"} <= set(idx["splits"]["train"]["conditioning"])
