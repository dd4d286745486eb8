"""OGBench play data ("ogbench-scene", "ogbench-cube"), generated here with OGBench's own oracles.

The official OGBench datasets are downloaded by ``ogbench.make_env_and_datasets``, which is not
possible on machines without internet; this generator follows OGBench's data-collection recipe
instead: the environment in ``mode="data_collection"`` (``terminate_at_goal=False``), the
non-Markovian plan oracles of ``ogbench.manipspace.oracles.plan`` chosen by
``info["privileged/target_task"]``, a new target (``env.unwrapped.set_new_target``) whenever the
current oracle is done, OGBench's per-environment cube-stacking probabilities, and, for the
scene, OGBench's health check (episodes where the cube leaves the visible area are redone).

Rendering: shadows and multisampling are off (`lpwm.envs.ogbench_env.apply_fast_render`), so
pixels differ from OGBench's official renders; evaluate in environments made with
`lpwm.envs.make_env`, which uses the same settings.

Stored per episode: frames uint8 [T, 1, H, W, 3] (the observation before each action), actions
float32 [T, 5] (OGBench's normalised actions), goal uint8 [1, H, W, 3] (a later frame of the
same episode: the last one by default, ``goal_offset`` frames before the end otherwise), done
(True on the last frame only) and states float32 [T, B, 7] (each cube's position and
quaternion wxyz). The oracle's sequence of target tasks is in ``meta["targets"]``.

Options: task ("scene", "cube" = cube-single, "cube-double", ..., or an OGBench id), noise and
noise_smoothing (the oracles'), p_random_action, goal_offset, health_check, decimate (simplified
robot meshes: about 4x faster rendering, pixels change slightly, physics is unchanged).
"""
from __future__ import annotations

import numpy as np

from lpwm.data.generators._sim import check_sizes, public_options, resolve, run

NAME = "ogbench"
DEFAULTS = dict(
    task="scene",          # scene, cube (single), cube-double, cube-triple, cube-quadruple, or an OGBench id
    noise=0.1,             # plan oracle noise (OGBench's default for play data)
    noise_smoothing=0.5,   # plan oracle noise smoothing
    p_random_action=0.0,   # probability of a uniformly random action instead of the oracle's
    goal_offset=0,         # the goal image is frame T - 1 - goal_offset
    health_check=True,     # scene: redo episodes where the cube leaves the visible area
    decimate=0,            # 0: OGBench's meshes; N: meshes simplified on an N-cell grid (32: ~4x faster)
)
MAX_RETRIES = 10


def stack_probability(env_id: str, rng: np.random.Generator) -> float:
    """OGBench's per-episode probability of stacking the target cube, by environment."""
    if "single" in env_id:
        return 0.0
    ranges = {"double": (0.0, 0.25), "triple": (0.05, 0.35), "quadruple": (0.1, 0.5), "octuple": (0.0, 0.35)}
    for key, (lo, hi) in ranges.items():
        if key in env_id:
            return float(rng.uniform(lo, hi))
    return 0.5


def scene_is_healthy(block_xyz: np.ndarray) -> bool:
    """OGBench's scene check: the cube never goes too far right, nor too far left outside the drawer."""
    if (block_xyz[:, 1] >= 0.29).any():
        return False
    too_left = (block_xyz[:, 1] <= -0.3) & ((block_xyz[:, 2] < 0.06) | (block_xyz[:, 2] > 0.08))
    return not too_left.any()


def _block_states(info: dict, n_blocks: int) -> np.ndarray:
    return np.stack([np.concatenate([info[f"privileged/block_{i}_pos"], info[f"privileged/block_{i}_quat"]])
                     for i in range(n_blocks)]).astype(np.float32)


def rollout(env, oracles: dict, seed: int, frames: int, opts: dict) -> dict:
    """One play episode of `frames` steps; numpy's global RNG (used by the oracles' noise) is
    seeded for the episode and restored afterwards."""
    rng = np.random.default_rng(seed)
    saved = np.random.get_state()
    np.random.seed(int(rng.integers(2**31 - 1)))
    try:
        ob, info = env.reset(seed=int(rng.integers(2**31 - 1)))
        n_blocks = sum(1 for k in info if k.startswith("privileged/block_") and k.endswith("_pos"))
        p_stack = stack_probability(env.spec.id, rng)
        agent = oracles[info["privileged/target_task"]]
        agent.reset(ob, info)
        targets = [[0, str(info["privileged/target_task"])]]
        obs, acts, states = [], [], []
        for t in range(frames):
            if rng.random() < opts["p_random_action"]:
                action = rng.uniform(-1.0, 1.0, 5)
            else:
                action = np.asarray(agent.select_action(ob, info))
            action = np.clip(action, -1.0, 1.0)
            obs.append(ob)
            acts.append(action)
            states.append(_block_states(info, n_blocks))
            ob, _, _, _, info = env.step(action)
            if agent.done and t + 1 < frames:
                agent_ob, agent_info = env.unwrapped.set_new_target(p_stack=p_stack)
                agent = oracles[agent_info["privileged/target_task"]]
                agent.reset(agent_ob, agent_info)
                targets.append([t + 1, str(agent_info["privileged/target_task"])])
    finally:
        np.random.set_state(saved)
    return {"frames": np.stack(obs)[:, None], "actions": np.stack(acts).astype(np.float32),
            "states": np.stack(states), "targets": targets}


def make_episode(env, oracles: dict, seed: int, frames: int, opts: dict):
    """One episode (an `Episode`); unhealthy scene episodes are redone with new seeds."""
    from lpwm.data.format import Episode, done_from_length

    rng = np.random.default_rng(seed)
    attempt_seed = seed
    check = opts["health_check"] and "scene" in env.spec.id
    for attempt in range(MAX_RETRIES):  # noqa: B007 (read after the loop: the attempts made)
        ep = rollout(env, oracles, attempt_seed, frames, opts)
        if not check or scene_is_healthy(ep["states"][:, 0, :3]):
            break
        attempt_seed = int(rng.integers(2**31 - 1))
    else:
        raise RuntimeError(f"{NAME}: {MAX_RETRIES} unhealthy episodes in a row (episode seed {seed}); "
                           "set health_check=False to keep them")
    goal_t = frames - 1 - int(opts["goal_offset"])
    meta = {"env_id": env.spec.id, "targets": ep["targets"], "goal_frame": goal_t, "attempts": attempt + 1,
            "rollout_seed": attempt_seed, "state_fields": ["x", "y", "z", "qw", "qx", "qy", "qz"],
            "render": render_meta(opts)}
    return Episode(frames=ep["frames"], actions=ep["actions"], goal=ep["frames"][goal_t].copy(),
                   done=done_from_length(frames, frames), states=ep["states"], meta=meta)


def render_meta(opts: dict) -> dict:
    """The render settings of the data (use the same with `lpwm.envs.make_env` for evaluation)."""
    return {"shadows": False, "msaa": False, "decimate": int(opts["decimate"])}


def resolve_options(options: dict, frames: int) -> dict:
    """The generator options with defaults filled in and checked."""
    opts = resolve(NAME, options, DEFAULTS)
    if not 0.0 <= float(opts["p_random_action"]) <= 1.0:
        raise ValueError(f"{NAME}: option 'p_random_action' must be in [0, 1], got {opts['p_random_action']!r}")
    if not 0 <= int(opts["goal_offset"]) < int(frames):
        raise ValueError(f"{NAME}: option 'goal_offset' must be in [0, frames), got {opts['goal_offset']!r}")
    for key in ("noise", "noise_smoothing", "decimate"):
        if not float(opts[key]) >= 0:
            raise ValueError(f"{NAME}: option {key!r} must be >= 0, got {opts[key]!r}")
    return opts


def make_env(task: str, frames: int, image_size: int, decimate: int = 0):
    """The data-collection environment for `task` with fast rendering."""
    from lpwm.envs.ogbench_env import env_id, make_ogbench_env

    eid = env_id(task)
    if not eid.startswith(("visual-cube", "visual-scene", "visual-puzzle")):
        raise ValueError(f"{NAME}: option 'task' must name a visual OGBench manipulation environment "
                         f"(scene, cube, cube-double, ... or visual-*-v0), got {task!r}")
    return make_ogbench_env(eid, decimate=decimate, terminate_at_goal=False, mode="data_collection",
                            max_episode_steps=int(frames) + 1, width=int(image_size), height=int(image_size))


def generate(out_dir, episodes, frames, image_size=64, seed=0, split_fracs=(0.8, 0.1, 0.1),
             overwrite=False, **options):
    """Write OGBench play data to `out_dir` (train/val/test); returns a summary dict.

    Options (defaults in `DEFAULTS`): task, noise, noise_smoothing, p_random_action,
    goal_offset, health_check, decimate.
    """
    from lpwm.envs.ogbench_env import env_id, make_plan_oracles

    check_sizes(NAME, frames, image_size)
    opts = resolve_options(options, frames)
    env = make_env(opts["task"], frames, image_size, int(opts["decimate"]))
    oracles = make_plan_oracles(env, noise=float(opts["noise"]), noise_smoothing=float(opts["noise_smoothing"]))
    name = f"{NAME}-{opts['task']}"
    meta = {"frames": int(frames), "image_size": int(image_size), "options": public_options(opts, DEFAULTS),
            "env_id": env_id(opts["task"]), "render": render_meta(opts)}
    try:
        return run(name, out_dir, episodes, seed, split_fracs, overwrite,
                   lambda s: make_episode(env, oracles, s, int(frames), opts), meta=meta)
    finally:
        env.close()
