"""A MuJoCo tabletop pushing environment (a LanguageTable / PandaPush stand-in).

Two or three objects (cubes and cylinders of distinct colours) stand on a bordered table; a
vertical stick end-effector, moved by 2-D delta actions, pushes them. Observations are RGB
renders, uint8 [V, H, W, 3] (V = 1 or 2 camera views: "front" and "side").

Task (sampled by `reset`): move object k into region r of the table, where the regions are the
centre, the four sides and the four corners as seen from the front camera (x to the right,
y away from the camera): left, right, top, bottom, top left, ... The goal configuration is the
current one with object k moved to the region centre; `reset` renders it into a goal image
(``info["goal_image"]``; the stick at its start position, or with ``goal_stick="behind"``
touching the object from behind, where a push ends: hindsight goals, the last frames of expert
episodes, look like that) and states it as a templated
instruction ("push the red cube to the left"). ``info["success"]`` is True when object k's
centre is within ``tolerance`` (default 0.05 m) of the region centre; the episode then
terminates (``terminate_on_success``) and otherwise is truncated after ``max_steps`` steps.
Reward: 1 on success steps, else 0.

Action: float [2] in [-1, 1] (clipped), the stick's target displacement in units of
``max_delta`` metres (default 0.03) per step (20 control steps per simulated second).
`expert_action(env)` is a scripted, noisy expert that solves the task (see `expert.py`).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

try:
    import gymnasium as gym
except ImportError as e:  # pragma: no cover - exercised only without the sim extra
    raise ImportError("lpwm.envs.pusher needs gymnasium: pip install 'lpwm[sim]'") from e

from lpwm.envs.render import import_mujoco, look_at_xyaxes, make_renderer, render_views

COLORS = {"red": (0.85, 0.15, 0.15), "green": (0.15, 0.70, 0.20), "blue": (0.15, 0.35, 0.90),
          "yellow": (0.95, 0.80, 0.10), "purple": (0.60, 0.25, 0.80)}
SHAPES = ("cube", "cylinder")
REGIONS = {"center": (0.0, 0.0), "left": (-0.17, 0.0), "right": (0.17, 0.0), "top": (0.0, 0.17),
           "bottom": (0.0, -0.17), "top left": (-0.16, 0.16), "top right": (0.16, 0.16),
           "bottom left": (-0.16, -0.16), "bottom right": (0.16, -0.16)}
GOAL_STICK = ("start", "behind")  # where the goal image draws the stick (PusherEnv docstring)
TEMPLATES = ("push the {obj} to {where}", "move the {obj} to {where}", "slide the {obj} to {where}")
CAMERAS = {"front": ((0.0, -0.5, 0.64), (0.0, 0.01, 0.0)), "side": ((0.6, -0.2, 0.56), (0.03, 0.0, 0.0))}
TABLE = 0.3          # the table top is [-TABLE, TABLE]^2
STICK_BOUND = 0.28   # the stick centre stays in [-STICK_BOUND, STICK_BOUND]^2 (default radius)
STICK_RADIUS = 0.015  # default stick radius (m)
SLOTS = 3            # object bodies per shape in the model (unused ones are parked off the table)


def region_phrase(region: str) -> str:
    """'the left', 'the center', 'the top left corner', ..."""
    return f"the {region} corner" if " " in region else f"the {region}"


def _model_xml(image_size: int, size: float, stick_radius: float = STICK_RADIUS) -> str:
    cams = "".join(f'<camera name="{n}" pos="{p[0]} {p[1]} {p[2]}" xyaxes="{look_at_xyaxes(p, t)}" fovy="45"/>'
                   for n, (p, t) in CAMERAS.items())
    bodies = []
    for shape in SHAPES:
        for j in range(SLOTS):
            geom = (f'type="box" size="{size} {size} {size}"' if shape == "cube"
                    else f'type="cylinder" size="{size} {size}"')
            bodies.append(f'<body name="{shape}{j}" pos="{5 + j} {5 + SHAPES.index(shape)} {size}">'
                          f'<freejoint/><geom name="{shape}{j}" {geom} density="800" friction="0.6 0.005 0.0001"/>'
                          f'</body>')
    t, w = TABLE, 0.01
    walls = "".join(f'<geom type="box" pos="{x} {y} 0.015" size="{sx} {sy} 0.015" rgba="0.45 0.32 0.2 1"/>'
                    for x, y, sx, sy in ((-t - w, 0, w, t + 2 * w), (t + w, 0, w, t + 2 * w),
                                         (0, -t - w, t, w), (0, t + w, t, w)))
    return f"""<mujoco model="lpwm_pusher">
  <option timestep="0.002"/>
  <visual>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.5 0.5 0.5" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="flat" rgb1="0.3 0.3 0.33" rgb2="0.3 0.3 0.33" width="8" height="8"/>
  </asset>
  <worldbody>
    <light directional="true" pos="0 -0.5 2" dir="0 0.3 -1" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" pos="0 0 -0.001" size="3 3 0.1" rgba="0.3 0.3 0.33 1"/>
    <geom name="table" type="box" pos="0 0 -0.0005" size="{t} {t} 0.0005" rgba="0.82 0.8 0.74 1"
          contype="0" conaffinity="0"/>
    {walls}
    {cams}
    <body name="stick" pos="0 0 0.055">
      <joint name="stick_x" type="slide" axis="1 0 0" damping="5"/>
      <joint name="stick_y" type="slide" axis="0 1 0" damping="5"/>
      <geom name="stick" type="cylinder" size="{stick_radius} 0.045" rgba="0.15 0.15 0.15 1" mass="1"/>
    </body>
    {''.join(bodies)}
  </worldbody>
  <actuator>
    <position name="ax" joint="stick_x" kp="1500" kv="70" forcerange="-25 25"/>
    <position name="ay" joint="stick_y" kp="1500" kv="70" forcerange="-25 25"/>
  </actuator>
</mujoco>"""


class PusherEnv(gym.Env):
    """The tabletop pushing environment (see the module docstring for the task)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, image_size: int = 64, views: int = 2, num_objects=(2, 3), max_steps: int = 80,
                 max_delta: float = 0.03, tolerance: float = 0.05, object_size: float = 0.035,
                 stick_radius: float = STICK_RADIUS, terminate_on_success: bool = True,
                 goal_stick: str = "start", render_mode: Optional[str] = None):
        if views not in (1, 2):
            raise ValueError(f"PusherEnv: views must be 1 or 2, got {views!r}")
        lo, hi = (num_objects, num_objects) if np.isscalar(num_objects) else tuple(num_objects)
        if not 1 <= lo <= hi <= SLOTS:
            raise ValueError(f"PusherEnv: num_objects must be in [1, {SLOTS}] (an int or a (min, max) pair), "
                             f"got {num_objects!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"PusherEnv: render_mode must be None or 'rgb_array', got {render_mode!r}")
        if not 8 <= int(image_size) <= 1024:
            raise ValueError(f"PusherEnv: image_size must be in [8, 1024], got {image_size!r}")
        self.image_size, self.views = int(image_size), int(views)
        self.num_objects = (int(lo), int(hi))
        self.max_steps, self.max_delta = int(max_steps), float(max_delta)
        self.tolerance, self.object_size = float(tolerance), float(object_size)
        if not 0.005 <= self.object_size <= 0.1:
            raise ValueError(f"PusherEnv: object_size (half side, m) must be in [0.005, 0.1], got {object_size!r}")
        if not 0.005 <= float(stick_radius) <= 0.06:
            raise ValueError(f"PusherEnv: stick_radius (m) must be in [0.005, 0.06], got {stick_radius!r}")
        self.stick_radius = float(stick_radius)
        # the stick stays clear of the walls whatever its radius (0.28 for the default radius)
        self.stick_bound = min(STICK_BOUND, TABLE - self.stick_radius - 0.005)
        # object spacing and stick start clearance (0.11 and 0.09 m for the default sizes)
        self._spacing = max(0.11, 2.0 * np.sqrt(2.0) * self.object_size + 0.01)
        self._stick_clearance = max(0.09, np.sqrt(2.0) * self.object_size + self.stick_radius + 0.025)
        # objects start where the stick can get behind them (0.18 m for the default sizes)
        self._layout = min(0.18, TABLE - np.sqrt(2.0) * self.object_size - 2.0 * self.stick_radius - 0.03)
        self.terminate_on_success = bool(terminate_on_success)
        if goal_stick not in GOAL_STICK:
            raise ValueError(f"PusherEnv: goal_stick must be one of {', '.join(GOAL_STICK)}, got {goal_stick!r}")
        self.goal_stick = goal_stick
        self.render_mode = render_mode
        self.cameras = list(CAMERAS)[: self.views]
        self.mujoco = import_mujoco()
        self.model = self.mujoco.MjModel.from_xml_string(
            _model_xml(self.image_size, self.object_size, self.stick_radius))
        self.data = self.mujoco.MjData(self.model)
        self._renderer = None
        self._n_sub = 25  # 0.05 s per control step
        self._stick_qadr = [self.model.jnt_qposadr[self.model.joint(n).id] for n in ("stick_x", "stick_y")]
        self._slot_qadr = {(s, j): self.model.jnt_qposadr[self.model.body(f"{s}{j}").jntadr[0]]
                           for s in SHAPES for j in range(SLOTS)}
        self._slot_geom = {(s, j): self.model.geom(f"{s}{j}").id for s in SHAPES for j in range(SLOTS)}
        self.observation_space = gym.spaces.Box(0, 255, (self.views, self.image_size, self.image_size, 3), np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.objects: list[dict] = []
        self.task: dict = {}
        self.goal_image: Optional[np.ndarray] = None
        self.instruction = ""
        self.steps = 0
        self.expert_rng = np.random.default_rng(0)
        self.expert_state: dict = {}

    # ----------------------------------------------------------------------------------------
    # State access
    # ----------------------------------------------------------------------------------------
    def object_xy(self, k: Optional[int] = None) -> np.ndarray:
        """Centre (x, y) of object k, or [N, 2] of all objects."""
        if k is None:
            return np.stack([self.object_xy(i) for i in range(len(self.objects))])
        a = self._slot_qadr[self.objects[k]["slot"]]
        return self.data.qpos[a:a + 2].copy()

    def object_yaw(self, k: int) -> float:
        a = self._slot_qadr[self.objects[k]["slot"]]
        w, _, _, z = self.data.qpos[a + 3:a + 7]
        return float(2.0 * np.arctan2(z, w))

    @property
    def effector_xy(self) -> np.ndarray:
        return self.data.qpos[self._stick_qadr].copy()

    @property
    def goal_xy(self) -> np.ndarray:
        return np.asarray(self.task["goal_xy"], dtype=float)

    def object_name(self, k: int) -> str:
        return f"{self.objects[k]['color']} {self.objects[k]['shape']}"

    def distance_to_goal(self) -> float:
        return float(np.linalg.norm(self.object_xy(self.task["object"]) - self.goal_xy))

    # ----------------------------------------------------------------------------------------
    # Reset: layout, task, goal image
    # ----------------------------------------------------------------------------------------
    def _set_object(self, k: int, xy, yaw: float) -> None:
        a = self._slot_qadr[self.objects[k]["slot"]]
        self.data.qpos[a:a + 7] = (xy[0], xy[1], self.object_size, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))

    def _sample_layout(self, rng, n: int):
        for _ in range(200):
            xy = [rng.uniform(-self._layout, self._layout, 2)]
            while len(xy) < n:
                p = rng.uniform(-self._layout, self._layout, 2)
                if min(np.linalg.norm(p - q) for q in xy) > self._spacing:
                    xy.append(p)
                elif rng.random() < 0.02:
                    break
            if len(xy) == n:
                return np.stack(xy)
        raise RuntimeError("PusherEnv: could not place the objects")

    def _sample_task(self, rng, xy: np.ndarray, options: dict):
        objs = [int(options["object"])] if "object" in options else list(range(len(xy)))
        regions = [options["region"]] if "region" in options else list(REGIONS)
        for name in regions:
            if name not in REGIONS:
                raise ValueError(f"PusherEnv.reset: unknown region {name!r} (regions: {', '.join(REGIONS)})")
        pairs = []
        for k in objs:
            if not 0 <= k < len(xy):
                raise ValueError(f"PusherEnv.reset: options['object']={k} but the scene has {len(xy)} objects")
            for r in regions:
                g = np.asarray(REGIONS[r])
                others = [np.linalg.norm(g - xy[j]) for j in range(len(xy)) if j != k]
                if np.linalg.norm(g - xy[k]) > 2.4 * self.tolerance and min(others, default=1.0) > 0.1:
                    pairs.append((k, r))
        if not pairs:
            return None
        return pairs[int(rng.integers(len(pairs)))]

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        """Sample a scene and a task. options: num_objects, object (index), region (name)."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"num_objects", "object", "region"})
        if unknown:
            raise ValueError(f"PusherEnv.reset: unknown option(s) {', '.join(unknown)} "
                             "(options: num_objects, object, region)")
        rng = self.np_random
        lo, hi = self.num_objects
        n = int(options.get("num_objects", rng.integers(lo, hi + 1)))
        if not 1 <= n <= SLOTS:
            raise ValueError(f"PusherEnv.reset: options['num_objects'] must be in [1, {SLOTS}], got {n}")
        for _ in range(100):
            xy = self._sample_layout(rng, n)
            task = self._sample_task(rng, xy, options)
            if task is not None:
                break
        else:
            raise ValueError(f"PusherEnv.reset: no layout of {n} objects allows the task {options} "
                             f"(the object must start >= {2.4 * self.tolerance:.2f} m from the region)")
        colors = rng.permutation(list(COLORS))[:n]
        shapes = [SHAPES[int(rng.integers(len(SHAPES)))] for _ in range(n)]
        used = {s: 0 for s in SHAPES}
        self.objects = []
        for color, shape in zip(colors, shapes, strict=True):
            self.objects.append({"color": str(color), "shape": shape, "slot": (shape, used[shape])})
            used[shape] += 1
        self.mujoco.mj_resetData(self.model, self.data)
        for s in SHAPES:  # park every slot off the table, then place the used ones
            for j in range(SLOTS):
                a = self._slot_qadr[(s, j)]
                self.data.qpos[a:a + 7] = (5 + j, 5 + SHAPES.index(s), self.object_size, 1, 0, 0, 0)
        for k, obj in enumerate(self.objects):
            self.model.geom_rgba[self._slot_geom[obj["slot"]]] = (*COLORS[obj["color"]], 1.0)
            self._set_object(k, xy[k], float(rng.uniform(-np.pi / 4, np.pi / 4)))
        for _ in range(100):
            stick = rng.uniform(-0.24, 0.24, 2)
            if min(np.linalg.norm(stick - p) for p in xy) > self._stick_clearance:
                break
        self.data.qpos[self._stick_qadr] = stick
        self.data.ctrl[:] = stick
        self.mujoco.mj_forward(self.model, self.data)
        k, region = task
        self.task = {"object": int(k), "region": region, "goal_xy": [float(v) for v in REGIONS[region]],
                     "object_name": self.object_name(k)}
        template = TEMPLATES[int(rng.integers(len(TEMPLATES)))]
        self.instruction = template.format(obj=self.object_name(k), where=region_phrase(region))
        self.steps = 0
        self.expert_rng = np.random.default_rng(int(rng.integers(2**31)))
        self.expert_state = {}
        self.goal_image = self._render_goal()
        obs = self._observe()
        info = self._info()
        info["goal_image"] = self.goal_image
        return obs, info

    def goal_stick_xy(self) -> np.ndarray:
        """Where the goal image draws the stick: its start position ("start"), or touching the
        target object at the goal from behind along the start-to-goal line, where a straight
        push ends ("behind"; kept inside the stick's bound)."""
        stick = self.effector_xy
        if self.goal_stick == "start":
            return stick
        to_goal = self.goal_xy - self.object_xy(self.task["object"])
        dist = float(np.linalg.norm(to_goal))
        if dist < 1e-6:
            return stick
        behind = self.goal_xy - to_goal / dist * (self.object_size + self.stick_radius + 0.002)
        return np.clip(behind, -self.stick_bound, self.stick_bound)

    def _render_goal(self) -> np.ndarray:
        """uint8 [V, H, W, 3]: the scene with the target object at the goal and the stick at
        `goal_stick_xy`."""
        qpos, qvel = self.data.qpos.copy(), self.data.qvel.copy()
        k = self.task["object"]
        self.data.qpos[self._stick_qadr] = self.goal_stick_xy()
        self._set_object(k, self.goal_xy, self.object_yaw(k))
        self.mujoco.mj_forward(self.model, self.data)
        img = self._observe()
        self.data.qpos[:], self.data.qvel[:] = qpos, qvel
        self.mujoco.mj_forward(self.model, self.data)
        return img

    # ----------------------------------------------------------------------------------------
    # Step and render
    # ----------------------------------------------------------------------------------------
    def _observe(self) -> np.ndarray:
        if self._renderer is None:
            self._renderer = make_renderer(self.model, self.image_size, self.image_size)
        return render_views(self._renderer, self.data, self.cameras)

    def _info(self) -> dict:
        dist = self.distance_to_goal()
        return {"success": bool(dist < self.tolerance), "distance": dist, "instruction": self.instruction,
                "task": dict(self.task), "object_xy": self.object_xy(), "effector_xy": self.effector_xy}

    def step(self, action):
        if not self.task:
            raise RuntimeError("PusherEnv.step called before reset")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        target = np.clip(self.effector_xy + a * self.max_delta, -self.stick_bound, self.stick_bound)
        self.data.ctrl[:] = target
        self.mujoco.mj_step(self.model, self.data, nstep=self._n_sub)
        self.steps += 1
        obs = self._observe()
        info = self._info()
        terminated = bool(info["success"] and self.terminate_on_success)
        truncated = bool(self.steps >= self.max_steps and not terminated)
        return obs, float(info["success"]), terminated, truncated, info

    def render(self):
        """The front view, uint8 [H, W, 3] (render_mode 'rgb_array')."""
        return self._observe()[0]

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ----------------------------------------------------------------------------------------
    # Language
    # ----------------------------------------------------------------------------------------
    def hindsight_instruction(self, start_xy: np.ndarray, min_move: float = 0.03) -> str:
        """What actually happened since `start_xy` ([N, 2] object centres): the object that moved
        most, with the region it ended in (or the direction it moved when it ended in none)."""
        end = self.object_xy()
        moved = np.linalg.norm(end - np.asarray(start_xy), axis=1)
        k = int(np.argmax(moved))
        if moved[k] < min_move:
            return "leave the objects where they are"
        names = list(REGIONS)
        d = [np.linalg.norm(end[k] - np.asarray(REGIONS[r])) for r in names]
        if min(d) < self.tolerance:
            return f"push the {self.object_name(k)} to {region_phrase(names[int(np.argmin(d))])}"
        dx, dy = end[k] - np.asarray(start_xy)[k]
        parts = [("top" if dy > 0 else "bottom") if abs(dy) > 0.4 * moved[k] else "",
                 ("right" if dx > 0 else "left") if abs(dx) > 0.4 * moved[k] else ""]
        return f"push the {self.object_name(k)} towards the {' '.join(p for p in parts if p)}"


def expert_action(env, rng: Optional[np.random.Generator] = None, noise: float = 0.3) -> np.ndarray:
    """The scripted noisy expert's action for `env` (a PusherEnv, possibly wrapped); see expert.py."""
    from lpwm.envs.expert import pusher_expert_action

    return pusher_expert_action(env.unwrapped, rng=rng, noise=noise)
