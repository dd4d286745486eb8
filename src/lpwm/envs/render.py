"""Headless MuJoCo rendering shared by the simulator environments and data generators.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` once, when ``mujoco`` is first imported, so
the choice is made here before that import: a ``MUJOCO_GL`` the user set is respected; otherwise
``egl`` is tried (in a short subprocess, so that a failure cannot poison this process) and
``osmesa`` after it. `import_mujoco()` returns the module with a working backend or raises a
`RenderError` that says what to install or set.

The render settings used for every generated dataset (and for evaluation, so that pixels match)
are "fast": no shadow maps and no multisampling (`fast_render_settings`).
"""
from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence

import numpy as np

_PROBE = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"
_BACKENDS = ("egl", "osmesa")


class RenderError(RuntimeError):
    """MuJoCo cannot render offscreen here; the message says which backend failed and why."""


def _probe(backend: str) -> str:
    """'' when `backend` can make a GL context in a fresh process, else its error text."""
    env = dict(os.environ, MUJOCO_GL=backend)
    env.pop("PYOPENGL_PLATFORM", None)
    try:
        res = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                             text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"{type(e).__name__}: {e}"
    if res.returncode == 0:
        return ""
    lines = [ln for ln in (res.stderr or res.stdout).strip().splitlines() if ln.strip()]
    return lines[-1] if lines else f"exit status {res.returncode}"


def choose_gl_backend() -> str:
    """Set ``MUJOCO_GL`` (egl, else osmesa) when unset and return the backend in use.

    Raises RenderError when ``mujoco`` was already imported without a headless backend, or when
    neither egl nor osmesa can create a context.
    """
    current = os.environ.get("MUJOCO_GL", "").strip().lower()
    if current:
        return current
    if "mujoco" in sys.modules:
        raise RenderError("mujoco was imported before MUJOCO_GL was set, so it uses its default "
                          "(windowed) OpenGL backend; set MUJOCO_GL=egl (or osmesa) in the "
                          "environment, or import lpwm's simulators before mujoco")
    errors = {}
    for backend in _BACKENDS:
        err = _probe(backend)
        if not err:
            os.environ["MUJOCO_GL"] = backend
            if backend == "osmesa":
                os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
            return backend
        errors[backend] = err
    detail = "; ".join(f"MUJOCO_GL={b}: {e}" for b, e in errors.items())
    raise RenderError("MuJoCo cannot render offscreen on this machine (" + detail + "). "
                      "EGL needs libEGL (Mesa's llvmpipe works without a GPU); OSMesa needs "
                      "`apt-get install libosmesa6`. Set MUJOCO_GL to force a backend.")


def import_mujoco():
    """The ``mujoco`` module with a headless backend chosen (see `choose_gl_backend`)."""
    backend = choose_gl_backend()
    try:
        import mujoco
    except ModuleNotFoundError as e:
        if e.name != "mujoco":
            raise
        raise ImportError("the simulators need MuJoCo: pip install 'lpwm[sim]' (or mujoco>=3.0)") from e
    except Exception as e:  # the OpenGL backend is loaded while mujoco is imported
        raise RenderError(f"importing mujoco with MUJOCO_GL={backend!r} failed ({type(e).__name__}: "
                          f"{e}); EGL needs libEGL, OSMesa needs `apt-get install libosmesa6`; "
                          "unset MUJOCO_GL to let lpwm pick a working backend") from e
    return mujoco


def fast_render_settings(model) -> None:
    """Turn shadows and multisampling off on an `MjModel` (before a renderer is made for it)."""
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    if model.nlight:
        model.light_castshadow[:] = 0


def make_renderer(model, height: int, width: int):
    """A `mujoco.Renderer` for `model`, with fast render settings; RenderError if it fails.

    The model's offscreen buffer must be at least height x width (``<global offwidth/offheight>``);
    it is enlarged here when it is not.
    """
    mujoco = import_mujoco()
    fast_render_settings(model)
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
    try:
        return mujoco.Renderer(model, height=int(height), width=int(width))
    except Exception as e:  # the GL errors are of several types (mujoco.FatalError, GLError, ...)
        raise RenderError(f"could not create a MuJoCo renderer with MUJOCO_GL="
                          f"{os.environ.get('MUJOCO_GL')!r} ({type(e).__name__}: {e}); set "
                          "MUJOCO_GL=egl or MUJOCO_GL=osmesa (needs libosmesa6)") from e


def look_at_xyaxes(pos: Sequence[float], target: Sequence[float]) -> str:
    """The MJCF ``xyaxes`` string of a camera at `pos` looking at `target` (world z is up)."""
    pos = np.asarray(pos, dtype=float)
    fwd = np.asarray(target, dtype=float) - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-8:  # looking straight down: keep world x to the right
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return " ".join(f"{v:.6f}" for v in (*right, *up))


def render_views(renderer, data, cameras: Sequence[str]) -> np.ndarray:
    """uint8 [V, H, W, 3]: the current state of `data` seen from each named camera."""
    out = []
    for cam in cameras:
        renderer.update_scene(data, camera=cam)
        out.append(renderer.render())
    return np.stack(out)
