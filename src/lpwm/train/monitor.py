"""What a run reports: metrics.jsonl, TensorBoard events, the progress bar and sample images.

Only the main process (global rank 0) creates a `RunMonitor` that writes; the others get one with
`enabled=False`, on which every method is a no-op.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

# Health signals the model may return in its logs; shown on the progress bar when present.
HEALTH_KEYS = ("psnr", "rendered_on", "fg_gain", "active_particles", "mean_scale")


class HealthWatch:
    """Warnings, with what to change, when the particles stop carrying the scene.

    Reads the model's logs `rendered_on` (rendered particles with z_t > 0.5, per frame) and
    `fg_gain` (share of the background-only error the particles remove) at each log step, from
    step `grace` on. A warning is given when the state changes to "off" (rendered_on < 0.5) or
    "swallowed" (particles on, fg_gain < 0.02), and a note when it recovers.

    Dynamic models also log `loss_kl_context`, the KL of the latent actions (inverse dynamics
    against the latent policy, nats per clip). Below `ctx_collapsed` nats the latent actions
    carry nothing about what happened (posterior collapse): predictions conditioned on them are
    the policy's average, whatever the clip did. That is warned once, after the same grace, with
    a note when they carry information again (above ten times the threshold). A window whose
    context KL is exactly 0 trained no latent actions (a static model, or a static stage without
    `train.static_dynamics`) and is not judged.
    """

    def __init__(self, grace: int = 200, n_render: int | None = None,
                 ctx_collapsed: float = 0.05):
        self.grace = grace
        self.n_render = n_render
        self.ctx_collapsed = ctx_collapsed
        self.state: str | None = None
        self.ctx_state: str | None = None

    def check(self, step: int, values: dict[str, float]) -> list[str]:
        if step < self.grace:
            return []
        return self._particles(step, values) + self._context(step, values)

    def _context(self, step: int, values: dict[str, float]) -> list[str]:
        kl = values.get("loss_kl_context")
        if kl is None or not math.isfinite(kl) or kl == 0.0:  # 0.0: no latent actions trained
            return []
        if kl < self.ctx_collapsed:
            state = "collapsed"
        elif kl > 10 * self.ctx_collapsed or self.ctx_state is None:
            state = "ok"
        else:
            state = self.ctx_state  # between the two thresholds: no change either way
        previous, self.ctx_state = self.ctx_state, state
        if state == previous:
            return []
        if state == "collapsed":
            return [f"warning (step {step}): the latent actions have collapsed onto the latent "
                    f"policy (context KL {kl:.2g} nats per clip): they carry nothing about what "
                    "happened, so predictions conditioned on them show the average future. "
                    "Start again with a lower weight on that KL, e.g. "
                    "--set loss.ctx_kl_scale=0.1 (docs/training.md, \"Latent actions that "
                    "collapse\")."]
        if previous is not None:
            return [f"step {step}: the latent actions carry information again (context KL "
                    f"{kl:.2g} nats per clip)"]
        return []

    def _particles(self, step: int, values: dict[str, float]) -> list[str]:
        on, gain = values.get("rendered_on"), values.get("fg_gain")
        if on is None or gain is None:
            return []
        state = "off" if on < 0.5 else "swallowed" if gain < 0.02 else "ok"
        previous, self.state = self.state, state
        if state == previous:
            return []
        of = f" of {self.n_render}" if self.n_render else ""
        if state == "off":
            return [f"warning (step {step}): the particles have switched off ({on:.2g}{of} "
                    "rendered particles per frame have z_t > 0.5); the background explains the "
                    "frames and the particles get no training signal. Start again with a longer "
                    "train.transparency_warmup (e.g. 300), train.transparency_static=true (held "
                    "through the static stage) or a lower loss.beta_obj (e.g. 0.02)."]
        if state == "swallowed":
            return [f"warning (step {step}): the particles are on ({on:.2g}{of} per frame) but "
                    f"remove only {max(gain, 0):.1%} of the background's error: the background "
                    "swallows the objects. Give it a few hundred steps; if it stays so, lower "
                    "model.particles.bg_feat_dim or raise train.transparency_warmup."]
        if previous is not None:
            return [f"step {step}: the particles carry the scene again ({on:.2g}{of} on, "
                    f"{gain:.1%} of the background's error removed)"]
        return []


def _short(v: float) -> str:
    return f"{v:.4g}" if math.isfinite(v) else str(v)


class RunMonitor:
    """Appends records to RUN/metrics.jsonl, mirrors scalars to TensorBoard and drives the
    progress bar (`lpwm.progress`: plain lines when stderr is not a terminal)."""

    def __init__(self, run_dir: Path, enabled: bool, start_step: int, total_steps: int,
                 progress: bool = True, tensorboard: bool = True):
        self.run_dir = Path(run_dir)
        self.enabled = enabled
        self._metrics = None
        self._tb = None
        self._bar = None
        self._deadline: float | None = None  # time.monotonic() at which train.max_minutes ends
        self.tb_error: str | None = None
        if not enabled:
            return
        self._metrics = open(self.run_dir / "metrics.jsonl", "a", buffering=1)
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                # purge_step drops events a crashed run wrote after the checkpoint we resume from
                self._tb = SummaryWriter(str(self.run_dir / "tb"),
                                         purge_step=start_step if start_step else None)
            except ImportError as e:
                self.tb_error = f"TensorBoard events disabled ({e})"
        if progress:
            from lpwm.progress import progress_bar
            self._bar = progress_bar(total=total_steps, initial=start_step, desc="train", unit="step",
                                     dynamic_ncols=True, file=sys.stderr)

    def say(self, message: str) -> None:
        """A line for the person watching (stderr, without breaking the progress bar)."""
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.write(message, file=sys.stderr)
        else:
            print(message, file=sys.stderr, flush=True)

    def record(self, kind: str, step: int, values: dict[str, Any]) -> None:
        """One JSON line {"kind", "step", "time", ...values} in metrics.jsonl."""
        if self._metrics is None:
            return
        line = {"kind": kind, "step": step, "time": round(time.time(), 3)}
        line.update(values)
        self._metrics.write(json.dumps(line) + "\n")

    def scalars(self, step: int, values: dict[str, float], prefix: str = "train") -> None:
        if self._tb is None:
            return
        for k, v in values.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                self._tb.add_scalar(f"{prefix}/{k}", v, step)

    def advance(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def time_limit(self, t_start: float, seconds: float) -> None:
        """Show the time left before a time limit (`train.max_minutes`) that started at
        `t_start` (time.monotonic()) on the bar, whose own ETA counts only steps."""
        self._deadline = t_start + seconds if seconds > 0 else None

    def show(self, values: dict[str, float]) -> None:
        """Put the loss and the health signals present in `values` on the progress bar (and
        the time left under a time limit)."""
        if self._bar is None:
            return
        shown = {k: _short(values[k]) for k in ("loss",) + HEALTH_KEYS if k in values}
        if self._deadline is not None:
            left = max(0, int(self._deadline - time.monotonic()))
            shown["time_left"] = f"{left // 60}:{left % 60:02d}"
        self._bar.set_postfix(shown, refresh=False)

    def image(self, step: int, name: str, grid: np.ndarray) -> Path | None:
        """Save a uint8 [H, W, 3] grid as RUN/samples/<name>_<step>.png (and to TensorBoard)."""
        if not self.enabled:
            return None
        from PIL import Image

        folder = self.run_dir / "samples"
        folder.mkdir(exist_ok=True)
        path = folder / f"{name}_{step:08d}.png"
        Image.fromarray(grid).save(path)
        if self._tb is not None:
            self._tb.add_image(f"samples/{name}", grid, step, dataformats="HWC")
        return path

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        if self._metrics is not None:
            self._metrics.close()
            self._metrics = None


def image_grid(images: torch.Tensor, pad: int = 2) -> np.ndarray:
    """Tile images into one uint8 [H', W', 3] array.

    images: [R, C, H, W, 3] (R rows of C frames) or [N, H, W, 3], uint8 or float in [0, 1];
    channel-first float [.., 3, H, W] is accepted too.
    """
    x = images.detach().cpu()
    if x.shape[-1] != 3 and x.shape[-3] == 3:
        x = x.movedim(-3, -1)
    if x.dtype != torch.uint8:
        x = (x.float().clamp(0, 1) * 255).round().to(torch.uint8)
    if x.dim() == 4:
        x = x.unsqueeze(0)
    if x.dim() != 5 or x.shape[-1] != 3:
        raise ValueError(f"image_grid: expected [R, C, H, W, 3] or [N, H, W, 3], got "
                         f"{tuple(images.shape)}")
    r, c, h, w, _ = x.shape
    grid = np.full((r * (h + pad) + pad, c * (w + pad) + pad, 3), 255, dtype=np.uint8)
    for i in range(r):
        for j in range(c):
            y0, x0 = pad + i * (h + pad), pad + j * (w + pad)
            grid[y0:y0 + h, x0:x0 + w] = x[i, j].numpy()
    return grid
