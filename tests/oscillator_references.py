"""Small NumPy references shared by the oscillator and forward-model tests."""

import math

import numpy as np
import torch

F64, F32 = torch.float64, torch.float32


NU = 1e-9   # models.forward.NOISE_FLOOR, the documented ν


def lyapunov_np(R: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Σ = R Σ Rᵀ + D from the Kronecker form (row-major vec): (1 − R ⊗ R) vec Σ = vec D."""
    n = R.shape[0]
    return np.linalg.solve(np.eye(n * n) - np.kron(R, R), D.reshape(-1)).reshape(n, n)


def rot_np(phi: float) -> np.ndarray:
    return np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])


def unstable_message(name: str, rho: float) -> str:
    return (f"{name} has spectral radius {rho:.10g} >= 1: the linear loop s_t+1 = R s_t + xi has no stationary "
            f"distribution (Eq. 13, 14), so its covariance and predictive information do not exist")
