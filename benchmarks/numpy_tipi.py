"""TiPI for one robot in plain NumPy: the comparison for the cost of pitorch's own controller step.

Written the way a user would write the rule from its equations for a single robot (vectors, lists of the last
τ + 1 steps, ``np.linalg.solve``, ``np.clip``), without pitorch's code: the same rule as
:class:`pitorch.optim.TiPI` (Martius, Der and Ay 2013; LpzRobots' ``pimax.cpp``; docs/rules.md, "TiPI"), so the
benchmark compares two implementations of one computation, and ``tests/pitorch/optim/test_tipi.py`` checks that
they agree.
"""

from __future__ import annotations

import numpy as np

__all__ = ["NumpyTiPI"]


class NumpyTiPI:
    """One robot's TiPI controller a = tanh(C s + h), C (m, n), with the defaults of :class:`pitorch.optim.TiPI`.

    ``step(s, A, S, b)`` takes the sensors s_t (n,) and the forward model's current A (n, m), S (n, n), b (n,),
    updates C and h once τ + 1 steps are buffered, and returns the action a_t = tanh(C s_t + h) computed before
    the update.
    """

    def __init__(self, C, h=None, *, lr=0.1, tau=2, sense=1.0, damping=1e-5, native=1.2, metric=True,
                 cov_rate=0.01, bias_factor=1.0, clip_C=0.015, clip_h=0.05, clip_damp=0.05, clip_delta=0.1):
        self.C = np.array(C, dtype=np.float64)
        m, n = self.C.shape
        self.h = np.zeros(m) if h is None else np.array(h, dtype=np.float64)
        self.lr, self.tau, self.sense, self.damping, self.native = lr, tau, sense, damping, native
        self.metric, self.cov_rate, self.bias_factor = metric, cov_rate, bias_factor
        self.clip_C, self.clip_h, self.clip_damp, self.clip_delta = clip_C, clip_h, clip_damp, clip_delta
        self.Sigma = 0.01 * np.eye(n)
        self.s, self.a, self.xi, self.g = [], [], [], []      # newest first: s[l] = s_{t-l}

    def step(self, s, A, S, b):
        s = np.asarray(s, dtype=np.float64)
        a = np.tanh(self.C @ s + self.h)
        xi = s - (A @ self.a[0] + S @ self.s[0] + b) if self.s else np.zeros_like(s)
        self.s = [s] + self.s[:self.tau]
        self.a = [a] + self.a[:self.tau]
        self.xi = [xi] + self.xi[:self.tau]
        # LpzRobots' g'(z) = 1.05 - tanh(z)^2; g'_{t-1} from z_{t-1} = C s_{t-1} + h with the C, h of now, and
        # kept for the later lags (pimax.cpp's gs_buffer); g'_t is not used
        g_prev = [1.05 - np.tanh(self.C @ self.s[1] + self.h) ** 2] if len(self.s) > 1 else []
        self.g = [None] + g_prev + self.g[1:self.tau - 1]
        tau = self.tau
        if len(self.s) < tau + 1:
            return a
        g = self.g

        def L(lag, v):                                              # L_{t-lag} = A diag(g') C + S
            return A @ (g[lag] * (self.C @ v)) + S @ v

        def LT(lag, u):
            return self.C.T @ (g[lag] * (A.T @ u)) + S.T @ u

        ds = [None] * tau                                           # delta s_{t-l}, l = tau-1 ... 0
        ds[tau - 1] = self.xi[tau - 1]
        for lag in range(tau - 2, -1, -1):
            ds[lag] = L(lag + 1, ds[lag + 1]) + self.xi[lag]
        ds[0] = np.clip(ds[0], -self.clip_delta, self.clip_delta)
        self.Sigma = self.Sigma + self.cov_rate * (np.outer(ds[0], ds[0]) - self.Sigma)
        if self.lr == 0:
            return a
        du = [None, np.linalg.solve(self.Sigma + 1e-4 * np.eye(len(s)), ds[0])]
        for lag in range(2, tau):
            du.append(LT(lag, du[lag - 1]))
        rate = self.lr / (100.0 * (tau - 1))
        dC = np.zeros_like(self.C)
        dh = np.zeros_like(self.h)
        for lag in range(1, tau):
            mu = g[lag] * (A.T @ du[lag])
            rho = 2.0 * self.sense * (self.C @ ds[lag]) * mu
            w = 1.0 / g[lag] ** 2 if self.metric else np.ones_like(mu)
            X = np.outer(w * mu, ds[lag]) - np.outer(w * rho * self.a[lag], self.s[lag])
            dC += np.clip(rate * X, -self.clip_C, self.clip_C)
            dh += np.clip(-rate * self.bias_factor * w * rho * self.a[lag], -self.clip_h, self.clip_h)
        if self.damping:
            C_native = self.native * np.eye(*self.C.shape)
            dC += np.clip(self.damping * (C_native - (self.C + dC)) ** 3, -self.clip_damp, self.clip_damp)
        self.C = self.C + dC
        self.h = self.h + dh
        return a


def numpy_swimmer_loop(env, joints, steps: int, *, lr: float = 0.3, model_lr: float = 0.05, noise: float = 0.1,
                       noise_rate: float = 0.1, seed: int = 0) -> float:
    """The whole loop of ``python -m train --experiment swimmer`` (TiPI variant) as a plain NumPy script: joint
    angles scaled to [-1, 1] plus coloured noise, the TiPI controller, the SGD forward model with S fixed at
    0.05 * 1, and the body stepped through gymnasium. ``env`` is a made Swimmer-v5, ``joints`` its
    :class:`models.bodies.JointSensors`. Returns the seconds per step."""
    import time

    rng = np.random.default_rng(seed)
    body = env.unwrapped
    m = n = len(joints.names)
    ctrl = NumpyTiPI(np.eye(m, n), lr=lr, tau=2)
    A, S, b = np.eye(n, m), 0.05 * np.eye(n), np.zeros(n)
    low, high = env.action_space.low, env.action_space.high
    color = np.zeros(n)

    def sense():
        nonlocal color
        color = color + np.sqrt(noise_rate) * rng.uniform(-1, 1, n) - noise_rate * color
        return joints.scale(body.data.qpos[joints.qpos]) + noise * color

    s = sense()
    a_prev = s_prev = None
    t0 = time.perf_counter()
    for _ in range(steps):
        if s_prev is not None:                              # the model learns from (s_{t-1}, a_{t-1}) -> s_t
            xi = s - (A @ a_prev + S @ s_prev + b)
            A += model_lr * np.outer(xi, a_prev)
            b += model_lr * xi
        a = ctrl.step(s, A, S, b)
        env.step((low + (np.clip(a, -1, 1) + 1) * 0.5 * (high - low)).astype(np.float32))
        s_prev, a_prev, s = s, a, sense()
    return (time.perf_counter() - t0) / steps
