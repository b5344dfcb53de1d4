"""MuJoCo state: the bodies behind a vector env, and their full integration state for exact checkpoints."""

from __future__ import annotations

import numpy as np

__all__ = ["mujoco_envs", "integration_state", "set_integration_state"]


def mujoco_envs(envs):
    """The MuJoCo environments behind a gymnasium vector env (their ``unwrapped``), or None for other
    environments."""
    inner = getattr(envs, "envs", None)
    ok = inner is not None and all(hasattr(e.unwrapped, "set_state") and hasattr(e.unwrapped, "data") for e in inner)
    return [e.unwrapped for e in inner] if ok else None


def integration_state(body) -> np.ndarray:
    """MuJoCo's full integration state (time, qpos, qvel, act, the solver's warm start, controls, …): what
    bit-identical continuation needs — qpos and qvel alone leave the constraint solver's warm start behind, and
    the next step then differs in the last bits."""
    import mujoco

    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(body.model, spec), dtype=np.float64)
    mujoco.mj_getState(body.model, body.data, state, spec)
    return state


def set_integration_state(body, state: np.ndarray) -> None:
    """Put ``body`` into an :func:`integration_state` and recompute its derived quantities."""
    import mujoco

    mujoco.mj_setState(body.model, body.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(body.model, body.data)
