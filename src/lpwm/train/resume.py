"""What a run carries across checkpoints: starting weights, the exact resume of a run, and the
health of the weights that decides which checkpoints are "good".

    init_weights(model, "runs/a/checkpoints/last", notes)     # train.init_from
    resumed = load_last(ckpts, model, optimizer, stream, cfg, info, notes)
    guard = WeightGuard(model, resumed.weights_ref); good, record = guard.judge()

The trainer (lpwm.train.trainer) owns the objects; these functions change them in place and
append what the user should know to `notes` (a list of strings the trainer prints and records).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Optional

import torch
from torch import nn

from lpwm.config import LpwmConfig, TrainConfig
from lpwm.train.checkpoint import CheckpointError, CheckpointManager, load_weights, resume_fields

# A checkpoint is "good" when its weights are finite and neither their RMS nor their largest
# magnitude grew by more than these factors since the previous good checkpoint (or the start).
GOOD_RMS_GROWTH = 10.0
GOOD_MAX_GROWTH = 100.0


def _few(keys: list[str]) -> str:
    return ", ".join(keys[:5]) + (f" (+{len(keys) - 5} more)" if len(keys) > 5 else "")


def init_weights(model: nn.Module, source: str, notes: list[str]) -> None:
    """Load the weights in `source` (train.init_from) into `model`; every key and shape must
    match, else CheckpointError names the keys that do not."""
    state = load_weights(source)
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if missing or unexpected or wrong:
        parts = [f"{len(missing)} missing: {_few(missing)}" if missing else "",
                 f"{len(unexpected)} unexpected: {_few(unexpected)}" if unexpected else "",
                 f"{len(wrong)} of another shape: {_few(wrong)}" if wrong else ""]
        raise CheckpointError(f"train.init_from={source}: the weights do not fit the model "
                              f"built from this config ({'; '.join(p for p in parts if p)})")
    model.load_state_dict(state)
    notes.append(f"initial weights from {source}")


def apply_hyperparameters(optimizer: torch.optim.Optimizer, tc: TrainConfig,
                          notes: list[str]) -> None:
    """Make a loaded Adam use the config's settings (the config, not the saved state, is what
    the run folder records), noting each that the checkpoint had otherwise. The rate compared
    is each group's "base_lr" (the rate before `train.lr_decay`) where it has one."""
    wanted = {"lr": tc.lr, "betas": tuple(tc.adam_betas), "eps": tc.adam_eps,
              "weight_decay": tc.weight_decay}
    names = {"lr": "train.lr", "betas": "train.adam_betas", "eps": "train.adam_eps",
             "weight_decay": "train.weight_decay"}
    for key, value in wanted.items():
        saved = {tuple(g[key]) if key == "betas" else g.get("base_lr", g[key]) if key == "lr"
                 else g[key] for g in optimizer.param_groups}
        if saved != {value}:
            was = ", ".join(str(list(v) if key == "betas" else v) for v in sorted(saved))
            notes.append(f"{names[key]} is now {list(value) if key == 'betas' else value} "
                         f"(the checkpoint's optimizer had {was})")
        for group in optimizer.param_groups:
            group[key] = value


@dataclass
class Resumed:
    """What `load_last` restored besides the objects it loaded in place."""

    step: int
    elapsed_s: float  # training time of the run before this fit
    weights_ref: Optional[dict[str, float]]  # the health of the last good checkpoint
    rng: Optional[dict]  # this process's RNG state, or None (another number of processes)
    reseed: Optional[int]  # with rng None: the seed to start this process's streams from
    static_ended: Optional[int] = None  # the step at which a train.static_share stage ended


def load_last(ckpts: CheckpointManager, model: nn.Module, optimizer: torch.optim.Optimizer,
              stream: Any, cfg: LpwmConfig, info: Any, notes: list[str]) -> Resumed:
    """Load the "last" checkpoint's weights, optimizer (with the config's hyperparameters) and
    data position (`stream.load_state_dict`) for process `info.rank` of `info.world_size`.

    A checkpoint written by as many processes continues exactly (its RNG state is returned);
    with another number, the data position is rescaled and noted, and `reseed` is given.
    """
    ckpt = ckpts.load("last", map_location="cpu")
    try:
        model.load_state_dict(ckpt.model_state)
    except RuntimeError as e:
        raise CheckpointError(f"{ckpt.path} does not fit the model built from the run's "
                              f"config: {e}") from e
    data, saved_world, rngs, elapsed, static_ended = resume_fields(ckpt)
    if ckpt.optim_state is not None:
        try:
            optimizer.load_state_dict(ckpt.optim_state)
        except (ValueError, KeyError, TypeError, RuntimeError) as e:
            raise CheckpointError(f"{ckpt.path}: the optimizer state does not fit the "
                                  f"model built from the run's config ({e})") from None
        apply_hyperparameters(optimizer, cfg.train, notes)
    health = ckpt.meta.get("health")
    ref = None
    if isinstance(health, dict) and isinstance(health.get("ref"), dict):
        ref = {k: float(v) for k, v in health["ref"].items() if isinstance(v, (int, float))} or None
    data = dict(data)
    notes.append(f"resumed from {ckpt.path.name} (step {ckpt.step})")
    if ckpts.rebuilt:
        notes.append(f"{ckpts.index_path} was missing; rebuilt from the checkpoint folders")
    if saved_world == info.world_size and len(rngs) == saved_world:
        stream.load_state_dict(data)
        return Resumed(ckpt.step, elapsed, ref, rngs[info.rank], None, static_ended)
    # Another number of processes: the shards differ, so only an approximate continuation.
    per_rank = data["index"] * saved_world // info.world_size
    data["index"] = per_rank - per_rank % cfg.data.batch_size
    stream.load_state_dict(data)
    notes.append(f"the checkpoint was written by {saved_world} process(es), this run has "
                 f"{info.world_size}: data order and noise continue approximately, not exactly")
    return Resumed(ckpt.step, elapsed, ref, None,
                   cfg.train.seed + 1 + info.rank + 7919 * ckpt.step, static_ended)


def weights_health(model: nn.Module) -> dict[str, float]:
    """{"rms", "max_abs", "finite"} of the trainable parameters (one device read)."""
    params = [p.detach() for p in model.parameters() if p.requires_grad]
    if not params:
        return {"rms": 0.0, "max_abs": 0.0, "finite": 1.0}
    with torch.no_grad():
        sq = torch.stack([p.float().pow(2).sum() for p in params]).sum()
        mx = torch.stack([p.float().abs().max() for p in params]).max()
        n = sum(p.numel() for p in params)
        sq, mx = torch.stack([sq, mx]).tolist()
    finite = math.isfinite(sq) and math.isfinite(mx)
    return {"rms": math.sqrt(sq / max(n, 1)) if finite else float("inf"),
            "max_abs": mx if finite else float("inf"), "finite": float(finite)}


class WeightGuard:
    """Judges the weights at each checkpoint against those of the last good one (or of the
    start, or `ref` from a resumed checkpoint): good when finite and grown by at most
    GOOD_RMS_GROWTH in RMS and GOOD_MAX_GROWTH in largest magnitude."""

    def __init__(self, model: nn.Module, ref: Optional[dict[str, float]] = None):
        self.model = model
        self.ref = ref if ref is not None else weights_health(model)

    def judge(self) -> tuple[bool, dict[str, Any]]:
        """(good, the health record stored with the checkpoint); a good one becomes the ref."""
        now, ref = weights_health(self.model), self.ref or {}
        good = bool(now["finite"]) and (
            now["rms"] <= GOOD_RMS_GROWTH * max(ref.get("rms", 0.0), 1e-3)
            and now["max_abs"] <= GOOD_MAX_GROWTH * max(ref.get("max_abs", 0.0), 1.0))
        if good:
            self.ref = now
        return good, {"good": good, "weights": now, "ref": dict(self.ref or {})}
