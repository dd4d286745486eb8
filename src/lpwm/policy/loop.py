"""The small supervised training loop shared by the mapping network and the GCBC baseline:
Adam, a progress bar, periodic validation and checkpoints."""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Optional

import torch

from lpwm.progress import progress_bar


def action_errors(pred: torch.Tensor, target: torch.Tensor, kind: str = "l1") -> torch.Tensor:
    """Per-sample action errors [...] of pred, target [..., A] (broadcast): kind "l1" (the
    paper's ||a - a_hat||_1) or "mse", both summed over A."""
    if kind == "l1":
        return (pred - target).abs().sum(-1)
    if kind == "mse":
        return (pred - target).pow(2).sum(-1)
    raise ValueError(f"loss {kind!r}: expected 'l1' or 'mse'")


def action_loss(pred: torch.Tensor, target: torch.Tensor, mask: Optional[torch.Tensor] = None,
                kind: str = "l1") -> torch.Tensor:
    """Mean per-sample action error (`action_errors`). pred, target [..., A]; mask [...]
    (True = counted)."""
    err = action_errors(pred, target, kind)
    if mask is None:
        return err.mean()
    mask = mask.to(err.dtype)
    return (err * mask).sum() / mask.sum().clamp_min(1.0)


def optimizer_step(opt: torch.optim.Optimizer, loss: torch.Tensor) -> float:
    """Backpropagate `loss`, take one step of `opt`; returns the loss as a float."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.item()


@dataclass
class FitResult:
    steps: int
    train_loss: float  # mean over the last logging window
    val_loss: Optional[float]
    elapsed_s: float
    history: list = field(default_factory=list)  # [{"step", "train_loss", "val_loss"}]
    extra: dict = field(default_factory=dict)  # further metrics of the caller (train_mapping)


def fit(step_fn: Callable[[int], float], steps: int, *, save_fn: Callable[[int, dict], None],
        val_fn: Optional[Callable[[], float]] = None, ckpt_every: int = 500,
        progress: bool = True, desc: str = "train") -> FitResult:
    """Run `step_fn(step) -> loss` for `steps` optimizer steps.

    Every `ckpt_every` steps and at the end: `val_fn()` (if given) and then
    `save_fn(step, record)` with record {"step", "train_loss", "val_loss", "elapsed_s",
    "history"}. A non-finite loss stops training with a ValueError naming the step.
    """
    if steps <= 0:
        raise ValueError(f"steps={steps}: must be > 0")
    t0 = time.monotonic()
    window: list[float] = []
    history: list[dict] = []
    val = None
    bar = progress_bar(range(1, steps + 1), desc=desc, disable=not progress, dynamic_ncols=True)
    for step in bar:
        loss = float(step_fn(step))
        if not math.isfinite(loss):
            raise ValueError(f"{desc}: the loss is {loss} at step {step}; lower the learning rate")
        window.append(loss)
        if progress and (step % 10 == 0 or step == steps):
            bar.set_postfix(loss=f"{sum(window[-50:]) / len(window[-50:]):.4f}",
                            **({"val": f"{val:.4f}"} if val is not None else {}))
        if step % ckpt_every == 0 or step == steps:
            val = val_fn() if val_fn is not None else None
            train_loss = sum(window) / len(window)
            history.append({"step": step, "train_loss": train_loss, "val_loss": val})
            window = []
            record = {"step": step, "train_loss": train_loss, "val_loss": val,
                      "elapsed_s": time.monotonic() - t0, "history": history}
            save_fn(step, record)
            if not progress:
                msg = f"{desc}: step {step}/{steps} train loss {train_loss:.4f}"
                print(msg + (f" val loss {val:.4f}" if val is not None else ""), flush=True)
    bar.close()
    last = history[-1]
    return FitResult(steps, last["train_loss"], last["val_loss"], time.monotonic() - t0, history)
