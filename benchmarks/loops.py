r"""Section 2: the full linear training loop in env-steps/s, against the bare simulation and a NumPy loop.

The loop is the ``stationary`` experiment of ``python -m train`` (:func:`train.experiments.build_stationary`):
LinearWorld (T = 0, V = 1 + 0.3 · strict upper triangle, D1 = σ² 1), LinearController with actuator noise,
LinearForwardModel (RLS, learn_world=False), GradientRule with PullbackGradient (ascent on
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
* ``bare``: s ← s Rᵀ + ξ in torch with the same generator and dtype: the floor (random numbers and one
  matrix product per step).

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

__all__ = ["NumpyLinearLoop", "make_config", "torch_pieces", "bare_step", "linear_loop", "loop_configs",
           "rule_agreement"]

NOISE_FLOOR = 1e-9  # models.forward.NOISE_FLOOR


def make_config(n: int, batch: int, *, warmup: int = 100):
    """The stationary experiment's config for a timing run: constant learning rate, no logging in between."""
    from train.experiments import StationaryConfig

    big = 10**9
    return StationaryConfig(n=n, batch=batch, steps=big, warmup=warmup, log_every=big, checkpoint_every=big,
                            histogram_every=big, lr_schedule="constant", actuator_noise=0.1)


def torch_pieces(cfg, seed: int = 0, *, check: bool = True):
    """The Setup of :func:`train.experiments.build_stationary` (optionally with the validation off)."""
    from train.experiments import build_stationary

    setup = build_stationary(cfg, {}, torch.Generator().manual_seed(seed))
    if not check:
        setup.world.check = False
        setup.model.check = False
    return setup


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
                self.guards[k] = self.guards.get(k, 0) + v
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
    """s ← s Rᵀ + ξ, ξ ~ N(0, 1): the floor of any simulation of the loop (returns the step function)."""
    g = torch.Generator().manual_seed(seed)
    R = 0.5 * torch.linalg.qr(torch.randn(n, n, dtype=torch.float64, generator=g))[0]   # any stable R
    Rt = R.mT.contiguous()
    state = {"s": torch.zeros(B, n, dtype=torch.float64)}

    def step():
        state["s"] = state["s"] @ Rt + torch.randn(B, n, dtype=torch.float64, generator=g)

    return step


def _time_steps(step, steps: int, repeats: int) -> list[float]:
    """Seconds per step of ``repeats`` blocks of ``steps`` steps (after the caller's warm-up)."""
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(steps):
            step()
        out.append((time.perf_counter() - t) / steps)
    return out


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
    """
    from train.logging import RunLogger
    from train.loop import Loop

    rows = []
    for n, B in configs:
        k = steps
        cfg = make_config(n, B, warmup=warmup)
        tmp = tempfile.mkdtemp(prefix="pitorch-bench-")
        runners: dict[str, object] = {}
        loggers = []
        with num_threads(threads):
            try:
                if "loop" in variants:
                    loop = Loop(torch_pieces(cfg, seed), tmp, cfg, progress=False)
                    logger = RunLogger(tmp)
                    loggers.append(logger)
                    loop.run(warmup + 10, logger)
                    target = {"total": warmup + 10}

                    def run_loop(loop=loop, logger=logger, target=target, k=k):
                        before = loop.loop_seconds
                        target["total"] += k
                        loop.run(target["total"], logger)
                        return loop.loop_seconds - before

                    runners["loop"] = run_loop
                for name, check in (("pieces", True), ("pieces_unchecked", False)):
                    if name in variants:
                        pl = _PiecesLoop(torch_pieces(cfg, seed, check=check), warmup)
                        for _ in range(warmup + 10):
                            pl.step()
                        runners[name] = pl
                if "numpy" in variants:
                    nl = NumpyLinearLoop(cfg, seed)
                    for _ in range(warmup + 10):
                        nl.step()
                    runners["numpy"] = nl
                if "bare" in variants:
                    bs = bare_step(n, B, seed)
                    for _ in range(10):
                        bs()
                    runners["bare"] = bs
                samples: dict[str, list[float]] = {name: [] for name in runners}
                for _ in range(max(1, repeats)):
                    for name, r in runners.items():
                        if name == "loop":
                            samples[name].append(r() / k)
                        else:
                            fn = r if callable(r) else r.step
                            samples[name].extend(_time_steps(fn, k, 1))
            finally:
                for lg in loggers:
                    lg.close()
                shutil.rmtree(tmp, ignore_errors=True)
        row = {"n": n, "B": B, "steps_per_block": k, "sec_per_step": {}, "env_steps_per_s": {}, "samples": samples,
               "guards": {}}
        for name, v in samples.items():
            med = float(np.median(v))
            row["sec_per_step"][name] = med
            row["env_steps_per_s"][name] = B / med
        for name, r in runners.items():
            g = getattr(r, "guards", None)
            if name == "loop":
                g = loop.guards
            if g is not None:
                row["guards"][name] = dict(g)
        sps = row["env_steps_per_s"]
        row["loop_over_bare"] = ratio(sps.get("loop"), sps.get("bare"))
        row["loop_over_numpy"] = ratio(sps.get("loop"), sps.get("numpy"))
        row["pieces_over_bare"] = ratio(sps.get("pieces"), sps.get("bare"))
        row["pieces_over_numpy"] = ratio(sps.get("pieces"), sps.get("numpy"))
        row["unchecked_gain"] = ratio(sps.get("pieces_unchecked"), sps.get("pieces"))
        rows.append(row)
    return {"threads": threads if threads is not None else torch.get_num_threads(), "rows": rows}


def loop_configs(ns=(2, 8), batches=(1, 64, 4096)) -> list[tuple[int, int]]:
    return [(n, B) for n in ns for B in batches]


def rule_agreement(n: int = 3, B: int = 64, seed: int = 0) -> dict:
    """One rule step of the NumPy loop and of the torch GradientRule from the same state: max |ΔC difference|.

    Both start from the same C, Â, b̂, D̂ (the torch model after a few learning steps), so this checks that the
    NumPy reference computes the same step as pitorch (same mathematics, not just the same speed).
    """
    cfg = make_config(n, B, warmup=0)
    su = torch_pieces(cfg, seed)
    s = su.world.reset()
    for _ in range(20):
        with torch.no_grad():
            a = su.controller(s)
            s_next = su.world.step(a)
        su.model.learn(s, a, s_next)
        s = s_next
    nl = NumpyLinearLoop(cfg, seed)
    nl.C = su.controller.C.detach().numpy().copy()
    nl.A = su.model.A.numpy().copy()
    nl.S = su.model.S.numpy().copy()
    nl.b = su.model.b.numpy().copy()
    nl.D = su.model.D.numpy().copy()
    C0 = nl.C.copy()
    nl.rule()
    su.rule.step(s, a, s)
    dC_torch = su.controller.C.detach().numpy() - C0
    dC_numpy = nl.C - C0
    return {"n": n, "max_abs_diff": float(np.abs(dC_torch - dC_numpy).max()),
            "max_abs_step": float(np.abs(dC_torch).max()), "numpy_guards": dict(nl.guards)}
