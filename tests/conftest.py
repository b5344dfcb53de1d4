import contextlib
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from pitorch.oscillator import rotation

if os.environ.get("PYTEST_XDIST_WORKER"):
    # several test processes share the cores (make test: pytest -n 2): one intra-op thread each, and the same for
    # the `python -m train` processes the tests start (torch's threads stall tiny operations on a busy machine)
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
"""The repository's root (where ``python -m train`` runs from)."""


def run_train(*args, check=True, env_extra=None, **kw):
    """``python -m train ARGS`` as a process of its own, from the repository's root (one torch thread)."""
    import subprocess
    import sys

    env = dict(os.environ, OMP_NUM_THREADS="1", **(env_extra or {}))
    return subprocess.run([sys.executable, "-m", "train", *args], cwd=ROOT, capture_output=True, text=True,
                          env=env, check=check, timeout=600, **kw)
F64 = torch.float64

V_NON_NORMAL = torch.tensor([[1.0, 0.5, 0.0], [0.0, 1.2, 0.3], [0.2, 0.0, 0.8]], dtype=F64)


def normal_matrix(n: int, seed: int, radius: float = 0.7) -> torch.Tensor:
    """A random normal matrix (orthogonal similarity of 2x2 rotation blocks and reals) of spectral radius ≤ radius."""
    g = torch.Generator().manual_seed(seed)
    Q, _ = torch.linalg.qr(torch.randn(n, n, dtype=F64, generator=g))
    B = torch.zeros(n, n, dtype=F64)
    i = 0
    while i < n:
        r = radius * (0.3 + 0.7 * torch.rand(1, dtype=F64, generator=g).item())
        if i + 1 < n:
            B[i:i + 2, i:i + 2] = r * rotation(torch.rand(1, dtype=F64, generator=g)[0] * math.pi)
            i += 2
        else:
            B[i, i] = r
            i += 1
    return Q @ B @ Q.T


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


@pytest.fixture(params=["small", "torch"])
def path(request, monkeypatch):
    """Run an optimizer on its NumPy path for one small learner, or on the torch path (size limits 0)."""
    import pitorch.small as small_paths

    monkeypatch.setattr(small_paths, "SMALL_ROWS", 4 if request.param == "small" else 0)
    monkeypatch.setattr(small_paths, "SMALL_DIM", 8 if request.param == "small" else 0)
    return request.param


def pytest_collection_modifyitems(config, items):
    """The slow tests first, each group in its collected order: under pytest-xdist's load scheduling (``make test``:
    ``-n 2``) the long tests then start early and the short ones fill the gaps, instead of one long test at the end
    keeping a core busy while the other idles."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
