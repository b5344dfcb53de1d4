"""The gymnasium side of a body: the optional extra, MuJoCo's OpenGL back-end, making an environment.

The optional extra ``mujoco`` (``pip install 'pitorch[mujoco]'``, i.e. ``gymnasium[mujoco]``) provides the
bodies; without it, :func:`gymnasium_module` raises :class:`MissingExtraError` naming the extra.
"""

from __future__ import annotations

__all__ = ["MissingExtraError", "default_gl", "gymnasium_module", "NO_TIME_LIMIT", "accepts"]


class MissingExtraError(ImportError):
    """An optional dependency is missing; the message names the pip extra that installs it."""


def default_gl() -> None:
    """On Linux without a display, make MuJoCo render offscreen through EGL unless MUJOCO_GL says otherwise.

    MuJoCo reads ``MUJOCO_GL`` once, when it is first imported; its default (GLFW) needs a display. Called before
    the first import of mujoco (by :class:`GymWorld` and ``python -m train.render``); does nothing after it."""
    import os
    import sys

    if "mujoco" in sys.modules or "MUJOCO_GL" in os.environ or os.environ.get("DISPLAY"):
        return
    if sys.platform.startswith("linux"):
        os.environ["MUJOCO_GL"] = "egl"


def gymnasium_module():
    """gymnasium, or :class:`MissingExtraError` naming the extra that installs it."""
    try:
        import gymnasium
    except ImportError as exc:
        raise MissingExtraError(
            "GymWorld needs gymnasium (and MuJoCo for MuJoCo bodies): install the optional extra with "
            "pip install 'pitorch[mujoco]'  (it installs gymnasium[mujoco])") from exc
    return gymnasium


NO_TIME_LIMIT = 2**62
"""``max_episode_steps`` that stands for "never": a body is not reset by gymnasium's time limit during a run."""


def accepts(env_id: str, gym, name: str) -> bool:
    """Whether the environment class behind ``env_id`` takes the keyword ``name``."""
    import inspect

    try:
        entry = gym.spec(env_id).entry_point
        cls = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
        return name in inspect.signature(cls).parameters
    except Exception:   # noqa: BLE001 (an unusual registration: do not guess)
        return False
