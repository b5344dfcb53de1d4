"""Small helpers shared by the tests of pitorch.estimators, pitorch.online and pitorch.metrics."""

import re

import numpy as np
import torch
from scipy.special import digamma

F64, F32 = torch.float64, torch.float32


def full(message: str) -> str:
    return "^" + re.escape(message) + "$"


def series(T, n, seed, scale=1.0):
    """A (T, n) AR(1) series (a rotation-like R plus unit noise): correlated neighbours, no ties."""
    rng = np.random.default_rng(seed)
    R = 0.7 * np.array([[0.8, -0.6], [0.6, 0.8]])[:n, :n]
    s = np.zeros((T, n))
    for t in range(1, T):
        s[t] = R @ s[t - 1] + rng.standard_normal(n)
    return scale * s


def ksg_reference(x: np.ndarray, y: np.ndarray, k: int) -> float:
    """Kraskov, Stögbauer, Grassberger (2004), algorithm 1 over all pairs (max-norm): ε_i the joint distance to the
    k-th nearest other point, n_x, n_y the other points strictly closer than ε_i in each marginal."""
    N = len(x)
    dx = np.abs(x[:, None, :] - x[None, :, :]).max(-1)
    dy = np.abs(y[:, None, :] - y[None, :, :]).max(-1)
    total = 0.0
    for i in range(N):
        others = [j for j in range(N) if j != i]
        eps = sorted(max(dx[i, j], dy[i, j]) for j in others)[k - 1]
        total += digamma(sum(dx[i, j] < eps for j in others) + 1) + digamma(sum(dy[i, j] < eps for j in others) + 1)
    return float(digamma(k) + digamma(N) - total / N)


def gaussian_mi(C: np.ndarray, n: int) -> float:
    """½ ln|C_xx| + ½ ln|C_yy| − ½ ln|C| of a 2n × 2n covariance."""
    ld = lambda a: np.linalg.slogdet(a)[1]  # noqa: E731
    return 0.5 * (ld(C[:n, :n]) + ld(C[n:, n:]) - ld(C))


def weighted_moments(s: np.ndarray, tau: int, decay: float):
    """Mean and (1/N) covariance of the pairs z = (s_u, s_{u+τ}) of s (T, B, n), update u's B pairs weighted by
    β^(U−1−u), normalized; explicit sums over u and b."""
    T, B, n = s.shape
    U = T - tau
    w = np.array([decay ** (U - 1 - u) for u in range(U)])
    w = w / w.sum()
    z = np.concatenate([s[:-tau], s[tau:]], axis=-1)
    mean = sum(w[u] * z[u, b] for u in range(U) for b in range(B)) / B
    cov = sum(w[u] * np.outer(z[u, b] - mean, z[u, b] - mean) for u in range(U) for b in range(B)) / B
    return mean, cov
