"""GymWorld: gymnasium environments (MuJoCo bodies among them) as batched worlds of the sensorimotor loop.

The optional extra ``mujoco`` (``pip install 'pitorch[mujoco]'``, i.e. ``gymnasium[mujoco]``) provides them;
without it, constructing a GymWorld raises :class:`MissingExtraError` naming the extra.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

__all__ = ["GymWorld", "MissingExtraError", "SENSOR_PRESETS"]


class MissingExtraError(ImportError):
    """An optional dependency is missing; the message names the pip extra that installs it."""


# Observation indices of the joint angles and joint velocities of MuJoCo bodies (gymnasium v5 layouts,
# with the default exclude_current_positions_from_observation=True).
SENSOR_PRESETS: dict[str, dict[str, list[int]]] = {
    # Swimmer: obs = [tip angle, joint 1, joint 2, vx, vy, tip angular velocity, joint 1 vel, joint 2 vel]
    "Swimmer-v5": {"angles": [1, 2], "velocities": [6, 7]},
    # HalfCheetah: obs = [rootz, rooty, 6 joint angles, 9 velocities (3 root, 6 joints)]
    "HalfCheetah-v5": {"angles": [2, 3, 4, 5, 6, 7], "velocities": [11, 12, 13, 14, 15, 16]},
}


def _gymnasium():
    try:
        import gymnasium
    except ImportError as exc:
        raise MissingExtraError(
            "GymWorld needs gymnasium (and MuJoCo for MuJoCo bodies): install the optional extra with "
            "pip install 'pitorch[mujoco]'  (it installs gymnasium[mujoco])") from exc
    return gymnasium


class GymWorld(nn.Module):
    r"""A batch of B gymnasium environments (a vector env) seen through a sensor selection.

    ``step(a)`` takes motor values a ∈ [−1, 1]^m (a tanh controller's range), maps them affinely onto the
    action space's bounds, steps all B environments and returns the selected sensors s_{t+1}, shape (B, n).
    Episodes that end (termination or time limit) are reset inside the vector env in the same step
    (gymnasium's ``AutoresetMode.SAME_STEP``): the returned s_{t+1} of such a copy is its new first
    observation, and ``done`` marks it so that the loop does not learn the forward model across the reset.

    Args:
        env_id: a registered gymnasium id with Box observation and action spaces, e.g. ``"Swimmer-v5"``.
        batch: number of environments B.
        seed: seeds the B environments (seed, seed + 1, ...) at ``reset``.
        sensors: observation indices to use as sensors; default: for MuJoCo bodies in
            :data:`SENSOR_PRESETS` the joint angles (plus joint velocities with ``velocities=True``), for
            other environments the whole observation.
        velocities: add the joint velocities of the preset.
        vectorization_mode: ``"sync"`` (default; cheap bodies) or ``"async"`` (one process per env).
        env_kwargs: passed to the environment (e.g. ``max_episode_steps``, ``xml_file``).

    Attributes:
        done: (B,) bool, the copies reset in the last step. ``info``: the last step's info dict.
        x_position: (B,) numpy array, the body's x position where the env reports it (``info["x_position"]``).
        distance: (B,) numpy array, the x distance travelled, summed over steps within episodes.
    """

    def __init__(self, env_id: str, batch: int = 1, *, seed: int = 0, sensors: list[int] | None = None,
                 velocities: bool = False, vectorization_mode: str = "sync", env_kwargs: dict | None = None):
        super().__init__()
        gym = _gymnasium()
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
        if vectorization_mode not in ("sync", "async"):
            raise ValueError(f"vectorization_mode must be 'sync' or 'async', got {vectorization_mode!r}")
        try:
            self.envs = gym.make_vec(env_id, num_envs=batch, vectorization_mode=vectorization_mode,
                                     vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
                                     **(env_kwargs or {}))
        except gym.error.DependencyNotInstalled as exc:
            raise MissingExtraError(f"{env_id} needs a dependency that is not installed ({exc}); install "
                                    f"pip install 'pitorch[mujoco]'") from exc
        except gym.error.Error as exc:
            raise ValueError(f"env_id {env_id!r} cannot be made: {exc}") from exc
        obs_space, act_space = self.envs.single_observation_space, self.envs.single_action_space
        Box = gym.spaces.Box
        if not isinstance(obs_space, Box) or not isinstance(act_space, Box):
            self.envs.close()
            raise ValueError(f"GymWorld needs Box observation and action spaces; {env_id} has "
                             f"{type(obs_space).__name__} and {type(act_space).__name__}")
        n_obs = obs_space.shape[0]
        if sensors is None:
            preset = SENSOR_PRESETS.get(env_id)
            sensors = (preset["angles"] + (preset["velocities"] if velocities else [])) if preset else \
                list(range(n_obs))
        sensors = [int(i) for i in sensors]
        if not sensors or min(sensors) < 0 or max(sensors) >= n_obs:
            self.envs.close()
            raise ValueError(f"sensors must be indices into the {n_obs} observations of {env_id}, got {sensors}")
        self.env_id, self.batch, self.seed, self.sensors = env_id, batch, int(seed), sensors
        self.n_sensors, self.n_motors = len(sensors), act_space.shape[0]
        self.low = np.asarray(act_space.low, dtype=np.float64)
        self.high = np.asarray(act_space.high, dtype=np.float64)
        if not (np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high))):
            self.envs.close()
            raise ValueError(f"the action space of {env_id} must be bounded, got low={self.low}, high={self.high}")
        # batch-last in memory, like every state _sensors returns (see models.affine): a resumed run then
        # computes with the same layouts, hence the same rounding, as an uninterrupted one
        self.register_buffer("state", torch.zeros(self.n_sensors, batch, dtype=torch.float64).mT)
        self.done = np.zeros(batch, dtype=bool)
        self.info: dict = {}
        self.x_position = np.zeros(batch)
        self.distance = np.zeros(batch)

    def _sensors(self, obs) -> torch.Tensor:
        """The selected observation columns as a (B, n) tensor stored batch-last (an (n, B) array in memory)."""
        cols = np.ascontiguousarray(np.asarray(obs)[:, self.sensors].T)
        return torch.as_tensor(cols, dtype=self.state.dtype, device=self.state.device).mT

    def reset(self) -> torch.Tensor:
        """Reset all B environments (seeds seed … seed + B − 1) and return the sensors, shape (B, n)."""
        obs, info = self.envs.reset(seed=self.seed)
        self.info = info
        self.done = np.zeros(self.batch, dtype=bool)
        self.x_position = np.asarray(info.get("x_position", np.zeros(self.batch)), dtype=np.float64)
        self.distance = np.zeros(self.batch)
        self.state = self._sensors(obs)
        return self.state

    def scale_action(self, a: torch.Tensor) -> np.ndarray:
        """Map a ∈ [−1, 1]^m (clipped) affinely onto [low, high] of the action space."""
        a = a.detach().cpu().double().numpy().clip(-1.0, 1.0)
        return (self.low + (a + 1.0) * 0.5 * (self.high - self.low)).astype(np.float32)

    def step(self, a: torch.Tensor) -> torch.Tensor:
        """Step the B environments with motor values a (B, m) in [−1, 1]; returns s_{t+1}, shape (B, n)."""
        if not isinstance(a, torch.Tensor) or tuple(a.shape) != (self.batch, self.n_motors):
            shape = tuple(a.shape) if isinstance(a, torch.Tensor) else type(a).__name__
            raise ValueError(f"a must have shape ({self.batch}, {self.n_motors}), got {shape}")
        if not bool(torch.isfinite(a).all()):
            raise ValueError("a must be finite, found NaN or inf in the motor values")
        obs, _, terminated, truncated, info = self.envs.step(self.scale_action(a))
        self.done = np.asarray(terminated) | np.asarray(truncated)
        self.info = info
        if "x_position" in info:
            x = np.asarray(info["x_position"], dtype=np.float64)
            self.distance += np.where(self.done, 0.0, x - self.x_position)
            self.x_position = x
        self.state = self._sensors(obs)
        return self.state

    # -- checkpoints: MuJoCo bodies of a sync vector env restore their exact simulator state ----------------

    def _mujoco_envs(self):
        envs = getattr(self.envs, "envs", None)
        if envs is None or not all(hasattr(e.unwrapped, "set_state") and hasattr(e.unwrapped, "data") for e in envs):
            return None
        return [e.unwrapped for e in envs]

    @staticmethod
    def _integration_state(body):
        """MuJoCo's full integration state (time, qpos, qvel, act, the solver's warm start, controls, …):
        what bit-identical continuation needs — qpos and qvel alone leave the constraint solver's warm start
        behind, and the next step then differs in the last bits."""
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(body.model, spec), dtype=np.float64)
        mujoco.mj_getState(body.model, body.data, state, spec)
        return state

    def get_extra_state(self):
        """Tensors and plain Python values only, so that a checkpoint loads with ``torch.load(...,
        weights_only=True)`` (torch's default since 2.6: opening someone else's checkpoint runs no code)."""
        bodies = self._mujoco_envs()

        def t(x):
            return torch.from_numpy(np.array(x, copy=True))

        return {
            "qpos": None if bodies is None else [t(b.data.qpos) for b in bodies],
            "qvel": None if bodies is None else [t(b.data.qvel) for b in bodies],
            "mj_state": None if bodies is None else [t(self._integration_state(b)) for b in bodies],
            "x_position": t(self.x_position), "distance": t(self.distance), "done": t(self.done),
        }

    def set_extra_state(self, state) -> None:
        """Reset the environments, then put each MuJoCo body back into its saved integration state. Other
        environments restart their episodes (their simulator state is not restored)."""

        def arr(x, dtype=np.float64):
            return (x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)).astype(dtype, copy=True)

        self.envs.reset(seed=self.seed)
        bodies = self._mujoco_envs()
        if bodies is not None and state.get("mj_state") is not None:
            import mujoco

            for b, full in zip(bodies, state["mj_state"], strict=True):
                mujoco.mj_setState(b.model, b.data, arr(full), mujoco.mjtState.mjSTATE_INTEGRATION)
                mujoco.mj_forward(b.model, b.data)
        elif bodies is not None and state["qpos"] is not None:
            for b, qpos, qvel in zip(bodies, state["qpos"], state["qvel"], strict=True):
                b.set_state(arr(qpos), arr(qvel))
        self.x_position = arr(state["x_position"])
        self.distance = arr(state["distance"])
        self.done = arr(state["done"], bool)

    def close(self) -> None:
        self.envs.close()

    def extra_repr(self) -> str:
        return f"{self.env_id!r}, batch={self.batch}, sensors={self.sensors}, n_motors={self.n_motors}"
