"""NumPy references shared by the tests of pitorch.info."""

import re

import numpy as np
import pytest
import torch

F64 = torch.float64


EPS = torch.finfo(F64).eps


def t(x, dtype=F64):
    return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype)


def sigma_np(R, D):
    """Σ = R Σ Rᵀ + D (Eq. 14) as the linear system (1 − R ⊗ R) vec Σ = vec D (row-major vec)."""
    R, D = np.asarray(R, dtype=np.float64), np.asarray(D, dtype=np.float64)
    n = len(R)
    return np.linalg.solve(np.eye(n * n) - np.kron(R, R), D.reshape(-1)).reshape(n, n)


def pi_np(R, D, tau=1):
    """I(S_{t+τ}; S_t) = ½ ln|Σ| + ½ ln|Σ| − ½ ln|C| with C = [[Σ, R^τ Σ], [Σ R^τᵀ, Σ]] the joint covariance."""
    R = np.asarray(R, dtype=np.float64)
    S = sigma_np(R, D)
    Rt = np.linalg.matrix_power(R, tau)
    C = np.block([[S, Rt @ S], [S @ Rt.T, S]])
    return 0.5 * (2 * np.linalg.slogdet(S)[1] - np.linalg.slogdet(C)[1])


def objective_np(R, D, damping, tau=1):
    """K = I − λ tr Σ (Eq. 37)."""
    return pi_np(R, D, tau) - damping * np.trace(sigma_np(R, D))


def fd_grad(f, R, h=1e-6):
    """Central finite differences ∂f/∂R_ij in float64."""
    R = np.asarray(R, dtype=np.float64)
    g = np.zeros_like(R)
    for idx in np.ndindex(*R.shape):
        E = np.zeros_like(R)
        E[idx] = h
        g[idx] = (f(R + E) - f(R - E)) / (2 * h)
    return g


def cond_np(R, D, tau):
    """Σ_{τ|0} = Σ_{k<τ} R^k D R^kᵀ (Eq. 12), term by term."""
    R, D = np.asarray(R, dtype=np.float64), np.asarray(D, dtype=np.float64)
    out, Rk = np.zeros_like(D), np.eye(len(R))
    for _ in range(tau):
        out = out + Rk @ D @ Rk.T
        Rk = R @ Rk
    return out


def stable(n, seed, radius=0.8):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, n))
    return radius * X / np.abs(np.linalg.eigvals(X)).max()


def spd(n, seed):
    rng = np.random.default_rng(seed)
    Y = rng.standard_normal((n, n))
    return np.eye(n) + 0.3 * Y @ Y.T


def singular_conditional_message(tau):
    return (f"Sigma_t+tau|t = sum_(k<tau) R^k D R^k^T is singular for tau = {tau}: the noise D is singular and "
            f"{tau} step(s) of R do not spread it over every sensor direction, so s_t+tau is determined by s_t "
            f"along some direction and the predictive information is infinite (it does not exist)")


def unstable_message(rho, where=""):
    return (f"R has spectral radius {rho} >= 1{where}: the linear loop s_t+1 = R s_t + xi has no stationary "
            f"distribution (Eq. 13, 14), so its covariance and predictive information do not exist")


def raises_exactly(exc, message):
    return pytest.raises(exc, match="^" + re.escape(message) + "$")
