"""Expert data from the pusher environment (`lpwm.envs.pusher`): a LanguageTable / PandaPush
stand-in with actions, language and goal images.

Each episode resets the environment with its own seed (a task: push object k to region r) and
runs the scripted noisy expert until the task succeeds or ``frames - 1`` actions were taken.
Stored per episode:

* frames uint8 [T, V, H, W, 3] (V = ``views``, front and side cameras); when the task succeeds
  early the remaining frames repeat the last real frame and ``done`` marks them (True from the
  last real frame on);
* actions float32 [T, 2] in [-1, 1] (action t moves the stick between frames t and t+1; zero on
  the last real frame and on padding);
* goal uint8 [V, H, W, 3]: the last real frame of the episode, per view (hindsight goal);
* instruction: the task that was asked ("push the red cube to the left"); the hindsight
  instruction, what actually moved, is ``meta["hindsight_instruction"]``;
* states float32 [T, 1 + 3, 4]: the stick (x, y, 0, 1) then up to three objects
  (x, y, yaw, present), metres in the table frame (x right, y away from the front camera).
"""
from __future__ import annotations

import numpy as np

from lpwm.data.generators._sim import check_sizes, int_range, public_options, resolve, run

NAME = "pusher"
STATE_FIELDS = ["x", "y", "yaw", "present"]
DEFAULTS = dict(
    views=2,               # 1: front camera; 2: front and side
    num_objects=[2, 3],    # objects on the table (int or inclusive range, at most 3)
    noise=0.3,             # expert noise (std of the correlated noise, in action units)
    max_delta=0.03,        # metres per unit action per step
    tolerance=0.05,        # success radius around the goal region centre (m)
    object_size=0.035,     # half side of the cubes / radius of the cylinders (m)
    stick_radius=0.015,    # radius of the stick end-effector (m)
    keep_failures=True,    # keep episodes where the expert did not succeed in time
)
MAX_RETRIES = 20


def _state(env) -> np.ndarray:
    out = np.zeros((4, len(STATE_FIELDS)), dtype=np.float32)
    out[0] = (*env.effector_xy, 0.0, 1.0)
    for k in range(len(env.objects)):
        out[1 + k] = (*env.object_xy(k), env.object_yaw(k), 1.0)
    return out


def rollout(env, seed: int, frames: int, noise: float) -> dict:
    """One expert episode in `env` (unwrapped PusherEnv) padded to `frames` frames."""
    from lpwm.envs.pusher import expert_action

    obs, info = env.reset(seed=seed)
    start_xy = env.object_xy()
    video, actions, states = [obs], [], [_state(env)]
    while len(video) < frames:
        a = expert_action(env, noise=noise)
        obs, _, terminated, truncated, info = env.step(a)
        video.append(obs)
        actions.append(a)
        states.append(_state(env))
        if terminated or truncated:
            break
    real = len(video)
    pad = frames - real
    video += [video[-1]] * pad
    states += [states[-1]] * pad
    acts = np.zeros((frames, 2), dtype=np.float32)
    if actions:
        acts[: len(actions)] = np.stack(actions)
    return {"frames": np.stack(video), "actions": acts, "states": np.stack(states), "real": real,
            "success": bool(info["success"]), "hindsight": env.hindsight_instruction(start_xy),
            "start_xy": start_xy}


def make_episode(env, seed: int, frames: int, opts: dict):
    """One episode (an `Episode`); with keep_failures off, failed seeds are replaced by new ones."""
    from lpwm.data.format import Episode, done_from_length

    rng = np.random.default_rng(seed)
    attempt_seed = seed
    for attempt in range(MAX_RETRIES):  # noqa: B007 (read after the loop: the attempts made)
        ep = rollout(env, attempt_seed, frames, float(opts["noise"]))
        if ep["success"] or opts["keep_failures"]:
            break
        attempt_seed = int(rng.integers(2**31 - 1))
    else:
        raise RuntimeError(f"{NAME}: the expert failed {MAX_RETRIES} times in a row (episode seed {seed}); "
                           "raise frames, lower noise or set keep_failures=True")
    real = ep["real"]
    meta = {
        "state_fields": STATE_FIELDS, "state_rows": ["stick", "object 0", "object 1", "object 2"],
        "cameras": list(env.cameras), "success": ep["success"], "length": real,
        "hindsight_instruction": ep["hindsight"], "task": env.task, "reset_seed": attempt_seed,
        "attempts": attempt + 1, "goal_source": "last real frame",
        "objects": [{"color": o["color"], "shape": o["shape"]} for o in env.objects],
    }
    return Episode(frames=ep["frames"], actions=ep["actions"], instruction=env.instruction,
                   goal=ep["frames"][real - 1].copy(), done=done_from_length(frames, real),
                   states=ep["states"], meta=meta)


def resolve_options(options: dict) -> dict:
    """The generator options with defaults filled in and checked."""
    opts = resolve(NAME, options, DEFAULTS)
    if opts["views"] not in (1, 2):
        raise ValueError(f"{NAME}: option 'views' must be 1 or 2, got {opts['views']!r}")
    opts["num_objects_range"] = int_range(NAME, "num_objects", opts["num_objects"], 1, 3)
    if not float(opts["noise"]) >= 0:
        raise ValueError(f"{NAME}: option 'noise' must be >= 0, got {opts['noise']!r}")
    for key in ("max_delta", "tolerance", "object_size", "stick_radius"):
        if not float(opts[key]) > 0:
            raise ValueError(f"{NAME}: option {key!r} must be > 0, got {opts[key]!r}")
    return opts


def generate(out_dir, episodes, frames, image_size=64, seed=0, split_fracs=(0.8, 0.1, 0.1),
             overwrite=False, **options):
    """Write a pusher dataset to `out_dir` (train/val/test); returns a summary dict.

    Options (defaults in `DEFAULTS`): views, num_objects, noise, max_delta, tolerance,
    object_size, stick_radius, keep_failures.
    """
    from lpwm.envs.pusher import PusherEnv

    check_sizes(NAME, frames, image_size)
    opts = resolve_options(options)
    env = PusherEnv(image_size=int(image_size), views=int(opts["views"]), num_objects=opts["num_objects_range"],
                    max_steps=int(frames) - 1, max_delta=float(opts["max_delta"]),
                    tolerance=float(opts["tolerance"]), object_size=float(opts["object_size"]),
                    stick_radius=float(opts["stick_radius"]))
    meta = {"frames": int(frames), "image_size": int(image_size), "options": public_options(opts, DEFAULTS),
            "state_fields": STATE_FIELDS, "cameras": list(env.cameras), "action_space": "stick delta xy in [-1, 1]"}
    try:
        return run(NAME, out_dir, episodes, seed, split_fracs, overwrite,
                   lambda s: make_episode(env, s, int(frames), opts), meta=meta)
    finally:
        env.close()
