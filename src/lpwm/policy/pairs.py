"""The frozen LPWM's side of policy learning: encoding episodes into particle states, the latent
inverse-dynamics actions of their transitions, and the (latent action, action) pairs the mapping
network (`lpwm.policy.mapping`) and its diagnostics learn from (paper Appendix "Policy Learning
with Latent Particle World Models"; docs/reference.md §10).

    states = encode_states(world, images_of(frames, "cpu"))      # ParticleState [B*V, F, ...]
    z = inverse_latent_actions(world, states, goal_proj)         # [B*V, F-1, M+1, d_c]
    pairs = latent_action_pairs(world, "data/pusher", "train")   # LatentActionPairs: .z, .actions
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from typing import Optional

import numpy as np
import torch

from lpwm.nn.goal_attention import STATE_DIM, particle_state  # noqa: F401 (re-exported)
from lpwm.progress import progress_bar
from lpwm.types import ParticleState


@dataclass
class LatentActionPairs:
    """The (latent action, action) pairs of a split (`latent_action_pairs`), on the CPU.

    S pairs, N = V*(M+1) latent-action tokens per pair (views major), E episodes. Always:
    z float [S, N, d_c] (the inverse head's means; with latents="policy" the latent policy's)
    and actions float [S, A]. The others are None unless asked for:

    - z_policy [S, N, d_c]: the latent policy's means beside the inverse ones (latents="both");
    - particles [S, V*M, 6]: the encoder's view of each transition (`particle_changes`; particles);
    - state [S, N, 3]: the particle states at t (`particle_state`; state);
    - h [S, N, D] and z_logvar [S, N, d_c]: the context backbone's output at t and the inverse
      head's log-variances (prior_inputs);
    - goal_proj [E, N, D] and episode long [S]: the goal tokens once per episode and each pair's
      episode (prior_inputs with a goal-conditioned model).
    """

    z: torch.Tensor
    actions: torch.Tensor
    z_policy: Optional[torch.Tensor] = None
    particles: Optional[torch.Tensor] = None
    state: Optional[torch.Tensor] = None
    h: Optional[torch.Tensor] = None
    z_logvar: Optional[torch.Tensor] = None
    goal_proj: Optional[torch.Tensor] = None
    episode: Optional[torch.Tensor] = None

    def __len__(self) -> int:
        return len(self.actions)

    def tensors(self) -> dict[str, torch.Tensor]:
        """The tensors present, by field name (what the pairs cache stores)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if getattr(self, f.name) is not None}

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor], where: str) -> LatentActionPairs:
        """The inverse of `tensors`; ValueError naming `where` for names that are no field or
        when z or actions is missing."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(tensors) - names)
        missing = [k for k in ("z", "actions") if k not in tensors]
        if unknown or missing:
            raise ValueError(f"{where}: not latent-action pairs (unknown tensors {unknown}, "
                             f"missing {missing})")
        return cls(**tensors)

    def goal_tokens(self, idx: torch.Tensor) -> Optional[torch.Tensor]:
        """Goal tokens [len(idx), N, D] of the pairs idx, None without goal tokens."""
        return None if self.goal_proj is None else self.goal_proj[self.episode[idx]]


# ------------------------------------------------------------------------- frozen LPWM helpers


def check_world_model(model) -> None:
    """Refuse world models whose latent actions cannot stand in for real actions."""
    w = model.cfg.world
    if not getattr(model, "dynamic", False):
        raise ValueError("the checkpoint is a single-image DLP (model.world.horizon=1): it has no "
                         "latent actions; train an LPWM (horizon > 1)")
    if w.action_dim > 0:
        raise ValueError(
            f"the world model is action-conditioned (model.world.action_dim={w.action_dim}): its "
            "latent actions are inferred with the true actions as input, which the controller "
            "does not have. Train the LPWM without action conditioning (action_dim=0, as the "
            "reference's panda/ogbench configs: action_condition=false) and with "
            "model.world.goal_condition=true")


def view_major(z: torch.Tensor, n_views: int) -> torch.Tensor:
    """Latent actions [B*V, T, M+1, d] (views folded into the batch, view inner) ->
    [B, T, V*(M+1), d] (one token set per timestep, views major)."""
    bv, t, n, d = z.shape
    return z.view(bv // n_views, n_views, t, n, d).transpose(1, 2).reshape(bv // n_views, t, n_views * n, d)


def images_of(frames: np.ndarray | torch.Tensor, device) -> torch.Tensor:
    """uint8 [B, F, V, H, W, 3] -> float [B*V, F, 3, H, W] in [0, 1] (the model's layout)."""
    x = torch.as_tensor(np.asarray(frames) if not isinstance(frames, torch.Tensor) else frames)
    x = x.to(device).permute(0, 2, 1, 5, 3, 4).float() / 255.0  # [B, V, F, 3, H, W]
    return x.flatten(0, 1)


def goal_images_of(goal: np.ndarray | torch.Tensor, device) -> torch.Tensor:
    """uint8 [B, V, H, W, 3] -> float [B*V, 3, H, W] in [0, 1]."""
    g = torch.as_tensor(np.asarray(goal) if not isinstance(goal, torch.Tensor) else goal)
    return (g.to(device).permute(0, 1, 4, 2, 3).float() / 255.0).flatten(0, 1)


@torch.no_grad()
def encode_states(model, x: torch.Tensor, chunk: int = 64) -> ParticleState:
    """Posterior means of frames x [B*V, F, 3, H, W] -> a state [B*V, F, ...], encoded `chunk`
    frames at a time (frames are encoded independently)."""
    parts = [model.encode(x[:, s:s + chunk], deterministic=True).state
             for s in range(0, x.shape[1], chunk)]
    return ParticleState.cat(parts)


def policy_episodes(model, data_dir, split: str, why_actions: str):
    """(EpisodeDataset, split info) of a split that fits the world model: it has episodes,
    actions (ValueError ending with `why_actions` otherwise), goal images when the model is
    goal-conditioned, and the model's number of views."""
    from lpwm.data.dataset import EpisodeDataset
    from lpwm.data.format import split_info

    episodes = EpisodeDataset(data_dir, split)
    if len(episodes) == 0:
        raise ValueError(f"{data_dir}: split {split!r} has no episodes")
    info = split_info(data_dir, split)
    cond = info["conditioning"]
    if not cond["actions"]:
        raise ValueError(f"{data_dir}: split {split!r} has no actions; {why_actions}")
    if model.cfg.world.goal_condition and not cond["goal"]:
        raise ValueError(f"{data_dir}: split {split!r} has no goal images, but the world model is "
                         "goal-conditioned")
    if int(info["views"]) != model.cfg.particles.n_views:
        raise ValueError(f"{data_dir} has {info['views']} view(s); the world model expects "
                         f"{model.cfg.particles.n_views}")
    return episodes, info


@torch.no_grad()
def inverse_latent_actions(model, states: ParticleState,
                           goal_proj: Optional[torch.Tensor] = None, first: int = 0) -> torch.Tensor:
    """Latent inverse-dynamics means of the transitions first..F-2 of a particle sequence.

    states: [B*V, F, ...]; goal_proj [B*V, 1, M+1, D] or None. The latent
    action of n -> n+1 is the posterior head's output at frame n+1 of the window of the last
    <= T+1 frames ending there (the reference's sliding window; one causal pass when F <= T+1).
    Returns [B*V, F-1-first, M+1, d_c].
    """
    T = model.cfg.world.horizon
    F = states.n_frames
    if F <= T + 1:
        return model.context(states, goal_proj=goal_proj).post_mu[:, first + 1:]
    out = []
    for n in range(first, F - 1):
        lo = max(0, n + 1 - T)
        c = model.context(states[:, lo:n + 2], goal_proj=goal_proj)
        out.append(c.post_mu[:, -1:])
    return torch.cat(out, 1)


# ------------------------------------------------------------------------- training data


@torch.no_grad()
def latent_action_pairs(model, data_dir, split: str = "train", window_stride: int = 1,
                        batch_windows: int = 64, device="cpu", progress: bool = True,
                        max_gb: float = 4.0, latents: str = "inverse",
                        particles: bool = False, state: bool = False,
                        prior_inputs: bool = False) -> LatentActionPairs:
    """(latent action, action) pairs of a split, from the frozen LPWM.

    Each episode is encoded once (posterior means); the context module then runs on every
    window of T+1 frames (offsets 0, s, 2s, ... with s = `window_stride`) with the episode's
    goal, and each transition t -> t+1 of a window whose frame t+1 is real gives one pair.
    latents: "inverse" (the inverse head's means, what the mapping network learns from),
    "policy" (the latent policy's means p(z_c^t | z^<=t, goal), which see frames <= t only:
    how well the mapping decodes them measures the controller's proposals offline), or "both"
    (the inverse latents as `z` and the policy's as `z_policy`, from the same pass).
    particles: also `particles`, the encoder's view of each pair's transition per particle
    (`particle_changes`), for the particle probe of `train_mapping`.
    state: also `state`, the particle states at t of each pair (`particle_state`), for a
    mapping network with `state_dim=3`.
    prior_inputs: also `h`, the context backbone's output at t (what the latent policy's head
    reads, `LatentActionModule.features`), and `z_logvar`, the inverse head's log-variances
    beside `z` (`lpwm.policy.grounding`); needs latents "inverse" or "both" and a model
    without `ctx_pool`. For a goal-conditioned model it adds the goal tokens once per episode,
    `goal_proj` (`project_goal`, view-major), and each pair's `episode` (what `GoalAttention`
    reads). Returns the `LatentActionPairs` (its docstring gives the shapes) on the CPU.
    """
    if latents not in ("inverse", "policy", "both"):
        raise ValueError(f"latents={latents!r}: expected 'inverse', 'policy' or 'both'")
    check_world_model(model)
    if prior_inputs and (latents == "policy" or model.cfg.world.ctx_pool != "none"):
        raise ValueError("prior_inputs needs latents 'inverse' or 'both' and a world model with "
                         "per-particle latent actions (model.world.ctx_pool=none)")
    T = model.cfg.world.horizon
    episodes, info = policy_episodes(model, data_dir, split, "the mapping network learns from "
                                                              "(video, action) pairs")
    V = int(info["views"])
    n_tok = V * (model.cfg.particles.n_particles + 1)
    est = sum(max(int(L) - T, 1) for L in episodes.lengths) / window_stride * T
    per_pair = n_tok * model.cfg.world.context_dim * (2 if latents == "both" else 1)
    if particles:
        per_pair += V * model.cfg.particles.n_particles * 6
    if state:
        per_pair += n_tok * STATE_DIM
    if prior_inputs:
        per_pair += n_tok * (model.cfg.world.dim + model.cfg.world.context_dim)
    est_gb = est * per_pair * 4 / 1e9
    if est_gb > max_gb:
        raise ValueError(f"about {est_gb:.1f} GB of latent actions for split {split!r} (more than "
                         f"{max_gb} GB); raise --window-stride")
    zs, zps, parts, sts, acts, hs, lvs, gps, eps = [], [], [], [], [], [], [], [], []
    for e in progress_bar(range(len(episodes)), desc=f"latent actions ({split})", disable=not progress,
                          dynamic_ncols=True):
        item = episodes[e]
        L = len(item["frames"])
        real = int(item["valid"].sum())
        states = encode_states(model, images_of(item["frames"][None], device))  # [V, L, ...]
        gp = (model.goal_projection(goal_images_of(item["goal"][None], device))
              if model.cfg.world.goal_condition else None)
        if prior_inputs and gp is not None:
            gps.append(gp.reshape(n_tok, -1).cpu())  # [V, 1, M+1, D] -> [V*(M+1), D]
        W = min(T + 1, L)
        offsets = [o for o in range(0, L - W + 1, window_stride) if o < real - 1]
        actions = torch.from_numpy(item["actions"]).float()
        valid = torch.from_numpy(item["valid"])
        for s in range(0, len(offsets), batch_windows):
            offs = offsets[s:s + batch_windows]
            win = states.map(partial(_stack_windows, offsets=offs, length=W))
            g = gp.repeat(len(offs), 1, 1, 1) if gp is not None else None
            # W <= T+1: one causal pass gives both heads (as in `inverse_latent_actions`); the
            # posterior at frame t+1 and the prior at frame t are the latent action of t -> t+1
            ctx = model.context
            h = ctx.features(ctx.tokens(win), goal_proj=g)
            c = ctx.decode(h, g, ctx.head_state(win))
            m = torch.stack([valid[o + 1:o + W] for o in offs])
            if latents != "policy":
                zs.append(view_major(c.post_mu[:, 1:], V).cpu()[m])  # [n, W-1, N, d_c] -> [s, N, d_c]
            if latents != "inverse":
                zps.append(view_major(c.prior_mu[:, :-1], V).cpu()[m])
            if particles:
                parts.append(view_major(particle_changes(win.pos, win.transp), V).cpu()[m])
            if prior_inputs:  # h is already view-major ([n, W, V*(M+1), D])
                hs.append(h[:, :-1, :n_tok].cpu()[m])
                if gp is not None:  # each pair's episode, an index into the goal tokens
                    eps.append(torch.full((int(m.sum()),), len(gps) - 1, dtype=torch.long))
                lvs.append(view_major(c.post_logvar[:, 1:], V).cpu()[m])
            if state:
                past = win[:, :-1]
                sts.append(view_major(particle_state(past.pos, past.transp), V).cpu()[m])
            acts.append(torch.stack([actions[o:o + W - 1] for o in offs])[m])
    if not acts:
        raise ValueError(f"{data_dir}: split {split!r} has no transitions into real frames")
    def cat(parts: list, asked: bool = True) -> Optional[torch.Tensor]:
        return torch.cat(parts) if asked else None

    return LatentActionPairs(
        z=cat(zps if latents == "policy" else zs), actions=cat(acts),
        z_policy=cat(zps, latents == "both"), particles=cat(parts, particles),
        state=cat(sts, state), h=cat(hs, prior_inputs), z_logvar=cat(lvs, prior_inputs),
        goal_proj=torch.stack(gps) if prior_inputs and gps else None,
        episode=cat(eps, prior_inputs and bool(gps)))


def _stack_windows(t: torch.Tensor, offsets: list[int], length: int) -> torch.Tensor:
    """The windows [o, o + length) of t [V, F, ...] for o in `offsets`: [n*V, length, ...],
    ordered (window, view)."""
    return torch.stack([t[:, o:o + length] for o in offsets]).flatten(0, 1)


def particle_changes(pos: torch.Tensor, transp: torch.Tensor) -> torch.Tensor:
    """What the particle encoder shows of each transition, per particle: pos [B, F, M, 2] and
    transp [B, F, M, 1] (posterior means) -> [B, F-1, M, 6] = (position at t, its change to
    t+1, transparency at t and at t+1). Input of the particle probe (`train_mapping`)."""
    return torch.cat([pos[:, :-1], pos[:, 1:] - pos[:, :-1], transp[:, :-1], transp[:, 1:]], -1)
