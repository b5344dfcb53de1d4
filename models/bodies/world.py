"""GymWorld: gymnasium environments (MuJoCo bodies among them) as batched worlds of the sensorimotor loop.

The optional extra ``mujoco`` (``pip install 'pitorch[mujoco]'``, i.e. ``gymnasium[mujoco]``) provides them;
without it, constructing a GymWorld raises :class:`models.bodies.MissingExtraError` naming the extra.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from pitorch.checks import check_int, check_number

from .environment import NO_TIME_LIMIT, MissingExtraError, accepts, default_gl, gymnasium_module
from .joints import RootFreedom, root_freedom
from .measures import EFFECTOR_CELL, CellCounter, Rows, joint_amplitude, joint_spread, speed, upright, visited_cells
from .muscles import provider_module, quiet_making
from .physics import Physics, never, termination, time_limit
from .sensing import choose_sensors
from .servo import ACTUATIONS, SERVO_KP, SERVO_KV, servo_bodies
from .state import load_world_state, mujoco_envs, world_state

__all__ = ["GymWorld", "NO_TERMINATION"]

NO_TERMINATION = {"terminate_when_unhealthy": False, "min_height": -float("inf"), "max_rot": float("inf"),
                  "far_th": float("inf")}
"""The environment keywords that switch its episode's end off, each passed where the environment's class takes it
and the caller did not set it: gymnasium's health termination (Hopper, Ant, ...), MyoSuite's walker's fall
(``min_height``, ``max_rot``) and its reachers' distance (``far_th``)."""


def _float64_array(a: torch.Tensor) -> np.ndarray:
    """``a`` as a float64 NumPy array (a view of a CPU float64 tensor, else a copy)."""
    a = a.detach()
    return a.numpy() if a.is_cpu and a.dtype == torch.float64 else a.cpu().double().numpy()


class GymWorld(nn.Module):
    r"""A batch of B gymnasium environments (a sync vector env) seen through a sensor selection.

    ``step(a)`` takes motor values a ∈ [−1, 1]^m (a tanh controller's range), maps them affinely onto the
    action space's bounds, steps all B environments and returns the sensors s_{t+1}, shape (B, n).

    Sensing (docs/bodies.md, "How a body is sensed"). For a MuJoCo body the default sensors are the angles of the joints
    that the actuators drive, scaled to [−1, 1] by each joint's range, both read from the MuJoCo model
    (:func:`joint_sensors`), so any body with hinge actuators works without an index table (a joint driven by
    several actuators is one sensor); a muscle body (MyoSuite, every actuator a MuJoCo muscle) senses its
    muscles' lengths instead (``sensors="muscles"``, its default), each normalized by its running range as depRL
    does (:func:`models.bodies.muscles.normalize_lengths`); ``velocities``
    adds the joint velocities times ``velocity_scale`` seconds over the half range (the fraction of the half
    range crossed in that time); ``orientation`` adds the torso's tilt: the up-axis of the root body in world
    coordinates, computed from the root's own coordinates in qpos (its x and z components for a planar runner,
    x, y and z for a free root; each in [−1, 1]; :func:`models.bodies.joints.up_axis`). Coloured
    sensor noise of strength σ (``noise``) and rate r (``noise_rate``)
    is added on top: s ← s + σ n with n ← n + √r U(−1, 1) − r n per step
    (:func:`models.bodies.noise.colored_noise_step`).

    Physics. A MuJoCo body of gymnasium's v5 classes is advanced by :class:`models.bodies.physics.Physics`:
    ``data.ctrl`` and ``mj_step`` × frame_skip on the body's own ``MjData``, without gymnasium's ``step`` (the
    observation, the reward, the info), so that its positions are those of ``env.step`` bit for bit at the cost
    of the simulator alone; ``physics_threads`` > 1 steps the bodies on a thread pool (same numbers). Its episode
    ends as gymnasium's would (:func:`models.bodies.physics.termination`, the ``TimeLimit``), and it is reset
    through ``env.reset``. Any other environment (a MyoSuite body among them: its step maps the motor values
    onto the muscles' excitations and integrates their activation dynamics) is stepped with its own ``env.step``
    (chosen once, here). A body
    that MuJoCo finds unstable (it warns and resets it) gets NaN sensors for that step, which ends its run.

    Continuity. By default no body is reset by gymnasium's time limit during a run (``max_episode_steps``
    "never"), and a body class with a health termination (``terminate_when_unhealthy``, e.g. Ant, Hopper)
    gets it switched off, as do MyoSuite's fall and distance terminations (:data:`NO_TERMINATION`). An episode
    that still ends is reset inside the vector env in the same step (``AutoresetMode.SAME_STEP``): its s_{t+1} is
    the new first observation and ``done`` marks it, so that the loop does not learn the forward model across the
    reset.

    Args:
        env_id: a registered gymnasium id with Box observation and action spaces, e.g. ``"Swimmer-v5"``.
        batch: number of environments B.
        seed: seeds the B environments (seed, seed + 1, ...) at ``reset``.
        sensors: ``"joints"`` (default for MuJoCo bodies), ``"muscles"`` (the normalized muscle lengths; default
            for muscle bodies), ``"observation"`` (the env's observation vector; the default for other
            environments) or a list of observation indices.
        velocities: with joint sensors, add the scaled joint velocities (n = 2m).
        orientation: with joint sensors, add the root body's up-axis (2 or 3 sensors, after the velocities); for a
            body whose root tilts (HalfCheetah, Hopper, Ant; not the Swimmer).
        velocity_scale: seconds; a joint velocity enters as qvel · velocity_scale / half range.
        noise: strength σ ≥ 0 of the coloured sensor noise (0: none).
        noise_rate: its rate r ∈ (0, 1] (LpzRobots' default colour is 0.1; 1 is white noise).
        generator: source of the sensor noise (a seeded ``torch.Generator`` reproduces it).
        env_kwargs: passed to the environment (e.g. ``max_episode_steps``, ``xml_file``,
            ``render_mode``, the overactuated arm's ``actuators_per_joint``); kept as :attr:`env_kwargs`.
        physics_threads: threads that step the MuJoCo bodies (1: a plain loop; 0: one per 32 bodies, see
            :func:`models.bodies.physics.auto_threads`; the results do not depend on it).
        effector: the name of a MuJoCo site (a hand, a foot) whose position each step records, for
            :meth:`effector_coverage`; None: none.
        actuation: ``"torque"`` (the body's own motors, default) or ``"servo"``: each actuator a PD position servo
            on its hinge within the motor's torque range, a motor value a target angle across the joint's range
            (LpzRobots' motors; :mod:`models.bodies.servo`); ``servo_kp``, ``servo_kv``: its gains (there).

    Attributes:
        done: (B,) bool, the copies reset in the last step. ``info``: the info of the last reset (the vector
            env's dict) or step (a list of the B environments' dicts): where ``env.step`` steps the bodies, every
            step's; else that of the last step in which a body ended its episode (the reset's info for the bodies
            reset then, empty dicts for the others).
        physics: the :class:`models.bodies.physics.Physics` of the B bodies, or None where ``env.step`` steps
            them.
        joints: the :class:`JointSensors` (joint sensing only). ``driven``: the joints whose angles the measures
            read (the sensed joints; for a muscle body the hinges its muscles cross,
            :func:`models.bodies.joints.driven_joints`). ``muscles``: whether the sensors are muscle lengths.
            ``dt``: simulated seconds per step.
        root: the :class:`models.bodies.joints.RootFreedom` of a MuJoCo body (the ground axes of its coverage,
            whether it can tilt), read from its root joints.
        x_position: (B,) numpy array, the x position of each body's root (``data.xpos[1]``).
        distance: (B,) numpy array, the x distance travelled, summed over steps within episodes.
        clean: (B, n) the last sensors before the noise.
    """

    def __init__(self, env_id: str, batch: int = 1, *, seed: int = 0, sensors: str | list[int] | None = None,
                 velocities: bool = False, orientation: bool = False, velocity_scale: float = 0.1, noise: float = 0.0,
                 noise_rate: float = 0.1, generator: torch.Generator | None = None,
                 env_kwargs: dict | None = None, physics_threads: int = 0, effector: str | None = None,
                 actuation: str = "torque", servo_kp: float = SERVO_KP, servo_kv: float = SERVO_KV):
        super().__init__()
        self._stack = None                  # the BodyStack whose arrays this world's are views of (it steps it)
        self._cells, self._effector_cells = None, {}   # the coverage counters, made at their first call
        default_gl()
        gym = gymnasium_module()
        batch = check_int(batch, "batch")
        noise = check_number(noise, "noise", 0.0, low_open=False)
        noise_rate = check_number(noise_rate, "noise_rate", 0.0, 1.0)
        velocity_scale = check_number(velocity_scale, "velocity_scale", 0.0)
        physics_threads = check_int(physics_threads, "physics_threads", 0)
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        if actuation not in ACTUATIONS:
            raise ValueError(f"actuation must be one of {', '.join(ACTUATIONS)}, got {actuation!r}")
        servo_kp = check_number(servo_kp, "servo_kp", 0.0)
        servo_kv = check_number(servo_kv, "servo_kv", 0.0, low_open=False)
        self.actuation, self.servo_kp, self.servo_kv = actuation, servo_kp, servo_kv
        if effector is not None and not isinstance(effector, str):
            raise ValueError(f"effector must be a site name or None, got {effector!r}")
        provider_module(env_id)
        kwargs = dict(env_kwargs or {})
        kwargs.setdefault("max_episode_steps", NO_TIME_LIMIT)
        for name, value in NO_TERMINATION.items():
            if name not in kwargs and accepts(env_id, gym, name):
                kwargs[name] = value
        try:
            with quiet_making(env_id):
                self.envs = gym.make_vec(env_id, num_envs=batch, vectorization_mode="sync",
                                         vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
                                         **kwargs)
        except gym.error.DependencyNotInstalled as exc:
            raise MissingExtraError(f"{env_id} needs a dependency that is not installed ({exc}); install "
                                    f"pip install 'pitorch[mujoco]'") from exc
        except gym.error.Error as exc:
            raise ValueError(f"env_id {env_id!r} cannot be made: {exc}") from exc
        except TypeError as exc:          # a keyword the environment does not take (another body's env_kwargs)
            raise ValueError(f"env_id {env_id!r} cannot be made with env_kwargs {sorted(kwargs)}: {exc}") from exc
        try:
            self._setup(gym, env_id, sensors, velocities, orientation, effector)
            self._choose_physics(physics_threads)
        except BaseException:
            self.envs.close()
            raise
        self.env_id, self.batch, self.seed = env_id, batch, int(seed)
        self.env_kwargs = dict(env_kwargs or {})     # as given (a copy of a body is made with them)
        self.velocities, self.velocity_scale = bool(velocities), float(velocity_scale)
        self.orientation = bool(orientation)
        self.noise, self.noise_rate, self.generator = float(noise), float(noise_rate), generator
        # batch-last in memory (see models.tensors.affine); after a step the state is a row of the stack's (P, B, n)
        # output, and the loop reads the stack's state, so a resumed run computes with the layouts of an
        # uninterrupted one
        self.register_buffer("state", torch.zeros(self.n_sensors, batch, dtype=torch.float64).mT)
        self.register_buffer("color", torch.zeros(batch, self.n_sensors, dtype=torch.float64))
        if self.muscles:     # the running range of each body's muscle lengths (float64: the simulator's lengths)
            self.register_buffer("length_low", torch.full((batch, self.n_sensors), float("inf"), dtype=torch.float64))
            self.register_buffer("length_high", torch.full((batch, self.n_sensors), -float("inf"),
                                                           dtype=torch.float64))
        self.clean = self.state
        self.info: dict = {}
        self._new_history()

    def _setup(self, gym, env_id, sensors, velocities, orientation, effector) -> None:
        obs_space, act_space = self.envs.single_observation_space, self.envs.single_action_space
        Box = gym.spaces.Box
        if not isinstance(obs_space, Box) or not isinstance(act_space, Box):
            raise ValueError(f"GymWorld needs Box observation and action spaces; {env_id} has "
                             f"{type(obs_space).__name__} and {type(act_space).__name__}")
        bodies = self.mujoco_envs()
        self.root = root_freedom(bodies[0].model) if bodies is not None else RootFreedom((), False)
        for name, value in vars(choose_sensors(bodies, env_id, obs_space.shape[0], sensors, velocities, orientation,
                                               effector)).items():
            setattr(self, name, value)
        self.n_motors = act_space.shape[0]
        self.low = np.asarray(act_space.low, dtype=np.float64)
        self.high = np.asarray(act_space.high, dtype=np.float64)
        if not (np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high))):
            raise ValueError(f"the action space of {env_id} must be bounded, got low={self.low}, high={self.high}")
        self.dt = float(getattr(bodies[0], "dt", 1.0)) if bodies is not None else 1.0
        if self.actuation == "servo":
            self.low, self.high = servo_bodies(bodies, self.servo_kp, self.servo_kv, env_id)

    def _choose_physics(self, threads: int) -> None:
        """Step the bodies with :class:`Physics` where every one's termination is known, else with ``env.step``."""
        bodies = self.mujoco_envs()
        ends = [termination(b) for b in bodies] if bodies is not None else [None]
        self.physics = None
        if any(e is None for e in ends):
            return
        self.physics = Physics(bodies, threads)
        self._ends = ends if any(e is not never for e in ends) else []   # []: no body can terminate
        limits = [time_limit(env) for env in self.envs.envs]
        self._limits = np.array([NO_TIME_LIMIT if x is None else x for x in limits], dtype=np.int64)

    def reset(self) -> torch.Tensor:
        """Reset all B environments (seeds seed … seed + B − 1) and return the sensors, shape (B, n)."""
        return self._solo().reset()[0]

    def reset_environments(self):
        """The environments' part of :meth:`reset` (a :class:`models.bodies.stack.BodyStack` senses after it):
        the vector env reset with the world's seeds, fresh histories and noise colour; the B observations."""
        obs, info = self.envs.reset(seed=self.seed)
        self.info = info
        self._stack = None             # the arrays below are new: a stack adopts them again
        self._new_history()
        self.color = torch.zeros_like(self.color)
        if self.muscles:
            self.length_low = torch.full_like(self.length_low, float("inf"))
            self.length_high = torch.full_like(self.length_high, -float("inf"))
        return list(obs)

    def observation(self, i: int) -> np.ndarray:
        """Body i's observation vector as its ``env.step`` computes it (``mj_rnePostConstraint`` first: the
        contact forces that some observations include)."""
        import mujoco

        body = self.mujoco_envs()[i]
        mujoco.mj_rnePostConstraint(body.model, body.data)
        return body._get_obs()

    def _apply(self, fn, recurse=True):
        """``Module.to`` and friends replace the buffers: the stack that stepped this world adopts them again."""
        self._stack = None
        return super()._apply(fn, recurse)

    def sensed(self, state: torch.Tensor, clean: torch.Tensor) -> None:
        """Take the sensors that the stepping :class:`models.bodies.stack.BodyStack` computed for this world: s_t
        with its noise (the ``state`` buffer) and without it (``clean``). A stack of P worlds makes P of these calls
        per step, so the module writes its own buffer and attribute dicts: ``nn.Module.__setattr__`` costs 5.7 µs
        a call here, ``register_buffer`` 3 µs, the dict write 0.2 µs."""
        self._buffers["state"] = state
        self.__dict__["clean"] = clean

    def _solo(self):
        """The stack of this world alone, which steps it (made again when another stack has adopted the world)."""
        from .stack import BodyStack

        stack = self._stack
        if stack is None or stack.members != 1:
            stack = BodyStack([self])
        return stack

    def scale_action(self, a: torch.Tensor | np.ndarray) -> np.ndarray:
        """Map a ∈ [−1, 1]^m (clipped) affinely onto [low, high] of the action space."""
        if isinstance(a, torch.Tensor):
            a = _float64_array(a)
        a = np.minimum(np.maximum(a, -1.0), 1.0)
        return (self.low + (a + 1.0) * 0.5 * (self.high - self.low)).astype(np.float32)

    def step(self, a: torch.Tensor) -> torch.Tensor:
        """Step the B environments with motor values a (B, m) in [−1, 1]; returns s_{t+1}, shape (B, n).

        MuJoCo bodies go through :attr:`physics` (no gymnasium ``step``); other environments are stepped with
        their own ``env.step``. A body whose episode ends is reset in the same step (what gymnasium's
        ``AutoresetMode.SAME_STEP`` does). The step is that of the stack of this world alone
        (:class:`models.bodies.stack.BodyStack`), the program that steps a population of worlds too."""
        if not isinstance(a, torch.Tensor) or tuple(a.shape) != (self.batch, self.n_motors):
            shape = tuple(a.shape) if isinstance(a, torch.Tensor) else type(a).__name__
            raise ValueError(f"a must have shape ({self.batch}, {self.n_motors}), got {shape}")
        return self._solo().step(a[None])[0]

    def sense_again(self) -> torch.Tensor:
        """The sensors of the bodies' current simulator state, with a new noise draw (after the state was set from
        outside, e.g. a copy of another body); also stored as :attr:`state`."""
        return self._solo().sense_again()[0]

    def prepare_action(self, a: torch.Tensor, rows: int | None = None) -> np.ndarray:
        """The checked motor values a (B, m) as the actuators' controls (B, m) (:meth:`scale_action`); ``rows``
        other than B checks a (rows, m), the bodies of several worlds of this kind at once."""
        rows = self.batch if rows is None else rows
        if not isinstance(a, torch.Tensor) or tuple(a.shape) != (rows, self.n_motors):
            shape = tuple(a.shape) if isinstance(a, torch.Tensor) else type(a).__name__
            raise ValueError(f"a must have shape ({rows}, {self.n_motors}), got {shape}")
        motors = _float64_array(a)
        if not np.isfinite(motors).all():
            raise ValueError("a must be finite, found NaN or inf in the motor values")
        return self.scale_action(motors)

    # -- measures of behaviour ------------------------------------------------------------------------------

    def _new_history(self) -> None:
        """Fresh per-body arrays: the episode ends, the time-limit counters, the root's x, the distance, and the
        measures' per-step rows."""
        self.done = np.zeros(self.batch, dtype=bool)
        if self.physics is not None:
            self._elapsed = np.zeros(self.batch, dtype=np.int64)   # steps into each body's episode
        self.x_position = np.zeros(self.batch)
        self.distance = np.zeros(self.batch)
        m = len(self.driven.names) if self.driven is not None else 0
        self._dx = Rows((self.batch,))           # per step: x displacement of each body (0 across a reset)
        self._path = Rows((self.batch, 2))       # per step: (B, 2) root x, y
        self._angles = Rows((self.batch, m))     # per step: (B, m) scaled joint angles, before the noise
        self._up_z = Rows((self.batch,))         # per step: (B,) z component of the root's up-axis
        self._effector = Rows((self.batch, 3))   # per step: (B, 3) the effector site's position (when named)

    @property
    def steps_taken(self) -> int:
        return len(self._dx)

    def speed(self, window: int) -> float:
        """|Δx| over the last ``window`` steps per simulated second, mean over bodies (m/s):
        :func:`models.bodies.measures.speed`."""
        return speed(self._dx, window, self.dt)

    def joint_spread(self, window: int) -> float:
        """Over the last ``window`` steps, the standard deviation of each driven joint's angle as a fraction of
        its range, mean over joints and bodies: :func:`models.bodies.measures.joint_spread`."""
        return joint_spread(self._angles, window)

    def effector_coverage(self, cell: float = EFFECTOR_CELL) -> float:
        """The distinct cells of side ``cell`` (2 cm) that the effector site visited over the run, mean over
        bodies: :func:`models.bodies.measures.effector_coverage` (0 without an effector), counted incrementally
        (:class:`models.bodies.measures.CellCounter`)."""
        if self.effector is None:
            return 0.0
        counters = self._effector_cells
        if cell not in counters:                   # counted incrementally, as the root's coverage
            counters[cell] = CellCounter((0, 1, 2), cell)
        return counters[cell].count(self._effector)

    def effector_positions(self) -> np.ndarray:
        """(steps + 1, B, 3): the effector site's positions since the reset (empty without an effector)."""
        return self._effector.array().copy()

    def joint_amplitude(self, window: int) -> float:
        """Standard deviation of the scaled joint angles over the last ``window`` steps:
        :func:`models.bodies.measures.joint_amplitude`."""
        return joint_amplitude(self._angles, window)

    def coverage(self) -> float:
        """Distinct 1 m cells visited by the roots over the run (x, y; x alone for a planar runner), mean over
        bodies: :func:`models.bodies.measures.coverage` (0 for a body without a root that travels), counted
        incrementally (:class:`models.bodies.measures.CellCounter`)."""
        if self._cells is None:
            self._cells = CellCounter(self.root.ground)
        return self._cells.count(self._path)

    def visited_cells(self) -> list[np.ndarray]:
        """Per body, the cells behind :meth:`coverage` (:func:`models.bodies.measures.visited_cells`)."""
        return visited_cells(self._path.array(), self.root.ground)

    def upright(self) -> float:
        """The fraction of the run's steps with the root's up-axis above the horizontal, mean over bodies
        (:func:`models.bodies.measures.upright`); meaningful where ``root.tilts``."""
        return upright(self._up_z)

    def path(self) -> np.ndarray:
        """(steps + 1, B, 2): the x, y path of each body's root since the reset."""
        return self._path.array().copy()

    # -- checkpoints: MuJoCo bodies of a sync vector env restore their exact simulator state ----------------

    def mujoco_envs(self):
        """The B MuJoCo environments behind the vector env (None for other environments), found once: they are
        read on every step (sensors, root positions)."""
        if not hasattr(self, "_bodies"):
            self._bodies = mujoco_envs(self.envs)
        return self._bodies

    def get_extra_state(self):
        """Tensors and plain Python values only, so that a checkpoint loads with ``torch.load(...,
        weights_only=True)``: :func:`models.bodies.state.world_state`."""
        return world_state(self)

    def set_extra_state(self, state) -> None:
        """Reset the environments, then put each MuJoCo body back into its saved integration state, and the
        measures' history with it: :func:`models.bodies.state.load_world_state`."""
        load_world_state(self, state)

    def close(self) -> None:
        if self.physics is not None:
            self.physics.close()
        self.envs.close()

    def extra_repr(self) -> str:
        what = f"joints={self.joints.names}" if self.joints is not None else \
            "sensors='muscles'" if self.muscles else f"sensors={self.sensors}"
        return (f"{self.env_id!r}, batch={self.batch}, {what}, n_motors={self.n_motors}, noise={self.noise}, "
                f"noise_rate={self.noise_rate}")
