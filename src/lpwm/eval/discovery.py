"""Object discovery: do the particles sit on the objects, and does their foreground cover them?

For datasets whose generator can redraw each object's pixels (`object_masks(states, meta,
image_size)` in its module: balls, sprites, physics2d, obj3d), every test frame is encoded with
the posterior means and rendered, and three numbers come out:

- ``found``: the share of visible ground-truth objects (object x frame, at least `min_pixels`
  visible pixels) matched one-to-one (Hungarian, per frame) to an active particle within
  `tol_px` pixels of the object's visible centroid. An active particle is a rendered one with
  transparency z_t > 0.5 whose alpha mask carries at least one pixel of weight.
- ``fg_iou``: the IoU, summed over frames, of the particles' foreground (1 - background mask
  > 0.5) with the union of the objects' pixels.
- ``kept``: of the objects found in two consecutive frames, the share held by the same particle
  (index) in both. Particles are tied to the proposal patch they come from (paper Sec. 3), so an
  object that crosses into another patch is often handed to another particle, and the dynamics
  must then predict one particle switching off and another switching on where the object is.
- ``missed``: why the objects not found were missed, as shares of all visible objects: an active
  rendered particle was within `tol_px` but held another object (``"taken"``), a rendered
  particle was there but off (``"off"``: the background explains the object), only a particle
  that was not rendered was there (``"unrendered"``: the L slots went elsewhere, often to
  several particles of one object), or no particle at all (``"none"``).

    res = object_discovery(model, "data/sprites", split="test")
    res.found, res.fg_iou
"""
from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from lpwm.data.format import Episode, load_episode, split_info


class DiscoveryUnavailable(ValueError):
    """The dataset's generator cannot redraw its objects (or the data has no states)."""


@dataclass
class Discovery:
    """Outcome of `object_discovery` (shares in [0, 1]; counts over object x frame)."""

    found: float
    fg_iou: float
    kept: Optional[float]  # None when no object was found in two consecutive frames
    kept_pairs: int
    objects: int
    matched: int
    active_per_frame: float
    objects_per_frame: float
    frames: int
    tol_px: float
    missed: Optional[dict] = None  # {"taken", "off", "unrendered", "none"}: shares of `objects`

    def to_dict(self) -> dict:
        return asdict(self)


def masks_function(episode: Episode) -> Callable[[np.ndarray, dict, int], np.ndarray]:
    """The generator's `object_masks` for an episode (from meta["generator"])."""
    from lpwm.data import generators

    name = episode.meta.get("generator")
    if not name:
        raise DiscoveryUnavailable("the episodes name no generator (meta['generator']), so their "
                                   "objects are unknown")
    try:
        mod = importlib.import_module(generators.module_name(name))
    except ValueError as e:
        raise DiscoveryUnavailable(str(e)) from None
    fn = getattr(mod, "object_masks", None)
    if fn is None:
        raise DiscoveryUnavailable(f"generator {name!r} cannot redraw its objects (no "
                                   "object_masks), so discovery cannot be measured")
    if episode.states is None:
        raise DiscoveryUnavailable(f"generator {name!r}: the episodes carry no states")
    return fn


def ground_truth(episode: Episode, view: int = 0) -> np.ndarray:
    """bool [T, N, H, W]: each object's visible pixels in every frame of `episode` (one view)."""
    size = episode.frames.shape[2]
    masks = masks_function(episode)(episode.states, episode.meta, size)
    if masks.ndim == 5:  # generators with several views return [T, V, N, H, W]
        masks = masks[:, view]
    return masks


@torch.no_grad()
def particle_maps(model, frames: torch.Tensor, chunk: int = 16):
    """frames float [T, C, H, W] in [0, 1] -> positions [T, L, 2] (pixels, (y, x)), active
    bool [T, L], foreground float [T, H, W] (1 - background mask), particle indices int
    [T, L] (of M) of the rendered particles, and the positions [T, M, 2] of all particles."""
    h = frames.shape[-1]
    pos, active, fg, ids, every = [], [], [], [], []
    for i in range(0, frames.shape[0], chunk):
        x = frames[i:i + chunk][None]
        post = model.encode(x, deterministic=True)
        r = model.decode_selected(post.state, post.render_idx)
        idx = post.render_idx[0]  # [F, L]
        p = torch.gather(post.z_pos[0], 1, idx[..., None].expand(-1, -1, 2))
        t = torch.gather(post.z_transp[0], 1, idx[..., None])[..., 0]
        mass = r.alpha_masks[0].flatten(2).sum(-1)  # [F, L, 1 * H * W] -> [F, L]
        pos.append((p + 1) * h / 2 - 0.5)
        active.append((t > 0.5) & (mass >= 1.0))
        fg.append(1 - r.bg_mask[0, :, 0])
        ids.append(idx)
        every.append((post.z_pos[0] + 1) * h / 2 - 0.5)
    return tuple(torch.cat(v).cpu().numpy() for v in (pos, active, fg, ids, every))


def match_pairs(objects: np.ndarray, particles: np.ndarray, tol: float) -> list[tuple[int, int]]:
    """Objects [N, 2] and particles [K, 2] (pixels): the (object row, particle row) pairs of a
    one-to-one assignment of minimal total distance that lie within `tol` of each other."""
    if len(objects) == 0 or len(particles) == 0:
        return []
    d = np.linalg.norm(objects[:, None] - particles[None], axis=-1)
    rows, cols = linear_sum_assignment(np.minimum(d, tol * 10))
    return [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if d[i, j] <= tol]


def match_frame(objects: np.ndarray, particles: np.ndarray, tol: float) -> int:
    """How many objects `match_pairs` places within `tol` of a particle."""
    return len(match_pairs(objects, particles, tol))


def object_discovery(model, data: str | Path, split: str = "test", max_episodes: int = 0,
                     tol_px: Optional[float] = None, min_pixels: Optional[int] = None,
                     device: str | torch.device = "cpu") -> Discovery:
    """Discovery of the objects of `split` by `model` (a particle world model, eval mode).

    tol_px: match radius in pixels (default 3 at 32x32, scaled with the image side);
    min_pixels: an object counts in a frame when at least this many of its pixels are visible
    (default 3 at 32x32, scaled with the image area); max_episodes: 0 = all.
    """
    if not callable(getattr(model, "decode_selected", None)):
        raise DiscoveryUnavailable(f"{type(model).__name__} has no particles, so object discovery "
                                   "does not apply")
    info = split_info(data, split)
    entries = info["episodes"][:max_episodes or None]
    size = int(info["height"])
    tol = float(tol_px) if tol_px is not None else 3.0 * size / 32
    min_px = int(min_pixels) if min_pixels is not None else max(1, round(3 * (size / 32) ** 2))
    n_obj = n_match = n_frames = n_pairs = n_kept = 0
    active_total, inter, union = 0, 0.0, 0.0
    missed = dict.fromkeys(("taken", "off", "unrendered", "none"), 0)
    for entry in entries:
        ep = load_episode(Path(data) / entry["file"])
        gt = ground_truth(ep)  # [T, N, H, W]
        frames = torch.from_numpy(ep.frames[:, 0]).permute(0, 3, 1, 2).float().div(255).to(device)
        pos, active, fg, ids, every = particle_maps(model, frames)
        yy, xx = np.mgrid[0:size, 0:size]
        holder_before: dict[int, int] = {}
        for t in range(gt.shape[0]):
            area = gt[t].sum((1, 2))
            seen = np.flatnonzero(area >= min_px)
            cy = (gt[t] * yy).sum((1, 2)) / np.maximum(area, 1)
            cx = (gt[t] * xx).sum((1, 2)) / np.maximum(area, 1)
            centres = np.stack([cy, cx], -1)[seen]
            n_obj += len(centres)
            on = np.flatnonzero(active[t])
            # object (its index in the episode) -> the particle index that holds it
            pairs = match_pairs(centres, pos[t][on], tol)
            holder = {int(seen[i]): int(ids[t][on[j]]) for i, j in pairs}
            n_match += len(holder)
            matched = {i for i, _ in pairs}
            for i in (i for i in range(len(centres)) if i not in matched):
                missed[_why_missed(centres[i], pos[t], active[t], every[t], tol)] += 1
            both = holder.keys() & holder_before.keys()
            n_pairs += len(both)
            n_kept += sum(holder[o] == holder_before[o] for o in both)
            holder_before = holder
            active_total += int(active[t].sum())
            true_fg = gt[t].any(0)
            pred_fg = fg[t] > 0.5
            inter += float((true_fg & pred_fg).sum())
            union += float((true_fg | pred_fg).sum())
        n_frames += gt.shape[0]
    if n_frames == 0:
        raise DiscoveryUnavailable(f"{data}: split {split!r} has no frames")
    return Discovery(found=n_match / max(n_obj, 1), fg_iou=inter / max(union, 1.0),
                     kept=n_kept / n_pairs if n_pairs else None, kept_pairs=n_pairs,
                     objects=n_obj,
                     matched=n_match, active_per_frame=active_total / n_frames,
                     objects_per_frame=n_obj / n_frames, frames=n_frames, tol_px=tol,
                     missed={k: v / max(n_obj, 1) for k, v in missed.items()})


def _why_missed(centre: np.ndarray, rendered: np.ndarray, active: np.ndarray,
                every: np.ndarray, tol: float) -> str:
    """Why an object at `centre` [2] was not matched: the nearest kind of particle within `tol`
    among the rendered [L, 2] (active [L]) and all particles [M, 2] (`Discovery.missed`)."""
    near = np.linalg.norm(rendered - centre, axis=-1) <= tol
    if (near & active).any():
        return "taken"
    if near.any():
        return "off"
    return "unrendered" if (np.linalg.norm(every - centre, axis=-1) <= tol).any() else "none"
