"""Simulated environments: lpwm's pusher ("lpwm/Pusher-v0") and OGBench, made with the render
settings used for data generation.

Importing this package registers "lpwm/Pusher-v0" with gymnasium (when gymnasium is installed);
the environment module itself is imported only when the environment is made.
"""
from __future__ import annotations

PUSHER_ID = "lpwm/Pusher-v0"
_PUSHER_ALIASES = (PUSHER_ID, "Pusher-v0", "pusher")


def register() -> bool:
    """Register "lpwm/Pusher-v0" with gymnasium (idempotent); False when gymnasium is missing."""
    try:
        import gymnasium
    except ImportError:
        return False
    if PUSHER_ID not in gymnasium.registry:
        gymnasium.register(id=PUSHER_ID, entry_point="lpwm.envs.pusher:PusherEnv")
    return True


def make_env(name: str, **kwargs):
    """Make an environment by name.

    name: "lpwm/Pusher-v0" (or "pusher"), an OGBench id ("visual-cube-single-v0",
    "visual-scene-v0", ...) or an OGBench short name ("scene", "cube", "cube-double", ...; see
    `lpwm.envs.ogbench_env.OGBENCH_TASKS`). kwargs go to the environment. OGBench environments
    get shadows and multisampling off, as in lpwm's generated data.
    """
    if name in _PUSHER_ALIASES:
        if not register():
            raise ImportError(f"{name} needs gymnasium: pip install 'lpwm[sim]'")
        import gymnasium

        return gymnasium.make(PUSHER_ID, **kwargs)
    from lpwm.envs.ogbench_env import make_ogbench_env

    return make_ogbench_env(name, **kwargs)


register()

__all__ = ["PUSHER_ID", "make_env", "register"]
