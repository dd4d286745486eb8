"""Bouncing balls and shapes in numpy: the sanity datasets ("balls", "balls-stochastic",
"balls-action").

Objects move at constant velocity, bounce off the walls and, in mode "interaction", collide
elastically (masses proportional to area, tested as discs). In mode "occlusion" they pass through
each other and the later-drawn object covers the earlier one (draw order = depth, object 0 at the
back). The stochastic variant adds random kicks: each object, each frame, with probability
`kick_prob`, gets a Gaussian velocity change of std `kick_std` (in image sizes per frame); speeds
are capped at `max_speed`.

The controlled variant (``controlled=True``, the "balls-action" preset) makes object 0 an agent
driven by a 2-d action a_t in [-1, 1]^2 (``actions`` float32 [T, 2]; a_t acts on the transition
t -> t+1): its velocity during that transition is ``a_t * agent_speed`` (image sizes per frame,
(y, x) order), it stops at the walls instead of bouncing, and it is infinitely heavy, so the
other objects bounce off it while it keeps its commanded velocity (in mode "occlusion" all pass
through each other). The actions are piecewise
constant: a_0 is uniform in [-1, 1]^2 and each later action is, with probability
`action_change_prob`, a fresh uniform draw, else a copy of the previous one. The other objects
get no kicks (``stochastic`` must stay False), so the actions are the only randomness after the
first frame. ``goal`` holds the last frame (uint8 [1, S, S, 3]).

Rendering is anti-aliased (exact box-filter coverage for squares, a 1-pixel ramp on the distance
for discs and diamonds) and touches only the pixels inside each object's box; all frames of one
object are composited in one vectorised step.

Ground truth: ``states`` float32 [T, N, 5] = (y, x, vy, vx, radius), positions in [-1, 1] (the
image spans -1..1), velocities per frame and radius in the same units; ``meta`` carries the
colours, shapes and options.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from lpwm.data.format import Episode, write_dataset
from lpwm.data.generators.common import (
    check_options,
    episode_rngs,
    split_counts,
    visible_masks,
    write_generated,
)

DEFAULTS = {
    "n_balls": 3,          # objects per episode (the same in every episode)
    "radius_min": 0.07,    # radius range, in image sizes
    "radius_max": 0.12,
    "speed": 0.04,         # initial speed, uniform in [speed/2, speed], image sizes per frame
    "shapes": "circle",    # "circle", "square", "diamond" or "mixed" (cycled per object)
    "mode": "interaction",  # "interaction" (elastic collisions) or "occlusion" (pass through)
    "stochastic": False,   # random kicks (the balls-stochastic preset)
    "kick_prob": 0.05,
    "kick_std": 0.02,
    "max_speed": 0.08,
    "background": 0.0,     # grey level in [0, 1]
    "substeps": 2,         # physics steps per frame
    "controlled": False,   # object 0 follows actions (the balls-action preset; module docstring)
    "agent_speed": 0.06,   # controlled: agent velocity = action * agent_speed (image sizes/frame)
    "action_change_prob": 0.25,  # controlled: chance per frame of a new uniform action
}
SHAPES = ("circle", "square", "diamond")
PALETTE = np.array([[230, 60, 60], [60, 200, 80], [70, 110, 240], [240, 200, 50],
                    [200, 80, 220], [60, 210, 220], [250, 140, 40], [235, 235, 235]], np.float32) / 255.0
STATE_FIELDS = ["y", "x", "vy", "vx", "radius"]
_CHUNK = 256  # frames rendered at once (bounds memory for long episodes)
_AGENT_MASS = 1e12  # the controlled object's mass: others bounce off it, it keeps its course


def sample_actions(rng: np.random.Generator, frames: int, change_prob: float) -> np.ndarray:
    """Piecewise-constant actions float32 [frames, 2] in [-1, 1]: a_0 uniform, then each frame
    a new uniform action with probability `change_prob`, else the previous one."""
    acts = rng.uniform(-1.0, 1.0, (frames, 2))
    keep = rng.random(frames) >= change_prob
    keep[0] = False
    for t in np.nonzero(keep)[0]:
        acts[t] = acts[t - 1]
    return acts.astype(np.float32)


def _check_controlled(o: dict) -> None:
    """ValueError naming the option when the controlled-agent options do not fit together."""
    if not o["controlled"]:
        return
    if o["stochastic"]:
        raise ValueError("balls: option controlled=True needs stochastic=False (the actions must "
                         "be the only randomness; balls-action is not combined with kicks)")
    if not o["agent_speed"] > 0:
        raise ValueError(f"balls: option agent_speed={o['agent_speed']!r} must be > 0")
    if not 0.0 <= o["action_change_prob"] <= 1.0:
        raise ValueError(f"balls: option action_change_prob={o['action_change_prob']!r} must be "
                         "in [0, 1]")


def _place(rng: np.random.Generator, size: int, radii: np.ndarray, separate: bool) -> np.ndarray:
    pos = np.zeros((len(radii), 2))
    for i, r in enumerate(radii):
        for _ in range(2000):
            p = rng.uniform(r, size - r, 2)
            if not separate or all(np.hypot(*(p - pos[j])) > r + radii[j] + 1.0 for j in range(i)):
                pos[i] = p
                break
        else:
            raise ValueError(f"balls: cannot place {len(radii)} objects of radius up to {radii.max():.1f} px "
                             f"apart in a {size} px image; lower n_balls or radius_max")
    return pos


def _collide(pos: np.ndarray, vel: np.ndarray, radii: np.ndarray, mass: np.ndarray,
             upper: np.ndarray, rng: np.random.Generator) -> None:
    """Elastic collisions of discs, in place; overlapping pairs are also pushed apart.
    upper: bool [N, N], True above the diagonal (each pair once)."""
    diff = pos[:, None] - pos[None, :]
    dist = np.sqrt((diff ** 2).sum(-1))
    hit = (dist < radii[:, None] + radii[None, :]) & upper
    for i, j in zip(*np.nonzero(hit), strict=True):
        d = dist[i, j]
        n = diff[i, j] / d if d > 1e-9 else rng.normal(size=2)
        n = n / np.linalg.norm(n)
        mi, mj = mass[i], mass[j]
        overlap = radii[i] + radii[j] - d
        pos[i] += n * overlap * mj / (mi + mj)
        pos[j] -= n * overlap * mi / (mi + mj)
        rel = float(np.dot(vel[i] - vel[j], n))
        if rel < 0:
            vel[i] -= 2 * mj / (mi + mj) * rel * n
            vel[j] += 2 * mi / (mi + mj) * rel * n


def simulate(rng: np.random.Generator, frames: int, size: int, o: dict,
             actions: Optional[np.ndarray] = None):
    """Trajectories in pixels: pos [T, N, 2] (y, x), vel [T, N, 2] (per frame), radii [N].

    With ``actions`` [T, 2] in [-1, 1] (controlled mode), object 0's velocity during the
    transition t -> t+1 is ``actions[t] * agent_speed * size`` (and is what vel[t] records); it
    is clipped at the walls and does not yield in collisions.
    """
    n = int(o["n_balls"])
    if n < 1:
        raise ValueError(f"balls: n_balls must be >= 1, got {n}")
    if not 0 < o["radius_min"] <= o["radius_max"] < 0.5:
        raise ValueError(f"balls: need 0 < radius_min <= radius_max < 0.5, got {o['radius_min']}, {o['radius_max']}")
    interact = o["mode"] == "interaction"
    radii = rng.uniform(o["radius_min"], o["radius_max"], n) * size
    mass = radii ** 2
    if actions is not None:
        if actions.shape != (frames, 2):
            raise ValueError(f"balls: actions must be [{frames}, 2], got {list(actions.shape)}")
        mass[0] = _AGENT_MASS
        agent_vel = actions.astype(np.float64) * (o["agent_speed"] * size)
    pos = _place(rng, size, radii, separate=interact)
    angle = rng.uniform(0, 2 * np.pi, n)
    speed = rng.uniform(0.5, 1.0, n) * o["speed"] * size
    vel = np.stack([np.sin(angle), np.cos(angle)], -1) * speed[:, None]
    vmax = o["max_speed"] * size
    sub = max(int(o["substeps"]), 1)
    lo, hi = radii[:, None], size - radii[:, None]
    upper = np.triu(np.ones((n, n), bool), 1)
    P, Vs = np.zeros((frames, n, 2)), np.zeros((frames, n, 2))
    for t in range(frames):
        if actions is not None:
            vel[0] = agent_vel[t]
        P[t], Vs[t] = pos, vel
        if o["stochastic"]:
            kick = rng.random(n) < o["kick_prob"]
            vel[kick] += rng.normal(0.0, o["kick_std"] * size, (int(kick.sum()), 2))
            sp = np.linalg.norm(vel, axis=1, keepdims=True)
            vel = np.where(sp > vmax, vel * vmax / np.maximum(sp, 1e-9), vel)
        for _ in range(sub):
            pos += vel / sub
            agent = pos[0].copy()
            below, above = pos < lo, pos > hi
            pos = np.where(below, 2 * lo - pos, np.where(above, 2 * hi - pos, pos))
            vel = np.where(below, np.abs(vel), np.where(above, -np.abs(vel), vel))
            if actions is not None:  # the agent stops at a wall and keeps its command
                pos[0], vel[0] = np.clip(agent, lo[0], hi[0]), agent_vel[t]
            if interact and n > 1:
                _collide(pos, vel, radii, mass, upper, rng)
            pos = np.clip(pos, lo, hi)
    return P, Vs, radii


def _coverage(shape: str, dy: np.ndarray, dx: np.ndarray, r: float) -> np.ndarray:
    """Anti-aliased coverage [T, B, B] from pixel-centre offsets dy [T, B], dx [T, B]."""
    if shape == "square":  # same area as the disc; separable box-filter coverage
        h = r * np.sqrt(np.pi) / 2
        return np.clip(h - np.abs(dy) + 0.5, 0, 1)[:, :, None] * np.clip(h - np.abs(dx) + 0.5, 0, 1)[:, None, :]
    if shape == "diamond":
        R = r * np.sqrt(np.pi / 2)
        d = (np.abs(dy)[:, :, None] + np.abs(dx)[:, None, :] - R) / np.sqrt(2)
        return np.clip(0.5 - d, 0, 1)
    dist = np.sqrt(dy[:, :, None] ** 2 + dx[:, None, :] ** 2)
    return np.clip(r - dist + 0.5, 0, 1)


def render(pos: np.ndarray, radii: np.ndarray, colors: np.ndarray, shapes: list, size: int,
           background: float = 0.0) -> np.ndarray:
    """uint8 [T, size, size, 3] from pos [T, N, 2] (pixels), radii [N], colors [N, 3] in [0, 1].

    Objects are composited in index order (later ones in front), each only inside its box: the
    coverage of all frames of an object is computed at once, then blended box by box.
    """
    T = pos.shape[0]
    out = np.empty((T, size, size, 3), np.uint8)
    out[:] = np.uint8(round(float(np.clip(background, 0, 1)) * 255))
    colors = colors.astype(np.float32) * 255.0
    for c0 in range(0, T, _CHUNK):
        p = pos[c0:c0 + _CHUNK]
        for i, r in enumerate(radii):
            ext = int(np.ceil(r * 1.3)) + 1
            k = np.arange(2 * ext + 1)
            origin = np.floor(p[:, i]).astype(np.int64) - ext  # [t, 2] top-left pixel of each box
            dy = origin[:, :1] + k + 0.5 - p[:, i, :1]
            dx = origin[:, 1:] + k + 0.5 - p[:, i, 1:]
            a = _coverage(shapes[i], dy, dx, float(r)).astype(np.float32)[..., None]  # [t, B, B, 1]
            lo = np.maximum(origin, 0)
            hi = np.minimum(origin + len(k), size)
            for j in range(len(p)):
                (y0, x0), (y1, x1), (oy, ox) = lo[j], hi[j], origin[j]
                box = out[c0 + j, y0:y1, x0:x1]
                f = box.astype(np.float32)
                f += (colors[i] - f) * a[j, y0 - oy:y1 - oy, x0 - ox:x1 - ox]
                f += 0.5
                box[...] = f
    return out


def object_masks(states: np.ndarray, meta: dict, image_size: int) -> np.ndarray:
    """bool [T, N, S, S]: the pixels where object n is visible (more than half covered, not
    hidden by a later object), from an episode's ``states`` [T, N, 5] and ``meta`` (shapes)."""
    pos = (states[..., :2] + 1.0) * (image_size / 2.0)
    radii = states[0, :, 4] * (image_size / 2.0)
    white = np.ones((1, 3), np.float32)
    cover = np.stack([render(pos[:, i:i + 1], radii[i:i + 1], white, [shape], image_size)[..., 0] > 127
                      for i, shape in enumerate(meta["shapes"])], 1)
    return visible_masks(cover)


def _shapes(o: dict, n: int, rng: np.random.Generator) -> list:
    s = o["shapes"]
    if s == "mixed":
        return [SHAPES[(i + int(rng.integers(3))) % 3] for i in range(n)]
    if s not in SHAPES:
        raise ValueError(f"balls: option shapes={s!r}: use one of {SHAPES + ('mixed',)}")
    return [s] * n


def _name(o: dict) -> str:
    """The registry name of the variant chosen by options `o`."""
    return "balls-action" if o["controlled"] else "balls-stochastic" if o["stochastic"] else "balls"


def make_episode(rng: np.random.Generator, frames: int, image_size: int = 64, **options) -> Episode:
    """One episode: frames uint8 [frames, 1, S, S, 3], states float32 [frames, N, 5]; with
    ``controlled=True`` also actions float32 [frames, 2] in [-1, 1] and goal uint8 [1, S, S, 3]
    (the last frame)."""
    o = check_options(options, DEFAULTS, "balls")
    _check_controlled(o)
    if o["mode"] not in ("interaction", "occlusion"):
        raise ValueError(f"balls: option mode={o['mode']!r}: use 'interaction' or 'occlusion'")
    if frames < 1 or image_size < 8:
        raise ValueError(f"balls: need frames >= 1 and image_size >= 8, got {frames}, {image_size}")
    n = int(o["n_balls"])
    pick = rng.permutation(len(PALETTE))[:n] if n <= len(PALETTE) else rng.integers(0, len(PALETTE), n)
    colors = PALETTE[pick]
    shapes = _shapes(o, n, rng)
    actions = sample_actions(rng, frames, float(o["action_change_prob"])) if o["controlled"] else None
    pos, vel, radii = simulate(rng, frames, image_size, o, actions)
    imgs = render(pos, radii, colors, shapes, image_size, float(o["background"]))
    scale = 2.0 / image_size
    states = np.concatenate([pos * scale - 1.0, vel * scale,
                             np.broadcast_to(radii[None, :, None] * scale, (frames, n, 1))], -1)
    meta = {"generator": _name(o), "options": o, "state_fields": STATE_FIELDS,
            "colors": colors.round(4).tolist(), "shapes": shapes, "image_size": image_size}
    if actions is None:
        return Episode(frames=imgs[:, None], states=states.astype(np.float32), meta=meta)
    meta["agent"] = 0
    return Episode(frames=imgs[:, None], actions=actions, goal=imgs[-1][None].copy(),
                   states=states.astype(np.float32), meta=meta)


def generate(out_dir, episodes: int, frames: int, image_size: int = 64, seed: int = 0,
             split_fracs=(0.8, 0.1, 0.1), overwrite: bool = False, progress: bool = True, **options) -> dict:
    """Write a balls dataset to out_dir (train/val/test by split_fracs); returns a report with
    splits, frames, seconds and frames_per_s. Options: see DEFAULTS."""
    o = check_options(options, DEFAULTS, "balls")  # fail before anything is written
    _check_controlled(o)
    name = _name(o)
    meta = {"generator": name, "seed": seed, "image_size": image_size, "frames": frames, "options": o}
    return write_generated(out_dir, lambda i, rng: make_episode(rng, frames, image_size, **o), episodes,
                           seed, split_fracs, overwrite, desc=name, meta=meta, progress=progress)


def tiny_episodes(n: int = 4, frames: int = 12, image_size: int = 32, seed: int = 0, **options) -> list:
    """n small episodes in memory (for tests): frames [frames, 1, image_size, image_size, 3]."""
    return [make_episode(rng, frames, image_size, **options) for rng in episode_rngs(seed, n)]


def tiny_dataset(out_dir, episodes: int = 6, frames: int = 12, image_size: int = 32, seed: int = 0,
                 overwrite: bool = False, split_fracs=(0.8, 0.1, 0.1), **options) -> Path:
    """Write a small balls dataset without a progress bar (for tests); returns out_dir."""
    eps = tiny_episodes(episodes, frames, image_size, seed, **options)
    splits, i = {}, 0
    for split, count in split_counts(episodes, split_fracs).items():
        splits[split], i = eps[i:i + count], i + count
    return write_dataset(out_dir, splits, overwrite=overwrite, meta={"generator": "balls", "seed": seed})


def preview(ep: Episode, path: Optional[str] = None) -> np.ndarray:
    """A contact sheet uint8 [H, T*W, 3] of one episode's first view (saved as PNG if path)."""
    sheet = np.concatenate(list(ep.frames[:, 0]), axis=1)
    if path:
        from PIL import Image
        Image.fromarray(sheet).save(path)
    return sheet
