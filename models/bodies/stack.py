"""BodyStack: the step of P worlds of bodies (:class:`models.GymWorld`, P ≥ 1) as one program over their P·B bodies.

A world of B bodies is a stack of one: :meth:`models.GymWorld.step` is :meth:`BodyStack.step` of the stack of
that world, and a population of bodies is the stack of its members' worlds. Per step:

1. the motor values a (P, B, m) become the actuators' controls (one affine map for all bodies);
2. the physics advances all P·B bodies in one call (:class:`models.bodies.physics.Physics`, on the worlds'
   ``physics_threads``), or, for an environment whose termination pitorch does not know, each body is stepped
   with its ``env.step``;
3. episodes end as gymnasium ends them, and an ended body is reset through ``env.reset``;
4. the measures' history (x displacements, root path, up-axis, joint angles) and the sensors with their coloured
   noise are computed for all bodies at once, on (P, B, ...) arrays.

Each world keeps its own identity: its environments, seed, noise generator (member k draws its noise from its
own generator, in the order and the shapes of its own run) and its measures, which read member views of the
stack's arrays (:class:`models.bodies.measures.MemberRows`). The stack "adopts" its worlds when it is made,
reset or loaded: their per-body arrays become views of the stack's, so that one NumPy operation updates every
member. Member k's numbers are those of its world stepped alone (``tests/models/test_physics.py``,
``tests/train/test_population.py``).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from pitorch.small import NUMPY_DTYPES

from .environment import NO_TIME_LIMIT
from .measures import MemberRows, Rows
from .muscles import normalize_lengths
from .noise import colored_noise_step, colored_noise_update
from .physics import Physics

__all__ = ["BodyStack"]

def _rows(arrays: list[np.ndarray]) -> np.ndarray:
    """The bodies' arrays as rows of one array, read only: a view of the one body's array, or a stack of several."""
    return arrays[0][None] if len(arrays) == 1 else np.stack(arrays)


def _kind(w) -> tuple:
    """What the worlds of one stack must share: the stack reads world 0's sensors, ranges and time step."""
    j = w.driven
    return (w.env_id, w.batch, w.n_sensors, w.n_motors, w.sensors, w.muscles, w.effector, w.velocities, w.orientation,
            w.velocity_scale, w.dt, tuple(w.low), tuple(w.high), w.actuation, w.servo_kp, w.servo_kv,
            None if j is None else (tuple(j.qpos), tuple(j.qvel), tuple(j.low), tuple(j.high)))


class BodyStack:
    """P worlds of bodies (:class:`models.GymWorld`, all of one kind: the same environment, sensors and batch B)
    behind one world interface with a leading member dimension: ``step(a)`` with a (P, B, m) returns the sensors
    (P, B, n), ``reset()`` resets every world with its own seed.

    Attributes:
        worlds: the P worlds. ``members``: P. ``batch``, ``n_sensors``, ``n_motors``, ``dt``: the worlds'.
        done: (P, B) bools, the bodies whose episode ended in the last step (they were reset).
        physics: the :class:`models.bodies.physics.Physics` of all P·B bodies, or None where the bodies are
            stepped with ``env.step``.
    """

    def __init__(self, worlds):
        self.worlds = list(worlds)
        first = self.worlds[0]
        for k, w in enumerate(self.worlds[1:], 1):
            if _kind(w) != _kind(first):
                raise ValueError(f"world {k} of a BodyStack differs from world 0 in its environment, batch, "
                                 f"sensors, action ranges or time step: such worlds cannot be stepped as one")
        self.members = len(self.worlds)
        self.batch, self.n_sensors, self.n_motors = first.batch, first.n_sensors, first.n_motors
        self.dt = first.dt
        self.bodies = [b for w in self.worlds for b in w.mujoco_envs()] if first.mujoco_envs() is not None else None
        if all(w.physics is not None for w in self.worlds):
            self.physics = first.physics if self.members == 1 else Physics(self.bodies, first.physics.requested)
        else:
            self.physics = None
        P = self.members
        if self.bodies is not None:                   # views of the simulator's own arrays, made once
            data = [b.data for b in self.bodies]
            self._qpos, self._qvel = [d.qpos for d in data], [d.qvel for d in data]
            self._xpos, self._xmat = [d.xpos[1] for d in data], [d.xmat[1] for d in data]
            site = first._site
            self._site = None if site is None else [d.site_xpos[site] for d in data]
            self._lengths = [d.actuator_length for d in data]
        if self.physics is not None:
            self._limits = np.stack([w._limits for w in self.worlds])
            self._ends = [(k, i, end) for k, w in enumerate(self.worlds) for i, end in enumerate(w._ends)]
            self._may_end = bool(self._ends) or bool((self._limits < NO_TIME_LIMIT).any())
        noise = np.array([w.noise for w in self.worlds], dtype=np.float64)
        rate = np.array([w.noise_rate for w in self.worlds], dtype=np.float64)
        self._noisy = np.flatnonzero(noise != 0)
        self._sigma = noise.reshape(P, 1, 1)
        self._rate = rate.reshape(P, 1, 1)
        self._sqrt_rate = np.array([math.sqrt(r) for r in rate]).reshape(P, 1, 1)
        self._coef: dict = {}
        self._noise_key, self._noise_cache = None, None
        self._adopt()

    # -- the worlds' arrays as views of the stack's ----------------------------------------------------------

    def _adopt(self) -> None:
        """Make the worlds' per-body arrays views of (P, B, ...) arrays of the stack (values copied in)."""
        ws = self.worlds
        lengths = {len(w._path) for w in ws}
        if len(lengths) > 1:
            raise ValueError(f"the worlds of this BodyStack have histories of {sorted(lengths)} rows: one of them was "
                             f"stepped or reset on its own; step and reset the stack, not its worlds")
        for name in ("x_position", "distance", "done") + (("_elapsed",) if self.physics is not None else ()):
            shared = np.stack([getattr(w, name) for w in ws])
            setattr(self, name, shared)
            for w, row in zip(ws, shared, strict=True):
                setattr(w, name, row)
        self.color = torch.stack([w.color for w in ws])
        for w, c in zip(ws, self.color.unbind(0), strict=True):
            w.register_buffer("color", c)
        if ws[0].muscles:                  # the running ranges of the muscle lengths, updated in place
            for name in ("length_low", "length_high"):
                shared = torch.stack([getattr(w, name) for w in ws])
                setattr(self, name, shared)
                for w, row in zip(ws, shared.unbind(0), strict=True):
                    w.register_buffer(name, row)
        for name in ("_dx", "_path", "_angles", "_up_z", "_effector"):
            rows = [getattr(w, name) for w in ws]
            shared = Rows((self.members, *rows[0].shape), np.stack([r.array() for r in rows], 1))
            setattr(self, name, shared)
            for k, w in enumerate(ws):
                setattr(w, name, MemberRows(shared, k))
        for w in ws:
            w._stack = self

    def _owns_its_worlds(self) -> bool:
        for w in self.worlds:   # a loop, not all(generator): once per step
            if w._stack is not self:
                return False
        return True

    # -- stepping ---------------------------------------------------------------------------------------------

    @property
    def state(self) -> torch.Tensor:
        return torch.stack([w.state for w in self.worlds])

    @state.setter
    def state(self, value: torch.Tensor) -> None:
        for w, v in zip(self.worlds, value, strict=True):
            w.state = v

    def reset(self) -> torch.Tensor:
        """Reset every world's environments (world k with its own seeds) and return the sensors (P, B, n)."""
        obs = [o for w in self.worlds for o in w.reset_environments()]
        self._adopt()
        w0 = self.worlds[0]
        return self._observe(obs if w0.joints is None and not w0.muscles else None, None)

    def step(self, a: torch.Tensor) -> torch.Tensor:
        """Step the P·B bodies with motor values a (P, B, m) in [−1, 1]; returns s_{t+1}, shape (P, B, n)."""
        P, B, m = self.members, self.batch, self.n_motors
        if not isinstance(a, torch.Tensor) or tuple(a.shape) != (P, B, m):
            shape = tuple(a.shape) if isinstance(a, torch.Tensor) else type(a).__name__
            raise ValueError(f"a must have shape ({P}, {B}, {m}), got {shape}")
        if not self._owns_its_worlds():
            self._adopt()                             # a world was moved (.to) or taken by another stack
        controls = self.worlds[0].prepare_action(a.reshape(P * B, m), P * B)
        if self.physics is None:
            return self._observe(self._env_steps(controls), None)
        unstable = self.physics.step(controls)
        unstable = unstable.reshape(P, B)
        obs = self._ends_and_resets() if self._may_end or self.worlds[0].joints is None else None
        return self._observe(obs, unstable)

    def _env_steps(self, controls: np.ndarray):
        """Each body stepped with its own ``env.step`` (and reset when its episode ends): the observations."""
        obs = []
        for k, w in enumerate(self.worlds):
            infos = []
            for i, env in enumerate(w.envs.envs):
                o, _, terminated, truncated, info = env.step(controls[k * self.batch + i])
                self.done[k, i] = terminated or truncated
                if self.done[k, i]:
                    o, info = env.reset()
                obs.append(o)
                infos.append(info)
            w.info = infos
        return obs

    def _ends_and_resets(self):
        """After the physics: the episodes that end (gymnasium's termination and time limit), their resets through
        ``env.reset``, and the observations where the sensors are the observation vector."""
        done = self.done
        if self._may_end:
            self._elapsed += 1
            np.greater_equal(self._elapsed, self._limits, out=done)
            for k, i, end in self._ends:
                if end(self.worlds[k].mujoco_envs()[i]):
                    done[k, i] = True
        need_obs = self.worlds[0].joints is None
        obs = [] if need_obs else None
        for k, w in enumerate(self.worlds):
            reset_obs = {}
            if done[k].any():
                infos = [{} for _ in range(self.batch)]
                for i in np.flatnonzero(done[k]):
                    reset_obs[i], infos[i] = w.envs.envs[i].reset()
                    self._elapsed[k, i] = 0
                w.info = infos
            if need_obs:   # a body reset in the step senses gymnasium's reset observation (AutoresetMode.SAME_STEP)
                obs.extend(reset_obs[i] if i in reset_obs else w.observation(i) for i in range(self.batch))
        return obs

    # -- sensing and the measures' history --------------------------------------------------------------------

    def _observe(self, obs, unstable: np.ndarray | None) -> torch.Tensor:
        """The step's bookkeeping for all bodies: x displacements, path, up-axis, joint angles, then the sensors."""
        P, B = self.members, self.batch
        if self.bodies is None:
            root, up = np.zeros((P, B, 2)), np.ones((P, B))
        else:
            root = _rows(self._xpos)[:, :2].reshape(P, B, 2)
            up = _rows(self._xmat)[:, 8].reshape(P, B)
        x = root[:, :, 0]
        if len(self._path):                           # a step (the reset's first row has no displacement)
            dx = x - self.x_position
            if self.done.any():
                dx[self.done] = 0.0
            if unstable is not None and unstable.any():
                dx[unstable] = 0.0                    # MuJoCo put the body back at its start: no travel
            np.add(self.distance, dx, out=self.distance)
            self._dx.append(dx)
        self.x_position[...] = x
        self._path.append(root)
        self._up_z.append(up)
        if self._site is not None:
            self._effector.append(_rows(self._site).reshape(P, B, 3))
        return self._sense(obs, unstable)

    def _read(self, obs) -> np.ndarray:
        """The sensors before the noise, a (P, B, n) float64 array."""
        w = self.worlds[0]
        P, B = self.members, self.batch
        if w.muscles:                                  # depRL's normalization by each muscle's running range
            low, high = (x.numpy().reshape(P * B, -1) for x in (self.length_low, self.length_high))
            return normalize_lengths(_rows(self._lengths), low, high).reshape(P, B, -1)
        if w.joints is None:
            return np.asarray(obs, dtype=np.float64)[:, w.sensors].reshape(P, B, -1)
        j = w.joints
        out = j.scale(_rows(self._qpos)[:, j.qpos])
        if w.velocities:
            qvel = _rows(self._qvel)[:, j.qvel]
            out = np.concatenate([out, qvel * w.velocity_scale / j.half], 1)
        if w.up_axis is not None:                     # the torso's tilt, from the root's coordinates in qpos
            out = np.concatenate([out, w.up_axis.up(_rows(self._qpos))], 1)
        return out.reshape(P, B, -1)

    def _sense(self, obs, unstable: np.ndarray | None, record: bool = True) -> torch.Tensor:
        """The sensors with each member's coloured noise, (P, B, n); NaN for the bodies found ``unstable``. Member k
        draws U(0, 1) of shape (B, n) from its own generator, only where its noise is on, as its run alone does."""
        cols = self._read(obs)
        w0 = self.worlds[0]
        if w0.driven is not None and record:
            if w0.joints is not None:                 # the sensed angles come first
                self._angles.append(cols[:, :, :len(w0.joints.names)])
            else:                                     # a muscle body: its driven joints, read from qpos
                self._angles.append(w0.driven.scale(_rows(self._qpos)[:, w0.driven.qpos]).reshape(
                    self.members, self.batch, -1))
        if unstable is not None and unstable.any():
            cols[unstable] = np.nan
        state, color = w0.state, self.color
        if state.dtype in NUMPY_DTYPES and state.is_cpu and color.is_cpu:
            cols = cols.astype(np.float32 if state.dtype == torch.float32 else np.float64, copy=False)
            clean = torch.from_numpy(cols)
            out = clean
            if len(self._noisy):
                rows, un, c, (sqrt_rate, rate, sigma) = self._noise_arrays(color)
                for k in self._noisy:   # torch.rand's numbers: its CPU kernel is this uniform_ (a third of its call)
                    rows[k].uniform_(generator=self.worlds[k].generator)
                if len(self._noisy) == self.members:
                    c[...] = colored_noise_update(c, un, sqrt_rate, rate)   # in place for all members
                    out = torch.from_numpy(cols + sigma * c)
                else:
                    idx = self._noisy
                    c[idx] = colored_noise_update(c[idx], un[idx], sqrt_rate[idx], rate[idx])
                    noisy = cols.astype(np.result_type(cols, c), copy=True)
                    noisy[idx] = cols[idx] + sigma[idx] * c[idx]
                    out = torch.from_numpy(noisy)
        else:                                         # a world moved to another device or dtype: torch ops
            clean = torch.as_tensor(cols, dtype=state.dtype, device=state.device)
            outs = []
            for k, w in enumerate(self.worlds):
                if w.noise == 0:
                    outs.append(clean[k])
                    continue
                self.color[k] = colored_noise_step(self.color[k], w.noise_rate, w.generator)
                outs.append(torch.add(clean[k], self.color[k], alpha=w.noise))
            out = torch.stack(outs)
        for w, s, cl in zip(self.worlds, out.unbind(0), clean.unbind(0), strict=True):
            w.sensed(s, cl)
        return out

    def _noise_arrays(self, color: torch.Tensor):
        """For the noise of the CPU path, kept between steps while ``color`` is the same tensor: the uniforms'
        buffer as each member's (B, n) tensor rows (its generator draws into them) and as a NumPy array, the colour's
        NumPy view and the coefficients (:meth:`_coefficients`)."""
        key = (id(color), color.data_ptr(), color.dtype, tuple(color.shape))
        if self._noise_key != key:
            u = torch.empty(color.shape, dtype=color.dtype, device="cpu")
            c = color.numpy()
            self._noise_cache = (u.unbind(0), u.numpy(), c, self._coefficients(c.dtype))
            self._noise_key = key
        return self._noise_cache

    def _coefficients(self, dtype) -> tuple[np.ndarray, ...]:
        """√r, r and σ per member, (P, 1, 1) in the noise colour's dtype: what a Python float becomes in a NumPy
        operation with an array of that dtype, so that float32 colours round as a single world's do."""
        key = np.dtype(dtype)
        if key not in self._coef:
            self._coef[key] = tuple(x.astype(key) for x in (self._sqrt_rate, self._rate, self._sigma))
        return self._coef[key]

    def sense_again(self) -> torch.Tensor:
        """The sensors of the bodies' current simulator state (a new noise draw), without stepping them."""
        if not self._owns_its_worlds():
            self._adopt()
        w0 = self.worlds[0]
        return self._sense(None if w0.joints is not None or w0.muscles else
                           [w.observation(i) for w in self.worlds for i in range(self.batch)], None, record=False)

    # -- checkpoints ------------------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        return {"members": [w.state_dict() for w in self.worlds]}

    def load_state_dict(self, state: dict) -> None:
        for w, st in zip(self.worlds, state["members"], strict=True):
            w.load_state_dict(st)
        self._adopt()

    def close(self) -> None:
        if self.physics is not None:
            self.physics.close()
        for w in self.worlds:
            w.close()
