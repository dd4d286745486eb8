"""OGBench environments with the render settings lpwm uses for data and for evaluation.

OGBench's official look (4096-pixel shadow maps, 4x MSAA, 185k-triangle robot meshes) renders at
about 3 frames/s on a 2-core CPU; with shadows and multisampling off it renders 15-24 frames/s.
Pixels differ from the official renders, so the same settings must be used for generated data
and for closed-loop evaluation: create environments with `make_ogbench_env` for both.

The data-collection oracles shipped in ``ogbench.manipspace.oracles.plan`` are assembled by
`make_plan_oracles` exactly as OGBench's own data generation script does for "play" data.
"""
from __future__ import annotations

import warnings

import numpy as np

from lpwm.envs.render import fast_render_settings, import_mujoco

# short task names -> OGBench environment ids
OGBENCH_TASKS = {
    "scene": "visual-scene-v0",
    "cube": "visual-cube-single-v0",
    "cube-single": "visual-cube-single-v0",
    "cube-double": "visual-cube-double-v0",
    "cube-triple": "visual-cube-triple-v0",
    "cube-quadruple": "visual-cube-quadruple-v0",
    "puzzle-3x3": "visual-puzzle-3x3-v0",
    "puzzle-4x4": "visual-puzzle-4x4-v0",
}


_MANIP_PREFIXES = ("cube-", "scene-", "puzzle-")


def import_ogbench():
    """The ``ogbench`` package (which registers its environments with gymnasium)."""
    import_mujoco()  # picks the headless GL backend before ogbench imports mujoco
    try:
        import ogbench
    except ImportError as e:
        raise ImportError("OGBench environments need the ogbench package: pip install 'lpwm[sim]' "
                          "(or ogbench>=1.1)") from e
    return ogbench


def env_id(name: str) -> str:
    """An OGBench id from a short task name ("scene", "cube-double", ...) or an id itself."""
    return OGBENCH_TASKS.get(name, name)


def decimate_meshes(model, cells: int) -> tuple[int, int]:
    """Simplify every mesh of a compiled `MjModel` for rendering, in place; returns the face
    counts (before, after).

    Vertex clustering: each mesh's bounding box is cut into cells (``cells`` along its longest
    side), every vertex is replaced by the first vertex of its cell, and faces that collapse or
    repeat are dropped. Only the faces change (vertices and normals stay), and only rendering
    reads them here: collisions use the convex hulls and inertias were computed at compile time,
    so the physics is unchanged. (Ray casts against meshes would be: OGBench uses none.)
    Must run before the renderer is created, which uploads the meshes.
    """
    before = after = 0
    for i in range(model.nmesh):
        fa, fn = int(model.mesh_faceadr[i]), int(model.mesh_facenum[i])
        va, vn = int(model.mesh_vertadr[i]), int(model.mesh_vertnum[i])
        verts, faces = model.mesh_vert[va:va + vn], model.mesh_face[fa:fa + fn].copy()
        lo = verts.min(0)
        cell = float((verts.max(0) - lo).max()) / cells + 1e-12
        keys = np.floor((verts - lo) / cell).astype(np.int64)
        _, first_of_key, key_of_vert = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        new = first_of_key[key_of_vert.ravel()][faces]
        ok = (new[:, 0] != new[:, 1]) & (new[:, 1] != new[:, 2]) & (new[:, 0] != new[:, 2])
        _, first = np.unique(np.sort(new[ok], axis=1), axis=0, return_index=True)
        keep = np.flatnonzero(ok)[np.sort(first)]
        before += fn
        if len(keep) < 4:  # a tiny mesh: leave it as it is
            after += fn
            continue
        k = len(keep)
        model.mesh_face[fa:fa + k] = new[keep]
        model.mesh_facenormal[fa:fa + k] = model.mesh_facenormal[fa:fa + fn][keep].copy()
        if model.mesh_facetexcoord.size:
            model.mesh_facetexcoord[fa:fa + k] = model.mesh_facetexcoord[fa:fa + fn][keep].copy()
        model.mesh_facenum[i] = k
        after += k
    return before, after


def apply_fast_render(env, decimate: int = 0) -> None:
    """Shadows and MSAA off for an OGBench env (and, with decimate > 0, simplified meshes).

    `gymnasium.make` has already compiled the model (it reads the observation space), and the
    renderer may exist: the settings go into the compiled model, into the MJCF (for later
    recompiles; the meshes are decimated only in the model at hand), and the renderer is closed
    so that the next render makes a fresh one.
    """
    u = env.unwrapped
    if getattr(u, "_model", None) is None:
        u.reset()
    mjcf = getattr(u, "_mjcf_model", None)
    if mjcf is not None:
        mjcf.visual.quality.shadowsize = 0
        mjcf.visual.quality.offsamples = 0
        for light in mjcf.find_all("light"):
            light.castshadow = False
    fast_render_settings(u._model)
    if decimate:
        decimate_meshes(u._model, int(decimate))
    if getattr(u, "_renderer", None) is not None:
        u._renderer.close()
        u._renderer = None


def make_ogbench_env(name: str, decimate: int = 0, **kwargs):
    """`gymnasium.make` of an OGBench environment (id or short name), with fast rendering.

    decimate: 0 keeps OGBench's meshes; N > 0 simplifies them on an N-cell grid
    (`decimate_meshes`; 32 renders 4-6x faster with small pixel changes). kwargs go to the
    environment (e.g. ``mode="data_collection"``, ``terminate_at_goal=False``,
    ``max_episode_steps=1001``, ``width=64``, ``height=64``).
    """
    import gymnasium

    import_ogbench()
    eid = env_id(name)
    manip = [k for k in gymnasium.registry if k.startswith(_MANIP_PREFIXES) or
             k.startswith(tuple("visual-" + p for p in _MANIP_PREFIXES))]
    if eid not in manip:
        listed = sorted(k for k in manip if k.startswith("visual-") and "singletask" not in k)
        raise ValueError(f"unknown environment {name!r}: lpwm makes lpwm/Pusher-v0 and OGBench's "
                         f"manipulation environments (short names: {', '.join(OGBENCH_TASKS)}; ids such as "
                         f"{', '.join(listed)}, their state-based and -singletask variants)")
    with warnings.catch_warnings():  # OGBench's float64 action bounds: harmless, and said on every make
        warnings.filterwarnings("ignore", message=".*precision lowered by casting.*")
        env = gymnasium.make(eid, **kwargs)
    apply_fast_render(env, decimate=decimate)
    return env


def make_plan_oracles(env, noise: float = 0.1, noise_smoothing: float = 0.5) -> dict:
    """{target task: PlanOracle} for an OGBench manipspace env in data-collection mode.

    Cube envs have only the cube oracle; scene has cube, button, drawer and window; puzzle has
    the button oracle with the gripper always closed.
    """
    from ogbench.manipspace.oracles.plan.button_plan import ButtonPlanOracle
    from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle
    from ogbench.manipspace.oracles.plan.drawer_plan import DrawerPlanOracle
    from ogbench.manipspace.oracles.plan.window_plan import WindowPlanOracle

    kw = dict(env=env, noise=noise, noise_smoothing=noise_smoothing)
    spec_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
    if "puzzle" in spec_id:
        return {"button": ButtonPlanOracle(gripper_always_closed=True, **kw)}
    if "scene" in spec_id:
        return {"cube": CubePlanOracle(**kw), "button": ButtonPlanOracle(**kw),
                "drawer": DrawerPlanOracle(**kw), "window": WindowPlanOracle(**kw)}
    if "cube" in spec_id:
        return {"cube": CubePlanOracle(**kw)}
    raise ValueError(f"no OGBench plan oracles for environment {spec_id!r} (cube, scene and puzzle have them)")
