"""A PHYRE-like 2D physics dataset made with pymunk (stands in for PHYRE ball-within-template).

Each episode is a square scene (256 x 256 world units, y up, gravity down, walls left, right and
below that are not drawn) holding 1-3 static black bars at random positions and angles, 1-3
dynamic balls (green, blue, purple or gray) and a red "action ball" placed at a sampled position
in the upper part of the scene (with probability ``p_aim`` above one of the balls, so that
something tends to happen). Everything starts at rest; the simulation is deterministic (same seed,
same frames). Frames are drawn on a white background with anti-aliased edges, at ``image_size``.

``states`` [T, N, 7] hold, for N = max_balls + 1 dynamic balls (the action ball first, absent
balls zero with present = 0): y, x (image coordinates in [-1, 1], y down), vy, vx (the same
units per frame), radius (same units), angle (radians) and present. The static bars are listed
in ``meta["bars"]`` as [y, x, half_length, half_thickness, angle] in the same units.

Note: the reference PHYRE loader inverts colours (1 - img) of the real PHYRE frames; these frames
are stored as seen (white background).
"""
from __future__ import annotations

import numpy as np

from lpwm.data.generators._sim import check_sizes, int_range, public_options, resolve, run
from lpwm.data.generators.common import disc_masks

NAME = "physics2d"
WORLD = 256.0
STATE_FIELDS = ["y", "x", "vy", "vx", "radius", "angle", "present"]
BALL_COLORS = {"green": (0.16, 0.69, 0.35), "blue": (0.22, 0.45, 0.85),
               "purple": (0.55, 0.30, 0.75), "gray": (0.55, 0.55, 0.55)}
ACTION_COLOR = (0.90, 0.20, 0.20)
BAR_COLOR = (0.05, 0.05, 0.05)
DEFAULTS = dict(
    n_bars=[1, 3],         # static bars per scene (int or inclusive range)
    n_balls=[1, 3],        # dynamic balls besides the action ball (int or inclusive range)
    fps=30.0,              # frames per simulated second
    substeps=4,            # physics steps per frame
    gravity=600.0,         # world units / s^2
    elasticity=0.4,
    friction=0.5,
    damping=0.9,           # fraction of velocity kept per simulated second
    p_aim=0.5,             # probability the action ball is dropped above one of the balls
)


def _require_pymunk():
    try:
        import pymunk
    except ImportError as e:
        raise ImportError(f"{NAME} needs pymunk: pip install 'lpwm[sim]' (or pymunk>=6.5)") from e
    return pymunk


# --------------------------------------------------------------------------------------------
# Scene sampling
# --------------------------------------------------------------------------------------------

def _bar_distance(p, bar) -> float:
    """Distance from point p (world) to a bar (cx, cy, half_len, half_thick, angle); <0 inside."""
    cx, cy, hl, ht, ang = bar
    c, s = np.cos(ang), np.sin(ang)
    dx, dy = p[0] - cx, p[1] - cy
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    qx, qy = abs(lx) - hl, abs(ly) - ht
    outside = np.hypot(max(qx, 0.0), max(qy, 0.0))
    return float(outside + min(max(qx, qy), 0.0))


def _free(p, r, bars, balls, margin=2.0) -> bool:
    """Whether a ball of radius r at p overlaps no bar, ball or wall."""
    if p[0] - r < margin or p[0] + r > WORLD - margin or p[1] - r < margin or p[1] + r > WORLD - margin:
        return False
    if any(_bar_distance(p, b) < r + margin for b in bars):
        return False
    return all(np.hypot(p[0] - q[0], p[1] - q[1]) >= r + qr + margin for q, qr in balls)


def sample_scene(rng: np.random.Generator, opts: dict) -> dict:
    """Bars, balls (position, radius, colour) and the action ball of one episode (world units)."""
    nb_lo, nb_hi = opts["n_bars_range"]
    nk_lo, nk_hi = opts["n_balls_range"]
    bars = []
    for _ in range(int(rng.integers(nb_lo, nb_hi + 1))):
        for _try in range(50):
            bar = (float(rng.uniform(40, 216)), float(rng.uniform(30, 190)), float(rng.uniform(25, 80)),
                   float(rng.uniform(3, 6)), float(rng.uniform(-0.6, 0.6)))
            if all(np.hypot(bar[0] - b[0], bar[1] - b[1]) > bar[2] + b[2] * 0.5 for b in bars):
                bars.append(bar)
                break
    balls = []
    names = list(BALL_COLORS)
    for _ in range(int(rng.integers(nk_lo, nk_hi + 1))):
        for _try in range(100):
            r = float(rng.uniform(8, 20))
            p = (float(rng.uniform(r, WORLD - r)), float(rng.uniform(r, 200)))
            if _free(p, r, bars, [(q, qr) for q, qr, _ in balls]):
                balls.append((p, r, names[int(rng.integers(len(names)))]))
                break
    placed = [(p, r) for p, r, _ in balls]
    action = None
    for _try in range(200):
        r = float(rng.uniform(6, 24))
        if balls and rng.random() < opts["p_aim"]:
            (tx, _), tr, _ = balls[int(rng.integers(len(balls)))]
            x = float(tx + rng.uniform(-tr, tr))
        else:
            x = float(rng.uniform(r, WORLD - r))
        p = (x, float(rng.uniform(150, WORLD - r)))
        if _free(p, r, bars, placed):
            action = (p, r)
            break
    if action is None:  # a crowded top: fall back to the highest free spot found on a grid
        for y in np.linspace(WORLD - 8, 100, 30):
            for x in np.linspace(8, WORLD - 8, 30):
                if _free((x, y), 6.0, bars, placed):
                    action = ((float(x), float(y)), 6.0)
                    break
            if action:
                break
    return {"bars": bars, "balls": balls, "action": action}


# --------------------------------------------------------------------------------------------
# Simulation and drawing
# --------------------------------------------------------------------------------------------

def _build_space(scene: dict, opts: dict):
    """A pymunk space with walls, static bars and dynamic balls; returns (space, bodies)."""
    pymunk = _require_pymunk()
    space = pymunk.Space()
    space.gravity = (0.0, -float(opts["gravity"]))
    space.damping = float(opts["damping"])
    walls = [((0, 0), (WORLD, 0)), ((0, 0), (0, WORLD * 2)), ((WORLD, 0), (WORLD, WORLD * 2))]
    for a, b in walls:
        seg = pymunk.Segment(space.static_body, a, b, 1.0)
        seg.elasticity, seg.friction = opts["elasticity"], opts["friction"]
        space.add(seg)
    for cx, cy, hl, ht, ang in scene["bars"]:
        body = pymunk.Body(body_type=pymunk.Body.STATIC)
        body.position, body.angle = (cx, cy), ang
        box = pymunk.Poly.create_box(body, (2 * hl, 2 * ht))
        box.elasticity, box.friction = opts["elasticity"], opts["friction"]
        space.add(body, box)
    bodies = []
    for p, r in [scene["action"]] + [(p, r) for p, r, _ in scene["balls"]]:
        mass = np.pi * r * r * 0.01
        body = pymunk.Body(mass, pymunk.moment_for_circle(mass, 0, r))
        body.position = p
        circ = pymunk.Circle(body, r)
        circ.elasticity, circ.friction = opts["elasticity"], opts["friction"]
        space.add(body, circ)
        bodies.append(body)
    return space, bodies


class _Canvas:
    """Anti-aliased drawing of bars and balls at `size` pixels (coverage from signed distances)."""

    def __init__(self, size: int):
        self.size = size
        self.scale = size / WORLD
        c = (np.arange(size) + 0.5) / self.scale  # pixel centres in world units
        self.cx = c
        self.cy = WORLD - c  # image rows go down, world y goes up

    def _blend(self, img, y0, y1, x0, x1, cover, color):
        cover = np.clip(cover, 0.0, 1.0)[..., None]
        img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * (1.0 - cover) + cover * np.asarray(color)

    def _box(self, cx, cy, extent):
        s = self.scale
        x0 = max(int((cx - extent) * s) - 1, 0)
        x1 = min(int((cx + extent) * s) + 2, self.size)
        y0 = max(int((WORLD - cy - extent) * s) - 1, 0)
        y1 = min(int((WORLD - cy + extent) * s) + 2, self.size)
        return y0, y1, x0, x1

    def ball(self, img, cx, cy, r, color):
        y0, y1, x0, x1 = self._box(cx, cy, r)
        if y0 >= y1 or x0 >= x1:
            return
        d = np.hypot(self.cx[None, x0:x1] - cx, self.cy[y0:y1, None] - cy) - r
        self._blend(img, y0, y1, x0, x1, 0.5 - d * self.scale, color)

    def bar(self, img, cx, cy, hl, ht, ang, color):
        y0, y1, x0, x1 = self._box(cx, cy, hl + ht)
        if y0 >= y1 or x0 >= x1:
            return
        dx = self.cx[None, x0:x1] - cx
        dy = self.cy[y0:y1, None] - cy
        c, s = np.cos(ang), np.sin(ang)
        qx = np.abs(c * dx + s * dy) - hl
        qy = np.abs(-s * dx + c * dy) - ht
        d = np.hypot(np.maximum(qx, 0), np.maximum(qy, 0)) + np.minimum(np.maximum(qx, qy), 0)
        self._blend(img, y0, y1, x0, x1, 0.5 - d * self.scale, color)


def simulate(scene: dict, frames: int, image_size: int, opts: dict):
    """Roll a scene out: frames uint8 [T, 1, H, W, 3] and states float32 [T, N, 7]."""
    space, bodies = _build_space(scene, opts)
    canvas = _Canvas(image_size)
    background = np.ones((image_size, image_size, 3), dtype=np.float32)
    for bar in scene["bars"]:
        canvas.bar(background, *bar, BAR_COLOR)
    colors = [ACTION_COLOR] + [BALL_COLORS[c] for _, _, c in scene["balls"]]
    radii = [scene["action"][1]] + [r for _, r, _ in scene["balls"]]
    n_slots = opts["n_balls_range"][1] + 1
    out = np.zeros((frames, 1, image_size, image_size, 3), dtype=np.uint8)
    states = np.zeros((frames, n_slots, len(STATE_FIELDS)), dtype=np.float32)
    dt = 1.0 / (float(opts["fps"]) * int(opts["substeps"]))
    to_img = 2.0 / WORLD
    for t in range(frames):
        if t > 0:
            for _ in range(int(opts["substeps"])):
                space.step(dt)
        img = background.copy()
        for k, (body, r, col) in enumerate(zip(bodies, radii, colors, strict=True)):
            x, y = body.position
            vx, vy = body.velocity
            canvas.ball(img, x, y, r, col)
            states[t, k] = (1.0 - y * to_img, x * to_img - 1.0, -vy * to_img / opts["fps"],
                            vx * to_img / opts["fps"], r * to_img, body.angle, 1.0)
        out[t, 0] = np.round(img * 255.0).astype(np.uint8)
    return out, states


def _scene_meta(scene: dict) -> dict:
    to_img = 2.0 / WORLD
    bars = [[1.0 - cy * to_img, cx * to_img - 1.0, hl * to_img, ht * to_img, ang]
            for cx, cy, hl, ht, ang in scene["bars"]]
    (ax, ay), ar = scene["action"]
    return {"bars": bars, "action_ball": [1.0 - ay * to_img, ax * to_img - 1.0, ar * to_img],
            "ball_colors": ["red"] + [c for _, _, c in scene["balls"]]}


def make_episode(seed: int, frames: int, image_size: int, opts: dict):
    """One episode (an `Episode`) from its seed."""
    from lpwm.data.format import Episode

    rng = np.random.default_rng(seed)
    scene = sample_scene(rng, opts)
    video, states = simulate(scene, frames, image_size, opts)
    meta = {"state_fields": STATE_FIELDS, "fps": float(opts["fps"]), **_scene_meta(scene)}
    return Episode(frames=video, states=states, meta=meta)


def object_masks(states: np.ndarray, meta: dict, image_size: int) -> np.ndarray:
    """bool [T, N, S, S]: the pixels of each dynamic ball (the action ball first; absent balls
    empty), drawn in order, from ``states`` [T, N, 7]. The static bars are background."""
    return disc_masks(states, image_size, y=0, x=1, radius=4, present=6)


def resolve_options(options: dict) -> dict:
    """The generator options with defaults filled in and ranges checked."""
    opts = resolve(NAME, options, DEFAULTS)
    opts["n_bars_range"] = int_range(NAME, "n_bars", opts["n_bars"], 0, 6)
    opts["n_balls_range"] = int_range(NAME, "n_balls", opts["n_balls"], 0, 8)
    for key in ("fps", "gravity", "substeps"):
        if not float(opts[key]) > 0:
            raise ValueError(f"{NAME}: option {key!r} must be > 0, got {opts[key]!r}")
    for key in ("damping", "p_aim"):
        if not 0.0 <= float(opts[key]) <= 1.0:
            raise ValueError(f"{NAME}: option {key!r} must be in [0, 1], got {opts[key]!r}")
    return opts


def generate(out_dir, episodes, frames, image_size=64, seed=0, split_fracs=(0.8, 0.1, 0.1),
             overwrite=False, **options):
    """Write a physics2d dataset to `out_dir` (train/val/test); returns a summary dict.

    Options (defaults in `DEFAULTS`): n_bars, n_balls (int or (min, max)), fps, substeps,
    gravity, elasticity, friction, damping, p_aim.
    """
    check_sizes(NAME, frames, image_size)
    opts = resolve_options(options)
    _require_pymunk()
    meta = {"frames": int(frames), "image_size": int(image_size), "options": public_options(opts, DEFAULTS),
            "state_fields": STATE_FIELDS}
    return run(NAME, out_dir, episodes, seed, split_fracs, overwrite,
               lambda s: make_episode(s, int(frames), int(image_size), opts), meta=meta)
