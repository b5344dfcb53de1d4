"""Small helpers shared by the tests of pitorch.checks, pitorch.lyapunov and pitorch.small."""

import importlib
import re

import numpy as np
import torch

lyap = importlib.import_module("pitorch.lyapunov")   # the module (pitorch.lyapunov is the function)


F64, F32 = torch.float64, torch.float32


def full(message: str) -> str:
    """A pattern that matches ``message`` exactly and in full."""
    return "^" + re.escape(message) + "$"


def stable(n, rho, seed):
    """A random non-normal n × n matrix scaled to spectral radius ``rho`` (NumPy)."""
    A = np.random.default_rng(seed).standard_normal((n, n))
    return rho * A / np.abs(np.linalg.eigvals(A)).max()


def spd(n, seed):
    V = np.random.default_rng(seed).standard_normal((n, n))
    return V @ V.T + 0.5 * np.eye(n)


# ---- UnstableDynamicsError -------------------------------------------------------------------------------------

TAIL = (": the linear loop s_t+1 = R s_t + xi has no stationary distribution (Eq. 13, 14), so its covariance and "
         "predictive information do not exist")
