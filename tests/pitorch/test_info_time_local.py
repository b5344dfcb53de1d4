"""pitorch.info: tau, conditional_covariance and time_local_pi (Eq. 12) against NumPy, messages in full."""

import math

import numpy as np
import pytest
import torch
from info_references import F64, cond_np, raises_exactly, spd, stable, t

import pitorch
from pitorch.info import conditional_covariance

# --- tau ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tau", [0, 2.0, True])
def test_tau_error_names_tau_and_the_value(tau):
    """A bad τ is refused with the message of check_int, naming τ and what it got."""
    with raises_exactly(ValueError, f"tau must be an integer >= 1, got {tau!r}"):
        pitorch.predictive_information(0.5 * torch.eye(2, dtype=F64), torch.eye(2, dtype=F64), tau=tau)


# --- conditional_covariance -------------------------------------------------------------------------------


def test_conditional_covariance_is_the_sum_of_eq12_and_defaults_to_one_step():
    """Σ_{τ|0} = Σ_{k<τ} R^k D R^kᵀ; the default τ = 1 gives D itself; a rank-4 batch of R or of D broadcasts."""
    R, D = stable(2, 0), spd(2, 1)
    torch.testing.assert_close(conditional_covariance(t(R), t(D)), t(D), rtol=0, atol=0)
    torch.testing.assert_close(conditional_covariance(t(R), t(D), 3), t(cond_np(R, D, 3)), rtol=1e-13, atol=0)
    Rs = np.stack([R, 0.5 * R, -R])[None]                 # (1, 3, 2, 2)
    Ds = np.stack([D, 2.0 * D, np.eye(2)])[None]
    got_r, got_d = conditional_covariance(t(Rs), t(D), 3), conditional_covariance(t(R), t(Ds), 3)
    assert got_r.shape == got_d.shape == (1, 3, 2, 2)
    for j in range(3):
        torch.testing.assert_close(got_r[0, j], t(cond_np(Rs[0, j], D, 3)), rtol=1e-13, atol=1e-15)
        torch.testing.assert_close(got_d[0, j], t(cond_np(R, Ds[0, j], 3)), rtol=1e-13, atol=1e-15)


def test_conditional_covariance_errors_name_the_argument_and_the_shapes():
    with raises_exactly(ValueError, "R must have shape (..., n, n) with at least 2 dimensions, got shape (2,)"):
        conditional_covariance(torch.ones(2, dtype=F64), torch.eye(2, dtype=F64))
    with raises_exactly(ValueError, "D must have shape (..., n, n) with at least 2 dimensions, got shape (2,)"):
        conditional_covariance(torch.eye(2, dtype=F64), torch.ones(2, dtype=F64))
    R = 0.5 * torch.eye(2, dtype=F64).expand(1, 3, 2, 2)
    with raises_exactly(ValueError, "D must have shape (..., 2, 2) to match R, got (3, 3)"):
        conditional_covariance(R, torch.eye(3, dtype=F64))


# --- time_local_pi -----------------------------------------------------------------------------------------


def test_time_local_pi_scalar_closed_form_and_default_tau_two():
    """n = 1: Σ_{τ|0} = d Σ_{k<τ} r^{2k}, so the time-local PI is ½ ln(1 + r² + … + r^{2(τ−1)}), for any d;
    the default τ is 2."""
    r, d = 0.8, 0.3
    R, D = torch.tensor([[r]], dtype=F64), torch.tensor([[d]], dtype=F64)
    assert pitorch.time_local_pi(R, D).item() == pytest.approx(0.5 * math.log(1 + r ** 2), rel=1e-14)
    assert pitorch.time_local_pi(R, D, 3).item() == pytest.approx(0.5 * math.log(1 + r ** 2 + r ** 4), rel=1e-14)
    # unstable scalar loop: still defined (Eq. 12 is a finite sum)
    assert pitorch.time_local_pi(torch.tensor([[1.5]], dtype=F64), D, 3).item() == pytest.approx(
        0.5 * math.log(1 + 1.5 ** 2 + 1.5 ** 4), rel=1e-14)


def test_time_local_pi_of_a_rank_four_batch_of_three_by_three_loops():
    """R of shape (2, 1, 3, 3) against one D: each element is ½ ln|Σ_{τ|0}| − ½ ln|D| of its own R."""
    Rs = np.stack([stable(3, 2), stable(3, 3, radius=1.3)])[:, None]
    D = spd(3, 4)
    got = pitorch.time_local_pi(t(Rs), t(D), 3)
    assert got.shape == (2, 1)
    for i in range(2):
        want = 0.5 * (np.linalg.slogdet(cond_np(Rs[i, 0], D, 3))[1] - np.linalg.slogdet(D)[1])
        assert got[i, 0].item() == pytest.approx(want, rel=1e-12)


def test_time_local_pi_float64_R_with_float32_D_is_computed_in_float64():
    R = stable(2, 5)
    D32 = torch.tensor([[1.0, 0.3], [0.3, 0.5]], dtype=torch.float32)
    v = pitorch.time_local_pi(t(R), D32, 3)
    assert v.dtype == F64
    D = D32.double().numpy()
    assert v.item() == pytest.approx(0.5 * (np.linalg.slogdet(cond_np(R, D, 3))[1] - np.linalg.slogdet(D)[1]),
                                     rel=1e-12)


def test_time_local_pi_errors_name_the_argument():
    eye = torch.eye(2, dtype=F64)
    with raises_exactly(ValueError, "R must have shape (..., n, n) with at least 2 dimensions, got shape (2,)"):
        pitorch.time_local_pi(torch.ones(2, dtype=F64), eye)
    with raises_exactly(ValueError, "D must have shape (..., n, n) with at least 2 dimensions, got shape (2,)"):
        pitorch.time_local_pi(eye, torch.ones(2, dtype=F64))
    bad = torch.tensor([[0.5, float("nan")], [0.0, 0.5]], dtype=F64)
    with raises_exactly(ValueError, "R must be finite, found nan at index (0, 1)"):
        pitorch.time_local_pi(bad, eye)
    with raises_exactly(ValueError, "D must be finite, found nan at index (0, 1)"):
        pitorch.time_local_pi(eye, bad)
    with raises_exactly(ValueError, "D must be positive definite, but its smallest eigenvalue is -1"):
        pitorch.time_local_pi(eye, torch.diag(torch.tensor([1.0, -1.0], dtype=F64)))


def test_time_local_pi_refuses_a_float32_d_that_is_indefinite_in_float64():
    """D = [[2, 1], [1, 1/2 − 2⁻²⁵]] in float32 passes float32's Cholesky (check_spd in D's own dtype), but its
    determinant −2⁻²⁴ is negative: in the float64 of R its factorization fails, and the error says so."""
    D32 = torch.tensor([[2.0, 1.0], [1.0, 0.5 - 2.0 ** -25]], dtype=torch.float32)
    if int(torch.linalg.cholesky_ex(D32).info) != 0:
        pytest.skip("this platform's float32 Cholesky already refuses D")
    assert float(D32[1, 1]) * 2.0 - 1.0 == -(2.0 ** -24)
    with raises_exactly(ValueError, "D is not positive definite (numerically singular); the PI is not finite"):
        pitorch.time_local_pi(0.5 * torch.eye(2, dtype=F64), D32, 3)
