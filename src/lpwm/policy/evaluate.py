"""Closed-loop evaluation of goal-conditioned policies in gymnasium environments.

Environments (made with `lpwm.envs.make_env`, the render settings of lpwm's generated data):

- "lpwm/Pusher-v0" ("pusher"): one task per number of objects in the environment's range
  ("objects=1", ...); the layout, target object and region are drawn from the episode's seed;
  the goal image is ``info["goal_image"]`` and success ``info["success"]``.
- OGBench visual manipulation ("cube", "scene", "visual-cube-single-v0", ...): OGBench's five
  evaluation tasks (``reset(options={"task_id": i})``), goal image ``info["goal"]``, success
  ``info["success"]``, episode length from OGBench's TimeLimit.

An episode succeeds when ``info["success"]`` is True at any step (both environments end the
episode on success, so this is also the success at the end). Every (seed, task, episode) has its
own environment seed, drawn from numpy's SeedSequence([seed, task, episode]) so that evaluation
layouts do not coincide with the generators' episode seeds (0, 1, 2, ...). Seeds are evaluation
seeds (layouts and the policy's sampling), not training seeds.

A policy has `reset(goal, seed)` (goal uint8 [V, H, W, 3]) and `act(obs) -> action`
(obs uint8 [V, H, W, 3]); actions are clipped to the action space.
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from lpwm.progress import progress_bar

PUSHER_NAMES = ("lpwm/Pusher-v0", "Pusher-v0", "pusher")


@dataclass
class Task:
    name: str
    options: dict


class RandomPolicy:
    """Uniform random actions in the action space (seeded per episode)."""

    name = "random"

    def __init__(self, action_space):
        self.space = action_space
        self.rng = np.random.default_rng(0)

    def reset(self, goal: np.ndarray, seed: Optional[int] = None) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(self.space.low, self.space.high).astype(np.float32)


class PusherExpertPolicy:
    """The pusher's scripted expert (`lpwm.envs.pusher.expert_action`, with the data
    generator's default noise): the upper reference of the pusher tables. It reads the
    simulator state, not the images."""

    name = "expert"

    def __init__(self, env, noise: float = 0.3):
        self.env, self.noise = env, float(noise)
        self.rng = np.random.default_rng(0)

    def reset(self, goal: np.ndarray, seed: Optional[int] = None) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        from lpwm.envs.pusher import expert_action

        return expert_action(self.env, rng=self.rng, noise=self.noise)


def as_views(img: np.ndarray) -> np.ndarray:
    """An observation or goal image as uint8 [V, H, W, 3] (OGBench gives [H, W, 3])."""
    img = np.asarray(img)
    if img.ndim == 3:
        img = img[None]
    if img.ndim != 4 or img.shape[-1] != 3:
        raise ValueError(f"expected an RGB image [H, W, 3] or views [V, H, W, 3], got {list(img.shape)}")
    return img


def make_eval_env(name: str, image_size: Optional[int] = None, n_views: Optional[int] = None,
                  **kwargs):
    """The environment `name` with the policy's image size and views (pusher: image_size and
    views; OGBench: width and height, one view). kwargs go to the environment."""
    from lpwm.envs import make_env

    if name in PUSHER_NAMES:
        if image_size is not None:
            kwargs.setdefault("image_size", image_size)
        if n_views is not None:
            kwargs.setdefault("views", n_views)
    else:
        if n_views not in (None, 1):
            raise ValueError(f"{name}: OGBench renders one view; the policy expects {n_views}")
        if image_size is not None:
            kwargs.setdefault("width", image_size)
            kwargs.setdefault("height", image_size)
    return make_env(name, **kwargs)


def env_tasks(name: str, env, tasks: Optional[Sequence[str]] = None) -> list[Task]:
    """The evaluation tasks of an environment (module docstring); `tasks` keeps those named
    (pusher: "objects=N"; OGBench: "task1", "task1_horizontal", ...)."""
    u = env.unwrapped
    if name in PUSHER_NAMES:
        lo, hi = u.num_objects
        all_tasks = [Task(f"objects={n}", {"num_objects": n}) for n in range(lo, hi + 1)]
    elif hasattr(u, "task_infos") and u.task_infos:
        all_tasks = [Task(info.get("task_name", f"task{i + 1}"), {"task_id": i + 1, "render_goal": False})
                     for i, info in enumerate(u.task_infos)]
    else:
        raise ValueError(f"{name}: no evaluation tasks (expected the pusher or an OGBench "
                         "manipulation environment in task mode)")
    if not tasks:
        return all_tasks
    chosen = [t for t in all_tasks if t.name in tasks or t.name.split("_")[0] in tasks]
    missing = [n for n in tasks if not any(n in (t.name, t.name.split("_")[0]) for t in all_tasks)]
    if missing:
        raise ValueError(f"{name}: unknown task(s) {', '.join(missing)}; tasks: "
                         f"{', '.join(t.name for t in all_tasks)}")
    return chosen


def goal_of(info: dict) -> np.ndarray:
    """The goal image uint8 [V, H, W, 3] from a reset info."""
    for key in ("goal_image", "goal"):
        g = info.get(key)
        if g is not None and np.asarray(g).dtype == np.uint8 and np.asarray(g).ndim in (3, 4):
            return as_views(g)
    raise ValueError("the environment's reset info holds no goal image ('goal_image', or "
                     "OGBench's 'goal' of a visual environment)")


def episode_seed(seed: int, task: int, episode: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(task), int(episode)]).generate_state(1)[0])


def run_episode(env, policy, task: Task, seed: int, max_steps: Optional[int] = None) -> dict:
    """One episode; returns {"success", "steps", "return"} (plus the pusher's final distance)."""
    obs, info = env.reset(seed=seed, options=dict(task.options))
    policy.reset(goal_of(info), seed=seed)
    low, high = env.action_space.low, env.action_space.high
    success, ret, steps = bool(info.get("success", False)), 0.0, 0
    while max_steps is None or steps < max_steps:
        action = np.clip(np.asarray(policy.act(as_views(obs)), dtype=np.float32), low, high)
        obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        ret += float(reward)
        success = success or bool(info.get("success", False))
        if terminated or truncated:
            break
    out = {"success": success, "steps": steps, "return": ret}
    if "distance" in info:
        out["final_distance"] = float(info["distance"])
    return out


def evaluate(policy, env_name: str, episodes: int, seeds: Sequence[int] = (0,),
             tasks: Optional[Sequence[str]] = None, max_steps: Optional[int] = None,
             env_kwargs: Optional[dict] = None, progress: bool = True,
             describe: Optional[dict] = None) -> dict[str, Any]:
    """Success rates of `policy` (an object, "random", or "expert" for the pusher) on every task
    of `env_name`: `episodes` episodes per task and seed. Returns the JSON-able report (see
    `summarize`); `describe` is stored in it as the policy's description."""
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: must be >= 1")
    env_kwargs = dict(env_kwargs or {})
    image_size = env_kwargs.pop("image_size", getattr(policy, "image_size", None))
    n_views = env_kwargs.pop("views", getattr(policy, "n_views", None))
    env = make_eval_env(env_name, image_size, n_views, **env_kwargs)
    env_kwargs.update(image_size=image_size, views=n_views)
    if isinstance(policy, str):
        if policy == "random":
            policy = RandomPolicy(env.action_space)
        elif policy == "expert" and env_name in PUSHER_NAMES:
            policy = PusherExpertPolicy(env)
        else:
            env.close()
            raise ValueError(f"policy {policy!r}: give a policy object, 'random', or 'expert' "
                             "(pusher only)")
    t0 = time.monotonic()
    records = []
    try:
        task_list = env_tasks(env_name, env, tasks)
        total = len(seeds) * len(task_list) * episodes
        bar = progress_bar(total=total, desc=f"eval {env_name}", disable=not progress, dynamic_ncols=True)
        for s in seeds:
            for ti, task in enumerate(task_list):
                for e in range(episodes):
                    es = episode_seed(s, ti, e)
                    r = run_episode(env, policy, task, es, max_steps)
                    records.append({"task": task.name, "seed": int(s), "episode": e, "env_seed": es, **r})
                    bar.update(1)
                    done = [x["success"] for x in records]
                    bar.set_postfix(success=f"{np.mean(done):.2f}")
        bar.close()
    finally:
        env.close()
    return summarize(records, env_name, episodes, list(seeds), policy, describe,
                     max_steps, env_kwargs, time.monotonic() - t0)


def summarize(records: list[dict], env_name: str, episodes: int, seeds: list, policy,
              describe: Optional[dict], max_steps, env_kwargs: dict, elapsed: float) -> dict:
    """The report: per task the success rate over all its episodes, its standard deviation over
    seeds and the per-seed rates, the mean episode length and (pusher) the mean final distance of
    the object to its goal; the same over all tasks ("overall"); every episode."""
    def stats(rows: list[dict]) -> dict:
        per_seed = {str(s): float(np.mean([r["success"] for r in rows if r["seed"] == s])) for s in seeds}
        out = {"success_rate": float(np.mean([r["success"] for r in rows])),
               "std_over_seeds": float(np.std(list(per_seed.values()))),
               "per_seed": per_seed, "episodes": len(rows),
               "mean_steps": float(np.mean([r["steps"] for r in rows]))}
        if rows and all("final_distance" in r for r in rows):  # the pusher: object to goal, m
            out["mean_final_distance"] = float(np.mean([r["final_distance"] for r in rows]))
        return out

    names = list(dict.fromkeys(r["task"] for r in records))
    return {
        "format": "lpwm-policy-eval", "env": env_name, "env_kwargs": env_kwargs,
        "policy": describe or {"kind": getattr(policy, "name", type(policy).__name__)},
        "episodes_per_task_per_seed": episodes, "seeds": seeds, "max_steps": max_steps,
        "success": "info['success'] at any step of the episode",
        "tasks": {n: stats([r for r in records if r["task"] == n]) for n in names},
        "overall": stats(records), "elapsed_s": elapsed, "records": records,
    }


def write_report(report: dict, path: str | Path) -> Path:
    """Write the report as JSON (atomically)."""
    from lpwm.utils import atomic_write_json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, report)
    return path


def format_report(report: dict) -> str:
    """A few lines for the terminal: the success rate per task and overall."""
    n = report["episodes_per_task_per_seed"]
    lines = [f"{report['env']}: {report['policy'].get('kind')} policy, {n} episodes per task x "
             f"{len(report['seeds'])} seed(s) {report['seeds']}"]
    for name, t in list(report["tasks"].items()) + [("overall", report["overall"])]:
        dist = (f", final distance {t['mean_final_distance']:.3f} m"
                if "mean_final_distance" in t else "")
        lines.append(f"  {name:24s} success {100 * t['success_rate']:5.1f}% "
                     f"(+- {100 * t['std_over_seeds']:.1f} over seeds, {t['episodes']} episodes, "
                     f"{t['mean_steps']:.0f} steps on average{dist})")
    return "\n".join(lines)
