r"""Section 3: the tanh loop with TiPI, the cost of control and learning beside the world's own step.

The loop's work per time step (timed here; the training loop's order of these calls is :data:`train.loop.ORDERS`, which
changes no cost):

    a = controller(s)            models.TanhController, a = tanh(C s + h)
    opt.step(s)                  pitorch.optim.TiPI (τ = 2): buffers s, a, z, ξ and updates C, h
    s' = world.step(a)           models.ChainWorld, or MuJoCo Swimmer-v5 through gymnasium's vector envs
    model.learn(s, a, s')        models.LinearForwardModel, the TiPI model (SGD, S fixed at 0.05 · 1)

Reported: seconds per step of the world alone (the same step with a fixed action) and of the whole loop, their
ratio (``overhead`` = loop / world: 1 means control and learning are free), and a breakdown of the loop by
piece (timed with perf_counter around each piece, so it adds a little of its own).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from .timing import num_threads, ratio

__all__ = ["chain_loop", "swimmer_loop", "tanh_section", "mujoco_available"]


def mujoco_available() -> tuple[bool, str]:
    """Whether ``import gymnasium, mujoco`` works (and Swimmer-v5 can be made); the reason if not."""
    try:
        import gymnasium  # noqa: F401
        import mujoco  # noqa: F401
    except Exception as exc:  # noqa: BLE001 (any import failure means: skip)
        return False, f"import gymnasium, mujoco failed: {type(exc).__name__}: {exc}"
    try:
        import gymnasium

        env = gymnasium.make("Swimmer-v5")
        env.close()
    except Exception as exc:  # noqa: BLE001
        return False, f"gymnasium.make('Swimmer-v5') failed: {type(exc).__name__}: {exc}"
    return True, ""


class _TanhPieces:
    def __init__(self, n: int, m: int, seed: int):
        from pitorch.models import LinearForwardModel, TanhController
        from pitorch.optim import TiPI

        dtype = torch.float64
        self.controller = TanhController(torch.eye(m, n, dtype=dtype))
        self.model = LinearForwardModel(n, m, estimator="sgd", lr=0.05, learn_world=False,
                                        S0=0.05 * torch.eye(n, dtype=dtype), dtype=dtype)
        self.opt = TiPI([self.controller.C, self.controller.h], lr=0.1, model=self.model, tau=2)
        self.times = {"controller": 0.0, "tipi": 0.0, "world": 0.0, "model": 0.0}


def _run(pieces: _TanhPieces, world_step, s0: torch.Tensor, steps: int, warmup: int, repeats: int,
         a_fixed: torch.Tensor) -> dict:
    """Time world-alone blocks and loop blocks, interleaved; then one breakdown block."""
    ctrl, opt, model = pieces.controller, pieces.opt, pieces.model
    state = {"s": s0}

    def loop_step():
        s = state["s"]
        with torch.no_grad():
            a = ctrl(s)
        opt.step(s)
        s_next = world_step(a)
        model.learn(s, a, s_next)
        state["s"] = s_next

    def world_only():
        world_step(a_fixed)

    for _ in range(warmup):
        loop_step()
    samples = {"world": [], "loop": []}
    for _ in range(max(1, repeats)):
        for name, fn in (("world", world_only), ("loop", loop_step)):
            t = time.perf_counter()
            for _ in range(steps):
                fn()
            samples[name].append((time.perf_counter() - t) / steps)
    # breakdown
    acc = dict.fromkeys(("controller", "tipi", "world", "model"), 0.0)
    for _ in range(steps):
        s = state["s"]
        t0 = time.perf_counter()
        with torch.no_grad():
            a = ctrl(s)
        t1 = time.perf_counter()
        opt.step(s)
        t2 = time.perf_counter()
        s_next = world_step(a)
        t3 = time.perf_counter()
        model.learn(s, a, s_next)
        t4 = time.perf_counter()
        state["s"] = s_next
        for k, dt in zip(acc, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            acc[k] += dt
    world = float(np.median(samples["world"]))
    loop = float(np.median(samples["loop"]))
    finite = bool(torch.isfinite(ctrl.C).all()) and bool(torch.isfinite(state["s"]).all())
    return {"sec_per_step": {"world": world, "loop": loop}, "overhead": ratio(loop, world),
            "breakdown": {k: v / steps for k, v in acc.items()}, "samples": samples, "finite": finite}


def chain_loop(n: int, B: int, *, steps: int = 200, warmup: int = 50, repeats: int = 5, seed: int = 0) -> dict:
    """TiPI on ChainWorld(n) with B robots (sensors = motors = n)."""
    from pitorch.models import ChainWorld

    world = ChainWorld(n, batch=B, generator=torch.Generator().manual_seed(seed))
    pieces = _TanhPieces(n, n, seed)
    s0 = world.reset()
    a_fixed = torch.zeros(B, n, dtype=torch.float64)
    out = _run(pieces, world.step, s0, steps, warmup, repeats, a_fixed)
    return {"world": "ChainWorld", "n": n, "m": n, "B": B, **out}


def swimmer_loop(B: int, *, steps: int = 100, warmup: int = 20, repeats: int = 3, seed: int = 0) -> dict:
    """TiPI on MuJoCo Swimmer-v5 (8 observations, 2 motors) in a gymnasium SyncVectorEnv of B copies."""
    import gymnasium

    envs = gymnasium.make_vec("Swimmer-v5", num_envs=B, vectorization_mode="sync")
    try:
        obs, _ = envs.reset(seed=seed)
        n, m = obs.shape[1], envs.single_action_space.shape[0]

        def world_step(a: torch.Tensor) -> torch.Tensor:
            o, *_ = envs.step(a.detach().numpy())
            return torch.from_numpy(np.ascontiguousarray(o, dtype=np.float64))

        pieces = _TanhPieces(n, m, seed)
        s0 = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float64))
        out = _run(pieces, world_step, s0, steps, warmup, repeats, torch.zeros(B, m, dtype=torch.float64))
    finally:
        envs.close()
    return {"world": "Swimmer-v5", "n": n, "m": m, "B": B, **out}


def tanh_section(chain: list[tuple[int, int]], swimmer: list[int], *, steps: int = 200, warmup: int = 50,
                 repeats: int = 5, threads: int | None = None, seed: int = 0) -> dict:
    """Rows for ChainWorld (n, B) pairs and Swimmer batch sizes (Swimmer skipped, with the reason, without MuJoCo)."""
    rows = []
    with num_threads(threads):
        for n, B in chain:
            rows.append(chain_loop(n, B, steps=steps, warmup=warmup, repeats=repeats, seed=seed))
        ok, why = mujoco_available() if swimmer else (False, "no Swimmer batch sizes requested")
        if ok:
            for B in swimmer:
                rows.append(swimmer_loop(B, steps=max(10, steps // 2), warmup=min(warmup, 20),
                                         repeats=repeats, seed=seed))
    return {"rows": rows, "swimmer": {"ran": ok, "skipped_because": None if ok else why}}
