"""From latent actions to real actions: the mapping network of the paper's imitation learning
(Sec. 5.2 "Imitation Learning with Pre-trained LPWM" and Appendix "Policy Learning with Latent
Particle World Models"; docs/reference.md §10).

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
V*(M+1) latent actions of a timestep are one token set (views major), plus [ACT]. The pairs it
learns from come from `lpwm.policy.pairs.latent_action_pairs`.

    world, cfg = load_model("runs/pusher")                       # frozen goal-conditioned LPWM
    result = train_mapping(world, cfg, "data/pusher", "policies/pusher", MappingTrainConfig(steps=2000))
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import torch
from torch import nn

from lpwm.nn.layers import RMSNorm
from lpwm.nn.transformer import Attention, Mlp
from lpwm.policy.config import MappingTrainConfig
from lpwm.policy.loop import FitResult, action_loss, fit, optimizer_step
from lpwm.policy.pairs import STATE_DIM, LatentActionPairs
from lpwm.policy.pairs_cache import cached_pairs
from lpwm.policy.store import PolicyError, check_new_folder, load_policy, save_policy
from lpwm.utils import resolve_device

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
    def from_dict(cls, d: dict[str, Any]) -> MappingConfig:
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


# ------------------------------------------------------------------------------ training


def train_mapping(world, world_cfg, data_dir, out, config: Optional[MappingTrainConfig] = None, *,
                  world_source: Optional[dict] = None) -> FitResult:
    """Train the mapping network on `data_dir` with the frozen LPWM `world` (config
    `world_cfg`, an LpwmConfig) and write the policy folder `out` (mapping + world weights).

    config (default `MappingTrainConfig()`): the network's shape, the optimisation and the
    data. The latent actions of the data are computed once (`latent_action_pairs`; read from
    or written to the folder `config.pairs_cache` when given, `lpwm.policy.pairs_cache`), then
    `steps` Adam steps on random batches of pairs; every `ckpt_every` steps the validation
    loss (on `val_split`, when the data has it) is measured and the policy folder is updated.
    world_source: recorded in policy.json as where the world model came from.

    probe_particles: first train the same network, for the same steps, on the encoder's
    particle changes of the same transitions (`particle_changes`) instead of the latent actions,
    and report its validation loss as `val_particle_loss`: how much of the action the particles
    themselves show. A mapping far above it says the latent actions lose what the particles see.

    with_state (not in the paper): the mapping network also reads the particle states at t
    (`particle_state`, MappingConfig.state_dim=3), so that it can tell where the motion its
    latent actions announce takes place. The controller gives it the imagined states.
    """
    c = config or MappingTrainConfig()
    if c.probe_particles and not c.val_split:
        raise ValueError("probe_particles needs a validation split (val_split)")
    out = check_new_folder(out, c.overwrite)
    dev = resolve_device(c.device)
    torch.manual_seed(c.seed)
    world = world.to(dev).eval()
    for p in world.parameters():
        p.requires_grad_(False)
    content = dict(particles=c.probe_particles, state=c.with_state)
    train = cached_pairs(c.pairs_cache, world, data_dir, c.split, c.window_stride, device=dev,
                         progress=c.progress, **content)
    val = None
    if c.val_split:
        try:
            val = cached_pairs(c.pairs_cache, world, data_dir, c.val_split, c.window_stride,
                               device=dev, progress=c.progress, latents="both", **content)
        except (FileNotFoundError, ValueError, KeyError) as e:
            print(f"no validation ({e})")
    if c.probe_particles and val is None:
        raise ValueError(f"probe_particles needs a validation split; {c.val_split!r} has none")
    n_tok, d_c = train.z.shape[1:]
    cfg = MappingConfig(context_dim=int(d_c), n_tokens=int(n_tok),
                        action_dim=int(train.actions.shape[1]),
                        state_dim=STATE_DIM if c.with_state else 0, **c.network())
    a_train = train.actions.to(dev)

    def regressor(net: MappingNetwork, x_train: torch.Tensor, s_train: Optional[torch.Tensor] = None):
        """(step_fn, loss_on) training `net` on inputs x_train [S, N, d] (and particle states
        s_train [S, N, state_dim] when the network reads them) -> a_train."""
        opt = torch.optim.AdamW(net.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        gen = torch.Generator(device="cpu").manual_seed(c.seed)
        x_train = x_train.to(dev)
        s_train = None if s_train is None else s_train.to(dev)

        def predict(x: torch.Tensor, st: Optional[torch.Tensor]) -> torch.Tensor:
            return net(x[:, None], None if st is None else st[:, None])[:, 0]

        def step_fn(step: int) -> float:
            net.train()
            idx = torch.randint(0, len(x_train), (c.batch_size,), generator=gen).to(dev)
            st = None if s_train is None else s_train[idx]
            return optimizer_step(opt, action_loss(predict(x_train[idx], st), a_train[idx],
                                                   kind=c.loss))

        @torch.no_grad()
        def loss_on(x_all: torch.Tensor, actions: torch.Tensor,
                    s_all: Optional[torch.Tensor] = None) -> float:
            net.eval()
            total = 0.0
            for s in range(0, len(x_all), 4096):
                x, a = x_all[s:s + 4096].to(dev), actions[s:s + 4096].to(dev)
                st = None if s_all is None else s_all[s:s + 4096].to(dev)
                total += action_loss(predict(x, st), a, kind=c.loss).item() * len(x)
            return total / len(x_all)

        return step_fn, loss_on

    extra: dict = {}
    probe_net, probe_cfg = None, None
    if c.probe_particles:
        n_part, d_part = train.particles.shape[1:]
        probe_cfg = MappingConfig.from_dict({**cfg.to_dict(), "context_dim": int(d_part),
                                             "n_tokens": int(n_part), "state_dim": 0})
        # its own RNG stream: the mapping network below is the same with or without the probe
        with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
            torch.manual_seed(c.seed + 1)
            probe_net = MappingNetwork(probe_cfg).to(dev)
            probe_step, probe_loss = regressor(probe_net, train.particles)
            fit(probe_step, c.steps, save_fn=lambda step, record: None, ckpt_every=c.steps,
                progress=c.progress, desc="particle probe")
            extra["val_particle_loss"] = probe_loss(val.particles, val.actions)
        print(f"particle probe: val {c.loss} {extra['val_particle_loss']:.4f}", flush=True)

    net = MappingNetwork(cfg).to(dev)
    step_fn, loss_on_x = regressor(net, train.z, train.state)

    def loss_on(pairs: LatentActionPairs, z: torch.Tensor) -> float:
        return loss_on_x(z, pairs.actions, pairs.state)

    def val_fn() -> Optional[float]:
        return None if val is None else loss_on(val, val.z)

    # reference points for the validation loss: the best constant action (the per-dimension
    # median for L1, the mean for MSE) and the mapping applied to the latent policy's means
    const = a_train.median(0).values if c.loss == "l1" else a_train.mean(0)
    val_const = (None if val is None else
                 action_loss(const.expand_as(val.actions), val.actions.to(dev), kind=c.loss).item())

    p = world_cfg.model.particles
    meta = {
        "mapping": cfg.to_dict(),
        "world": {"config": world_cfg.to_dict(), **(world_source or {})},
        "action_dim": cfg.action_dim, "image_size": p.image_size, "n_views": p.n_views,
        "data": {"path": str(Path(data_dir).resolve()), "split": c.split, "val_split": c.val_split,
                 "pairs": len(train), "val_pairs": None if val is None else len(val),
                 "window_stride": c.window_stride, "probe_particles": c.probe_particles,
                 "with_state": c.with_state},
        "optim": {"steps": c.steps, "batch_size": c.batch_size, "lr": c.lr,
                  "weight_decay": c.weight_decay, "loss": c.loss, "seed": c.seed},
    }
    if probe_cfg is not None:
        meta["particle_mapping"] = probe_cfg.to_dict()

    def save_fn(step: int, record: dict) -> None:
        if val is not None:
            extra.update(val_const_loss=val_const, val_policy_loss=loss_on(val, val.z_policy))
        weights = {"mapping": net.state_dict(), "world": world.state_dict()}
        if probe_net is not None:  # kept: the controller can map imagined particle changes with it
            weights["particle_mapping"] = probe_net.state_dict()
        save_policy(out, "lpwm", weights, dict(meta, train={**record, **extra}))

    result = fit(step_fn, c.steps, save_fn=save_fn, val_fn=val_fn, ckpt_every=c.ckpt_every,
                 progress=c.progress, desc="mapping")
    result.extra = dict(extra)
    return result


def load_lpwm_policy(folder, device="cpu"):
    """(world model, mapping network, policy.json) of an "lpwm" policy folder, in eval mode."""
    meta, weights = load_policy(folder, kind="lpwm", device=device)
    return lpwm_policy_from(meta, weights, device)


def lpwm_policy_from(meta: dict, weights: dict, device="cpu"):
    """`load_lpwm_policy` on an already loaded (policy.json, weights) pair of `load_policy`."""
    from lpwm.config import LpwmConfig
    from lpwm.models import build_model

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
