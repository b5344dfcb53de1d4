"""MuJoCo bodies advanced by a control step with no gymnasium ``step``: the physics of every body of a step (all
members, all batch rows) in one call, on one thread or on a pool of threads.

gymnasium's ``MujocoEnv.step`` is ``data.ctrl[:] = action``, ``mj_step(model, data, nstep=frame_skip)`` and
``mj_rnePostConstraint`` (forces for the observation), then the observation, the reward and the info, which a
body of the sensorimotor loop does not read. :class:`Physics` does the first two on the bodies' own ``MjData``, so
that positions and velocities are those of ``env.step`` bit for bit (``tests/models/test_physics.py``), at the
cost of the simulator alone. MuJoCo releases Python's global lock inside ``mj_step``: with ``threads`` > 1 the
bodies are split into that many contiguous chunks stepped on a persistent thread pool, and each ``MjData`` still
sees the same operations in the same order, so the numbers do not depend on the number of threads.

gymnasium stays the source of each body: its model and XML, its ``frame_skip``, its reset noise (resets go through
``env.reset``) and its termination. :func:`termination` reads how an environment ends its episodes; where
pitorch does not know that (an environment class outside the table of gymnasium's v5 bodies, a subclass, a
``render_mode="human"``), the world steps that environment with ``env.step`` instead (:class:`models.GymWorld`
chooses once, at construction).

Instability. MuJoCo does not return NaN from a diverging simulation: it warns (``mjWARN_BADQPOS``,
``mjWARN_BADQVEL``, ``mjWARN_BADQACC``) and resets the body to its initial pose (time 0). :meth:`Physics.step`
reports the bodies so reset in the step: those whose time did not advance, and, in the first control step after
t = 0 (where the time cannot tell), those whose warning counters, set to 0 before that step, are no longer 0. The
world turns their sensors into NaN, so that the loop's check of the sensors ends that body's run (a population
drops only that member).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor, wait

import numpy as np

__all__ = ["Physics", "termination", "never", "time_limit", "UNSTABLE_WARNINGS", "auto_threads", "limit_threads",
           "BODIES_PER_THREAD"]

# the classes of gymnasium's v5 bodies and pitorch's own, by how their ``step`` decides ``terminated``, and the
# modules that define them
_NEVER = ("SwimmerEnv", "HalfCheetahEnv", "ReacherEnv", "PusherEnv", "HumanoidStandupEnv", "OveractuatedArmEnv")
_HEALTH = ("HopperEnv", "Walker2dEnv", "AntEnv", "HumanoidEnv")
_MODULES = {"SwimmerEnv": "gymnasium.envs.mujoco.swimmer_v5", "HalfCheetahEnv": "gymnasium.envs.mujoco.half_cheetah_v5",
            "ReacherEnv": "gymnasium.envs.mujoco.reacher_v5", "PusherEnv": "gymnasium.envs.mujoco.pusher_v5",
            "HumanoidStandupEnv": "gymnasium.envs.mujoco.humanoidstandup_v5",
            "HopperEnv": "gymnasium.envs.mujoco.hopper_v5", "Walker2dEnv": "gymnasium.envs.mujoco.walker2d_v5",
            "AntEnv": "gymnasium.envs.mujoco.ant_v5", "HumanoidEnv": "gymnasium.envs.mujoco.humanoid_v5",
            "OveractuatedArmEnv": "pitorch.models.bodies.arm"}


def never(env) -> bool:
    """The termination of a body that never ends its episode (its ``step`` returns ``terminated=False``)."""
    return False


def _unhealthy(env) -> bool:
    """gymnasium's own rule of its health-terminated bodies: ``(not is_healthy) and terminate_when_unhealthy``."""
    return (not env.is_healthy) and env._terminate_when_unhealthy


def termination(env):
    """How the MuJoCo environment ``env`` (an ``unwrapped`` gymnasium env) decides ``terminated`` after its physics,
    as a function of it; or None where pitorch cannot tell without calling its ``step``.

    Known are the classes of gymnasium's v5 bodies and pitorch's overactuated arm, exactly (not their subclasses,
    which may step differently): Swimmer, HalfCheetah, Reacher, Pusher, HumanoidStandup and the arm never
    terminate; Hopper, Walker2d, Ant and Humanoid
    terminate when ``is_healthy`` fails and ``terminate_when_unhealthy`` is on. A body that renders in its step
    (``render_mode="human"``) is not stepped past gymnasium either."""
    import importlib

    name = type(env).__name__
    if name not in _MODULES or getattr(env, "render_mode", None) == "human":
        return None
    try:
        cls = getattr(importlib.import_module(_MODULES[name]), name)
    except (ImportError, AttributeError):
        return None
    if type(env) is not cls:
        return None
    return never if name in _NEVER else _unhealthy


def time_limit(env) -> int | None:
    """The ``max_episode_steps`` of gymnasium's ``TimeLimit`` wrapper around ``env`` (a made env), or None."""
    from gymnasium.wrappers import TimeLimit

    while env is not None:
        if isinstance(env, TimeLimit):   # its public spec carries its own limit (an env made by gymnasium.make)
            spec = env.spec
            return None if spec is None or spec.max_episode_steps is None else int(spec.max_episode_steps)
        env = getattr(env, "env", None)
    return None


UNSTABLE_WARNINGS = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC")
"""MuJoCo's warnings of a diverging simulation (it resets the body when it raises them)."""


BODIES_PER_THREAD = 32
"""``threads=0`` (auto) gives one physics thread per this many bodies: measured on two cores (``python -m
benchmarks --sections bodies``), 2 threads are 1.3× faster than 1 for 64 swimmers, 1.4× for 256, but slower for 8
(the pool's hand-off costs more than half of 4 bodies' physics)."""

_cap: int | None = None


def limit_threads(n: int | None) -> None:
    """Cap the threads that ``threads=0`` (auto) may take in this process (None: the machine's CPUs). A Ray Tune
    trial calls it with its ``--cpus-per-trial``."""
    global _cap
    _cap = None if n is None else max(1, int(n))


def _usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, which containers and ``taskset`` narrow)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:            # not on Linux
        return os.cpu_count() or 1


def auto_threads(bodies: int) -> int:
    """The physics threads of ``threads=0`` for this many bodies: one per :data:`BODIES_PER_THREAD`, at least
    one, at most the CPUs (or the cap of :func:`limit_threads`)."""
    cap = _cap if _cap is not None else _usable_cpus()
    return max(1, min(cap, bodies // BODIES_PER_THREAD))


class Physics:
    """Advance MuJoCo bodies, each a ``(model, data)`` pair with its ``frame_skip``, by one control step.

    ``step(ctrl)`` with ctrl (N, nu) sets each body's ``data.ctrl`` and calls ``mj_step(model, data, frame_skip)``;
    it returns the (N,) bools of the bodies that MuJoCo found unstable in this step (:data:`UNSTABLE_WARNINGS`).

    Args:
        bodies: the unwrapped gymnasium MuJoCo environments (``.model``, ``.data``, ``.frame_skip``).
        threads: the number of threads asked for (1: a plain loop in this thread; 0: :func:`auto_threads`); the
            pool never has more threads than there are bodies. Results do not depend on it.

    Attributes:
        requested: ``threads`` as given (a stack of worlds builds its physics with it). ``threads``: the resolved
            number (``auto_threads`` for 0), before the cap by the number of bodies.
    """

    def __init__(self, bodies, threads: int = 1):
        import mujoco

        self.models = [b.model for b in bodies]
        self.datas = [b.data for b in bodies]
        self.skips = [int(b.frame_skip) for b in bodies]
        self._dt = [float(m.opt.timestep) for m in self.models]
        self.requested = int(threads)              # as asked: a stack of worlds builds its physics with it
        self.threads = auto_threads(len(self.datas)) if self.requested == 0 else max(1, self.requested)
        chunks = min(self.threads, len(self.datas))
        self._warn = [int(getattr(mujoco.mjtWarning, w)) for w in UNSTABLE_WARNINGS]
        self._mj_step = mujoco.mj_step
        self._pool = None              # made at the first step: a world stepped only through a stack needs none
        bounds = np.linspace(0, len(self.datas), chunks + 1).round().astype(int)
        self._chunks = [range(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        self._bad = np.zeros(len(self.datas), dtype=bool)

    def __len__(self) -> int:
        return len(self.datas)

    def _run(self, idx: range, ctrl: np.ndarray) -> None:
        """Step the bodies ``idx``. A MuJoCo reset inside ``mj_step`` sets the time back to 0, so a body whose time
        did not advance by at least half a substep was found unstable; in the first control step after t = 0
        (where that cannot be told from the time) the warning counters decide: they are set to 0 before the
        step (a reset zeroes them and counts the new warning, so only a zero start tells a second reset)."""
        step, models, datas, skips, bad, dts, warn = (self._mj_step, self.models, self.datas, self.skips, self._bad,
                                                     self._dt, self._warn)
        for i in idx:
            d = datas[i]
            t0 = d.time
            early = t0 < skips[i] * dts[i]
            if early:
                d.warning.number[warn] = 0
            d.ctrl[:] = ctrl[i]
            step(models[i], d, skips[i])
            bad[i] = d.time < t0 + 0.5 * dts[i] or (early and bool(d.warning.number[warn].any()))

    def step(self, ctrl: np.ndarray) -> np.ndarray:
        """Set the controls (N, nu) and advance every body by its frame_skip; the (N,) bools of unstable bodies."""
        if len(self._chunks) == 1:
            self._run(self._chunks[0], ctrl)
        else:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(len(self._chunks), thread_name_prefix="pitorch-physics")
            futures = [self._pool.submit(self._run, idx, ctrl) for idx in self._chunks]
            wait(futures)                 # every chunk has finished its mj_step before an error is raised
            for f in futures:
                f.result()
        return self._bad

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
