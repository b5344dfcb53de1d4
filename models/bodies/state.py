"""MuJoCo state: the bodies behind a vector env, their full integration state, and a world's checkpoint (the
bodies' states, the measures' history) for exact continuation."""

from __future__ import annotations

import numpy as np
import torch

from .measures import Rows

__all__ = ["mujoco_envs", "integration_state", "set_integration_state", "world_state", "load_world_state"]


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


def world_state(world) -> dict:
    """A :class:`models.GymWorld`'s extra state for its checkpoint: tensors and plain Python values only, so that it
    loads with ``torch.load(..., weights_only=True)`` (torch's default since 2.6: opening someone else's
    checkpoint runs no code)."""
    bodies = world.mujoco_envs()

    def t(x):
        return torch.from_numpy(np.array(x, copy=True))

    def hist(rows: Rows):
        return t(rows.array())

    return {
        "mj_state": None if bodies is None else [t(integration_state(b)) for b in bodies],
        "x_position": t(world.x_position), "distance": t(world.distance), "done": t(world.done),
        "elapsed": None if world.physics is None else t(world._elapsed),
        # the bodies' reset-noise generators: a body reset after a resume draws what it would have drawn
        "reset_rng": None if bodies is None else [b.np_random.bit_generator.state for b in bodies],
        "dx": hist(world._dx), "path": hist(world._path), "angles": hist(world._angles), "up": hist(world._up_z),
        "effector": hist(world._effector),
        "clean": world.clean.detach().cpu().clone(),
    }



def load_world_state(world, state: dict) -> None:
    """Reset the world's environments, then put each MuJoCo body back into its saved integration state (other
    environments restart their episodes: their simulator state is not restored), and the measures' history."""
    def arr(x, dtype=np.float64):
        return (x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)).astype(dtype, copy=True)

    world.envs.reset(seed=world.seed)
    world._stack = None             # the arrays below are new: a stack adopts them again
    bodies = world.mujoco_envs()
    if bodies is not None and state.get("mj_state") is not None:
        for b, full in zip(bodies, state["mj_state"], strict=True):
            set_integration_state(b, arr(full))
    world.x_position = arr(state["x_position"])
    world.distance = arr(state["distance"])
    world.done = arr(state["done"], bool)
    if world.physics is not None:
        world._elapsed = arr(state["elapsed"], np.int64) if state.get("elapsed") is not None else \
            np.zeros(world.batch, dtype=np.int64)   # a checkpoint of an earlier version: counted from here
    if bodies is not None and state.get("reset_rng") is not None:
        for b, rng in zip(bodies, state["reset_rng"], strict=True):
            b.np_random.bit_generator.state = rng
    world._dx = Rows((world.batch,), arr(state["dx"]))
    world._path = Rows((world.batch, 2), arr(state["path"]))
    world._angles = Rows(world._angles.shape, arr(state["angles"]))
    # a checkpoint of an earlier version has no up-axis history: upright then counts the steps from here on
    world._up_z = Rows((world.batch,), arr(state["up"]) if "up" in state else None)
    # a checkpoint of an earlier version has no effector history: its coverage counts the steps from here on
    world._effector = Rows((world.batch, 3), arr(state["effector"]) if "effector" in state else None)
    clean = state["clean"].to(dtype=world.state.dtype, device=world.state.device)
    world.clean = clean.mT.contiguous().mT

