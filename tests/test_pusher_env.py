"""The pusher environment: gymnasium registration, seeded tasks, the expert solves, random does not;
and `make_env` for OGBench with fast render settings."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest


@pytest.fixture(scope="module")
def env():
    for mod in ("mujoco", "gymnasium"):
        if importlib.util.find_spec(mod) is None:
            pytest.skip(f"needs {mod} (pip install 'lpwm[sim]')")
    from lpwm.envs.render import RenderError, choose_gl_backend

    try:
        choose_gl_backend()
    except RenderError as e:
        pytest.skip(f"MuJoCo cannot render offscreen here: {e}")
    from lpwm.envs import make_env

    e = make_env("lpwm/Pusher-v0")
    yield e
    e.close()


def _run(env, policy, seed):
    env.reset(seed=seed)
    for _ in range(env.unwrapped.max_steps):
        _, _, terminated, truncated, info = env.step(policy())
        if terminated or truncated:
            break
    return info["success"]


def test_spaces_reset_and_goal(env):
    obs, info = env.reset(seed=0)
    assert obs.shape == (2, 64, 64, 3) and obs.dtype == np.uint8 and env.observation_space.contains(obs)
    assert info["goal_image"].shape == (2, 64, 64, 3)
    assert not np.array_equal(info["goal_image"], obs)
    assert not info["success"]
    u = env.unwrapped
    assert u.object_name(u.task["object"]) in info["instruction"]
    obs2, info2 = env.reset(seed=0)
    np.testing.assert_array_equal(obs, obs2)
    assert info2["instruction"] == info["instruction"]
    _, info3 = env.reset(seed=1, options={"object": 0, "region": "center", "num_objects": 2})
    assert info3["task"]["region"] == "center" and len(info3["object_xy"]) == 2
    with pytest.raises(ValueError, match="region"):
        env.reset(seed=1, options={"region": "moon"})


def test_expert_succeeds_random_does_not(env):
    from lpwm.envs.pusher import expert_action

    expert = [_run(env, lambda: expert_action(env), seed) for seed in range(5)]
    rand = [_run(env, env.action_space.sample, 100 + seed) for seed in range(5)]
    assert sum(expert) >= 4, expert
    assert sum(rand) <= 1, rand


def test_hindsight_instruction_reports_the_moved_object(env):
    from lpwm.envs.pusher import expert_action

    env.reset(seed=3)
    u = env.unwrapped
    start = u.object_xy()
    assert u.hindsight_instruction(start) == "leave the objects where they are"
    for _ in range(u.max_steps):
        *_, terminated, truncated, info = env.step(expert_action(env))
        if terminated or truncated:
            break
    if info["success"]:
        assert u.hindsight_instruction(start) == (f"push the {u.object_name(u.task['object'])} to "
                                                  f"{info['instruction'].split(' to ', 1)[1]}")


def test_large_objects_are_drawn_larger_and_still_solvable(env):
    """object_size / stick_radius: bigger objects cover more pixels, start where the stick can get
    behind them, and the expert still solves the tasks."""
    from lpwm.envs import make_env
    from lpwm.envs.pusher import expert_action

    big = make_env("pusher", image_size=32, views=1, num_objects=1, object_size=0.055, stick_radius=0.03)
    small = make_env("pusher", image_size=32, views=1, num_objects=1)
    try:
        def object_pixels(img):  # object pixels: saturated colours (table, floor, walls and stick are not)
            img = img.astype(int)
            return int((img.max(-1) - img.min(-1) > 100).sum())

        drawn = [(object_pixels(big.reset(seed=s)[0][0]), object_pixels(small.reset(seed=s)[0][0])) for s in range(4)]
        assert all(b > 1.8 * s for b, s in drawn), drawn
        u = big.unwrapped
        assert u.stick_bound < 0.28 and u.model.geom_size[u.model.geom("stick").id][0] == pytest.approx(0.03)
        for s in range(8):
            big.reset(seed=s)
            assert np.abs(u.object_xy()).max() <= u._layout + 1e-9
        solved = [_run(big, lambda: expert_action(big), seed) for seed in range(6)]
        assert sum(solved) >= 5, solved
    finally:
        big.close()
        small.close()


def test_goal_stick_behind_looks_like_the_end_of_a_push(env):
    """goal_stick="behind": the goal image draws the stick where a push ends, so it is closer to
    the last frame of a solved episode than the default goal image (stick at its start); the
    observations and the stick itself are unchanged."""
    from lpwm.envs import make_env
    from lpwm.envs.expert import clean_action

    kw = dict(image_size=32, views=1, num_objects=1, object_size=0.055, stick_radius=0.03)
    start, behind = make_env("pusher", **kw), make_env("pusher", goal_stick="behind", **kw)
    try:
        closer = []
        for seed in range(6):
            obs_s, info_s = start.reset(seed=seed)
            obs_b, info_b = behind.reset(seed=seed)
            np.testing.assert_array_equal(obs_s, obs_b)
            u = behind.unwrapped
            np.testing.assert_allclose(u.effector_xy, start.unwrapped.effector_xy)
            push = u.goal_xy - u.object_xy(0)
            rel = u.goal_stick_xy() - u.goal_xy
            assert float(rel @ push) < 0  # behind the object, seen from the push direction
            assert np.linalg.norm(rel) == pytest.approx(u.object_size + u.stick_radius + 0.002, abs=1e-6)
            for _ in range(u.max_steps):
                _, _, done, _, info = behind.step(clean_action(u).astype(np.float32))
                if done:
                    break
            if not info["success"]:
                continue
            last = behind.unwrapped._observe().astype(float)
            closer.append(((info_b["goal_image"] - last) ** 2).mean() < ((info_s["goal_image"] - last) ** 2).mean())
        assert len(closer) >= 4 and sum(closer) >= len(closer) - 1, closer
    finally:
        start.close()
        behind.close()


def test_bad_arguments():
    if importlib.util.find_spec("gymnasium") is None or importlib.util.find_spec("mujoco") is None:
        pytest.skip("needs gymnasium and mujoco")
    from lpwm.envs import make_env

    with pytest.raises(ValueError, match="views"):
        make_env("pusher", views=3)
    with pytest.raises(ValueError, match="stick_radius"):
        make_env("pusher", stick_radius=0.2)
    with pytest.raises(ValueError, match="object_size"):
        make_env("pusher", object_size=0.0)
    with pytest.raises(ValueError, match="goal_stick"):
        make_env("pusher", goal_stick="left")
    if importlib.util.find_spec("ogbench") is not None:
        with pytest.raises(ValueError, match="unknown environment"):
            make_env("no-such-env")


@pytest.mark.filterwarnings("ignore:.*precision lowered")
def test_make_env_ogbench_fast_render():
    for mod in ("mujoco", "gymnasium", "ogbench"):
        if importlib.util.find_spec(mod) is None:
            pytest.skip(f"needs {mod} (pip install 'lpwm[sim]')")
    from lpwm.envs import make_env

    env = make_env("visual-scene-v0")
    try:
        model = env.unwrapped._model
        assert model.vis.quality.shadowsize == 0 and model.vis.quality.offsamples == 0
        assert not model.light_castshadow.any()
        ob, info = env.reset(seed=0, options=dict(task_id=1, render_goal=True))
        assert ob.shape == (64, 64, 3) and info["goal_rendered"].shape == (64, 64, 3)
        ob, _, _, _, info = env.step(env.action_space.sample())
        assert "success" in info
    finally:
        env.close()
