"""Offline diagnosis of an LPWM policy: where, between the particles and the executed actions,
is the expert's action lost? (`lpwm policy diagnose`; a tool of this library, not in the paper.)

The controller (`lpwm.policy.controller`) turns a goal and the last frames into k actions
through four stages: the encoder's particles, the latent actions, the dynamics' imagined
particles and the mapping network. On recorded (video, action) episodes every stage can be fed
the truth instead of its own output, so the action error of each variant says which stage
loses the action. For windows starting at frame t of each episode (the `history` real frames
t-h+1..t condition the rollout; the expert's actions a_t..a_{t+k-1} are the targets):

* ``constant``: the per-dimension median of the split's actions (the mean for MSE);
* ``previous action``: a_{t-1} for all k steps (what simply continuing the motion gives);
* ``GCBC``: with a GCBC policy given (``--gcbc``), its action for each real frame t..t+k-1 and
  the goal: the baseline's one-step error on the very same windows;
* ``real``: the real frames t-h+1..t+k, mapped as the controller maps a rollout (the inverse
  head on the real particles; with the particle probe, the real particle changes): how well
  the mapping decodes true transitions;
* ``imagined, true latent actions``: the dynamics unrolled k steps with the inverse head's
  latent actions of the real future (rollout mode "latent_action"), then mapped: what the
  dynamics keeps of the action when it is told the right latent actions;
* ``imagined, latent policy samples`` and ``... means``: the controller's own plan (rollout
  mode "policy"): what the closed loop would execute, without its goal-distance ranking;
* ``... samples (oracle best)``: per window, the error of the best of the samples, chosen with
  the true actions: what a perfect ranking of that many candidates could reach at most. Its
  reference is ``random plans (oracle best)``: as many plans of k actions drawn at random from
  the split's actions, the best one per window chosen the same way.

Errors are the mean per-step action loss of `lpwm.policy.loop.action_loss` (L1 summed over the
action dimensions by default), averaged over windows and, for sampled plans, over samples.
"""
from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace
from typing import Optional

import numpy as np
import torch

from lpwm.policy.controller import LATENTS, rollout_actions
from lpwm.policy.loop import action_errors, action_loss
from lpwm.policy.pairs import (
    check_world_model,
    encode_states,
    goal_images_of,
    images_of,
    policy_episodes,
)
from lpwm.progress import progress_bar

SOURCES = ("real", "imagined, true latent actions", "imagined, latent policy samples",
           "imagined, latent policy samples (oracle best)", "imagined, latent policy means")


@dataclass
class Diagnosis:
    """rows: {name: mean action error}; windows: how many windows were scored; settings: the
    horizon k, history h, samples, window spacing, split and loss used."""

    rows: dict[str, float]
    windows: int
    settings: dict

    def to_dict(self) -> dict:
        return {"rows": dict(self.rows), "windows": self.windows, "settings": dict(self.settings)}

    def format(self) -> str:
        s = self.settings
        lines = [f"{s['loss']} action error over {self.windows} windows of {s['horizon']} actions "
                 f"({s['split']} split, history {s['history']}; lower is better)"]
        width = max(len(k) for k in self.rows)
        lines += [f"  {k:<{width}}  {v:.4f}" for k, v in self.rows.items()]
        return "\n".join(lines)


@torch.no_grad()
def diagnose(world, mapping, data_dir, split: str = "val", *, particle_mapping=None, gcbc=None,
             horizon: Optional[int] = None, history: int = 2, samples: int = 4, every: int = 4,
             episodes: Optional[int] = None, loss: str = "l1", seed: int = 0, device="cpu",
             progress: bool = True) -> Diagnosis:
    """Score each stage of the controller on recorded episodes (module docstring).

    world, mapping: a policy's frozen LPWM and mapping network; particle_mapping: its particle
    probe, when it has one (adds the same rows mapped from particle changes); gcbc: a GCBCNet
    (`lpwm.policy.gcbc`) of the same image size and views, for the "GCBC" row. horizon: k
    (default T+1-history, the controller's); samples: latent-policy samples per window; every:
    spacing of the window starts; episodes: at most this many episodes of the split.
    """
    check_world_model(world)
    T = world.cfg.world.horizon
    if not 1 <= history <= T + 1:
        raise ValueError(f"history={history} must be in [1, T+1={T + 1}]")
    k = horizon if horizon is not None else max(T + 1 - history, 1)
    if k < 1:
        raise ValueError(f"horizon={horizon} must be >= 1")
    if samples < 1 or every < 1:
        raise ValueError(f"samples={samples} and every={every} must be >= 1")
    data, _ = policy_episodes(world, data_dir, split, "the plans are compared with them")
    n_ep = len(data) if episodes is None else min(int(episodes), len(data))
    dev = torch.device(device)
    world = world.to(dev).eval()
    nets = {"inverse": mapping.to(dev).eval()}
    if particle_mapping is not None:
        nets["particles"] = particle_mapping.to(dev).eval()
    V, goal_cond = world.cfg.particles.n_views, world.cfg.world.goal_condition
    size = world.cfg.particles.image_size
    if gcbc is not None:
        if (gcbc.cfg.image_size, gcbc.cfg.n_views) != (size, V):
            raise ValueError(f"the GCBC policy sees {gcbc.cfg.n_views} view(s) of {gcbc.cfg.image_size}x"
                             f"{gcbc.cfg.image_size}, the world model {V} of {size}x{size}")
        gcbc = gcbc.to(dev).eval()
    first = max(history - 1, 1)  # a_{t-1} must exist for the "previous action" row

    sums: dict[str, float] = {}
    count = 0
    all_actions, targets = [], []
    gen_devices = [dev.index or 0] if dev.type == "cuda" else []
    with torch.random.fork_rng(devices=gen_devices):
        torch.manual_seed(seed)
        for e in progress_bar(range(n_ep), desc=f"diagnose ({split})", disable=not progress,
                              dynamic_ncols=True):
            item = data[e]
            real = int(item["valid"].sum())
            acts = torch.from_numpy(item["actions"]).float().to(dev)
            all_actions.append(acts[:max(real - 1, 0)])
            starts = list(range(first, real - k, every))  # frames t+k (and actions t+k-1) are real
            if not starts:
                continue
            frames = item["frames"]
            goal = goal_images_of(item["goal"][None], dev) if goal_cond else None  # [V, 3, H, W]
            truth = torch.stack([acts[t:t + k] for t in starts])  # [W, k, A]
            targets.append(truth)
            prev = torch.stack([acts[t - 1].expand(k, -1) for t in starts])
            W = len(starts)

            # helpers of this episode's windows (its frames, starts, goal, W and truth bound)
            def clips(n_after: int, frames=frames, starts=starts) -> torch.Tensor:
                # [W*V, history+n_after, 3, H, W]
                return images_of(np.stack([frames[t - history + 1:t + 1 + n_after] for t in starts]), dev)

            def goals(n: int, goal=goal):
                return None if goal is None else goal.repeat(n, 1, 1, 1)

            def add(name: str, pred: torch.Tensor, n: int = 1, W=W, truth=truth) -> None:
                # pred [n*W, k, A]
                err = action_loss(pred.view(n, W, k, -1), truth.expand(n, -1, -1, -1), kind=loss)
                sums[name] = sums.get(name, 0.0) + float(err) * W

            def add_best(name: str, pred: torch.Tensor, n: int, W=W, truth=truth) -> None:
                # the best of n per window
                err = action_errors(pred.view(n, W, k, -1), truth, kind=loss).mean(-1)  # [n, W]
                sums[name] = sums.get(name, 0.0) + float(err.min(0).values.sum())

            add("previous action", prev)
            if gcbc is not None:  # one action per real frame t..t+k-1, towards the episode's goal
                if item.get("goal") is None:
                    raise ValueError(f"{data_dir}: split {split!r} has no goal images for the GCBC row")
                obs = goal_images_of(np.stack([frames[t + j] for t in starts for j in range(k)]), dev)
                g = goal_images_of(item["goal"][None], dev)[None]  # [1, V, 3, H, W]
                obs = obs.view(W * k, *g.shape[1:])
                add("GCBC", gcbc(obs, g.expand_as(obs)).view(W, k, -1))
            states = encode_states(world, clips(k))
            gp = world.goal_projection(goals(W)) if goal is not None else None
            real_roll = SimpleNamespace(goal_proj=gp, z_context=None, state=states)
            teacher = world.rollout(clips(k), cond=history, horizon=k, mode="latent_action",
                                    deterministic=True, goal=goals(W))
            policy_mean = world.rollout(clips(0), cond=history, horizon=k, mode="policy",
                                        deterministic=True, goal=goals(W))
            policy_sample = world.rollout(clips(0).repeat(samples, 1, 1, 1, 1), cond=history,
                                          horizon=k, mode="policy", deterministic=False,
                                          goal=goals(W * samples))
            for latent, net in nets.items():
                tag = "" if latent == "inverse" else " (particle probe)"
                add("real" + tag, rollout_actions(world, real_roll, history, latent, net))
                add("imagined, true latent actions" + tag,
                    rollout_actions(world, teacher, history, latent, net))
                sampled = rollout_actions(world, policy_sample, history, latent, net)
                add("imagined, latent policy samples" + tag, sampled, n=samples)
                add_best("imagined, latent policy samples (oracle best)" + tag, sampled, samples)
                add("imagined, latent policy means" + tag,
                    rollout_actions(world, policy_mean, history, latent, net))
            count += W
    if count == 0:
        raise ValueError(f"{data_dir}: no window of {history} + {k} real frames in split {split!r}; "
                         "lower --horizon or --history")
    a = torch.cat(all_actions)
    const = a.median(0).values if loss == "l1" else a.mean(0)
    truths = torch.cat(targets)
    rows = {"constant": float(action_loss(const.expand_as(truths), truths, kind=loss))}
    # the oracle row's reference: `samples` plans of k actions drawn from the split's actions
    gen = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, len(a), (samples, *truths.shape[:2]), generator=gen).to(a.device)
    err = action_errors(a[idx], truths, kind=loss).mean(-1)  # [n, W]
    rows["random plans (oracle best)"] = float(err.min(0).values.mean())
    rows.update({name: total / count for name, total in sums.items()})
    order = (["constant", "previous action", "GCBC", "random plans (oracle best)"]
             + [s + tag for tag in ("", " (particle probe)") for s in SOURCES])
    rows = {name: rows[name] for name in order if name in rows}
    settings = {"horizon": k, "history": history, "samples": samples, "every": every,
                "episodes": n_ep, "split": split, "loss": loss, "seed": seed,
                "latents": [x for x in LATENTS if x in nets]}
    return Diagnosis(rows=rows, windows=count, settings=settings)

