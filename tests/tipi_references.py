"""The TiPI rule written out in NumPy, the reference of the TiPI contract tests, and their shared helpers."""

import numpy as np
import torch

from pitorch.optim import TiPI

F64, F32 = torch.float64, torch.float32


INF = float("inf")


# -- the rule written out -------------------------------------------------------------------------------------

def ref_update(C, h, A, S, s, a, z, xi, Sigma, *, lr=0.1, sense=1.0, damping=1e-5, native=1.2, metric=True,
               cov_rate=0.01, bias_factor=1.0, clip_C=0.015, clip_h=0.05, clip_damp=0.05, clip_delta=0.1):
    """Steps 1-6 for B robots (buffers (τ, B, ·), lag 0 = now): returns ΔC, Δh, Σ, δs_t."""
    tau, B = s.shape[:2]
    m, n = C.shape
    gp = 1.05 - np.tanh(z) ** 2

    def L(lag, b):                                       # L_{t−lag} = A diag(g′) C + S of robot b
        return A @ np.diag(gp[lag, b]) @ C + S

    ds = np.zeros((tau, B, n))
    du = np.zeros((tau, B, n))
    for b in range(B):
        ds[tau - 1, b] = xi[tau - 1, b]
        for lag in range(tau - 2, -1, -1):
            ds[lag, b] = L(lag + 1, b) @ ds[lag + 1, b] + xi[lag, b]
    ds[0] = np.clip(ds[0], -clip_delta, clip_delta)
    Sigma = Sigma + cov_rate * (sum(np.outer(x, x) for x in ds[0]) / B - Sigma)
    for b in range(B):
        du[1, b] = np.linalg.solve(Sigma + 1e-4 * np.eye(n), ds[0, b])
        for lag in range(2, tau):
            du[lag, b] = L(lag, b).T @ du[lag - 1, b]
    dC, dh = np.zeros((m, n)), np.zeros(m)
    if lr == 0:
        return dC, dh, Sigma, ds[0]
    eps = lr / (100 * (tau - 1))
    for lag in range(1, tau):
        XC, Xh = np.zeros((m, n)), np.zeros(m)
        for b in range(B):
            g = gp[lag, b]
            mu = g * (A.T @ du[lag, b])
            rho = 2 * sense * (C @ ds[lag, b]) * mu
            w = 1 / g ** 2 if metric else np.ones(m)
            XC += np.diag(w) @ (np.outer(mu, ds[lag, b]) - np.outer(rho * a[lag, b], s[lag, b]))
            Xh += w * rho * a[lag, b]
        dC += np.clip(eps * XC / B, -clip_C, clip_C)
        dh += np.clip(-eps * bias_factor * Xh / B, -clip_h, clip_h)
    if damping:
        dC += np.clip(damping * (native * np.eye(m, n) - (C + dC)) ** 3, -clip_damp, clip_damp)
    return dC, dh, Sigma, ds[0]


def as_np(x):
    return (x.detach().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)).astype(np.float64)


def ref_run(C, h, model, sensors, *, tau=2, recompute_g=True, **hyper):
    """The optimizer's loop around :func:`ref_update` for a fixed model (A, S, b): C, h, Σ, ξ buffer at the end.
    a is buffered as emitted (with the C, h before the step's update), z of lag 1 with the C, h of the step."""
    C, h, A, S, b = (as_np(x) for x in (C, h, *model))
    m, n = C.shape
    B = sensors[0].shape[0]
    buf = {k: np.zeros((tau, B, d)) for k, d in (("s", n), ("a", m), ("z", m), ("xi", n))}
    Sigma = 0.01 * np.eye(n)
    for t, s in enumerate(sensors):
        s = as_np(s)
        z = s @ C.T + h
        xi = s - (buf["a"][0] @ A.T + buf["s"][0] @ S.T + b) if t >= 1 else np.zeros_like(s)
        for k, new in (("s", s), ("a", np.tanh(z)), ("z", z), ("xi", xi)):
            buf[k] = np.concatenate([new[None], buf[k][:-1]])
        if t >= 1 and recompute_g:          # z_{t−1} again with the C, h of now (pimax.cpp's gs_buffer)
            buf["z"][1] = buf["s"][1] @ C.T + h
        if t + 1 >= tau + 1:
            dC, dh, Sigma, _ = ref_update(C, h, A, S, buf["s"], buf["a"], buf["z"], buf["xi"], Sigma, **hyper)
            C, h = C + dC, h + dh
    return C, h, Sigma, buf["xi"]


def problem(m=2, n=2, B=1, T=8, seed=0):
    """C (m, n), h, a model (A, S, b) with b ≠ 0, and T sensor batches (B, n), all float64."""
    g = torch.Generator().manual_seed(seed)
    C = 0.9 * torch.eye(m, n, dtype=F64) + 0.3 * torch.randn(m, n, dtype=F64, generator=g)
    h = 0.1 * torch.randn(m, dtype=F64, generator=g)
    A = torch.eye(n, m, dtype=F64) + 0.3 * torch.randn(n, m, dtype=F64, generator=g)
    S = 0.2 * torch.randn(n, n, dtype=F64, generator=g)
    b = 0.1 * torch.randn(n, dtype=F64, generator=g)
    sensors = [0.5 * torch.randn(B, n, dtype=F64, generator=g) for _ in range(T)]
    return C, h, (A, S, b), sensors


def make_opt(C, h, model, **kw):
    Cp, hp = torch.nn.Parameter(C.clone()), torch.nn.Parameter(h.clone())
    return Cp, hp, TiPI([Cp, hp], model=model, **kw)


class Model:
    """A forward model object with attributes A, S, b (as models.LinearForwardModel has)."""

    def __init__(self, A, S, b):
        self.A, self.S, self.b = A.clone(), S.clone(), b.clone()


def took(opt, path):
    assert (opt.impl == "numpy") == (path == "small"), "the step did not take the path asked for"


MODEL = (torch.eye(2, dtype=F64), 0.1 * torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64))
