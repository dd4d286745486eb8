"""Can the latent actions of an LPWM's next move be predicted from the state and the goal well
enough to be decoded into the expert's action?

For every transition t -> t+1 of a split (posterior means of the frozen encoder), this script
collects the inverse head's latent action (the truth the mapping network was trained on), the
latent policy's mean p(z_c^t | z^<=t, goal), and a probe input: every particle's position,
transparency and features at t and its position and transparency at t-1, and the goal image's
particles (by particle index). It then trains a three-layer MLP (MSE) from the probe input to the
inverse latents on the training split and, every 500 steps, decodes its validation predictions
with the policy's mapping network. Printed: the latent MSE to the inverse latents and the
mapped action error (the policy's loss, L1 by default) of the truth, the latent policy's means,
the MLP and a constant action.

If the MLP's predictions decode no better than a constant, what can be predicted of the latent
actions from the state and goal carries none of the action, whatever the latent policy's
capacity (docs/policy-measured.md). Needs a policy trained with `lpwm policy train
--with-state` or without; the mapping is used as it was trained.

With `--target actions` the same MLP regresses the expert's action itself from the same input
(the policy's loss): behaviour cloning from the particles, the most that any latent policy
decoded by a mapping could give from this state. Compare it with GCBC's validation loss, which
reads the same observations and goals as images.

With `--target state` (data with ground-truth `states`, as `lpwm data make pusher` writes) it
regresses the simulator state at t instead and prints the mean absolute error of every state
field next to that field's spread: how precisely the particles locate the objects. Every run
first prints how many particles are on (transparency > 0.5) per frame, and how much the latent
policy uses the goal: its means decoded with each validation episode's own goal image and with
the next episode's.

Collecting the transitions is the slow part (minutes per thousand episodes on a CPU);
`--cache FILE` saves them on the first run and reloads them on later ones (checked against the
policy, data, stride and episodes it was made with).

    python scripts/latent_policy_probe.py POLICY --data DIR [--steps 4000] [--stride 2] \
        [--target latents|actions|state] [--cache FILE]
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Optional

import torch
from torch import nn

from lpwm.policy.loop import action_loss
from lpwm.policy.mapping import load_lpwm_policy
from lpwm.policy.pairs import (
    encode_states,
    goal_images_of,
    images_of,
    inverse_latent_actions,
    particle_state,
    policy_episodes,
)
from lpwm.progress import progress_bar
from lpwm.types import ParticleState


@torch.no_grad()
def policy_means(model, states: ParticleState, goal_proj, n: int) -> torch.Tensor:
    """The latent policy's means of the transitions 0..n-1 of one sequence (a state [1, F, ...]):
    the prior at frame t of a window of at most T frames ending at t (as the pairs of
    `latent_action_pairs` see it). Returns [n, M+1, d_c]."""
    T = model.cfg.world.horizon
    first = model.context(states[:, :T], goal_proj=goal_proj).prior_mu[0]
    out = [first[:min(n, T)]]
    if n > T:  # windows t+1-T..t for t = T..n-1, in one batch
        starts = range(1, n - T + 1)
        win = ParticleState.cat([states[:, s:s + T] for s in starts], dim=0)
        gp = goal_proj.expand(len(starts), *goal_proj.shape[1:])
        out.append(model.context(win, goal_proj=gp).prior_mu[:, -1])
    return torch.cat(out)


@torch.no_grad()
def transitions(model, data_dir, split: str, stride: int = 1, max_episodes: Optional[int] = None,
                progress: bool = True) -> dict[str, torch.Tensor]:
    """Per transition t -> t+1 into a real frame (every `stride`-th t of each episode), one view:
    "x" [S, M, 9 + 2 d_feat] probe input, "z" / "z_policy" [S, M+1, d_c] inverse latents and latent policy
    means, "state" [S, M+1, 3] (`particle_state` at t), "actions" [S, A]; where the data has
    ground-truth object states, "sim_state" [S, N*F] (the data's `states` at t, flattened); for
    a goal-conditioned model and more than one episode, "z_policy_swapped" [S, M+1, d_c]: the
    latent policy's means with the next episode's goal image instead of the episode's own."""
    if model.cfg.particles.n_views != 1:
        raise ValueError("latent_policy_probe handles single-view models only")
    eps, _ = policy_episodes(model, data_dir, split, "the probe compares decoded actions with them")
    n_ep = len(eps) if max_episodes is None else min(len(eps), int(max_episodes))
    keys = ("x", "z", "z_policy", "z_policy_swapped", "state", "actions", "sim_state")
    out: dict[str, list] = {k: [] for k in keys}
    swap = model.cfg.world.goal_condition and n_ep > 1
    for e in progress_bar(range(n_ep), desc=f"transitions ({split})", disable=not progress,
                          dynamic_ncols=True):
        item = eps[e]
        real = int(item["valid"].sum())
        if real < 2:
            continue
        st = encode_states(model, images_of(item["frames"][None, :real], "cpu"))
        goal = goal_images_of(item["goal"][None], "cpu")
        g = encode_states(model, goal[:, None])
        gp = model.goal_projection(goal)
        z = inverse_latent_actions(model, st, gp)[0]  # [real-1, M+1, d_c]
        zp = policy_means(model, st, gp, real - 1)
        pos, tr, ft = st.pos[0], st.transp[0], st.feat[0]
        goal_x = torch.cat([g.pos[0, 0], g.transp[0, 0], g.feat[0, 0]], -1)
        t = torch.arange(0, real - 1, stride)
        prev = (t - 1).clamp_min(0)
        out["x"].append(torch.cat([pos[t], tr[t], ft[t], pos[prev], tr[prev],
                                   goal_x.expand(len(t), -1, -1)], -1))
        out["z"].append(z[t])
        out["z_policy"].append(zp[t])
        if swap:
            other = goal_images_of(eps[(e + 1) % n_ep]["goal"][None], "cpu")
            out["z_policy_swapped"].append(policy_means(model, st, model.goal_projection(other), real - 1)[t])
        out["state"].append(particle_state(pos[None], tr[None])[0, t])
        out["actions"].append(torch.from_numpy(item["actions"][:real - 1]).float()[t])
        if "states" in item:
            out["sim_state"].append(torch.from_numpy(item["states"][:real - 1]).float().flatten(1)[t])
    if not out["z"]:
        raise ValueError(f"{data_dir}: split {split!r} has no transitions into real frames")
    return {k: torch.cat(v) for k, v in out.items() if v}


def active_histogram(x: torch.Tensor, threshold: float = 0.5) -> dict[int, float]:
    """Fraction of transitions with n particles on (transparency > threshold) at t, per n,
    from probe inputs x [S, M, 9 + 2 d_feat] (transparency at index 2)."""
    n = (x[..., 2] > threshold).sum(-1)
    return {int(k): float((n == k).float().mean()) for k in torch.unique(n)}


def cached_transitions(world, policy: str, data: str, stride: int, episodes: Optional[int],
                       cache: Optional[str], progress: bool = True) -> tuple[dict, dict]:
    """(train, val) transitions; with `cache`, loaded from that file when it was written for the
    same policy, data, stride and episodes (ValueError naming the difference otherwise), else
    collected and saved there (atomically)."""
    key = {"policy": str(Path(policy).resolve()), "data": str(Path(data).resolve()),
           "stride": int(stride), "episodes": episodes}
    if cache is not None and Path(cache).exists():
        blob = torch.load(cache, map_location="cpu", weights_only=True)
        for k, v in key.items():
            if blob["key"].get(k) != v:
                raise ValueError(f"--cache {cache}: made with {k}={blob['key'].get(k)!r}, this run has "
                                 f"{k}={v!r}; use another cache file or delete this one")
        return blob["train"], blob["val"]
    train = transitions(world, data, "train", stride, episodes, progress)
    val = transitions(world, data, "val", 1, episodes, progress)
    if cache is not None:
        tmp = f"{cache}.tmp{os.getpid()}"
        torch.save({"key": key, "train": train, "val": val}, tmp)
        os.replace(tmp, cache)
    return train, val


def goal_swap_report(mapping, pairs: dict, loss: str) -> Optional[dict[str, float]]:
    """How much the latent policy uses the goal: the decoded action error of its means with the
    episode's own goal ("true") and with another episode's ("swapped"), and the mean L1 distance
    between the two decoded actions ("moved") next to the data's mean |a| ("data"); None without
    "z_policy_swapped"."""
    if "z_policy_swapped" not in pairs:
        return None
    with torch.no_grad():
        state = pairs["state"][:, None] if mapping.cfg.state_dim else None
        a_true = mapping(pairs["z_policy"][:, None], state)[:, 0]
        a_swap = mapping(pairs["z_policy_swapped"][:, None], state)[:, 0]
    return {"true": float(action_loss(a_true, pairs["actions"], kind=loss)),
            "swapped": float(action_loss(a_swap, pairs["actions"], kind=loss)),
            "moved": float((a_true - a_swap).abs().sum(-1).mean()),
            "data": float(pairs["actions"].abs().sum(-1).mean())}


def decoded_error(mapping, z: torch.Tensor, pairs: dict, loss: str) -> float:
    """Action error of the mapping network on latents z [S, N, d_c] with the pairs' states."""
    with torch.no_grad():
        state = pairs["state"][:, None] if mapping.cfg.state_dim else None
        return float(action_loss(mapping(z[:, None], state)[:, 0], pairs["actions"], kind=loss))


TARGETS = ("latents", "actions", "state")


def probe_mlp(train: dict, val: dict, d_out: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, nn.Module]:
    """The probe's inputs, normalised by the training split's statistics and flattened
    (x, xv [S, M * (9 + 2 d_feat)]), and its three-layer MLP with d_out outputs (seeded)."""
    torch.manual_seed(seed)
    mu, sd = train["x"].mean(0), train["x"].std(0).clamp_min(0.05)
    x, xv = ((train["x"] - mu) / sd).flatten(1), ((val["x"] - mu) / sd).flatten(1)
    net = nn.Sequential(nn.Linear(x.shape[1], 512), nn.GELU(), nn.Linear(512, 512), nn.GELU(),
                        nn.Linear(512, d_out))
    return x, xv, net


def fit_probe(net: nn.Module, x: torch.Tensor, y: torch.Tensor, xv: torch.Tensor, criterion,
              evaluate, steps: int, seed: int, every: int) -> list[dict]:
    """AdamW (lr 1e-3) on batches of 256 of (x, y) with `criterion(pred, target)`; every `every`
    steps and at the end, `evaluate(step, net(xv))` gives one record. Returns the records."""
    opt = torch.optim.AdamW(net.parameters(), 1e-3)
    gen = torch.Generator().manual_seed(seed)
    records = []
    for step in range(1, steps + 1):
        idx = torch.randint(0, len(x), (256,), generator=gen)
        err = criterion(net(x[idx]), y[idx])
        opt.zero_grad()
        err.backward()
        opt.step()
        if step % every == 0 or step == steps:
            with torch.no_grad():
                records.append(evaluate(step, net(xv)))
    return records


def state_probe(train: dict, val: dict, steps: int, seed: int = 0, every: int = 500,
                log=print) -> list[dict]:
    """The probe's MLP regressing the data's ground-truth state at t ("sim_state") with an L1 loss;
    logs and returns the validation mean absolute error per state column that varies
    ({"step", "state_error": [C], "columns": [C] indices, "spread": [C] mean absolute deviations})."""
    if "sim_state" not in train or "sim_state" not in val:
        raise ValueError("--target state needs ground-truth states in the data (the `states` of its "
                         "episodes, as `lpwm data make pusher` writes them)")
    cols = torch.nonzero(train["sim_state"].std(0) > 1e-6).flatten()
    y, yv = train["sim_state"][:, cols], val["sim_state"][:, cols]
    spread = (yv - yv.median(0).values).abs().mean(0)
    x, xv, net = probe_mlp(train, val, len(cols), seed)
    log(f"state columns {cols.tolist()}: mean absolute deviation from the median (val) "
        + " ".join(f"{float(v):.4f}" for v in spread))

    def evaluate(step, pred):
        e = (pred - yv).abs().mean(0)
        log(f"step {step}: MLP mean absolute state error " + " ".join(f"{float(v):.4f}" for v in e))
        return {"step": step, "state_error": e.tolist(), "columns": cols.tolist(), "spread": spread.tolist()}

    return fit_probe(net, x, y, xv, lambda p, t: (p - t).abs().mean(), evaluate, steps, seed, every)


def run_probe(mapping, train: dict, val: dict, steps: int, loss: str = "l1", seed: int = 0,
              every: int = 500, log=print, target: str = "latents") -> list[dict]:
    """Train the MLP probe and log the table rows; returns one record per evaluation
    ({"step", "latent_mse", "action_error"}; no "latent_mse" with target "actions"; target
    "state": `state_probe`'s records)."""
    if target not in TARGETS:
        raise ValueError(f"target={target!r}: expected one of {', '.join(TARGETS)}")
    if target == "state":
        return state_probe(train, val, steps, seed, every, log)
    to_actions = target == "actions"
    goal = (train["actions"] if to_actions else train["z"]).flatten(1)
    x, xv, net = probe_mlp(train, val, goal.shape[1], seed)
    const = train["actions"].median(0).values if loss == "l1" else train["actions"].mean(0)
    log(f"val {loss}: inverse latents {decoded_error(mapping, val['z'], val, loss):.4f}; latent policy "
        f"means {decoded_error(mapping, val['z_policy'], val, loss):.4f} (latent MSE "
        f"{(val['z_policy'] - val['z']).pow(2).mean():.4f}); constant "
        f"{float(action_loss(const.expand_as(val['actions']), val['actions'], kind=loss)):.4f}")

    def evaluate(step, pred):
        if to_actions:
            rec = {"step": step, "action_error": float(action_loss(pred, val["actions"], kind=loss))}
            log(f"step {step}: MLP {loss} to the actions {rec['action_error']:.4f}")
            return rec
        pred = pred.view_as(val["z"])
        rec = {"step": step, "latent_mse": float((pred - val["z"]).pow(2).mean()),
               "action_error": decoded_error(mapping, pred, val, loss)}
        log(f"step {step}: MLP latent MSE {rec['latent_mse']:.4f}, mapped {loss} {rec['action_error']:.4f}")
        return rec

    criterion = ((lambda p, t: action_loss(p, t, kind=loss)) if to_actions
                 else (lambda p, t: (p - t).pow(2).mean()))
    return fit_probe(net, x, goal, xv, criterion, evaluate, steps, seed, every)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("policy", help="an lpwm policy folder (`lpwm policy train`)")
    ap.add_argument("--data", required=True, help="dataset folder (video, actions, goals)")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--stride", type=int, default=2, help="every S-th training transition")
    ap.add_argument("--episodes", type=int, help="at most N episodes per split")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--target", choices=TARGETS, default="latents",
                    help="what the MLP regresses: the inverse latents (decoded by the mapping), "
                         "the actions themselves (behaviour cloning from the particles) or the "
                         "data's ground-truth state at t (how precisely the particles locate the objects)")
    ap.add_argument("--cache", help="transitions file: written on the first run, read on later ones")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    world, mapping, meta = load_lpwm_policy(args.policy)
    t0 = time.time()
    train, val = cached_transitions(world, args.policy, args.data, args.stride, args.episodes, args.cache,
                                    progress=not args.no_progress)
    print(f"{len(train['z'])} training / {len(val['z'])} validation transitions ({time.time() - t0:.0f} s)")
    print("particles on per frame (val): " + ", ".join(f"{n}: {p:.1%}" for n, p in active_histogram(val["x"]).items()))
    swap = goal_swap_report(mapping, val, meta["optim"]["loss"])
    if swap is not None:
        print(f"latent policy means with another episode's goal (val): decoded {meta['optim']['loss']} "
              f"{swap['swapped']:.4f} against {swap['true']:.4f} with the own goal; the decoded actions "
              f"move by {swap['moved']:.4f} on average (the data's |a|: {swap['data']:.4f})")
    run_probe(mapping, train, val, args.steps, meta["optim"]["loss"], args.seed, target=args.target)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
