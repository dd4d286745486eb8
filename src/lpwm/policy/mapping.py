"""From latent actions to real actions: the mapping network of the paper's imitation learning
(Sec. 5.2 "Imitation Learning with Pre-trained LPWM" and Appendix "Policy Learning with Latent
Particle World Models"; reference-spec 1.11).

A frozen, pre-trained LPWM encodes a video; its latent inverse-dynamics head gives one latent
action per particle and transition, z_c^t [M+1, d_c] (M foreground particles, then the
background). The mapping network m_w

1. projects each latent action to the inner width D (and adds a learned per-token embedding,
   see `MappingConfig.token_embed`),
2. appends a learned [ACT] token at every timestep: tokens [B, T, M+2, D],
3. runs a compact two-layer transformer over the tokens of each timestep (attention pooling
   over the particles; timesteps are independent),
4. regresses the global action from the [ACT] output: a_hat_t = m_w([z_c^t, ACT])_{M+1, t},

trained with the L1 loss ||a_t - a_hat_t||_1 on (video, action) pairs. With V camera views the
V*(M+1) latent actions of a timestep are one token set (views major), plus [ACT].

    world, cfg = load_model("runs/pusher")                       # frozen goal-conditioned LPWM
    result = train_mapping(world, cfg, "data/pusher", "policies/pusher", steps=2000)
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from lpwm.nn.layers import RMSNorm
from lpwm.nn.transformer import Attention, Mlp
from lpwm.policy.loop import FitResult, action_loss, fit, optimizer_step, resolve_device
from lpwm.policy.store import PolicyError, check_new_folder, load_policy, save_policy

STATE_KEYS = ("z_pos", "z_scale", "z_transp", "z_depth", "z_feat", "z_bg")  # ContextModule order


# ------------------------------------------------------------------------------------- network


@dataclass
class MappingConfig:
    """The mapping network m_w. n_tokens = V*(M+1) latent actions per timestep of d_c =
    context_dim values each; action_dim A. token_embed adds a learned embedding per token
    index: LPWM particle m keeps its patch anchor m, so the index says where a particle lives
    (the paper does not say whether its network has one; `token_embed=False` is the plain
    permutation-invariant attention pooling). state_dim > 0 (not in the paper; `lpwm policy
    train --with-state`): each token also gets state_dim values of the particle state at t
    (`particle_state`: position and transparency; zeros for the background token)."""

    context_dim: int
    n_tokens: int
    action_dim: int
    dim: int = 128
    layers: int = 2
    heads: int = 4
    dropout: float = 0.0
    token_embed: bool = True
    state_dim: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "MappingConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"mapping config: unknown key(s) {', '.join(unknown)}")
        return cls(**d)


class PoolingBlock(nn.Module):
    """Pre-norm self-attention + MLP block over the tokens of one timestep: x [S, N, D]."""

    def __init__(self, dim: int, heads: int, dropout: float):
        super().__init__()
        self.norm_1 = RMSNorm(dim)
        self.attn = Attention(dim, heads, dropout)
        self.norm_2 = RMSNorm(dim)
        self.mlp = Mlp(dim, dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm_1(x))[0]
        return x + self.mlp(self.norm_2(x))


class MappingNetwork(nn.Module):
    """Latent actions [B, T, N, d_c] (N = V*(M+1)) -> global actions [B, T, A]; with
    cfg.state_dim > 0 also the particle states state [B, T, N, state_dim] at t."""

    def __init__(self, cfg: MappingConfig):
        super().__init__()
        if cfg.dim % cfg.heads:
            raise ValueError(f"mapping dim={cfg.dim} must be divisible by heads={cfg.heads}")
        self.cfg = cfg
        self.in_proj = nn.Linear(cfg.context_dim + cfg.state_dim, cfg.dim)
        self.token_embed = (nn.Parameter(0.02 * torch.randn(1, cfg.n_tokens, cfg.dim))
                            if cfg.token_embed else None)
        self.act_token = nn.Parameter(0.02 * torch.randn(1, 1, cfg.dim))
        self.blocks = nn.ModuleList(PoolingBlock(cfg.dim, cfg.heads, cfg.dropout)
                                    for _ in range(cfg.layers))
        self.norm = RMSNorm(cfg.dim)
        self.head = nn.Linear(cfg.dim, cfg.action_dim)

    def tokens(self, z: torch.Tensor, state: Optional[torch.Tensor] = None) -> torch.Tensor:
        """z [B, T, N, d_c] (and state [B, T, N, state_dim]) -> transformer input
        [B, T, N+1, D] ([ACT] last)."""
        b, t, n, d = z.shape
        if (n, d) != (self.cfg.n_tokens, self.cfg.context_dim):
            raise ValueError(f"mapping network built for {self.cfg.n_tokens} latent actions of "
                             f"{self.cfg.context_dim} values per timestep, got [.., {n}, {d}]")
        if self.cfg.state_dim:
            want = (b, t, n, self.cfg.state_dim)
            if state is None or tuple(state.shape) != want:
                got = None if state is None else list(state.shape)
                raise ValueError(f"mapping network built with state_dim={self.cfg.state_dim}: "
                                 f"expected particle states {list(want)}, got {got}")
            z = torch.cat([z, state], -1)
        elif state is not None:
            raise ValueError("mapping network built without particle states (state_dim=0), "
                             "got some")
        x = self.in_proj(z)
        if self.token_embed is not None:
            x = x + self.token_embed
        act = self.act_token.expand(b * t, 1, -1).reshape(b, t, 1, -1)
        return torch.cat([x, act], dim=2)

    def forward(self, z: torch.Tensor, state: Optional[torch.Tensor] = None) -> torch.Tensor:
        b, t = z.shape[:2]
        x = self.tokens(z, state).flatten(0, 1)  # [B*T, N+1, D]: attention pools within a timestep
        for block in self.blocks:
            x = block(x)
        return self.head(self.norm(x[:, -1])).view(b, t, -1)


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
def encode_states(model, x: torch.Tensor, chunk: int = 64) -> dict[str, torch.Tensor]:
    """Posterior means of frames x [B*V, F, 3, H, W] -> {key: [B*V, F, ...]} (STATE_KEYS),
    encoded `chunk` frames at a time (frames are encoded independently)."""
    parts = [model.encode(x[:, s:s + chunk], deterministic=True) for s in range(0, x.shape[1], chunk)]
    return {k: torch.cat([getattr(p, k) for p in parts], 1) for k in STATE_KEYS}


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
def inverse_latent_actions(model, states: dict[str, torch.Tensor],
                           goal_proj: Optional[torch.Tensor] = None, first: int = 0) -> torch.Tensor:
    """Latent inverse-dynamics means of the transitions first..F-2 of a particle sequence.

    states: {key: [B*V, F, ...]} (STATE_KEYS); goal_proj [B*V, 1, M+1, D] or None. The latent
    action of n -> n+1 is the posterior head's output at frame n+1 of the window of the last
    <= T+1 frames ending there (the reference's sliding window; one causal pass when F <= T+1).
    Returns [B*V, F-1-first, M+1, d_c].
    """
    T = model.cfg.world.horizon
    F = states["z_pos"].shape[1]
    if F <= T + 1:
        return model.context(*(states[k] for k in STATE_KEYS), goal_proj=goal_proj).post_mu[:, first + 1:]
    out = []
    for n in range(first, F - 1):
        lo = max(0, n + 1 - T)
        c = model.context(*(states[k][:, lo:n + 2] for k in STATE_KEYS), goal_proj=goal_proj)
        out.append(c.post_mu[:, -1:])
    return torch.cat(out, 1)


# ------------------------------------------------------------------------- training data


@torch.no_grad()
def latent_action_pairs(model, data_dir, split: str = "train", window_stride: int = 1,
                        batch_windows: int = 64, device="cpu", progress: bool = True,
                        max_gb: float = 4.0, latents: str = "inverse",
                        particles: bool = False, state: bool = False) -> dict[str, torch.Tensor]:
    """(latent action, action) pairs of a split, from the frozen LPWM.

    Each episode is encoded once (posterior means); the context module then runs on every
    window of T+1 frames (offsets 0, s, 2s, ... with s = `window_stride`) with the episode's
    goal, and each transition t -> t+1 of a window whose frame t+1 is real gives one pair.
    latents: "inverse" (the inverse head's means, what the mapping network learns from),
    "policy" (the latent policy's means p(z_c^t | z^<=t, goal), which see frames <= t only:
    how well the mapping decodes them measures the controller's proposals offline), or "both"
    (the inverse latents as "z" and the policy's as "z_policy", from the same pass).
    particles: also return "particles" float [S, V*M, 6], the encoder's view of each pair's
    transition per particle (`particle_changes`), for the particle probe of `train_mapping`.
    state: also return "state" float [S, V*(M+1), 3], the particle states at t of each pair
    (`particle_state`), for a mapping network with `state_dim=3`.
    Returns {"z": float [S, V*(M+1), d_c], "actions": float [S, A]} on the CPU.
    """
    if latents not in ("inverse", "policy", "both"):
        raise ValueError(f"latents={latents!r}: expected 'inverse', 'policy' or 'both'")
    check_world_model(model)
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
    est_gb = est * per_pair * 4 / 1e9
    if est_gb > max_gb:
        raise ValueError(f"about {est_gb:.1f} GB of latent actions for split {split!r} (more than "
                         f"{max_gb} GB); raise --window-stride")
    zs, zps, parts, sts, acts = [], [], [], [], []
    for e in tqdm(range(len(episodes)), desc=f"latent actions ({split})", disable=not progress,
                  dynamic_ncols=True):
        item = episodes[e]
        L = len(item["frames"])
        real = int(item["valid"].sum())
        states = encode_states(model, images_of(item["frames"][None], device))  # [V, L, ...]
        gp = (model.goal_projection(goal_images_of(item["goal"][None], device))
              if model.cfg.world.goal_condition else None)
        W = min(T + 1, L)
        offsets = [o for o in range(0, L - W + 1, window_stride) if o < real - 1]
        actions = torch.from_numpy(item["actions"]).float()
        valid = torch.from_numpy(item["valid"])
        for s in range(0, len(offsets), batch_windows):
            offs = offsets[s:s + batch_windows]
            win = {k: torch.stack([v[:, o:o + W] for o in offs]).flatten(0, 1) for k, v in states.items()}
            g = gp.repeat(len(offs), 1, 1, 1) if gp is not None else None
            # W <= T+1: one causal pass gives both heads (as in `inverse_latent_actions`); the
            # posterior at frame t+1 and the prior at frame t are the latent action of t -> t+1
            c = model.context(*(win[k] for k in STATE_KEYS), goal_proj=g)
            m = torch.stack([valid[o + 1:o + W] for o in offs])
            if latents != "policy":
                zs.append(view_major(c.post_mu[:, 1:], V).cpu()[m])  # [n, W-1, N, d_c] -> [s, N, d_c]
            if latents != "inverse":
                zps.append(view_major(c.prior_mu[:, :-1], V).cpu()[m])
            if particles:
                parts.append(view_major(particle_changes(win["z_pos"], win["z_transp"]), V).cpu()[m])
            if state:
                sts.append(view_major(particle_state(win["z_pos"][:, :-1], win["z_transp"][:, :-1]), V).cpu()[m])
            acts.append(torch.stack([actions[o:o + W - 1] for o in offs])[m])
    if not acts:
        raise ValueError(f"{data_dir}: split {split!r} has no transitions into real frames")
    if latents == "policy":
        out = {"z": torch.cat(zps), "actions": torch.cat(acts)}
    else:
        out = {"z": torch.cat(zs), "actions": torch.cat(acts)}
        if latents == "both":
            out["z_policy"] = torch.cat(zps)
    if particles:
        out["particles"] = torch.cat(parts)
    if state:
        out["state"] = torch.cat(sts)
    return out


def particle_changes(pos: torch.Tensor, transp: torch.Tensor) -> torch.Tensor:
    """What the particle encoder shows of each transition, per particle: pos [B, F, M, 2] and
    transp [B, F, M, 1] (posterior means) -> [B, F-1, M, 6] = (position at t, its change to
    t+1, transparency at t and at t+1). Input of the particle probe (`train_mapping`)."""
    return torch.cat([pos[:, :-1], pos[:, 1:] - pos[:, :-1], transp[:, :-1], transp[:, 1:]], -1)


STATE_DIM = 3  # values per token of `particle_state`


def particle_state(pos: torch.Tensor, transp: torch.Tensor) -> torch.Tensor:
    """The particle state a state-aware mapping network sees beside each latent action:
    pos [B, F, M, 2] and transp [B, F, M, 1] -> [B, F, M+1, 3] = (position, transparency) per
    particle and zeros for the background token (last, as in the latent actions). Where a
    latent action says that a particle switches on or moves, the state says where it is:
    the two together locate the motion that the latent action alone leaves ambiguous
    (docs/policy.md, "Measured")."""
    x = torch.cat([pos, transp], -1)
    return torch.cat([x, x.new_zeros(*x.shape[:-2], 1, x.shape[-1])], -2)


# ------------------------------------------------------------------------------ training


def train_mapping(world, world_cfg, data_dir, out, *, steps: int = 2000, batch_size: int = 256,
                  lr: float = 3e-4, weight_decay: float = 0.0, mapping: Optional[dict] = None,
                  loss: str = "l1", split: str = "train", val_split: Optional[str] = "val",
                  window_stride: int = 1, seed: int = 0, device="auto", ckpt_every: int = 500,
                  progress: bool = True, overwrite: bool = False,
                  world_source: Optional[dict] = None, probe_particles: bool = False,
                  with_state: bool = False) -> FitResult:
    """Train the mapping network on `data_dir` with the frozen LPWM `world` (config
    `world_cfg`, an LpwmConfig) and write the policy folder `out` (mapping + world weights).

    mapping: MappingConfig fields to override (dim, layers, heads, dropout, token_embed).
    The latent actions of the data are computed once (`latent_action_pairs`), then `steps`
    Adam steps on random batches of pairs; every `ckpt_every` steps the validation L1 (on
    `val_split`, when the data has it) is measured and the policy folder is updated.

    probe_particles: first train the same network, for the same steps, on the encoder's
    particle changes of the same transitions (`particle_changes`) instead of the latent actions,
    and report its validation loss as `val_particle_loss`: how much of the action the particles
    themselves show. A mapping far above it says the latent actions lose what the particles see.

    with_state (not in the paper): the mapping network also reads the particle states at t
    (`particle_state`, MappingConfig.state_dim=3), so that it can tell where the motion its
    latent actions announce takes place. The controller gives it the imagined states.
    """
    if probe_particles and not val_split:
        raise ValueError("probe_particles needs a validation split (val_split)")
    out = check_new_folder(out, overwrite)
    dev = resolve_device(device)
    torch.manual_seed(seed)
    world = world.to(dev).eval()
    for p in world.parameters():
        p.requires_grad_(False)
    train = latent_action_pairs(world, data_dir, split, window_stride, device=dev, progress=progress,
                                particles=probe_particles, state=with_state)
    val = None
    if val_split:
        try:
            val = latent_action_pairs(world, data_dir, val_split, window_stride, device=dev,
                                      progress=progress, latents="both", particles=probe_particles,
                                      state=with_state)
        except (FileNotFoundError, ValueError, KeyError) as e:
            print(f"no validation ({e})")
    if probe_particles and val is None:
        raise ValueError(f"probe_particles needs a validation split; {val_split!r} has none")
    n_tok, d_c = train["z"].shape[1:]
    cfg = MappingConfig(context_dim=int(d_c), n_tokens=int(n_tok),
                        action_dim=int(train["actions"].shape[1]),
                        state_dim=STATE_DIM if with_state else 0)
    cfg = MappingConfig.from_dict({**cfg.to_dict(), **(mapping or {})})
    a_train = train["actions"].to(dev)

    def regressor(net: MappingNetwork, x_train: torch.Tensor, s_train: Optional[torch.Tensor] = None):
        """(step_fn, loss_on) training `net` on inputs x_train [S, N, d] (and particle states
        s_train [S, N, state_dim] when the network reads them) -> a_train."""
        opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
        gen = torch.Generator(device="cpu").manual_seed(seed)
        x_train = x_train.to(dev)
        s_train = None if s_train is None else s_train.to(dev)

        def predict(x: torch.Tensor, st: Optional[torch.Tensor]) -> torch.Tensor:
            return net(x[:, None], None if st is None else st[:, None])[:, 0]

        def step_fn(step: int) -> float:
            net.train()
            idx = torch.randint(0, len(x_train), (batch_size,), generator=gen).to(dev)
            st = None if s_train is None else s_train[idx]
            return optimizer_step(opt, action_loss(predict(x_train[idx], st), a_train[idx], kind=loss))

        @torch.no_grad()
        def loss_on(x_all: torch.Tensor, actions: torch.Tensor,
                    s_all: Optional[torch.Tensor] = None) -> float:
            net.eval()
            total = 0.0
            for s in range(0, len(x_all), 4096):
                x, a = x_all[s:s + 4096].to(dev), actions[s:s + 4096].to(dev)
                st = None if s_all is None else s_all[s:s + 4096].to(dev)
                total += action_loss(predict(x, st), a, kind=loss).item() * len(x)
            return total / len(x_all)

        return step_fn, loss_on

    extra: dict = {}
    probe_net, probe_cfg = None, None
    if probe_particles:
        n_part, d_part = train["particles"].shape[1:]
        probe_cfg = MappingConfig.from_dict({**cfg.to_dict(), "context_dim": int(d_part),
                                             "n_tokens": int(n_part), "state_dim": 0})
        # its own RNG stream: the mapping network below is the same with or without the probe
        with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
            torch.manual_seed(seed + 1)
            probe_net = MappingNetwork(probe_cfg).to(dev)
            probe_step, probe_loss = regressor(probe_net, train["particles"])
            fit(probe_step, steps, save_fn=lambda step, record: None, ckpt_every=steps,
                progress=progress, desc="particle probe")
            extra["val_particle_loss"] = probe_loss(val["particles"], val["actions"])
        print(f"particle probe: val {loss} {extra['val_particle_loss']:.4f}", flush=True)

    net = MappingNetwork(cfg).to(dev)
    step_fn, loss_on_x = regressor(net, train["z"], train.get("state"))

    def loss_on(pairs: dict) -> float:
        return loss_on_x(pairs["z"], pairs["actions"], pairs.get("state"))

    def val_fn() -> Optional[float]:
        return None if val is None else loss_on(val)

    # reference points for the validation loss: the best constant action (the per-dimension
    # median for L1, the mean for MSE) and the mapping applied to the latent policy's means
    const = a_train.median(0).values if loss == "l1" else a_train.mean(0)
    val_const = (None if val is None else
                 action_loss(const.expand_as(val["actions"]), val["actions"].to(dev), kind=loss).item())

    p = world_cfg.model.particles
    meta = {
        "mapping": cfg.to_dict(),
        "world": {"config": world_cfg.to_dict(), **(world_source or {})},
        "action_dim": cfg.action_dim, "image_size": p.image_size, "n_views": p.n_views,
        "data": {"path": str(Path(data_dir).resolve()), "split": split, "val_split": val_split,
                 "pairs": len(train["z"]), "val_pairs": None if val is None else len(val["z"]),
                 "window_stride": window_stride, "probe_particles": probe_particles,
                 "with_state": with_state},
        "optim": {"steps": steps, "batch_size": batch_size, "lr": lr, "weight_decay": weight_decay,
                  "loss": loss, "seed": seed},
    }
    if probe_cfg is not None:
        meta["particle_mapping"] = probe_cfg.to_dict()

    def save_fn(step: int, record: dict) -> None:
        if val is not None:
            extra.update(val_const_loss=val_const,
                         val_policy_loss=loss_on({**val, "z": val["z_policy"]}))
        weights = {"mapping": net.state_dict(), "world": world.state_dict()}
        if probe_net is not None:  # kept: the controller can map imagined particle changes with it
            weights["particle_mapping"] = probe_net.state_dict()
        save_policy(out, "lpwm", weights, dict(meta, train={**record, **extra}))

    result = fit(step_fn, steps, save_fn=save_fn, val_fn=val_fn, ckpt_every=ckpt_every,
                 progress=progress, desc="mapping")
    result.extra = dict(extra)
    return result


def load_lpwm_policy(folder, device="cpu"):
    """(world model, mapping network, policy.json) of an "lpwm" policy folder, in eval mode."""
    from lpwm.config import LpwmConfig
    from lpwm.world_model import build_model

    meta, weights = load_policy(folder, kind="lpwm", device=device)
    world_cfg = LpwmConfig.from_dict(meta["world"]["config"])
    world = build_model(world_cfg.model)
    world.load_state_dict(weights["world"])
    net = MappingNetwork(MappingConfig.from_dict(meta["mapping"]))
    net.load_state_dict(weights["mapping"])
    return world.to(device).eval(), net.to(device).eval(), meta


def load_particle_mapping(folder, device="cpu") -> MappingNetwork:
    """The particle probe of an "lpwm" policy folder (trained with `probe_particles`): particle
    changes [B, T, V*M, 6] -> actions [B, T, A], in eval mode (`latent="particles"`)."""
    meta, weights = load_policy(folder, kind="lpwm", device=device)
    if "particle_mapping" not in weights or "particle_mapping" not in meta:
        raise PolicyError(f"{folder}: no particle mapping; train the policy with "
                          "`lpwm policy train ... --probe-particles`")
    net = MappingNetwork(MappingConfig.from_dict(meta["particle_mapping"]))
    net.load_state_dict(weights["particle_mapping"])
    return net.to(device).eval()
