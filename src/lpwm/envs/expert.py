"""The scripted expert of the pusher environment.

The expert pushes the target object straight towards the goal from behind. Working in the
frame of the push direction d (object -> goal) and its normal n, with the stick at
``along`` (along d) and ``lateral`` (along n) relative to the object:

* push: when the stick is behind the object and roughly on the line through it, move along d
  (slowing down near the goal) while correcting the lateral offset, so that rotations and
  drift of the object are followed;
* go around: otherwise, first step sideways out of the object's way (keeping the side the stick
  is on), then back behind the object, then onto the pre-push point behind it.

Noise is temporally correlated Gaussian noise (AR(1), correlation ``rho``) added to the
normalised action, which is then clipped to [-1, 1]. The mode (push or approach) has a little
hysteresis kept in ``env.expert_state``; `PusherEnv.reset` clears it.
"""
from __future__ import annotations

from typing import Optional

import numpy as np


def _toward(env, stick: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Normalised action moving the stick towards `point`, at most max_delta per step."""
    delta = point - stick
    norm = np.linalg.norm(delta)
    if norm > env.max_delta:
        delta = delta * (env.max_delta / norm)
    return delta / env.max_delta


def clean_action(env) -> np.ndarray:
    """The noiseless expert action for the current state of an (unwrapped) PusherEnv."""
    k = env.task["object"]
    obj = env.object_xy(k)
    goal = env.goal_xy
    stick = env.effector_xy
    to_goal = goal - obj
    dist = float(np.linalg.norm(to_goal))
    if dist < 0.4 * env.tolerance:
        return np.zeros(2)
    d = to_goal / dist
    n = np.array([-d[1], d[0]])
    rel = stick - obj
    along, lateral = float(rel @ d), float(rel @ n)
    half = env.object_size
    reach = half * np.sqrt(2.0) + env.stick_radius  # stick centre to object centre when touching a corner
    contact = half + env.stick_radius               # ... when touching a face
    pushing = env.expert_state.get("pushing", False)
    lat_ok = abs(lateral) < (0.9 if pushing else 0.5) * half
    behind = along < -(0.6 if pushing else 0.85) * contact
    if lat_ok and behind:
        env.expert_state["pushing"] = True
        speed = min(env.max_delta, dist + 0.004)
        close_gap = np.clip(-(along + contact), -env.max_delta, env.max_delta)
        delta = d * (speed + 0.5 * close_gap) - n * lateral
        norm = np.linalg.norm(delta)
        if norm > env.max_delta:
            delta *= env.max_delta / norm
        return delta / env.max_delta
    env.expert_state["pushing"] = False
    side = np.sign(lateral) if abs(lateral) > 1e-6 else 1.0
    clear = reach + 0.02
    pre_push = obj - d * clear
    if along < -0.9 * reach:  # behind the object: go onto the pre-push point
        return _toward(env, stick, pre_push)
    if abs(lateral) < clear:  # beside or ahead, in the object's way: step sideways
        return _toward(env, stick, stick + n * side * (clear + 0.01 - abs(lateral)))
    return _toward(env, stick, obj + n * side * clear - d * clear)  # then back behind it


def pusher_expert_action(env, rng: Optional[np.random.Generator] = None, noise: float = 0.3,
                         rho: float = 0.7) -> np.ndarray:
    """Noisy expert action float32 [2] in [-1, 1] for an unwrapped PusherEnv.

    rng: the noise generator (default: the env's expert generator, seeded by `reset`).
    noise: standard deviation of the noise in normalised action units (0 for the clean expert).
    """
    rng = env.expert_rng if rng is None else rng
    action = clean_action(env)
    if noise > 0:
        prev = env.expert_state.get("noise", np.zeros(2))
        eps = rho * prev + np.sqrt(1.0 - rho * rho) * rng.normal(0.0, noise, 2)
        env.expert_state["noise"] = eps
        action = action + eps
    return np.clip(action, -1.0, 1.0).astype(np.float32)
