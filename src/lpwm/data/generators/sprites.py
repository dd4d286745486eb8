"""Sprites over a textured background: the "sprites" dataset, a test of object discovery.

Each episode draws 3-5 sprites (discs, squares, triangles and diamonds; a distinct colour each,
several sizes) that drift, turn and get random kicks over a static, textured and non-uniform
background. The sprites bounce off the walls and pass over each other (sprite 0 at the back).
The background of each episode is a random smooth field (a muted base colour, a brightness
pattern of low-frequency waves and a weaker tint pattern) with a fine fixed grain, so neither a
constant colour nor a blur explains it; some sprites pass over areas of similar colour.

Rendering is anti-aliased (coverage from the signed distance of each pixel centre to the shape,
over a 1-pixel ramp) and vectorised over all frames of one sprite.

Ground truth: ``states`` float32 [T, N, 7] = (y, x, vy, vx, radius, angle, present), positions
in [-1, 1] (the image spans -1..1, y down), velocities per frame and the radius (of the
circumscribing disc) in the same units, the angle in radians, present = 1. `object_masks`
turns the states and ``meta`` back into each sprite's visible pixels, for discovery metrics.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from lpwm.data.format import Episode
from lpwm.data.generators.common import check_options, visible_masks, write_generated

NAME = "sprites"
SHAPES = ("disc", "square", "triangle", "diamond")
STATE_FIELDS = ["y", "x", "vy", "vx", "radius", "angle", "present"]
PALETTE = np.array([[235, 50, 50], [40, 190, 70], [50, 90, 245], [250, 210, 40],
                    [210, 60, 230], [30, 215, 225], [255, 140, 20], [250, 250, 250],
                    [130, 60, 20], [20, 20, 20]], np.float32) / 255.0
DEFAULTS = {
    "n_sprites": [3, 5],     # sprites per episode (inclusive range, or one number)
    "radius_min": 0.08,      # circumscribed radius range, in image sizes
    "radius_max": 0.15,
    "speed": 0.035,          # initial speed, uniform in [speed/2, speed], image sizes per frame
    "max_speed": 0.07,
    "kick_prob": 0.1,        # chance per sprite and frame of a random velocity change
    "kick_std": 0.02,
    "spin": 0.15,            # angular velocity std, radians per frame
    "spin_change_prob": 0.1,  # chance per sprite and frame of a new angular velocity
    "texture": 0.12,         # amplitude of the background's waves (0 = a plain colour)
    "grain": 0.02,           # amplitude of the background's fine fixed noise
}


def _options(options: dict) -> dict:
    o = check_options(options, DEFAULTS, NAME)
    n = o["n_sprites"]
    if isinstance(n, str):
        try:
            n = [int(v) for v in n.split(",")]
        except ValueError:
            raise ValueError(f"{NAME}: option n_sprites={n!r}: expected an int or min,max") from None
    pair = (n, n) if np.isscalar(n) else tuple(n)
    if len(pair) != 2 or not 1 <= int(pair[0]) <= int(pair[1]) <= len(PALETTE):
        raise ValueError(f"{NAME}: option n_sprites={o['n_sprites']!r}: expected an int or a "
                         f"[min, max] pair with 1 <= min <= max <= {len(PALETTE)}")
    o["n_sprites"] = [int(pair[0]), int(pair[1])]
    if not 0 < o["radius_min"] <= o["radius_max"] < 0.5:
        raise ValueError(f"{NAME}: need 0 < radius_min <= radius_max < 0.5, got "
                         f"{o['radius_min']}, {o['radius_max']}")
    for key in ("speed", "max_speed", "kick_std", "spin", "texture", "grain"):
        if o[key] < 0:
            raise ValueError(f"{NAME}: option {key}={o[key]!r} must be >= 0")
    for key in ("kick_prob", "spin_change_prob"):
        if not 0 <= o[key] <= 1:
            raise ValueError(f"{NAME}: option {key}={o[key]!r} must be in [0, 1]")
    return o


def background(rng: np.random.Generator, size: int, texture: float, grain: float) -> np.ndarray:
    """float32 [size, size, 3] in [0, 1]: a muted base colour, a brightness pattern of 3 random
    waves (1-3 cycles per image, amplitude up to `texture`), a weaker tint pattern of one wave
    per channel, and fixed pixel noise (`grain`)."""
    yy, xx = np.meshgrid(np.arange(size) / size, np.arange(size) / size, indexing="ij")

    def wave(amp: float) -> np.ndarray:
        f = rng.uniform(1.0, 3.0)
        th, ph = rng.uniform(0, 2 * np.pi, 2)
        return amp * rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * f * (np.cos(th) * yy + np.sin(th) * xx) + ph)

    base = rng.uniform(0.25, 0.7, 3)
    light = sum(wave(texture) for _ in range(3))
    tint = np.stack([wave(texture * 0.4) for _ in range(3)], -1)
    img = base + light[..., None] + tint + grain * rng.uniform(-1, 1, (size, size, 1))
    return np.clip(img, 0, 1).astype(np.float32)


def simulate(rng: np.random.Generator, frames: int, n: int, o: dict):
    """Trajectories in image units: pos [T, N, 2] (y, x in [0, 1]), vel [T, N, 2], radii [N],
    angles [T, N]. Random kicks and spin changes; walls reflect."""
    radii = rng.uniform(o["radius_min"], o["radius_max"], n)
    pos = rng.uniform(radii[:, None], 1 - radii[:, None], (n, 2))
    ang = rng.uniform(0, 2 * np.pi, n)
    speed = rng.uniform(0.5, 1.0, n) * o["speed"]
    vel = np.stack([np.sin(ang), np.cos(ang)], -1) * speed[:, None]
    theta = rng.uniform(0, 2 * np.pi, n)
    omega = rng.normal(0, o["spin"], n)
    lo, hi = radii[:, None] * 0.7, 1 - radii[:, None] * 0.7
    P, V, A = np.zeros((frames, n, 2)), np.zeros((frames, n, 2)), np.zeros((frames, n))
    for t in range(frames):
        P[t], V[t], A[t] = pos, vel, theta
        kick = rng.random(n) < o["kick_prob"]
        vel[kick] += rng.normal(0, o["kick_std"], (int(kick.sum()), 2))
        sp = np.linalg.norm(vel, axis=1, keepdims=True)
        vel = np.where(sp > o["max_speed"], vel * o["max_speed"] / np.maximum(sp, 1e-9), vel)
        turn = rng.random(n) < o["spin_change_prob"]
        omega[turn] = rng.normal(0, o["spin"], int(turn.sum()))
        pos = pos + vel
        below, above = pos < lo, pos > hi
        pos = np.where(below, 2 * lo - pos, np.where(above, 2 * hi - pos, pos))
        vel = np.where(below, np.abs(vel), np.where(above, -np.abs(vel), vel))
        pos = np.clip(pos, lo, hi)
        theta = theta + omega
    return P, V, radii, A


def _polygon_sd(py: np.ndarray, px: np.ndarray, k: int, r: np.ndarray, th: np.ndarray) -> np.ndarray:
    """Signed distance (pixels, < 0 inside) of points (py, px) [T, H, W] relative to the sprite
    centre to a regular k-gon of circumradius r [T, 1, 1] turned by th [T, 1, 1]."""
    apothem = r * np.cos(np.pi / k)
    sd = np.full(py.shape, -np.inf)
    for j in range(k):
        a = th + (2 * j + 1) * np.pi / k  # the outward normal of edge j
        sd = np.maximum(sd, py * np.sin(a) + px * np.cos(a) - apothem)
    return sd


def coverage(shape: str, pos: np.ndarray, radius: float, angle: np.ndarray, size: int) -> np.ndarray:
    """Anti-aliased coverage float32 [T, size, size] in [0, 1] of one sprite: pos [T, 2] (image
    units), circumradius `radius` (image units), angle [T] (radians)."""
    c = (np.arange(size) + 0.5)[None]
    py = c[:, :, None] - pos[:, 0, None, None] * size  # [T, H, 1]
    px = c[:, None, :] - pos[:, 1, None, None] * size  # [T, 1, W]
    py, px = np.broadcast_arrays(py, px)
    r = np.full((len(pos), 1, 1), radius * size)
    th = angle[:, None, None]
    if shape == "disc":
        sd = np.sqrt(py ** 2 + px ** 2) - r * 0.85
    elif shape == "square":
        sd = _polygon_sd(py, px, 4, r, th)
    elif shape == "diamond":
        sd = _polygon_sd(py, px, 4, r, th + np.pi / 4)
    elif shape == "triangle":
        sd = _polygon_sd(py, px, 3, r, th)
    else:
        raise ValueError(f"{NAME}: unknown shape {shape!r}; shapes are {SHAPES}")
    return np.clip(0.5 - sd, 0, 1).astype(np.float32)


def render(pos: np.ndarray, radii: np.ndarray, angles: np.ndarray, colors: np.ndarray,
           shapes: list, bg: np.ndarray) -> np.ndarray:
    """uint8 [T, S, S, 3]: sprites composited in index order (later in front) over bg [S, S, 3]."""
    T, size = len(pos), bg.shape[0]
    img = np.broadcast_to(bg, (T, size, size, 3)).copy()
    for i in range(len(radii)):
        a = coverage(shapes[i], pos[:, i], float(radii[i]), angles[:, i], size)[..., None]
        img += (colors[i] - img) * a
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def object_masks(states: np.ndarray, meta: dict, image_size: int) -> np.ndarray:
    """bool [T, N, S, S]: the pixels where sprite n is visible (coverage > 0.5 and not covered
    by a later sprite), from an episode's ``states`` [T, N, 7] and ``meta`` (shapes)."""
    pos = (states[..., :2] + 1.0) / 2.0
    radii = states[0, :, 4] / 2.0
    cov = np.stack([coverage(s, pos[:, i], float(radii[i]), states[:, i, 5], image_size) > 0.5
                    for i, s in enumerate(meta["shapes"])], 1)
    return visible_masks(cov)


def make_episode(rng: np.random.Generator, frames: int, image_size: int = 64, **options) -> Episode:
    """One episode: frames uint8 [frames, 1, S, S, 3], states float32 [frames, N, 7]."""
    o = _options(options)
    if frames < 1 or image_size < 8:
        raise ValueError(f"{NAME}: need frames >= 1 and image_size >= 8, got {frames}, {image_size}")
    n = int(rng.integers(o["n_sprites"][0], o["n_sprites"][1] + 1))
    colors = PALETTE[rng.permutation(len(PALETTE))[:n]]
    shapes = [SHAPES[int(k)] for k in rng.integers(0, len(SHAPES), n)]
    bg = background(rng, image_size, float(o["texture"]), float(o["grain"]))
    pos, vel, radii, angles = simulate(rng, frames, n, o)
    imgs = render(pos, radii, angles, colors, shapes, bg)
    states = np.concatenate([pos * 2 - 1, vel * 2, np.broadcast_to(radii[None, :, None] * 2, (frames, n, 1)),
                             angles[..., None], np.ones((frames, n, 1))], -1)
    meta = {"generator": NAME, "options": o, "state_fields": STATE_FIELDS, "shapes": shapes,
            "colors": colors.round(4).tolist(), "image_size": image_size}
    return Episode(frames=imgs[:, None], states=_pad_states(states, o["n_sprites"][1]), meta=meta)


def _pad_states(states: np.ndarray, n_max: int) -> np.ndarray:
    """Absent sprites are rows of zeros (present = 0), so every episode has n_max rows."""
    T, n, S = states.shape
    out = np.zeros((T, n_max, S), np.float32)
    out[:, :n] = states
    return out


def generate(out_dir, episodes: int, frames: int, image_size: int = 64, seed: int = 0,
             split_fracs=(0.8, 0.1, 0.1), overwrite: bool = False, progress: bool = True,
             **options) -> dict:
    """Write a sprites dataset to out_dir (train/val/test by split_fracs); returns a report.
    Options: see DEFAULTS."""
    o = _options(options)
    meta = {"generator": NAME, "seed": seed, "image_size": image_size, "frames": frames, "options": o}
    return write_generated(out_dir, lambda i, rng: make_episode(rng, frames, image_size, **o), episodes,
                           seed, split_fracs, overwrite, desc=NAME, meta=meta, progress=progress)


def preview(ep: Episode, path: Optional[str] = None) -> np.ndarray:
    """A contact sheet uint8 [H, T*W, 3] of one episode (saved as PNG if path)."""
    sheet = np.concatenate(list(ep.frames[:, 0]), axis=1)
    if path:
        from PIL import Image
        Image.fromarray(sheet).save(path)
    return sheet
