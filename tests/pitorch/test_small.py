"""pitorch.small: NumPy views of tensors (Views) against numpy_view and plain identity checks."""

import numpy as np
import pytest
import torch
from check_references import F64, lyap

from pitorch import small
from pitorch.stability import UnstableDynamicsError, spectral_radius

# ---- small.Views -----------------------------------------------------------------------------------------------

def test_views_of_another_tensor_on_the_same_storage():
    """A transposed view shares the data pointer of its base: Views must still give it its own array."""
    x = torch.arange(6.0, dtype=F64).reshape(2, 3)
    v = small.Views()
    (a,) = v.get(x)
    assert a.shape == (2, 3)
    xt = x.mT
    assert xt.data_ptr() == x.data_ptr()
    (b,) = v.get(xt)
    assert b.shape == (3, 2) and np.array_equal(b, np.arange(6.0).reshape(2, 3).T)
    assert v.get() == ()


def test_a_direct_solver_asked_for_solves_a_loop_too_slow_for_doubling():
    """method="kronecker" is the Kronecker solve, not the doubling: at ρ = 1 − 1e-15 the series Eq. 13 does not
    converge in float64's 51 doubling steps (the doubling raises), while the linear system still has the
    stationary Σ = D / (1 − r²) (to the ≈ 5 % that rounding of 1 − r² allows)."""
    r = 1 - 1e-15
    R, D = r * torch.eye(3, dtype=F64), torch.eye(3, dtype=F64)
    with pytest.raises(UnstableDynamicsError):
        lyap.lyapunov(R, D, method="doubling")
    S = lyap.lyapunov(R, D, method="kronecker")
    np.testing.assert_allclose(S.numpy(), np.eye(3) / (1 - r * r), rtol=0.1)


def test_spectral_radius_names_r_and_reads_the_size_of_the_matrix_not_of_a_batch():
    """spectral_radius refuses a non-square R naming R; a (2, 1, 3, 3) batch (a batch dimension of size 1 where a
    2-d R has its column count) is a batch of 3 x 3 matrices, compared with NumPy's eigenvalues."""
    with pytest.raises(ValueError, match=r"^R must "):
        spectral_radius(torch.zeros(2, 3, dtype=F64))
    rng = np.random.default_rng(5)
    R = rng.standard_normal((2, 1, 3, 3)) * 0.4
    got = spectral_radius(torch.tensor(R))
    assert tuple(got.shape) == (2, 1)
    np.testing.assert_allclose(got.numpy(), np.abs(np.linalg.eigvals(R)).max(-1), rtol=1e-12)
