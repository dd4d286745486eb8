"""How policies are trained: one typed configuration per trainer, sharing `PolicyTrainConfig`.

| trainer                                        | config              | command                  |
|------------------------------------------------|---------------------|--------------------------|
| `lpwm.policy.mapping.train_mapping`            | `MappingTrainConfig`| `lpwm policy train`      |
| `lpwm.policy.grounding.ground_latent_policy`   | `GroundingConfig`   | `lpwm policy ground`     |
| `lpwm.policy.gcbc.train_gcbc`                  | `GCBCTrainConfig`   | `lpwm policy train-gcbc` |

Each class's defaults are its command's defaults (`lpwm.policy.cli` takes them from here and
builds the config once from the parsed options):

    from lpwm.policy.config import MappingTrainConfig
    train_mapping(world, cfg, "data/pusher", "policies/pusher", MappingTrainConfig(steps=500))

Nothing here imports torch.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional


@dataclass
class PolicyTrainConfig:
    """What every policy trainer reads: Adam(W) on random batches of the training split,
    validated and written to the policy folder every `ckpt_every` steps (`lpwm.policy.loop`)."""

    steps: int = 2000
    batch_size: int = 256
    lr: float = 3e-4
    weight_decay: float = 0.0
    loss: str = "l1"  # the action error: "l1" (the paper's ||a - a_hat||_1) or "mse"
    split: str = "train"
    val_split: Optional[str] = "val"  # None: no validation
    seed: int = 0
    ckpt_every: int = 500
    device: str = "auto"  # lpwm.utils.resolve_device
    progress: bool = True
    overwrite: bool = False  # replace an existing policy folder


@dataclass
class PairsTrainConfig(PolicyTrainConfig):
    """Trainers that learn from the frozen LPWM's (latent action, action) pairs
    (`lpwm.policy.pairs.latent_action_pairs`)."""

    window_stride: int = 1  # pairs from every S-th window offset of each episode
    pairs_cache: Optional[str] = None  # folder caching the pairs (lpwm.policy.pairs_cache)


@dataclass
class MappingTrainConfig(PairsTrainConfig):
    """`train_mapping`: the mapping network's shape (the `MappingConfig` fields that do not
    come from the data; the same defaults) and the optional extras of docs/policy.md."""

    dim: int = 128
    layers: int = 2
    heads: int = 4
    dropout: float = 0.0
    token_embed: bool = True
    # also train the same network on the encoder's particle changes (val_particle_loss)
    probe_particles: bool = False
    # the mapping network also reads the particle states at t (not in the paper)
    with_state: bool = False

    def network(self) -> dict[str, Any]:
        """The `MappingConfig` fields this config sets."""
        return {"dim": self.dim, "layers": self.layers, "heads": self.heads,
                "dropout": self.dropout, "token_embed": self.token_embed}


@dataclass
class GroundingConfig(PairsTrainConfig):
    """`ground_latent_policy` (not in the paper; lpwm.policy.grounding). The action error is
    the policy's own mapping loss, so `loss` stays "l1"."""

    batch_size: int = 128
    lr: float = 3e-3
    window_stride: int = 4
    kl_weight: float = 0.1  # weight of the context KL to the inverse head's posterior
    sample: bool = False  # decode reparameterised samples of the latent policy, not its means
    goal_attention: int = 0  # GoalAttention blocks put in front of the prior head


@dataclass
class GCBCTrainConfig(PolicyTrainConfig):
    """`train_gcbc`: the goal-conditioned behaviour-cloning baseline (lpwm.policy.gcbc)."""

    steps: int = 5000
    batch_size: int = 64
    goal: str = "episode"  # "episode": the stored goal; "future": a later frame (hindsight)
    max_goal_dist: Optional[int] = None  # with goal "future": at most this many frames ahead
    augment: bool = True  # random shifts of up to H/16 pixels
    channels: tuple[int, ...] = (32, 64, 128, 128)
    hidden: int = 256
