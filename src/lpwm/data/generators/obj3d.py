"""An OBJ3D-like dataset made with MuJoCo: a ball launched into a cluster of objects on a floor.

Each episode places 3-5 objects (spheres, cubes and cylinders in CLEVR colours, rubber or metal
looking) near the centre of a gray floor and rolls a sphere from the edge of the view towards a
point of the cluster; the collisions that follow are deterministic (same seed, same frames).
One camera (``views=1``) looks from the front and above, as in OBJ3D; ``views=2`` adds a second
camera from the side. Rendering uses no shadows and no multisampling.

``states`` [T, N, 13] hold, for N = max objects + 1 bodies (the launched ball first, absent
objects zero with present = 0): x, y, z (metres, world frame, z up), the orientation quaternion
qw, qx, qy, qz, the linear velocity vx, vy, vz (m/s), size (sphere/cylinder radius or cube
half-side), shape (0 sphere, 1 cube, 2 cylinder) and present.
"""
from __future__ import annotations

import numpy as np

from lpwm.data.generators._sim import (
    check_sizes,
    float_range,
    int_range,
    public_options,
    resolve,
    run,
)

NAME = "obj3d"
STATE_FIELDS = ["x", "y", "z", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "size", "shape", "present"]
SHAPES = ("sphere", "cube", "cylinder")
CLEVR_COLORS = {
    "gray": (0.34, 0.34, 0.34), "red": (0.68, 0.14, 0.14), "blue": (0.16, 0.29, 0.84),
    "green": (0.11, 0.41, 0.08), "brown": (0.51, 0.29, 0.10), "purple": (0.51, 0.15, 0.75),
    "cyan": (0.16, 0.82, 0.82), "yellow": (1.0, 0.93, 0.20),
}
MATERIALS = {"rubber": (0.1, 0.1), "metal": (0.9, 0.9)}  # specular, shininess
CAMERAS = {"front": ((0.0, -2.1, 1.8), (0.0, -0.15, 0.0)), "side": ((2.0, -0.7, 1.8), (0.1, -0.15, 0.0))}
DEFAULTS = dict(
    views=1,               # 1: the front camera; 2: front and side
    n_objects=[3, 5],      # objects in the cluster (int or inclusive range)
    frame_dt=0.02,         # simulated seconds per frame
    timestep=0.002,        # physics step (s)
    speed=[2.0, 3.0],      # launch speed range (m/s)
    cluster_radius=0.4,   # objects are placed within this distance of the centre (m)
)


def _require_mujoco():
    from lpwm.envs.render import import_mujoco

    return import_mujoco()


def sample_scene(rng: np.random.Generator, opts: dict) -> dict:
    """Objects of the cluster and the launched ball of one episode."""
    lo, hi = opts["n_objects_range"]
    colors = list(CLEVR_COLORS)
    objects = []
    for _ in range(int(rng.integers(lo, hi + 1))):
        for _try in range(100):
            size = float(rng.uniform(0.12, 0.2))
            rad = opts["cluster_radius"] * np.sqrt(rng.random())
            ang = rng.uniform(0, 2 * np.pi)
            xy = (float(rad * np.cos(ang)), float(rad * np.sin(ang)))
            if all(np.hypot(xy[0] - o["xy"][0], xy[1] - o["xy"][1]) > 1.5 * (size + o["size"]) for o in objects):
                objects.append({"shape": SHAPES[int(rng.integers(3))], "size": size, "xy": xy,
                                "yaw": float(rng.uniform(0, 2 * np.pi)),
                                "color": colors[int(rng.integers(len(colors)))],
                                "material": list(MATERIALS)[int(rng.integers(2))]})
                break
    # The ball starts near the front/side edge of the front view and rolls towards the cluster.
    phi = rng.uniform(np.deg2rad(-150), np.deg2rad(-30))
    dist = rng.uniform(1.1, 1.3)
    start = np.array([dist * np.cos(phi), dist * np.sin(phi)])
    aim = objects[int(rng.integers(len(objects)))]["xy"] if objects else (0.0, 0.0)
    direction = np.asarray(aim) - start
    turn = rng.uniform(-0.12, 0.12)
    c, s = np.cos(turn), np.sin(turn)
    direction = np.array([c * direction[0] - s * direction[1], s * direction[0] + c * direction[1]])
    direction /= np.linalg.norm(direction)
    speed = rng.uniform(*opts["speed"])
    ball = {"shape": "sphere", "size": float(rng.uniform(0.13, 0.18)), "xy": (float(start[0]), float(start[1])),
            "yaw": 0.0, "color": colors[int(rng.integers(len(colors)))],
            "material": list(MATERIALS)[int(rng.integers(2))],
            "density": 1500.0, "velocity": (float(direction[0] * speed), float(direction[1] * speed))}
    return {"ball": ball, "objects": objects}


def _geom_xml(obj: dict, name: str) -> str:
    r, g, b = CLEVR_COLORS[obj["color"]]
    look = f'rgba="{r} {g} {b} 1" material="{obj["material"]}" density="{obj.get("density", 500)}"'
    s = obj["size"]
    if obj["shape"] == "sphere":
        return f'<geom name="{name}" type="sphere" size="{s}" {look}/>'
    if obj["shape"] == "cube":
        return f'<geom name="{name}" type="box" size="{s} {s} {s}" {look}/>'
    return f'<geom name="{name}" type="cylinder" size="{s} {s}" {look}/>'


def scene_xml(scene: dict, image_size: int, opts: dict) -> str:
    """The MJCF of one episode."""
    from lpwm.envs.render import look_at_xyaxes

    bodies = []
    for k, obj in enumerate([scene["ball"]] + scene["objects"]):
        x, y = obj["xy"]
        z = obj["size"]
        half = obj["yaw"] / 2
        bodies.append(f'<body name="obj{k}" pos="{x} {y} {z}" quat="{np.cos(half)} 0 0 {np.sin(half)}">'
                      f'<freejoint name="j{k}"/>{_geom_xml(obj, f"g{k}")}</body>')
    cams = "".join(f'<camera name="{n}" pos="{p[0]} {p[1]} {p[2]}" xyaxes="{look_at_xyaxes(p, t)}" fovy="40"/>'
                   for n, (p, t) in CAMERAS.items())
    mats = "".join(f'<material name="{m}" specular="{sp}" shininess="{sh}"/>' for m, (sp, sh) in MATERIALS.items())
    return f"""<mujoco model="obj3d">
  <option timestep="{opts['timestep']}" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>
  <default><geom friction="0.3 0.01 0.02" condim="6" density="500"/></default>
  <asset>
    <texture name="sky" type="skybox" builtin="flat" rgb1="0.45 0.45 0.45" rgb2="0.45 0.45 0.45" width="8" height="8"/>
    <material name="floor" rgba="0.55 0.55 0.55 1" specular="0.05"/>
    {mats}
  </asset>
  <worldbody>
    <light directional="true" pos="0 -2 4" dir="0.2 0.4 -1" castshadow="false" diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" size="8 8 0.1" material="floor" condim="3"/>
    {cams}
    {''.join(bodies)}
  </worldbody>
</mujoco>"""


def _read_states(data, scene: dict, n_slots: int) -> np.ndarray:
    out = np.zeros((n_slots, len(STATE_FIELDS)), dtype=np.float32)
    for k, obj in enumerate([scene["ball"]] + scene["objects"]):
        qpos = data.qpos[7 * k: 7 * k + 7]
        vel = data.qvel[6 * k: 6 * k + 3]
        out[k] = (*qpos, *vel, obj["size"], SHAPES.index(obj["shape"]), 1.0)
    return out


def simulate(scene: dict, frames: int, image_size: int, opts: dict):
    """frames uint8 [T, V, H, W, 3] and states float32 [T, N, 13] of one scene."""
    from lpwm.envs.render import make_renderer, render_views

    mujoco = _require_mujoco()
    model = mujoco.MjModel.from_xml_string(scene_xml(scene, image_size, opts))
    data = mujoco.MjData(model)
    vx, vy = scene["ball"]["velocity"]
    r = scene["ball"]["size"]
    data.qvel[0:6] = (vx, vy, 0.0, -vy / r, vx / r, 0.0)  # rolling without slipping: w = z x v / r
    mujoco.mj_forward(model, data)
    cams = list(CAMERAS)[: int(opts["views"])]
    n_sub = max(int(round(opts["frame_dt"] / opts["timestep"])), 1)
    n_slots = opts["n_objects_range"][1] + 1
    video = np.zeros((frames, len(cams), image_size, image_size, 3), dtype=np.uint8)
    states = np.zeros((frames, n_slots, len(STATE_FIELDS)), dtype=np.float32)
    renderer = make_renderer(model, image_size, image_size)
    try:
        for t in range(frames):
            if t > 0:
                mujoco.mj_step(model, data, nstep=n_sub)
            video[t] = render_views(renderer, data, cams)
            states[t] = _read_states(data, scene, n_slots)
    finally:
        renderer.close()
    return video, states


def make_episode(seed: int, frames: int, image_size: int, opts: dict):
    """One episode (an `Episode`) from its seed."""
    from lpwm.data.format import Episode

    rng = np.random.default_rng(seed)
    scene = sample_scene(rng, opts)
    video, states = simulate(scene, frames, image_size, opts)
    meta = {"state_fields": STATE_FIELDS, "cameras": list(CAMERAS)[: int(opts["views"])],
            "frame_dt": float(opts["frame_dt"]), "scene": scene}
    return Episode(frames=video, states=states, meta=meta)


def object_masks(states: np.ndarray, meta: dict, image_size: int) -> np.ndarray:
    """bool [T, V, N, S, S]: the pixels where each body (the launched ball first, absent slots
    empty) is seen from each camera of ``meta["cameras"]``, from the poses in ``states``
    [T, N, 13] (MuJoCo's segmentation rendering of the episode's scene, ``meta["scene"]``)."""
    from lpwm.envs.render import make_renderer

    mujoco = _require_mujoco()
    scene = meta["scene"]
    opts = {"timestep": 0.002}
    model = mujoco.MjModel.from_xml_string(scene_xml(scene, image_size, opts))
    data = mujoco.MjData(model)
    bodies = [scene["ball"]] + scene["objects"]
    geom_to_slot = np.full(model.ngeom, -1)
    for k in range(len(bodies)):
        geom_to_slot[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"g{k}")] = k
    cams = meta.get("cameras") or [next(iter(CAMERAS))]
    T, n_slots = states.shape[:2]
    out = np.zeros((T, len(cams), n_slots, image_size, image_size), dtype=bool)
    renderer = make_renderer(model, image_size, image_size)
    renderer.enable_segmentation_rendering()
    try:
        for t in range(T):
            for k in range(len(bodies)):
                data.qpos[7 * k: 7 * k + 7] = states[t, k, :7]
            mujoco.mj_forward(model, data)
            for v, cam in enumerate(cams):
                renderer.update_scene(data, camera=cam)
                seg = renderer.render()
                ids = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
                slot = np.where(ids >= 0, geom_to_slot[np.clip(ids, 0, None)], -1)
                for k in range(len(bodies)):
                    out[t, v, k] = slot == k
    finally:
        renderer.close()
    return out


def resolve_options(options: dict) -> dict:
    """The generator options with defaults filled in and checked."""
    opts = resolve(NAME, options, DEFAULTS)
    if opts["views"] not in (1, 2):
        raise ValueError(f"{NAME}: option 'views' must be 1 or 2, got {opts['views']!r}")
    opts["n_objects_range"] = int_range(NAME, "n_objects", opts["n_objects"], 1, 10)
    opts["speed"] = float_range(NAME, "speed", opts["speed"])
    for key in ("frame_dt", "timestep", "cluster_radius"):
        if not float(opts[key]) > 0:
            raise ValueError(f"{NAME}: option {key!r} must be > 0, got {opts[key]!r}")
    return opts


def generate(out_dir, episodes, frames, image_size=64, seed=0, split_fracs=(0.8, 0.1, 0.1),
             overwrite=False, **options):
    """Write an OBJ3D-like dataset to `out_dir` (train/val/test); returns a summary dict.

    Options (defaults in `DEFAULTS`): views (1 or 2), n_objects (int or (min, max)), frame_dt,
    timestep, speed, cluster_radius.
    """
    check_sizes(NAME, frames, image_size)
    opts = resolve_options(options)
    _require_mujoco()
    meta = {"frames": int(frames), "image_size": int(image_size), "options": public_options(opts, DEFAULTS),
            "state_fields": STATE_FIELDS, "cameras": list(CAMERAS)[: int(opts["views"])]}
    return run(NAME, out_dir, episodes, seed, split_fracs, overwrite,
               lambda s: make_episode(s, int(frames), int(image_size), opts), meta=meta)
