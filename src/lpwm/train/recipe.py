"""The training recipe's per-run and per-step choices, apart from the training loop
(`lpwm.train.trainer`): the precision of the loss (`train.bf16`, `train.fast`), what the
particle CNNs keep for backward (`train.cnn_memory`), the loss config of each step (the static
stage of `train.static_steps` or `train.static_share`, `train.static_dynamics`, the context KL
warm-up), the learning rate of each step (`train.lr_decay`) and the transparency head that
`train.transparency_warmup` holds back (docs/training.md).
"""
from __future__ import annotations

import math
from dataclasses import replace

import torch
from torch import nn

from lpwm.config import ConfigError, LossConfig, LpwmConfig, TrainConfig
from lpwm.perf import native_bf16


def uses_bf16(tc: TrainConfig, device: torch.device, notes: list[str]) -> bool:
    """Whether the loss runs under bf16 autocast: always with `train.bf16`, with `train.fast`
    where the device runs bf16 natively (as `lpwm.perf.fast_dtype`); a note says what was chosen
    when the device has no native bf16."""
    native = native_bf16(device)
    if tc.bf16 and not native:
        notes.append(f"train.bf16: {device} has no native bf16, so bf16 is emulated and slower "
                     "than float32 (train.fast=true runs float32 there)")
    if tc.fast and not tc.bf16 and not native:
        notes.append(f"train.fast: {device} has no native bf16, so fast mode trains in float32")
    return bool(tc.bf16 or (tc.fast and native))


def cnn_memory_mode(tc: TrainConfig) -> str:
    """The particle CNNs' memory mode of a run: `train.cnn_memory`, where "auto" is "keep" in
    fast mode (the fastest; the gradients are bit-identical in every mode) and "lean"
    otherwise (a third of the CNN activations, for some more time per step)."""
    if tc.cnn_memory != "auto":
        return tc.cnn_memory
    return "keep" if tc.fast else "lean"


def transparency_head(model: nn.Module) -> list[nn.Parameter]:
    """The parameters of the final layer of the particle encoder's transparency head
    (`encoder.particle_attribute_enc.obj_on_head[2]`), held back by `train.transparency_warmup`
    and `train.transparency_static`."""
    try:
        layer = model.encoder.particle_attribute_enc.obj_on_head[2]
    except (AttributeError, IndexError, TypeError):
        raise ConfigError(f"train.transparency_warmup > 0 (or train.transparency_static) needs "
                          f"a particle model "
                          f"(encoder.particle_attribute_enc.obj_on_head[2]); "
                          f"{type(model).__name__} has none") from None
    params = [p for p in layer.parameters() if p.requires_grad]
    if not params:
        raise ConfigError("train.transparency_warmup > 0 (or train.transparency_static): the "
                          "transparency head has no trainable parameters")
    return params


def run_progress(tc: TrainConfig, step: int, elapsed_s: float) -> float:
    """How far the run is, from 0 to 1: step / train.steps, or `elapsed_s` / train.max_minutes
    when that is further (a time budget: `elapsed_s` is this fit's training time)."""
    progress = step / tc.steps
    if tc.max_minutes > 0:
        progress = max(progress, elapsed_s / (60.0 * tc.max_minutes))
    return progress


def loss_config_at(cfg: LpwmConfig, step: int, static: bool | None = None) -> LossConfig:
    """The loss config of optimizer step `step` (0-based). In the static stage (`static`, or
    when it is None, the first `train.static_steps`) every frame of a clip gets the static ELBO
    (n_static_frames = T + 1: a single-frame DLP stage, no dynamics or context loss unless
    `train.static_dynamics`, which trains them on detached posteriors; each clip on one
    background with `train.static_background`); during
    `train.context_kl_warmup` the context KL's scale rises in ten equal stages (few distinct
    values, for compile)."""
    tc, loss = cfg.train, cfg.loss
    if static is None:
        static = step < tc.static_steps
    if static:
        loss = replace(loss, n_static_frames=cfg.model.world.horizon + 1,
                       dyn_detached=tc.static_dynamics, bg_clip_mean=tc.static_background)
    warm = tc.context_kl_warmup
    if step < warm:
        stage = math.floor(10 * step / warm) / 10
        loss = replace(loss, ctx_kl_scale=loss.ctx_kl_scale * stage)
    return loss


class StaticStage:
    """Whether each optimizer step is in the static stage: the first `train.static_steps`
    steps, and while `train.static_share` > 0 the first share of the run's progress
    (`run_progress`: its steps, or its time budget `train.max_minutes`). The share-counted stage
    ends once: `ended_at` (the first step past it, kept in the run's checkpoints) stops it
    from coming back when a resumed run's clock starts again."""

    def __init__(self, tc: TrainConfig, ended_at: int | None = None):
        self.tc, self.ended_at = tc, ended_at

    def may_be_on(self, step: int) -> bool:
        """Whether the stage can still hold at `step` or later (DDP must then expect modules
        without gradients)."""
        return step < self.tc.static_steps or (self.tc.static_share > 0 and self.ended_at is None)

    def at(self, step: int, elapsed_s: float) -> bool:
        """Whether step `step`, after `elapsed_s` seconds of this fit, trains in the static stage;
        the first step past the share is remembered in `ended_at`."""
        tc = self.tc
        if step < tc.static_steps:
            return True
        if tc.static_share <= 0 or self.ended_at is not None:
            return False
        if run_progress(tc, step, elapsed_s) < tc.static_share:
            return True
        self.ended_at = step
        return False


def lr_factor(tc: TrainConfig, step: int, elapsed_s: float) -> float:
    """The multiplier of `train.lr` at optimizer step `step` (0-based) after `elapsed_s` seconds
    of training: 1, then over the last `train.lr_decay` of the run a linear fall to 0 at its
    end (a "warmup-stable-decay" schedule without warm-up). The run's progress is step /
    train.steps, or elapsed / train.max_minutes when that is further (`run_progress`)."""
    if tc.lr_decay <= 0:
        return 1.0
    progress = run_progress(tc, step, elapsed_s)
    return min(1.0, max(0.0, (1.0 - progress) / tc.lr_decay))
