import contextlib

import numpy as np
import pytest
import torch


def random_stable(n: int, rho: float, seed: int, normal: bool = False) -> np.ndarray:
    """A random n x n matrix with spectral radius exactly ``rho`` (non-normal unless ``normal``)."""
    rng = np.random.default_rng(seed)
    if normal:
        Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
        A = Q @ np.diag(rng.uniform(-1, 1, n)) @ Q.T
    else:
        A = rng.standard_normal((n, n))
    return A * (rho / np.max(np.abs(np.linalg.eigvals(A))))


def random_spd(n: int, seed: int, cond: float = 10.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return Q @ np.diag(np.geomspace(1.0, 1.0 / cond, n)) @ Q.T


@contextlib.contextmanager
def foreign_defaults(dtype: torch.dtype):
    """torch's default dtype set to ``dtype`` and its default device to ``meta`` inside the block (restored after):
    a tensor made without naming its device or dtype shows, as a meta tensor or the wrong float."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        with torch.device("meta"):
            yield
    finally:
        torch.set_default_dtype(previous)


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)


# Small matrices are fastest single-threaded, and OpenMP spin-waits badly on a loaded 2-core machine.
torch.set_num_threads(1)
