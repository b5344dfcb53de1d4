"""The learning rules written out in NumPy, as references for the tests of pitorch.rules and pitorch.optim
(and the small helpers those tests share)."""

import math
import re

import numpy as np
import scipy.linalg
import torch

F64, F32 = torch.float64, torch.float32


def t(a, dtype=F64):
    return torch.tensor(np.asarray(a), dtype=dtype)


def full(message):
    """A pytest ``match`` pattern for the whole message."""
    return "^" + re.escape(message) + "$"


def rot(c, phi):
    return c * np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])


# ---- numpy references: the equations written out ------------------------------------------------------------

def np_r_space(R, gamma=None):
    """(1 − RRᵀ)⁻¹ R, or (1 − RRᵀ)⁻² (γ − RRᵀ) R (Eq. 42, 64), one matrix."""
    n = R.shape[-1]
    Q = np.eye(n) - R @ R.T
    if gamma is None:
        return np.linalg.solve(Q, R)
    return np.linalg.solve(Q, np.linalg.solve(Q, (gamma * np.eye(n) - R @ R.T) @ R))


def np_objective(R, damping=0.0):
    """K = ½ ln det Σ − ½ ln det D − damping · tr Σ for D = 1, Σ = R Σ Rᵀ + 1 (SciPy's Lyapunov solver)."""
    Sigma = scipy.linalg.solve_discrete_lyapunov(R, np.eye(R.shape[0]))
    return 0.5 * np.linalg.slogdet(Sigma)[1] - damping * np.trace(Sigma)


def fd_grad(f, R, h=1e-6):
    """Central finite differences of a scalar function of a matrix."""
    g = np.zeros_like(R)
    for idx in np.ndindex(R.shape):
        E = np.zeros_like(R)
        E[idx] = h
        g[idx] = (f(R + E) - f(R - E)) / (2 * h)
    return g


def np_dep_raw(X, M, tau, theta):
    """C = Σ_{k=1}^{K} ⟨M ẋ_{t−k} ẋ_{t−k−θ}ᵀ⟩_batch, K = min(t − θ, τ) − 2, ẋ_u = x_u − x_{u−1}; X is the whole
    history (t + 1, B, n), oldest first (dep.py's module docstring)."""
    t_ = X.shape[0] - 1
    K = min(t_ - theta, tau) - 2
    C = np.zeros((M.shape[0], X.shape[-1]))
    for k in range(1, K + 1):
        now = X[t_ - k] - X[t_ - k - 1]
        past = X[t_ - k - theta] - X[t_ - k - theta - 1]
        for b in range(X.shape[1]):
            C += np.outer(M @ now[b], past[b]) / X.shape[1]
    return C


def np_dep_norm(C, M, kappa, reg=1e-12):
    """Each row scaled to κ / (‖(C Mᵀ)_i‖ + δ)."""
    return C * (kappa / (np.linalg.norm(C @ M.T, axis=-1, keepdims=True) + reg))


def np_dep_run(xs, ys, M, kappa, tau, theta, bias_rate, h0, reg=1e-12):
    """C and h after stepping DEP with xs[k] (B, n) and ys[k] (B, m) (None: no bias step): C is recomputed from
    the whole history, h ← h − clip(r_b ⟨y⟩, ±0.05) − 0.001 h on every step with a window of ≥ θ + 3 values."""
    h = np.array(h0, dtype=float)
    C = np.zeros((M.shape[0], xs[0].shape[-1]))
    for k in range(len(xs)):
        if k + 1 >= theta + 3:
            C = np_dep_norm(np_dep_raw(np.stack(xs[:k + 1]), M, tau, theta), M, kappa, reg)
            if ys[k] is not None:
                h = h - np.clip(bias_rate * ys[k].mean(0), -0.05, 0.05) - 0.001 * h
    return C, h


def np_hebbian(C, V, s, damping=0.0, backprojection=True, T=None):
    """The mean of ã s̃ᵀ minus the damping term: V⁻¹ (Σ̂ − λ/2 (Σ̂₁Σ̂₂ + Σ̂₂Σ̂₁)) R (least squares for tall V) or
    Vᵀ (…) R, Σ̂ = ⟨s sᵀ⟩, Σ̂₁, Σ̂₂ the same over the first and second half (hebbian.py's docstring)."""
    R = V @ C + (0 if T is None else T)
    s = s.reshape(-1, s.shape[-1])
    N = s.shape[0]
    Sig = s.T @ s / N
    if damping:
        a, b = s[:N // 2], s[N // 2:]
        S1, S2 = a.T @ a / len(a), b.T @ b / len(b)
        Sig = Sig - 0.5 * damping * (S1 @ S2 + S2 @ S1)
    X = Sig @ R
    return np.linalg.pinv(V) @ X if backprojection else V.T @ X


I2 = torch.eye(2, dtype=F64)
