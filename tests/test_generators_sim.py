"""The simulator-based generators: physics2d (pymunk), obj3d and pusher (MuJoCo), OGBench play data.

Small on purpose (a couple of short episodes each); every test skips with the reason when its
simulator is not installed or MuJoCo cannot render here.
"""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from lpwm.data.format import load_episode, validate_dataset


def _need(*modules: str) -> None:
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        pytest.skip(f"needs {', '.join(missing)} (pip install 'lpwm[sim]')")


def _need_mujoco(*extra: str) -> None:
    _need("mujoco", *extra)
    from lpwm.envs.render import RenderError, choose_gl_backend

    try:
        choose_gl_backend()
    except RenderError as e:
        pytest.skip(f"MuJoCo cannot render offscreen here: {e}")


def _episodes(root, split="train"):
    rep = validate_dataset(root)
    assert rep.ok, rep.format()
    return [load_episode(p) for p in sorted((root / split).glob("ep_*.npz"))]


def test_physics2d_deterministic_with_states(tmp_path):
    _need("pymunk")
    from lpwm.data.generators import physics2d

    rep = physics2d.generate(tmp_path / "a", episodes=3, frames=12, image_size=32, seed=4)
    assert rep["frames"] == 36
    physics2d.generate(tmp_path / "b", episodes=3, frames=12, image_size=32, seed=4)
    physics2d.generate(tmp_path / "c", episodes=3, frames=12, image_size=32, seed=5)
    a, b, c = (_episodes(tmp_path / d)[0] for d in "abc")
    assert a.frames.shape == (12, 1, 32, 32, 3) and a.frames.dtype == np.uint8
    assert a.states.shape == (12, 4, 7) and a.meta["state_fields"][-1] == "present"
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.states, b.states)
    assert not np.array_equal(a.frames, c.frames)
    present = a.states[0, :, -1] > 0
    assert present[0]  # the action ball
    assert np.abs(a.states[-1, present, 0] - a.states[0, present, 0]).max() > 0.01  # things fall


def test_physics2d_option_errors(tmp_path):
    _need("pymunk")
    from lpwm.data.generators import physics2d

    with pytest.raises(ValueError, match="n_ball"):
        physics2d.generate(tmp_path, 2, 10, n_ball=2)
    with pytest.raises(ValueError, match="n_balls"):
        physics2d.generate(tmp_path, 2, 10, n_balls=[3, 1])
    with pytest.raises(ValueError, match="frames"):
        physics2d.generate(tmp_path, 2, 1)
    assert physics2d.resolve_options({"n_balls": "1,2"})["n_balls_range"] == (1, 2)  # --opt n_balls=1,2


def test_obj3d_two_views(tmp_path):
    _need_mujoco()
    from lpwm.data.generators import obj3d

    obj3d.generate(tmp_path, episodes=2, frames=10, image_size=32, seed=1, views=2, split_fracs=(1, 0, 0))
    ep = _episodes(tmp_path)[0]
    assert ep.frames.shape == (10, 2, 32, 32, 3)
    assert ep.states.shape == (10, 6, 13)
    assert not np.array_equal(ep.frames[:, 0], ep.frames[:, 1])  # two different cameras
    ball = ep.states[:, 0, :2]
    assert np.linalg.norm(ball[-1] - ball[0]) > 0.1  # the ball was launched
    with pytest.raises(ValueError, match="views"):
        obj3d.generate(tmp_path / "x", 1, 5, views=3)


def test_pusher_generator_fields(tmp_path):
    _need_mujoco("gymnasium")
    from lpwm.data.generators import pusher

    pusher.generate(tmp_path, episodes=2, frames=30, image_size=32, seed=2, split_fracs=(1, 0, 0))
    for ep in _episodes(tmp_path):
        T = 30
        assert ep.frames.shape == (T, 2, 32, 32, 3) and ep.actions.shape == (T, 2)
        assert ep.instruction.startswith(("push the", "move the", "slide the"))
        assert isinstance(ep.meta["hindsight_instruction"], str) and ep.meta["hindsight_instruction"]
        real = ep.meta["length"]
        assert ep.done.sum() == T - real + 1 and ep.done[real - 1] and not ep.done[: real - 1].any()
        np.testing.assert_array_equal(ep.goal, ep.frames[real - 1])
        assert np.abs(ep.actions[real - 1:]).max() == 0.0
        assert np.abs(ep.actions).max() <= 1.0
        assert ep.states.shape == (T, 4, 4)


def test_ogbench_cube_play_data(tmp_path):
    _need_mujoco("gymnasium", "ogbench")
    from lpwm.data.generators import ogbench_gen

    ogbench_gen.generate(tmp_path, episodes=1, frames=8, seed=0, task="cube", goal_offset=2, decimate=32)
    ep = _episodes(tmp_path)[0]
    assert ep.frames.shape == (8, 1, 64, 64, 3)
    assert ep.actions.shape == (8, 5) and np.abs(ep.actions).max() <= 1.0
    np.testing.assert_array_equal(ep.goal, ep.frames[5])
    assert ep.done.tolist() == [False] * 7 + [True]
    assert ep.states.shape == (8, 1, 7)
    assert ep.meta["env_id"] == "visual-cube-single-v0" and ep.meta["targets"][0][1] == "cube"
    assert ep.meta["render"] == {"shadows": False, "msaa": False, "decimate": 32}
    with pytest.raises(ValueError, match="task"):
        ogbench_gen.generate(tmp_path / "x", 1, 8, task="antmaze-large-navigate-v0")


def _sphere_mesh_xml(n: int = 40) -> str:
    th, ph = np.meshgrid(np.linspace(0.05, np.pi - 0.05, n), np.linspace(0, 2 * np.pi, n, endpoint=False))
    v = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3) * 0.1
    idx = np.arange(n * n).reshape(n, n)
    a, b = idx, np.roll(idx, -1, axis=0)
    f = np.concatenate([np.stack([a[:, :-1], b[:, :-1], a[:, 1:]], -1).reshape(-1, 3),
                        np.stack([b[:, :-1], b[:, 1:], a[:, 1:]], -1).reshape(-1, 3)])
    verts = " ".join(f"{x:.5f}" for x in v.ravel())
    faces = " ".join(str(i) for i in f.ravel())
    return (f'<mujoco><asset><mesh name="m" vertex="{verts}" face="{faces}"/></asset><worldbody>'
            '<geom type="plane" size="1 1 .1"/><body pos="0 0 .5"><freejoint/>'
            '<geom type="mesh" mesh="m"/></body></worldbody></mujoco>')


def test_decimate_meshes_keeps_physics():
    _need_mujoco()
    from lpwm.envs.ogbench_env import decimate_meshes
    from lpwm.envs.render import import_mujoco

    mujoco = import_mujoco()
    runs = []
    for cells in (0, 8):
        model = mujoco.MjModel.from_xml_string(_sphere_mesh_xml())
        faces = int(model.mesh_facenum[0])
        if cells:
            before, after = decimate_meshes(model, cells)
            assert before == faces and after < faces / 4
            assert int(model.mesh_facenum[0]) == after
        data = mujoco.MjData(model)
        mujoco.mj_step(model, data, nstep=300)
        runs.append(data.qpos.copy())
    np.testing.assert_array_equal(runs[0], runs[1])
