"""Rollout videos: ground truth | latent-action conditioned | sampled, side by side.

    video = rollout_video(model, inp, cond=4, horizon=20, sample=True, samples=2, overlay=True)
    write_video("rollout.mp4", video.frames, fps=8)

Panels (each an `lpwm.rollout` run on the same conditioning frames):

- "ground truth": the clip (only the input image, then grey, when generating from one image);
- "latent actions": `mode="latent_action"`, deterministic: the latent actions are inferred from
  the ground-truth clip, the paper's video-prediction setting (needs cond + horizon real frames);
- "policy (mean)" or "sample k": `mode="policy"`, latent actions from the latent policy, its
  means or (`sample=True`) samples, `samples` panels drawn after `torch.manual_seed(seed)`.

Model panels have a green border on the (reconstructed) conditioning frames and a red one on the
generated frames. `overlay=True` draws the rendered particles' positions on every panel (the
ground truth shows the particles the encoder finds), coloured by particle index, so a particle
keeps its colour while it moves.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from lpwm.eval.protocol import ModelInputs
from lpwm.particles.model import gather_particles
from lpwm.safety import OutputError, cleanup_on_error, os_error_message
from lpwm.viz.draw import display_factor, draw_points, palette, text_strip, to_uint8, upscale

GREEN, RED, GREY = (40, 190, 70), (220, 50, 50), (150, 150, 150)


@dataclass
class Panel:
    """One column of the video: frames float [N, C, H, W]; particle positions [N, L, 2] and
    indices [N, L] (into the M particles) for the overlay, or None."""

    title: str
    frames: torch.Tensor
    model: bool  # a model output (coloured borders) rather than data
    pos: Optional[torch.Tensor] = None
    idx: Optional[torch.Tensor] = None
    transp: Optional[torch.Tensor] = None


@dataclass
class Video:
    """A composed video: frames uint8 [N, H, W, 3], the panel titles and what was left out."""

    frames: np.ndarray
    titles: list
    cond: int
    notes: list = field(default_factory=list)


def _rendered(roll, b: int = 0):
    """(pos [N, L, 2], idx [N, L], transp [N, L]) of the particles a rollout rendered."""
    idx = torch.cat([roll.cond_render_idx[b], roll.render_idx_generated[b]], 0)
    return (gather_particles(roll.state.pos[b], idx).cpu(), idx.cpu(),
            gather_particles(roll.state.transp[b], idx)[..., 0].cpu())


@torch.no_grad()
def rollout_panels(model, inp: ModelInputs, cond: int, horizon: int, *, have_gt: bool = True,
                   sample: bool = False, samples: int = 1, seed: int = 0) -> tuple[list, list]:
    """The panels for the first clip of `inp` (x [1, >=cond, C, H, W]) -> (panels, notes).

    have_gt: the clip holds real frames (False for a single input image).
    """
    n_total = cond + horizon
    if inp.views != 1:
        raise ValueError(f"rollout videos show single-view models; this input has {inp.views} views")
    inp = inp.clips(0, 1)
    x = inp.x
    notes, panels = [], []
    real = x.shape[1] if have_gt else 0
    shown_gt = min(real, n_total) if have_gt else cond  # frames of the first panel; grey after
    gt = torch.full((n_total, *x.shape[2:]), 0.5)
    gt[:shown_gt] = x[0, :shown_gt].cpu()
    enc = model.encode(x[:, :shown_gt], deterministic=True)
    shown = enc.render_idx.shape[1]
    gt_pos = torch.zeros(n_total, enc.render_idx.shape[2], 2)
    gt_idx = torch.full((n_total, enc.render_idx.shape[2]), -1, dtype=torch.long)
    gt_pos[:shown] = gather_particles(enc.z_pos[0], enc.render_idx[0]).cpu()
    gt_idx[:shown] = enc.render_idx[0].cpu()
    panels.append(Panel("ground truth" if have_gt else "input", gt, False, gt_pos, gt_idx))
    if real >= n_total:
        roll = model.rollout(x[:, :n_total], cond=cond, horizon=horizon, mode="latent_action",
                             deterministic=True, **inp.conditioning())
        panels.append(Panel("latent actions", roll.frames[0].cpu(), True, *_rendered(roll)))
    else:
        notes.append("no latent-action panel: it needs cond + horizon = "
                     f"{n_total} real frames, the input has {real}")
    if have_gt and real < n_total:
        notes.append(f"the ground truth ends after frame {real} (grey afterwards)")
    if not sample and samples > 1:
        raise ValueError(f"--samples {samples} without --sample would draw {samples} identical "
                         "policy rollouts (the policy means); add --sample")
    k = samples if sample else 1
    torch.manual_seed(seed)
    rep = inp.repeat(k)
    roll = model.rollout(rep.x[:, :cond], cond=cond, horizon=horizon, mode="policy",
                         deterministic=not sample, **rep.conditioning())
    for i in range(k):
        title = f"sample {i + 1}" if sample else "policy (mean)"
        panels.append(Panel(title, roll.frames[i].cpu(), True, *_rendered(roll, i)))
    return panels, notes


TITLE_H = 16  # pixels of a panel's title and of the frame counter


def _panel_size(h: int, w: int, factor: Optional[int] = None) -> tuple[int, int, int, int]:
    """(upscale factor, border, panel height, panel width) of an h x w frame in a video."""
    f = factor or display_factor(max(h, w))
    b = max(2, f)
    return f, b, h * f + 2 * b, w * f + 2 * b


def video_bytes(frames: int, panels: int, size: int) -> int:
    """About how much memory `rollout_video` needs for `frames` frames of `panels` panels of
    size x size images: the composed uint8 video (held twice while it is stacked and written)
    and the float32 panel frames."""
    _, _, ph, pw = _panel_size(size, size)
    composed = frames * (ph + 2 * TITLE_H) * panels * (pw + 2) * 3
    return 2 * composed + panels * frames * 3 * size * size * 4


def compose(panels: list, cond: int, overlay: bool = False, factor: Optional[int] = None,
            n_particles: int = 64, progress: bool = False) -> np.ndarray:
    """Panels -> uint8 video [N, H', W', 3]: titles on top, a frame counter at the bottom."""
    from tqdm import tqdm

    n, _, h, w = panels[0].frames.shape
    f, b, ph, pw = _panel_size(h, w, factor)
    colors = palette(n_particles)
    title_h = TITLE_H
    out = []
    for t in tqdm(range(n), desc="compose", unit="frame", disable=not progress):
        tiles = []
        for p in panels:
            img = upscale(to_uint8(p.frames[t]), f)
            if overlay and p.pos is not None:
                ok = p.idx[t] >= 0
                if ok.any():
                    filled = None if p.transp is None else (p.transp[t][ok] >= 0.2).tolist()
                    img = draw_points(img, p.pos[t][ok].numpy(), colors[p.idx[t][ok].numpy() % n_particles],
                                      radius=1.2 * f ** 0.5 + 1, filled=filled)
            border = (GREEN if t < cond else RED) if p.model else GREY
            canvas = np.empty((ph, pw, 3), np.uint8)
            canvas[:] = border
            canvas[b:b + h * f, b:b + w * f] = img
            tiles.append(np.concatenate([text_strip(p.title, pw, title_h), canvas], 0))
        row = np.concatenate([np.concatenate([tl, np.full((tl.shape[0], 2, 3), 255, np.uint8)], 1)
                              for tl in tiles], 1)
        phase = "conditioning" if t < cond else "generated"
        out.append(np.concatenate([row, text_strip(f"frame {t + 1}/{n} ({phase})", row.shape[1])], 0))
    return np.stack(out)


def rollout_video(model, inp: ModelInputs, cond: int, horizon: int, *, have_gt: bool = True,
                  sample: bool = False, samples: int = 1, overlay: bool = False, seed: int = 0,
                  factor: Optional[int] = None, progress: bool = False) -> Video:
    """`rollout_panels` composed into a `Video` (see the module docstring); `progress` shows a
    progress bar while the frames are composed."""
    panels, notes = rollout_panels(model, inp, cond, horizon, have_gt=have_gt, sample=sample,
                                   samples=samples, seed=seed)
    frames = compose(panels, cond, overlay, factor, model.cfg.particles.n_particles, progress)
    return Video(frames, [p.title for p in panels], cond, notes)


def _pad16(frames: np.ndarray) -> np.ndarray:
    """Pad [N, H, W, 3] with white to multiples of 16 (what H.264 encoders want)."""
    n, h, w, _ = frames.shape
    H, W = -(-h // 16) * 16, -(-w // 16) * 16
    if (H, W) == (h, w):
        return frames
    out = np.full((n, H, W, 3), 255, np.uint8)
    out[:, :h, :w] = frames
    return out


def write_video(path, frames: np.ndarray, fps: float = 8.0) -> Path:
    """Write uint8 frames [N, H, W, 3] as .mp4 (H.264, imageio-ffmpeg) or .gif (looping)."""
    import imageio.v2 as iio2
    import imageio.v3 as iio

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise ValueError(f"{path}: the video must be .mp4 or .gif")
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    tmp = path.with_name(f".{path.stem}.tmp{suffix}")  # renamed into place once complete
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with cleanup_on_error(tmp):
            if suffix == ".gif":
                iio.imwrite(tmp, frames, duration=int(round(1000 / fps)), loop=0)
            else:
                writer = iio2.get_writer(tmp, fps=fps, codec="libx264", quality=8,
                                         macro_block_size=16)
                try:
                    for frame in _pad16(frames):
                        writer.append_data(frame)
                finally:
                    writer.close()
            os.replace(tmp, path)
    except Exception as e:  # OSError, or the encoder's own error when the disk is full
        reason = os_error_message(e) if isinstance(e, OSError) else f"{type(e).__name__}: {e}"
        raise OutputError(f"{path}: cannot write the video ({reason})") from None
    return path
