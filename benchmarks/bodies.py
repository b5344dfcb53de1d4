"""Bodies at the physics' own speed: TiPI populations of MuJoCo bodies against the raw physics of the same bodies.

Measured side by side, in interleaved blocks, for each body and P:

* **the raw physics**, with the same uniform random controls for every way of stepping (µs per body-step):
  a plain Python loop of ``mj_step`` × frame_skip over one ``MjData`` per body on one thread (**the floor**);
  :class:`models.bodies.physics.Physics` on 1 thread and on all the machine's threads (its thread pool); and
  ``mujoco.rollout`` on 1 and on all threads, with the full physics state in and out (rollout does not carry the
  solver's warm start from one call to the next, so it is timed here but not used);
* **a TiPI population** of P bodies (one body per member, as a seed study runs them), through
  :class:`train.loop.Loop` with logging, at ``physics_threads`` 1 and 2: env-steps/s (body-steps per second of
  the loop's own clock) and its ratio to the rate of **its own physics**: the controls that the population
  applied in a block are recorded, with the bodies' states at its start, and replayed on copies of the bodies by a
  plain one-thread loop of ``mj_step`` (the same bodies, states and controls: exactly the physics the loop did;
  a TiPI swimmer that swings to its joint limits costs MuJoCo more per step than one under random controls).

A single body (P = 1) is also compared with the bare ``gymnasium.make("Swimmer-v5").step`` rate, the baseline of
the earlier table "one body".
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time

import numpy as np

from .population import TimedPopulation, bench_config
from .timing import ratio

__all__ = ["bodies_section", "raw_physics", "bodies_figure", "plain_seconds"]

_EXPERIMENT = {"Swimmer-v5": "swimmer", "HalfCheetah-v5": "halfcheetah"}


def _bodies(env_id: str, n: int, seed: int):
    import gymnasium

    from pitorch.models.bodies import NO_TIME_LIMIT

    envs = [gymnasium.make(env_id, max_episode_steps=NO_TIME_LIMIT) for _ in range(n)]
    for i, e in enumerate(envs):
        e.reset(seed=seed + i)
    return envs


def plain_seconds(bodies, controls) -> float:
    """s per body-step of a plain one-thread loop ``data.ctrl[:] = u; mj_step(model, data, frame_skip)`` over
    ``bodies`` ((model, data, frame_skip) triples) for each step's controls (N, nu) in ``controls``."""
    import mujoco

    step = mujoco.mj_step
    t0 = time.perf_counter()
    for c in controls:
        for (m, d, skip), u in zip(bodies, c, strict=True):
            d.ctrl[:] = u
            step(m, d, skip)
    return (time.perf_counter() - t0) / (len(controls) * len(bodies))


class RawPhysics:
    """N bodies of one kind stepped with fixed uniform random controls in the ways listed in the module's doc."""

    def __init__(self, env_id: str, n: int, steps: int, seed: int = 0):
        import mujoco
        from mujoco import rollout

        from pitorch.models.bodies.physics import Physics

        self.envs = _bodies(env_id, n, seed)
        bodies = [e.unwrapped for e in self.envs]
        self.model, self.datas = bodies[0].model, [b.data for b in bodies]
        self.skip = int(bodies[0].frame_skip)
        low, high = self.model.actuator_ctrlrange.T
        rng = np.random.default_rng(seed)
        self.controls = rng.uniform(low, high, size=(steps, n, self.model.nu))
        self.threads = max(2, os.cpu_count() or 1)
        self.physics = {1: Physics(bodies, 1), self.threads: Physics(bodies, self.threads)}
        self.rollouts = {1: rollout.Rollout(nthread=1), self.threads: rollout.Rollout(nthread=self.threads)}
        self.scratch = {k: [mujoco.MjData(self.model) for _ in range(k)] for k in self.rollouts}
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.state = np.stack([self._get(d) for d in self.datas])
        self.n = n

    def _get(self, d):
        import mujoco

        out = np.empty(mujoco.mj_stateSize(self.model, self.spec))
        mujoco.mj_getState(self.model, d, out, self.spec)
        return out

    def plain(self) -> float:
        return plain_seconds([(self.model, d, self.skip) for d in self.datas], self.controls)

    def pitorch(self, threads: int) -> float:
        physics = self.physics[threads]
        t0 = time.perf_counter()
        for c in self.controls:
            physics.step(c)
        return (time.perf_counter() - t0) / (len(self.controls) * self.n)

    def rollout(self, threads: int) -> float:
        r = self.rollouts[threads]
        models = [self.model] * self.n
        data = self.scratch[threads]       # rollout's per-thread scratch data (it sets each state from `state`)
        out = np.empty((self.n, self.skip, self.state.shape[1]))
        sensors = np.empty((self.n, self.skip, self.model.nsensordata))
        state = self.state.copy()
        t0 = time.perf_counter()
        for c in self.controls:
            r.rollout(models, data, state, c[:, None, :], nstep=self.skip, state=out, sensordata=sensors)
            state[...] = out[:, -1]
        return (time.perf_counter() - t0) / (len(self.controls) * self.n)

    def close(self) -> None:
        for p in self.physics.values():
            p.close()
        for r in self.rollouts.values():
            r.close()
        for e in self.envs:
            e.close()


def raw_physics(env_id: str, n: int, *, steps: int = 200, repeats: int = 3, seed: int = 0) -> dict:
    """µs per body-step of N bodies in each way of stepping (median of interleaved repeats)."""
    raw = RawPhysics(env_id, n, steps, seed)
    ways = {"plain loop, 1 thread": raw.plain, "Physics, 1 thread": lambda: raw.pitorch(1),
            f"Physics, {raw.threads} threads": lambda: raw.pitorch(raw.threads),
            "rollout, 1 thread": lambda: raw.rollout(1),
            f"rollout, {raw.threads} threads": lambda: raw.rollout(raw.threads)}
    samples: dict[str, list[float]] = {k: [] for k in ways}
    try:
        for _ in range(repeats):
            for k, fn in ways.items():
                samples[k].append(fn())
    finally:
        raw.close()
    return {"env_id": env_id, "bodies": n, "us_per_body_step": {k: 1e6 * statistics.median(v)
                                                                 for k, v in samples.items()}}


class Replay:
    """The physics of a population's block, recorded (the bodies' integration states at its start and the
    controls of every step) and replayed by a plain one-thread ``mj_step`` loop on copies of the bodies."""

    def __init__(self, stack):
        self.stack, self.controls = stack, []
        self._step = stack.physics.step

    def __enter__(self):
        from pitorch.models.bodies.state import integration_state

        self.states = [integration_state(b) for b in self.stack.bodies]
        self.controls = []

        def recording(ctrl):
            self.controls.append(np.array(ctrl, copy=True))
            return self._step(ctrl)

        self.stack.physics.step = recording
        return self

    def __exit__(self, *exc):
        del self.stack.physics.step                   # the instance attribute: the class's method again

    def plain(self) -> float:
        """s per body-step of the recorded block, replayed."""
        import mujoco

        bodies = self.stack.bodies
        datas = [mujoco.MjData(b.model) for b in bodies]
        for b, d, st in zip(bodies, datas, self.states, strict=True):
            mujoco.mj_setState(b.model, d, st, mujoco.mjtState.mjSTATE_INTEGRATION)
        return plain_seconds([(b.model, d, int(b.frame_skip)) for b, d in zip(bodies, datas, strict=True)],
                             self.controls)


def _bare_gymnasium(steps: int, seed: int) -> float:
    """s per step of ``gymnasium.make("Swimmer-v5").step`` with uniform random actions."""
    (env,) = _bodies("Swimmer-v5", 1, seed)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(steps, 2)).astype(np.float32)
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    env.close()
    return (time.perf_counter() - t0) / steps


def bodies_section(plan=(("Swimmer-v5", (1, 8, 64, 256)), ("HalfCheetah-v5", (64,))), *, steps: int = 100,
                   warmup: int = 50, repeats: int = 3, threads=(1, 2), seed: int = 1) -> dict:
    """The rows of the section: per body and P, the raw physics of P bodies and TiPI populations of P at each
    ``physics_threads``, interleaved; skipped, with the reason, without MuJoCo."""
    from .tanh import mujoco_available

    ok, why = mujoco_available()
    if not ok:
        return {"ran": False, "skipped_because": why}
    rows, physics = [], []
    for env_id, sizes in plan:
        name = _EXPERIMENT[env_id]
        for P in sizes:
            with tempfile.TemporaryDirectory(prefix="bench-bodies-") as tmp:
                pops = {}
                for th in threads:
                    exp, cfg = bench_config(name, 10**9, None, physics_threads=th)
                    pops[th] = TimedPopulation(exp, cfg, P, tempfile.mkdtemp(dir=tmp))
                    pops[th].block(warmup)
                floor, bare, t = [], [], {th: [] for th in threads}
                try:
                    for _ in range(repeats):       # interleaved: every way sees the same machine state
                        for th in threads:
                            if th == threads[0]:
                                with Replay(pops[th].loop.setup.world) as replay:
                                    t[th].append(pops[th].block(steps) / P)
                                floor.append(replay.plain())
                            else:
                                t[th].append(pops[th].block(steps) / P)
                        if P == 1 and env_id == "Swimmer-v5":
                            bare.append(_bare_gymnasium(max(steps, 200), seed))
                finally:
                    for pop in pops.values():
                        pop.close()
            f = statistics.median(floor)
            for th in threads:
                per_body = statistics.median(t[th])
                row = {"env_id": env_id, "P": P, "physics_threads": th, "env_steps_per_s": 1.0 / per_body,
                       "us_per_body_step": 1e6 * per_body, "floor_us_per_body_step": 1e6 * f,
                       "over_floor": ratio(f, per_body)}
                if bare:
                    row["over_bare_gymnasium"] = ratio(statistics.median(bare), per_body)
                rows.append(row)
        physics.append(raw_physics(env_id, max(sizes), steps=max(steps // 2, 1), repeats=repeats, seed=seed))
    return {"ran": True, "rows": rows, "physics": physics, "steps": steps, "repeats": repeats,
            "note": "TiPI populations (one body per member, logging every 100 steps) in interleaved blocks; floor: "
                    "the physics of the physics_threads=1 population's own block (its states and controls) replayed "
                    "by a plain one-thread mj_step loop; over_floor = env-steps/s over the floor's body-steps/s"}


def bodies_figure(section: dict, path) -> None:
    """env-steps/s against P for each body and physics_threads, with the one-thread raw floor, log-log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.6))
    for env_id, color in zip(sorted({r["env_id"] for r in section["rows"]}), ("tab:red", "tab:blue", "tab:green"),
                             strict=False):
        for th, style in zip(sorted({r["physics_threads"] for r in section["rows"]}), ("o-", "s:"), strict=False):
            rs = sorted((r for r in section["rows"] if r["env_id"] == env_id and r["physics_threads"] == th),
                        key=lambda r: r["P"])
            ax.plot([r["P"] for r in rs], [r["env_steps_per_s"] for r in rs], style, color=color,
                    label=f"{env_id} TiPI population, physics_threads={th}")
        rs = sorted((r for r in section["rows"] if r["env_id"] == env_id and r["physics_threads"] == 1),
                    key=lambda r: r["P"])
        ax.plot([r["P"] for r in rs], [1e6 / r["floor_us_per_body_step"] for r in rs], "x--", color=color, lw=1,
                label=f"{env_id}: its own physics replayed, one thread (the floor)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("P (bodies, one per member)")
    ax.set_ylabel("env-steps/s")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
