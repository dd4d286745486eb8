"""The training loop: one `Trainer` for the CPU, one CUDA GPU, and many processes under torchrun.

    trainer = Trainer(cfg, "runs/tiny")            # model and data built from the config
    result = trainer.fit()
    result = Trainer.resume("runs/tiny", steps=4000).fit()

Optimisation follows docs/reference.md §7: Adam with the config's lr, betas, eps and weight decay,
no scheduler, no clipping. The first `train.warmup_steps` optimizer steps call the loss with
`warmup=True` (docs/reference.md §4, "Warmup"). During the first `train.transparency_warmup` steps
the final layer of the encoder's transparency head gets no update (its gradient is dropped), and
with `train.transparency_static` for as long as the static stage lasts too.
One optimizer step averages the gradients of `train.grad_accum` micro-batches of
`data.batch_size` windows on every process; under DDP the gradients are all-reduced once per
optimizer step.

The model contract (lpwm.world_model): `compute_loss(batch, loss_cfg, warmup=False)` returns a
scalar loss tensor and a dict of float logs. An optional `sample_images(batch)` returning images
([R, C, H, W, 3] uint8 or float in [0, 1]) is saved to RUN/samples at every checkpoint.

The hot loop reads nothing back from the device: losses stay on the device until a log,
evaluation or checkpoint step, where one check covers every step since the previous one.
"""
from __future__ import annotations

import contextlib
import copy
import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import Dataset

from lpwm.config import ConfigError, LossConfig, LpwmConfig
from lpwm.particles.spatial import set_cnn_memory
from lpwm.perf import retain_freed_memory
from lpwm.train import distributed as dist_utils
from lpwm.train.checkpoint import CheckpointManager, capture_rng, restore_rng
from lpwm.train.evaluation import as_float, seed_all, side_rng, validation_means
from lpwm.train.monitor import HealthWatch, RunMonitor, image_grid
from lpwm.train.recipe import (
    StaticStage,
    cnn_memory_mode,
    loss_config_at,
    lr_factor,
    transparency_head,
    uses_bf16,
)
from lpwm.train.resume import WeightGuard, init_weights, load_last
from lpwm.train.rundir import RunDirError, check_run_dir, write_run_dir
from lpwm.train.stream import BatchStream

_STOP_REASONS = {1: "time limit (train.max_minutes)", 2: "SIGTERM"}
_NO_STEP = 2 ** 62


class NonFiniteLossError(RuntimeError):
    """The loss or one of its terms became NaN or infinite; training stopped at `step` (on the
    CPU before that step's backward pass). `checkpoint` is the last good checkpoint (now also
    `last`, so that a resume starts from it); `set_aside` describes the newer checkpoints left
    out as diverged."""

    def __init__(self, step: int, terms: dict[str, float], checkpoint: Path | None,
                 checkpoint_step: int | None, set_aside: str = "", run: Path | None = None):
        self.step, self.terms, self.checkpoint = step, terms, checkpoint
        bad = [k for k, v in terms.items() if not math.isfinite(v)]
        shown = ", ".join(f"{k}={v:.4g}" for k, v in terms.items()) or "no logs recorded"
        run_text = str(run) if run is not None else "RUN"
        if checkpoint is not None:
            where = (f"the last good checkpoint is {checkpoint} (step {checkpoint_step}){set_aside}"
                     f". Check the data or lower the learning rate, then continue from that "
                     f"checkpoint with `lpwm train --resume {run_text} --lr NEW_LR` (the new "
                     "rate replaces the saved optimizer's and is recorded in config.json)")
        else:
            where = (f"no good checkpoint had been written yet{set_aside}. Check the data or "
                     f"lower train.lr, then start again with `lpwm train ... --out {run_text} "
                     "--overwrite --set train.lr=NEW_LR`")
        super().__init__(f"non-finite loss at step {step}: non-finite terms: "
                         f"{', '.join(bad) or 'loss'}; all terms: {shown}. Training stopped; "
                         f"{where}.")


@dataclass
class TrainResult:
    """How `fit` ended: `reason` is "done", "time limit (train.max_minutes)" or "SIGTERM"."""

    run_dir: Path
    step: int
    reason: str
    checkpoint: Path | None
    last_log: dict[str, float] = field(default_factory=dict)


class _LossModule(nn.Module):
    """Routes `forward` to `model.compute_loss`, so that DDP sees (and syncs) a forward call."""

    def __init__(self, model: nn.Module, loss_cfg: LossConfig):
        super().__init__()
        self.model = model
        self.loss_cfg = loss_cfg

    def forward(self, batch, warmup: bool):
        return self.model.compute_loss(batch, self.loss_cfg, warmup=warmup)


def _make_deterministic() -> None:
    import os

    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True)
    torch.backends.cudnn.benchmark = False
    torch.backends.cudnn.deterministic = True


def _build_model(cfg: LpwmConfig) -> nn.Module:
    from lpwm.models import build_model  # the model classes load only when a trainer builds one

    return build_model(cfg.model)


class Trainer:
    """Trains `model` (default: `build_model(cfg.model)`) on `train_data` (default: the
    `train` split of `WindowDataset(cfg.data.path, ..., horizon + 1)`), writing `run_dir`.

    resume: continue the run in `run_dir` from its last checkpoint (see `Trainer.resume`).
    overwrite: delete an existing run folder first (refused for folders that are not runs).
    deterministic: deterministic kernels (needed for bitwise-equal resumes on CUDA).
    val_batches: batches per process in each evaluation.
    """

    def __init__(self, cfg: LpwmConfig, run_dir: str | Path, *, model: nn.Module | None = None,
                 train_data: Dataset | None = None, val_data: Dataset | None = None,
                 collate_fn: Callable[[list], Any] | None = None, resume: bool = False,
                 overwrite: bool = False, progress: bool = True, tensorboard: bool = True,
                 deterministic: bool = False, find_unused_parameters: bool = False,
                 val_batches: int = 20, sample_count: int = 4):
        self.cfg = copy.deepcopy(cfg).validate()
        tc = self.cfg.train
        self.run_dir = Path(run_dir)
        self.info, self.device = dist_utils.setup_distributed(tc.device)
        if deterministic:
            _make_deterministic()
        self._lock = check_run_dir(self.run_dir, self.info, resume, overwrite)
        try:
            self._build(model, train_data, val_data, collate_fn, resume, progress, tensorboard,
                        find_unused_parameters, val_batches, sample_count)
        except BaseException:
            if self._lock is not None:
                self._lock.abandon()  # a new folder that holds nothing yet is removed again
            raise

    def _build(self, model, train_data, val_data, collate_fn, resume, progress, tensorboard,
               find_unused_parameters, val_batches, sample_count) -> None:
        tc = self.cfg.train
        notes: list[str] = []
        self.ckpts = CheckpointManager(self.run_dir / "checkpoints")
        self.val_batches = val_batches

        seed_all(tc.seed)  # identical initial weights on every process
        self.model = (model if model is not None else _build_model(self.cfg)).to(self.device)
        if not callable(getattr(self.model, "compute_loss", None)):
            raise TypeError(f"{type(self.model).__name__} has no compute_loss(batch, loss_cfg, "
                            "warmup) method")
        if tc.init_from and not resume:
            init_weights(self.model, tc.init_from, notes)
        holds = tc.transparency_warmup > 0 or tc.transparency_static
        self._held_back = transparency_head(self.model) if holds else []
        self._step_static = False  # whether the step being trained is in the static stage
        self.optimizer = torch.optim.Adam(
            [p for p in self.model.parameters() if p.requires_grad], lr=tc.lr,
            betas=tuple(tc.adam_betas), eps=tc.adam_eps, weight_decay=tc.weight_decay)
        train_data, self.val_data, self.collate_fn = self._datasets(train_data, val_data,
                                                                    collate_fn, notes)
        self._cuda = self.device.type == "cuda"
        self._bf16 = uses_bf16(tc, self.device, notes)
        if tc.retain_freed_memory and self.device.type == "cpu":
            retain_freed_memory(True)  # for the whole process: the trainer owns it
        set_cnn_memory(self.model, cnn_memory_mode(tc))
        self.stream = BatchStream(train_data, self.collate_fn, self.cfg.data.batch_size,
                                  self.info, tc.seed, self.cfg.data.num_workers, self._cuda)
        shown = self.val_data if self.val_data is not None else train_data
        n, total = min(sample_count, len(shown)), len(shown)  # type: ignore[arg-type]
        spread = [round(i * (total - 1) / max(n - 1, 1)) for i in range(n)]  # across episodes
        self._sample_batch = self.collate_fn([shown[i] for i in spread]) if n else None
        if model is None and self._sample_batch is not None:
            self._check_data_fits(self._sample_batch.frames)

        self.step = 0
        self._elapsed_before = 0.0
        rng, weights_ref, static_ended = None, None, None
        if resume:  # before DDP copies the weights
            got = load_last(self.ckpts, self.model, self.optimizer, self.stream, self.cfg,
                            self.info, notes)
            self.step, self._elapsed_before, weights_ref, rng = (got.step, got.elapsed_s,
                                                                 got.weights_ref, got.rng)
            static_ended = got.static_ended
            if got.reseed is not None:
                seed_all(got.reseed)
        self._static = StaticStage(tc, static_ended)
        self._guard = WeightGuard(self.model, weights_ref)
        # On the CPU the loss is checked before each backward pass (a non-finite loss can crash
        # it); reading a CPU scalar costs nothing, whereas on a GPU it would stall every step.
        self._check_each_step = self.device.type == "cpu"
        notes = write_run_dir(self.run_dir, self.cfg, self.info, resume) + notes

        self._ddp: DistributedDataParallel | None = None
        forward: nn.Module = _LossModule(self.model, self.cfg.loss)
        self._loss_module = forward
        if self.info.distributed:
            # the static stage's loss leaves the dynamics and context modules without gradients
            unused = find_unused_parameters or self._static.may_be_on(self.step)
            self._ddp = DistributedDataParallel(
                forward, device_ids=[self.device.index] if self._cuda else None,
                find_unused_parameters=unused)
            forward = self._ddp
        self._forward = torch.compile(forward) if tc.compile else forward

        self.monitor = RunMonitor(self.run_dir, self.info.is_main, self.step, tc.steps,
                                  progress=progress, tensorboard=tensorboard)
        for note in notes + ([self.monitor.tb_error] if self.monitor.tb_error else []):
            self.monitor.say(note)
            self.monitor.record("note", self.step, {"message": note})
        self._reset_window()
        held_until = max(tc.transparency_warmup,
                         tc.static_steps if tc.transparency_static else 0)
        self._health = HealthWatch(grace=max(200, held_until + 100),
                                   n_render=getattr(self.cfg.model.particles, "n_render", None))
        self._last_log: dict[str, float] = {}
        self._sigterm = False
        self._sampling_ok = True
        # Last of all, so that nothing above shifts the random streams of training.
        if rng is not None:
            restore_rng(rng, self.device)
        elif not resume:
            seed_all(tc.seed + 1 + self.info.rank)  # different noise on every process

    @classmethod
    def resume(cls, run_dir: str | Path, steps: int | None = None, data: str | None = None,
               lr: float | None = None, **kwargs: Any) -> Trainer:
        """A Trainer that continues RUN from its last checkpoint, exactly where it stopped.

        steps: a new total number of optimizer steps; data: a new data.path (the data moved);
        lr: a new learning rate, set in the loaded optimizer and recorded in config.json (the
        continuation is then exact up to the change of rate).
        """
        run_dir = Path(run_dir)
        config = run_dir / "config.json"
        if not config.is_file():
            raise RunDirError(f"{run_dir} is not a run folder (no config.json)")
        cfg = LpwmConfig.from_json(config)
        if steps is not None:
            cfg.train.steps = steps
        if data is not None:
            cfg.data.path = str(data)
        if lr is not None:
            if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr > 0):
                raise ConfigError(f"--lr {lr}: the learning rate must be a finite number > 0")
            cfg.train.lr = float(lr)
        return cls(cfg, run_dir, resume=True, **kwargs)

    # ------------------------------------------------------------------------------ set-up

    def _datasets(self, train_data, val_data, collate_fn, notes: list[str]):
        if train_data is None or collate_fn is None:
            from lpwm.data.dataset import WindowDataset, collate

            collate_fn = collate_fn or collate
            if train_data is None:
                if not self.cfg.data.path:
                    raise ValueError("data.path is empty: give the data folder (--data DIR)")
                horizon = self.cfg.model.world.horizon
                window = horizon + 1 if horizon > 1 else 1  # single-image DLP trains on frames
                d = self.cfg.data
                goals = dict(goal=d.goal, max_goal_dist=d.max_goal_dist or None)
                train_data = WindowDataset(d.path, "train", window, **goals)
                if val_data is None and self.cfg.train.eval_every > 0:
                    try:
                        val_data = WindowDataset(d.path, "val", window, **goals)
                    except (FileNotFoundError, ValueError) as e:
                        notes.append(f"no validation split, so no evaluation ({e})")
        if val_data is not None and len(val_data) == 0:  # type: ignore[arg-type]
            val_data = None
        return train_data, val_data, collate_fn

    def _check_data_fits(self, frames: torch.Tensor) -> None:
        """Frames [B, T+1, V, H, W, 3] against the model config, before a cryptic shape error."""
        p = self.cfg.model.particles
        _, t, v, h, w, _ = frames.shape
        if (h, w) != (p.image_size, p.image_size) or v != p.n_views:
            raise ValueError(f"the data in {self.cfg.data.path} has {v} view(s) of {h}x{w} "
                             f"images, the model expects {p.n_views} of {p.image_size}x"
                             f"{p.image_size}: set model.particles.image_size / n_views (or "
                             "choose a preset made for this data)")

    def _stop_before_backward(self, loss: torch.Tensor, logs: dict[str, Any]) -> None:
        """Called with a micro-batch's loss before its backward pass (CPU): all processes agree
        whether any loss is non-finite, and if so training stops here, at this step."""
        bad = torch.tensor([0.0 if bool(torch.isfinite(loss.detach())) else 1.0])
        if self.info.distributed:
            bad = dist_utils.all_reduce_max(bad.to(self.device))
        if float(bad[0]) == 0.0:
            return
        step = self.step + 1
        self._unchecked.append((step, loss.detach().float()))
        self._recent_logs[step] = logs
        self._fail(step)

    def close(self) -> None:
        """Release the run folder's lock (after `fit`, which does it itself, or instead of it)."""
        if self._lock is not None:
            self._lock.release()

    # ------------------------------------------------------------------------------ the loop

    def fit(self) -> TrainResult:
        """Train to `train.steps` (or until the time limit or SIGTERM); checkpoint on the way."""
        tc = self.cfg.train
        t_start = time.monotonic()
        self._t_log, self._step_log = t_start, self.step
        self._fit_elapsed = 0.0  # seconds of this fit, as agreed at the last sync step
        self.monitor.time_limit(t_start, 60.0 * tc.max_minutes)
        reason = "done"
        if self._lock is not None and not self._lock.held:
            self._lock.acquire()  # a second fit() of this trainer: the run is written again
        old_handler = self._install_sigterm()
        try:
            if self.step == 0 and self.info.is_main and self._sample_batch is not None:
                self.monitor.image(0, "data", image_grid(self._sample_batch.frames[:, :, 0]))
            self.monitor.say(f"training {self.run_dir} from step {self.step} to {tc.steps} on "
                             f"{self.info.world_size} x {self.device}")
            while self.step < tc.steps:
                loss, logs = self._train_step(self.step < tc.warmup_steps)
                self.step += 1
                self._track(loss, logs)
                step, at_end = self.step, self.step >= tc.steps
                log_now = step % tc.log_every == 0 or at_end
                eval_now = (tc.eval_every > 0 and self.val_data is not None
                            and (step % tc.eval_every == 0 or at_end))
                ckpt_now = step % tc.ckpt_every == 0 or at_end
                stop = self._local_stop(t_start)
                # One process may stop on its own; several agree at the next sync step.
                if log_now or eval_now or ckpt_now or (stop and not self.info.distributed):
                    stop = self._check_health(stop, time.monotonic() - t_start)
                    if log_now or stop:
                        self._log()
                    val = self._evaluate() if eval_now else None
                    if ckpt_now or eval_now or stop:
                        self._save(val, time.monotonic() - t_start)
                    if stop:
                        reason = _STOP_REASONS[stop]
                self.monitor.advance()
                if reason != "done":
                    self.monitor.say(f"stopped at step {self.step}: {reason}")
                    self.monitor.record("stop", self.step, {"reason": reason})
                    break
        finally:
            if old_handler is not None:
                signal.signal(signal.SIGTERM, old_handler)
            self.monitor.close()
            self.close()
        last = self.ckpts.path("last") if self.info.is_main else None
        return TrainResult(self.run_dir, self.step, reason, last, dict(self._last_log))

    def _autocast(self):
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16,
                              enabled=self._bf16)

    def _train_step(self, warmup: bool) -> tuple[torch.Tensor, dict[str, Any]]:
        """One optimizer step over `grad_accum` micro-batches; returns the mean loss and logs."""
        accum = self.cfg.train.grad_accum
        self._loss_module.loss_cfg = self._loss_cfg_at(self.step)
        self.optimizer.zero_grad(set_to_none=True)
        losses, logs_sum = [], {}
        for i in range(accum):
            batch = next(self.stream)
            if self._cuda:
                batch = batch.to(self.device, non_blocking=True)
            no_sync = self._ddp is not None and i < accum - 1
            with self._ddp.no_sync() if no_sync else contextlib.nullcontext():
                with self._autocast():
                    loss, logs = self._forward(batch, warmup)
                if loss.dim() != 0:
                    raise ValueError(f"compute_loss returned a loss of shape "
                                     f"{tuple(loss.shape)}; expected a scalar")
                if self._check_each_step:
                    self._stop_before_backward(loss, logs)
                (loss / accum).backward()
            losses.append(loss.detach().float())
            for k, v in logs.items():
                logs_sum[k] = logs_sum.get(k, 0.0) + v
        if self._head_held():
            for p in self._held_back:  # Adam skips parameters without a gradient
                p.grad = None
        self._set_lr()
        self.optimizer.step()
        mean = losses[0] if accum == 1 else torch.stack(losses).mean()
        return mean, {k: v / accum for k, v in logs_sum.items()}

    def _head_held(self) -> bool:
        """Whether this step holds the transparency head back (`train.transparency_warmup`, and
        the static stage with `train.transparency_static`)."""
        tc = self.cfg.train
        return self.step < tc.transparency_warmup or (tc.transparency_static and self._step_static)

    def _set_lr(self) -> None:
        """This step's learning rate (`train.lr_decay`); each group keeps `train.lr` as
        "base_lr", which a resumed run compares with its config."""
        tc = self.cfg.train
        lr = tc.lr * lr_factor(tc, self.step, self._fit_elapsed)
        for group in self.optimizer.param_groups:
            group["lr"], group["base_lr"] = lr, tc.lr

    def _loss_cfg_at(self, step: int) -> LossConfig:
        """The loss config of optimizer step `step` (`lpwm.train.recipe.loss_config_at`), in the
        static stage or not (`StaticStage`: its share is judged on the clock agreed at the last
        sync step, the same on every process); the end of a share-counted stage is noted."""
        was_on = self._static.ended_at is None
        static = self._step_static = self._static.at(step, self._fit_elapsed)
        if was_on and self._static.ended_at is not None:
            tc = self.cfg.train
            msg = (f"the static stage (train.static_share={tc.static_share}) ended "
                   f"after {step} steps: the dynamic ELBO trains from here")
            if tc.transparency_static:
                msg += ", and the transparency head with it (train.transparency_static)"
                self._health.grace = max(self._health.grace, step + 100)
            self.monitor.say(msg)
            self.monitor.record("note", step, {"message": msg})
        return loss_config_at(self.cfg, step, static)

    def _reset_window(self) -> None:
        self._win_losses: list[torch.Tensor] = []
        self._win_logs: dict[str, Any] = {}
        self._unchecked: list[tuple[int, torch.Tensor]] = []
        self._recent_logs: dict[int, dict[str, Any]] = {}
        self._bad_local = _NO_STEP

    def _track(self, loss: torch.Tensor, logs: dict[str, Any]) -> None:
        """Remember this step's loss and logs; host-side logs are checked for NaN/Inf at once."""
        self._win_losses.append(loss)
        self._unchecked.append((self.step, loss))
        self._recent_logs[self.step] = logs
        for k, v in logs.items():
            self._win_logs[k] = self._win_logs.get(k, 0.0) + v
        host_bad = any(isinstance(v, (int, float)) and not math.isfinite(v) for v in logs.values())
        if host_bad and self._bad_local == _NO_STEP:
            self._bad_local = self.step
            if not self.info.distributed:
                self._check_health(0)  # raises, naming the first bad step (maybe an earlier one)

    def _local_stop(self, t_start: float) -> int:
        if self._sigterm:
            return 2
        limit = self.cfg.train.max_minutes
        return 1 if limit > 0 and time.monotonic() - t_start > 60.0 * limit else 0

    def _check_health(self, stop: int, elapsed_s: Optional[float] = None) -> int:
        """The one device read of a sync step: first non-finite step and stop request, agreed
        by all processes, and the fit's elapsed time (the slowest process's: every process
        then computes the same learning rate, `lpwm.train.recipe.lr_factor`). Raises
        NonFiniteLossError; returns the agreed stop code."""
        steps = torch.tensor([s for s, _ in self._unchecked], device=self.device)
        finite = torch.isfinite(torch.stack([loss for _, loss in self._unchecked]))
        first_bad = torch.where(finite, _NO_STEP, steps).min().clamp(max=self._bad_local)
        ms = int(1000 * elapsed_s) if elapsed_s is not None else 0
        flags = torch.stack([-first_bad, torch.tensor(stop, device=self.device),
                             torch.tensor(ms, device=self.device)])
        bad_neg, stop, ms = dist_utils.all_reduce_max(flags).tolist()
        if -bad_neg < _NO_STEP:
            self._fail(-bad_neg)
        if elapsed_s is not None:
            self._fit_elapsed = ms / 1000.0
        self._unchecked, self._recent_logs = [], {}
        return int(stop)

    def _fail(self, step: int) -> None:
        terms = {k: as_float(v) for k, v in self._recent_logs.get(step, {}).items()}
        losses = dict(self._unchecked)
        if step in losses:
            terms = {"loss": as_float(losses[step]), **terms}
        set_aside = ""
        if self.info.is_main:
            index = self.ckpts.index()
            before = index.get("last")
            good = self.ckpts.fall_back_to_good() if before is not None else None
            if before is not None and good != before:
                since = f"after step {good['step']}" if good else "so far"
                set_aside = (f"; the checkpoints {since} hold diverged weights (sudden growth: "
                             "see \"health\" in their state.json) and are no longer used")
            last = good
        else:
            last = None
        last, set_aside = dist_utils.broadcast_object((last, set_aside))  # every process fails here
        path = self.ckpts.root / last["dir"] if last else None
        err = NonFiniteLossError(step, terms, path, last["step"] if last else None, set_aside,
                                 self.run_dir)
        self.monitor.record("nonfinite", step, {"terms": terms, "message": str(err)})
        self.monitor.say(str(err))
        self.monitor.close()
        raise err

    def _log(self) -> None:
        n = len(self._win_losses)
        if n == 0:
            return
        loss = dist_utils.all_reduce_sum(torch.stack(self._win_losses).mean().reshape(1))
        now = time.monotonic()
        dt, steps = max(now - self._t_log, 1e-9), self.step - self._step_log
        per_step = self.cfg.data.batch_size * self.cfg.train.grad_accum * self.info.world_size
        values = {"loss": loss.item() / self.info.world_size}
        values.update({k: as_float(v) / n for k, v in self._win_logs.items()})
        values.update({"lr": self.optimizer.param_groups[0]["lr"], "epoch": self.stream.epoch,
                       "warmup": self.step <= self.cfg.train.warmup_steps,
                       "steps_per_s": steps / dt, "samples_per_s": steps * per_step / dt})
        self.monitor.record("train", self.step, values)
        self.monitor.scalars(self.step, values)
        self.monitor.show(values)
        held = self._head_held()  # the particles are half-on by construction: nothing to say
        for message in [] if held else self._health.check(self.step, values):
            self.monitor.say(message)
            self.monitor.record("note", self.step, {"message": message})
        self._last_log = values
        self._t_log, self._step_log = now, self.step
        self._win_losses, self._win_logs = [], {}

    # ------------------------------------------------------------------------------ eval, save

    def _side_rng(self, seed: int):
        return side_rng(self.model, self.device, seed, self._autocast)

    def _evaluate(self) -> dict[str, float] | None:
        """Mean validation loss and logs over up to `val_batches` batches per process."""
        with self._side_rng(self.cfg.train.seed + 99991 + self.info.rank):
            val = validation_means(self.model, self.val_data, self.cfg.loss,
                                   batch_size=self.cfg.data.batch_size, collate_fn=self.collate_fn,
                                   max_batches=self.val_batches, info=self.info,
                                   device=self.device, pin_memory=self._cuda)
        self.monitor.record("val", self.step, val)
        self.monitor.scalars(self.step, val, prefix="val")
        self.monitor.say(f"step {self.step}: val loss {val['val_loss']:.5g}")
        return val

    def _save(self, val: dict[str, float] | None, elapsed: float) -> None:
        rngs = dist_utils.all_gather_objects(capture_rng(self.device))
        if not self.info.is_main:
            return
        good, health = self._guard.judge()
        meta = {"config": self.cfg.to_dict(), "rng": rngs, "data": self.stream.state_dict(),
                "world_size": self.info.world_size, "elapsed_s": self._elapsed_before + elapsed,
                "static_ended_at": self._static.ended_at,
                "torch": torch.__version__, "health": health}
        val = val or {}
        path = self.ckpts.save(self.step, self.model.state_dict(), self.optimizer.state_dict(),
                               meta, val_loss=val.get("val_loss"), lpips=val.get("val_lpips"),
                               good=good)
        if not good:
            w = health["weights"]
            msg = (f"checkpoint at step {self.step} is not kept as good: its weights "
                   f"{'are not finite' if not w['finite'] else 'grew suddenly'} (RMS "
                   f"{w['rms']:.3g}, largest {w['max_abs']:.3g}; the last good had RMS "
                   f"{health['ref'].get('rms', float('nan')):.3g})")
            self.monitor.say(msg)
            self.monitor.record("note", self.step, {"message": msg})
        kept = {k: val[k] for k in ("val_loss", "val_lpips") if k in val}
        self.monitor.record("checkpoint", self.step, {"dir": path.name, **kept})
        self._save_samples()

    def _save_samples(self) -> None:
        sample = getattr(self.model, "sample_images", None)
        if not (callable(sample) and self._sampling_ok and self._sample_batch is not None):
            return
        try:
            with self._side_rng(self.cfg.train.seed + 7):
                images = sample(self._sample_batch.to(self.device))
            self.monitor.image(self.step, "model", image_grid(images))
        except Exception as e:  # a broken visualisation must not end a long run
            self._sampling_ok = False
            msg = f"sample_images failed at step {self.step} and is disabled: {e!r}"
            self.monitor.say(msg)
            self.monitor.record("note", self.step, {"message": msg})

    def _install_sigterm(self):
        """SIGTERM (cluster pre-emption, torchrun shutting down) asks for a checkpoint and stop."""
        if threading.current_thread() is not threading.main_thread():
            return None

        def handler(signum, frame):
            self._sigterm = True

        return signal.signal(signal.SIGTERM, handler)
