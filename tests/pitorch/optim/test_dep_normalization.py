"""DEP's row normalization beside depRL's literal "independent" indexing: the same row factors, applied to rows
here (LpzRobots' dep.cpp) and to columns there (depRL's einsum "ijk,ik->ijk"); they agree only where every row
has the same norm, and depRL's cannot run with n != m."""

import numpy as np
import pytest
import torch

from pitorch.optim import dep_normalize

F64 = torch.float64


def deprl_independent(C: np.ndarray, M: np.ndarray, kappa: float, reg: float) -> np.ndarray:
    """depRL's normalization, literally: C (batch i, motors j, sensors k), M (batch i, motors m, sensors k)."""
    R = np.einsum("ijk, imk->ijm", C, M)
    factor = kappa / (np.linalg.norm(R, axis=-1) + reg)
    return np.einsum("ijk,ik->ijk", C, factor)


def test_rows_are_scaled_here_and_columns_by_the_row_factors_there():
    g = torch.Generator().manual_seed(0)
    C = torch.randn(3, 3, dtype=F64, generator=g)           # a non-symmetric C: its rows have different norms
    M = torch.eye(3, dtype=F64)
    ours = dep_normalize(C, M, kappa=2.0).numpy()
    theirs = deprl_independent(C.numpy()[None], M.numpy()[None], 2.0, 1e-12)[0]
    factor = 2.0 / (np.linalg.norm(C.numpy() @ M.numpy().T, axis=-1) + 1e-12)
    np.testing.assert_allclose(ours, factor[:, None] * C.numpy(), rtol=1e-14)      # row j times f_j
    np.testing.assert_allclose(theirs, C.numpy() * factor[None, :], rtol=1e-14)    # column k times f_k
    np.testing.assert_allclose(np.linalg.norm(ours @ M.numpy().T, axis=-1), 2.0, rtol=1e-12)  # rows of norm κ
    assert np.abs(ours - theirs).max() > 0.1
    assert not np.allclose(np.linalg.norm(theirs @ M.numpy().T, axis=-1), 2.0)


def test_they_agree_where_every_row_has_the_same_norm():
    C = torch.tensor([[0.0, 2.0], [2.0, 0.0]], dtype=F64)   # a permutation: equal row norms
    M = torch.eye(2, dtype=F64)
    np.testing.assert_allclose(dep_normalize(C, M, kappa=1.5).numpy(),
                               deprl_independent(C.numpy()[None], M.numpy()[None], 1.5, 1e-12)[0], rtol=1e-14)


def test_deprl_indexing_cannot_run_with_more_sensors_than_motors():
    C = torch.ones(2, 3, dtype=F64)                          # m = 2 motors, n = 3 sensors (velocities, say)
    M = torch.eye(2, 3, dtype=F64)
    assert dep_normalize(C, M, kappa=1.0).shape == (2, 3)
    with pytest.raises(ValueError):
        deprl_independent(C.numpy()[None], M.numpy()[None], 1.0, 1e-12)
