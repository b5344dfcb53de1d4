r"""Section 2: the full linear training loop in env-steps/s, against the bare simulation and a NumPy loop.

The loop is the ``stationary`` experiment of ``python -m train`` (:func:`train.experiments.build_stationary`):
LinearWorld (T = 0, V = 1 + 0.3 · strict upper triangle, D1 = σ² 1), LinearController with actuator noise,
LinearForwardModel (RLS, learn_world=False), the gradient rule with PullbackGradient (ascent on
K = I − λ tr Σ of the learned model, with the loop's guard). Four ways to run it, side by side:

* ``loop``: :class:`train.loop.Loop` itself (world, controller, model, rule, plus what the Loop adds every
  step: the finiteness check of s_{t+1}, the online PI estimate, the prediction-error sum and the phase and
  spectrum buffers; logging once per timed run). Timed by the Loop's own ``loop_seconds``.
* ``pieces``: a minimal loop calling the same four pieces and nothing else.
* ``pieces_unchecked``: the same with the world's and the model's input validation off (``check=False``, an
  existing option of both), to measure what those checks cost.
* ``numpy``: :class:`NumpyLinearLoop`, the same mathematics written in plain NumPy/SciPy, as a user without
  pitorch would: NumPy's default generator, the RLS update with ``numpy.linalg.solve``, the PI gradient from
  two ``scipy.linalg.solve_discrete_lyapunov`` calls and the closed-form adjoint, the pull-back step, and the
  same guard (spectral radius by ``numpy.linalg.eigvals``, step halving). It leaves out the Loop's extras.
* ``bare``: s ← s Rᵀ + ξ in torch with the same generator and dtype, state batch-last: the floor (random
  numbers and one matrix product per step, in the fastest layout).

All run float64 on the CPU; the PI step is on. env-steps/s = B × steps / seconds.
"""

from __future__ import annotations

import shutil
import tempfile
import time

import numpy as np
import scipy.linalg
import torch

from .timing import num_threads, ratio

__all__ = ["NumpyLinearLoop", "make_config", "torch_pieces", "bare_step", "linear_loop", "loop_configs"]

NOISE_FLOOR = 1e-9  # models.forward.NOISE_FLOOR


def make_config(n: int, batch: int, *, warmup: int = 100):
    """The stationary experiment's config for a timing run: constant learning rate, no logging in between."""
    from pitorch.train.experiments import StationaryConfig

    big = 10**9
    return StationaryConfig(n=n, batch=batch, steps=big, warmup=warmup, log_every=big, checkpoint_every=big,
                            histogram_every=big, lr_schedule="constant", actuator_noise=0.1)


def torch_pieces(cfg, seed: int = 0, *, check: bool = True):
    """The Setup of :func:`train.experiments.build_stationary` (optionally with the validation off), stacked as
    the loop runs it: a population of one, its tensors (1, …)."""
    from pitorch.train.experiments import build_stationary
    from pitorch.train.stacking import stack_setups

    setup = build_stationary(cfg, {}, torch.Generator().manual_seed(seed))
    if not check:
        setup.world.check = False
        setup.model.check = False
    return stack_setups([setup])


class _PiecesLoop:
    """world → controller → model → rule, nothing else (the Loop's core)."""

    def __init__(self, setup, warmup: int):
        self.su, self.warmup, self.t = setup, warmup, 0
        self.s = setup.world.reset()
        self.guards: dict[str, int] = {}

    def step(self):
        su = self.su
        s = self.s
        with torch.no_grad():
            a = su.controller(s)
            s_next = su.world.step(a)
        su.model.learn(s, a, s_next)
        if self.t >= self.warmup:
            for k, v in su.rule.step(s, a, s_next).items():
                self.guards[k] = self.guards.get(k, 0) + int(v.sum())
        self.s = s_next
        self.t += 1


class NumpyLinearLoop:
    r"""The stationary experiment in plain NumPy/SciPy, step for step the mathematics of the torch pieces.

    World s' = T s + V a + ξ, a = C s + θ; RLS on x = [a; 1], y = s' − S s (S = 0 fixed):
    R_xx ← λ R_xx + Σ x xᵀ, R_xy ← λ R_xy + Σ x yᵀ, (R_xx + δ 1) W = R_xy + δ W₀; D̂ ← (1 − r) D̂ + r (⟨ξ ξᵀ⟩ + ν 1).
    Rule: R̂ = Ŝ + Â C; skip if ρ(R̂) ≥ 1; Σ = dlyap(R̂, D̂); K = ½ ln|Σ| − ½ ln|D̂| − λ_d tr Σ;
    Λ = dlyap(R̂ᵀ, ½ Σ⁻¹ − λ_d 1); ∂K/∂R = 2 Λ R̂ Σ; ΔC = ε (ÂᵀÂ)⁻¹ Âᵀ ∂K/∂R (the pull-back rule, Eq. 44);
    the guard: ρ(R̂') < max_radius and ‖R̂' − R̂‖_F ≤ max_delta, else halve the step up to ``retries`` times.
    """

    def __init__(self, cfg, seed: int = 0):
        n = m = cfg.n
        self.n, self.m, self.B = n, m, cfg.batch
        self.rng = np.random.default_rng(seed)
        self.T = np.zeros((n, n))
        self.V = np.eye(n) + 0.3 * np.triu(np.ones((n, n)), 1)
        self.L1 = np.linalg.cholesky(cfg.sigma2 * np.eye(n))
        self.L2 = np.linalg.cholesky(cfg.actuator_noise * np.eye(m)) if cfg.actuator_noise > 0 else None
        self.C = np.linalg.solve(self.V, cfg.r0 * np.eye(n))
        self.lr, self.damping, self.warmup = cfg.lr, cfg.damping, cfg.warmup
        self.forgetting, self.ridge, self.noise_rate = cfg.forgetting, 1e-3, cfg.noise_rate
        self.max_delta, self.max_radius, self.retries = cfg.max_delta, 0.995, 6
        self.A = np.eye(n, m)
        self.S = np.zeros((n, n))
        self.b = np.zeros(n)
        self.D = 0.01 * np.eye(n)
        self.Rxx = np.zeros((m + 1, m + 1))
        self.Rxy = np.zeros((m + 1, n))
        self.prior = np.vstack([self.A.T, self.b[None]])
        self.s = self.rng.standard_normal((self.B, n)) @ self.L1.T
        self.t = 0
        self.guards: dict[str, int] = {}
        self.last_objective = float("nan")

    def learn(self, s, a, s_next):
        xi = s_next - (a @ self.A.T + s @ self.S.T + self.b)
        x = np.hstack([a, np.ones((s.shape[0], 1))])
        y = s_next - s @ self.S.T
        self.Rxx = self.forgetting * self.Rxx + x.T @ x
        self.Rxy = self.forgetting * self.Rxy + x.T @ y
        p = x.shape[1]
        W = np.linalg.solve(self.Rxx + self.ridge * np.eye(p), self.Rxy + self.ridge * self.prior)
        self.A = W[: self.m].T.copy()
        self.b = W[-1].copy()
        M = xi.T @ xi / s.shape[0] + NOISE_FLOOR * np.eye(self.n)
        D = (1 - self.noise_rate) * self.D + self.noise_rate * M
        self.D = 0.5 * (D + D.T)
        return xi

    def _radius(self, R) -> float:
        return float(np.abs(np.linalg.eigvals(R)).max())

    def gradient(self):
        """∂K/∂C of the model loop (None where the model loop is unstable)."""
        R = self.S + self.A @ self.C
        if self._radius(R) >= 1:
            return None, R
        Sigma = scipy.linalg.solve_discrete_lyapunov(R, self.D)
        self.last_objective = 0.5 * (np.linalg.slogdet(Sigma)[1] - np.linalg.slogdet(self.D)[1]) \
            - self.damping * np.trace(Sigma)
        G = 0.5 * np.linalg.inv(Sigma) - self.damping * np.eye(self.n)
        Lam = scipy.linalg.solve_discrete_lyapunov(R.T, G)
        grad_R = Lam @ R @ Sigma.T + Lam.T @ R @ Sigma
        return self.A.T @ grad_R, R

    def rule(self):
        grad_C, R = self.gradient()
        if grad_C is None:
            self.guards["guard/unstable_model"] = self.guards.get("guard/unstable_model", 0) + 1
            return
        step = self.lr * np.linalg.solve(self.A.T @ self.A, grad_C)
        before = self.C
        for k in range(self.retries + 1):
            C = before + step
            R_new = self.S + self.A @ C
            if self._radius(R_new) < self.max_radius and np.linalg.norm(R_new - R) <= self.max_delta:
                self.C = C
                if k:
                    self.guards["guard/shrunk"] = self.guards.get("guard/shrunk", 0) + 1
                return
            step = 0.5 * step
        self.guards["guard/rejected"] = self.guards.get("guard/rejected", 0) + 1

    def step(self):
        s = self.s
        a = s @ self.C.T
        if self.L2 is not None:
            a = a + self.rng.standard_normal((self.B, self.m)) @ self.L2.T
        s_next = s @ self.T.T + a @ self.V.T + self.rng.standard_normal((self.B, self.n)) @ self.L1.T
        self.learn(s, a, s_next)
        if self.t >= self.warmup:
            self.rule()
        self.s = s_next
        self.t += 1


def bare_step(n: int, B: int, seed: int = 0):
    """s ← s Rᵀ + ξ, ξ ~ N(0, 1): the floor of any simulation of the loop (returns the step function).

    The state is kept batch-last, (n, B) in memory, and the step is one ``addmm`` into the fresh normals:
    the fastest form of this step here (the row-major ``s @ R.mT`` is 3-6× slower for the product at
    B = 4096), so that the floor is a floor and not a flattering baseline."""
    g = torch.Generator().manual_seed(seed)
    R = 0.5 * torch.linalg.qr(torch.randn(n, n, dtype=torch.float64, generator=g))[0]   # any stable R
    state = {"sT": torch.zeros(n, B, dtype=torch.float64)}

    def step():
        state["sT"] = torch.addmm(torch.randn(n, B, dtype=torch.float64, generator=g), R, state["sT"])

    return step


class _LoopRunner:
    """train.loop.Loop, run on for ``k`` more steps per block; timed by the Loop's own ``loop_seconds``."""

    def __init__(self, cfg, seed: int, tmp: str):
        from pitorch.train.loop import Loop
        from pitorch.train.tensorboard import RunLogger

        self.logger = RunLogger(tmp)
        # as train.runner builds it: the Loop validates each s_{t+1} itself, the world's and model's checks are off
        self.loop = Loop(torch_pieces(cfg, seed, check=False), tmp, cfg, progress=False)
        self.guards = self.loop.guards

    def warm(self, steps: int):
        self.loop.run(self.loop.global_step + steps, self.logger)
        self.guards = self.loop.guards

    def block(self, k: int) -> float:
        before = self.loop.loop_seconds
        self.loop.run(self.loop.global_step + k, self.logger)
        self.guards = self.loop.guards
        return (self.loop.loop_seconds - before) / k

    def close(self):
        self.logger.close()


class _StepRunner:
    """Anything with a ``step()``: timed with perf_counter around ``k`` calls."""

    def __init__(self, stepper):
        self.stepper = stepper
        self.step = stepper if callable(stepper) else stepper.step

    @property
    def guards(self):
        return getattr(self.stepper, "guards", None)

    def warm(self, steps: int):
        for _ in range(steps):
            self.step()

    def block(self, k: int) -> float:
        t = time.perf_counter()
        for _ in range(k):
            self.step()
        return (time.perf_counter() - t) / k

    def close(self):
        pass


def _runner(name: str, cfg, n: int, B: int, seed: int, tmp: str):
    if name == "loop":
        return _LoopRunner(cfg, seed, tempfile.mkdtemp(prefix=f"loop{seed}-", dir=tmp))
    if name in ("pieces", "pieces_unchecked"):
        return _StepRunner(_PiecesLoop(torch_pieces(cfg, seed, check=name == "pieces"), cfg.warmup))
    if name == "numpy":
        return _StepRunner(NumpyLinearLoop(cfg, seed))
    if name == "bare":
        return _StepRunner(bare_step(n, B, seed))
    raise ValueError(f"unknown variant {name!r}")


MAX_RESTARTS = 3
"""A run that fails (the learning can drive a world unstable at B = 1) is restarted with the next seed."""


def linear_loop(configs: list[tuple[int, int]], *, steps: int = 200, warmup: int = 100, repeats: int = 5,
                threads: int | None = None, variants: tuple[str, ...] = ("loop", "pieces", "pieces_unchecked",
                                                                          "numpy", "bare"),
                seed: int = 0) -> dict:
    """Seconds per step and env-steps/s of each variant for each (n, B); ratios to the bare and NumPy loops.

    Args:
        configs: (n, B) pairs.
        steps: timed steps per block.
        warmup: untimed steps first (the model learns; the PI step starts at ``warmup`` too).
        repeats: timed blocks per variant, interleaved across the variants; the median is reported.
        threads: torch threads (None: leave as is).

    A run that raises (at B = 1 the learned model can be wrong enough for the controller to drive the true
    world unstable) is restarted from scratch with the next seed, up to MAX_RESTARTS times; the errors and
    the restarts are reported, and a variant that keeps failing gets NaN.
    """
    with num_threads(threads):
        rows = [_loop_row(n, B, steps, warmup, repeats, variants, seed) for n, B in configs]
    return {"threads": threads if threads is not None else torch.get_num_threads(), "rows": rows}


def _loop_row(n: int, B: int, steps: int, warmup: int, repeats: int, variants, seed: int) -> dict:
    cfg = make_config(n, B, warmup=warmup)
    tmp = tempfile.mkdtemp(prefix="pitorch-bench-")
    runners: dict = {}
    errors: dict[str, list[str]] = {}
    restarts = dict.fromkeys(variants, 0)
    samples: dict[str, list[float]] = {}

    def fresh(name):
        """Build and warm up a run of ``name``; restart on failure. Returns False when it gave up."""
        while restarts[name] <= MAX_RESTARTS:
            old = runners.pop(name, None)
            if old is not None:
                old.close()
            try:
                r = _runner(name, cfg, n, B, seed + restarts[name], tmp)
                runners[name] = r
                r.warm(warmup + 10 if name != "bare" else 10)
                return True
            except Exception as exc:  # noqa: BLE001 (reported, not hidden)
                errors.setdefault(name, []).append(f"{type(exc).__name__}: {exc}")
                restarts[name] += 1
        return False

    try:
        for name in variants:
            if fresh(name):
                samples[name] = []
        for _ in range(max(1, repeats)):
            for name in list(samples):
                try:
                    samples[name].append(runners[name].block(steps))
                except Exception as exc:  # noqa: BLE001
                    errors.setdefault(name, []).append(f"{type(exc).__name__}: {exc}")
                    restarts[name] += 1
                    if not fresh(name):
                        del samples[name]
    finally:
        for r in runners.values():
            r.close()
        shutil.rmtree(tmp, ignore_errors=True)
    row = {"n": n, "B": B, "steps_per_block": steps, "sec_per_step": {}, "env_steps_per_s": {},
           "samples": samples, "guards": {}, "errors": errors, "restarts": restarts}
    for name in variants:
        v = samples.get(name)
        med = float(np.median(v)) if v else float("nan")
        row["sec_per_step"][name] = med
        row["env_steps_per_s"][name] = B / med if v else float("nan")
        r = runners.get(name)
        if r is not None and r.guards is not None:
            row["guards"][name] = dict(r.guards)
    sps = row["env_steps_per_s"]
    row["loop_over_bare"] = ratio(sps.get("loop"), sps.get("bare"))
    row["loop_over_numpy"] = ratio(sps.get("loop"), sps.get("numpy"))
    row["bare_over_numpy"] = ratio(sps.get("bare"), sps.get("numpy"))
    row["pieces_over_bare"] = ratio(sps.get("pieces"), sps.get("bare"))
    row["pieces_over_numpy"] = ratio(sps.get("pieces"), sps.get("numpy"))
    row["unchecked_gain"] = ratio(sps.get("pieces_unchecked"), sps.get("pieces"))
    return row


def loop_configs(ns=(2, 8), batches=(1, 64, 4096)) -> list[tuple[int, int]]:
    return [(n, B) for n in ns for B in batches]
