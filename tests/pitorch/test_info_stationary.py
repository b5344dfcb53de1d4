"""pitorch.info: predictive_information (Eq. 18) and pi_objective (Eq. 37) against SciPy's Lyapunov solver and
NumPy determinants: values, dtypes, batches, the singularity tests, messages in full."""

import math

import numpy as np
import pytest
import torch
from info_references import (
    EPS,
    F64,
    objective_np,
    pi_np,
    raises_exactly,
    singular_conditional_message,
    spd,
    stable,
    t,
)

import pitorch

# --- predictive_information: values, dtypes, batches --------------------------------------------------------


@pytest.mark.parametrize("n", [2, 3])
def test_pi_of_a_rank_four_batch_equals_the_definition(n):
    """R of shape (2, 1, n, n): the size of a batch dimension never selects the n ≤ 2 closed form or the
    n = 1 branch (PI from the joint covariance of (s_{t+τ}, s_t))."""
    Rs = np.stack([stable(n, 6), stable(n, 7, radius=0.95)])[:, None]
    D = spd(n, 8)
    for tau in (1, 2):
        got = pitorch.predictive_information(t(Rs), t(D), tau)
        assert got.shape == (2, 1)
        for i in range(2):
            assert got[i, 0].item() == pytest.approx(pi_np(Rs[i, 0], D, tau), rel=1e-10)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_pi_mixed_dtypes_promote_to_float64(n):
    """A float32 R with a float64 D, and a float64 R with a float32 D (τ = 1 and 2), give the float64 PI of the
    same numbers."""
    R, D = stable(n, 9), spd(n, 10)
    R32, D32 = t(R, torch.float32), t(D, torch.float32)
    for tau in (1, 2):
        v = pitorch.predictive_information(R32, t(D), tau)
        assert v.dtype == F64
        assert v.item() == pytest.approx(pi_np(R32.double().numpy(), D, tau), rel=1e-10)
        v = pitorch.predictive_information(t(R), D32, tau)
        assert v.dtype == F64
        assert v.item() == pytest.approx(pi_np(R, D32.double().numpy(), tau), rel=1e-10)


def test_pi_is_invariant_under_scaling_the_noise():
    """Eq. 18 is a ratio of determinants: PI(R, s D) = PI(R, D) for every s > 0 (here s = 1e±30, n = 3), also
    in a batch whose members differ in scale by 1e20; the singularity test is relative to each matrix."""
    R, D = stable(3, 11), spd(3, 12)
    for tau in (1, 2):
        want = pi_np(R, D, tau)
        for s in (1e-30, 1e30):
            assert pitorch.predictive_information(t(R), t(s * D), tau).item() == pytest.approx(want, rel=1e-9)
        both = pitorch.predictive_information(t(R), t(np.stack([1e-20 * D, D])), tau)
        np.testing.assert_allclose(both.numpy(), [want, want], rtol=1e-9)


def test_method_is_passed_to_the_lyapunov_solver():
    R, D = torch.eye(3, dtype=F64) * 0.5, torch.eye(3, dtype=F64)
    msg = "method='closed' is for n <= 2, got n = 3; use method='doubling'"
    with raises_exactly(ValueError, msg):
        pitorch.predictive_information(R, D, method="closed")
    with raises_exactly(ValueError, msg):
        pitorch.whitened_operator(R, D, method="closed")


def test_check_false_skips_the_validation_and_check_true_runs_it():
    """check=True refuses a D asymmetric beyond 1e-10; check=False does not validate (Σ is then that of the
    symmetric part), in predictive_information, pi_objective (default check=True) and pi_objective_grad's
    general path."""
    R = stable(2, 13)
    Ds = np.array([[1.0, 0.3], [0.3, 2.0]])
    Da = Ds.copy()
    Da[1, 0] += 1e-8
    msg = "D must be symmetric, but max |D - D^T| / max |D| = 5e-09 > 1e-10"
    want = pi_np(R, Ds)
    for call in (lambda **kw: pitorch.predictive_information(t(R), t(Da), **kw),
                 lambda **kw: pitorch.pi_objective(t(R), t(Da), 0.0, 1, **kw),
                 lambda **kw: pitorch.pi_objective_grad(t(R), t(Da), 0.0, method="doubling", **kw)[0]):
        with raises_exactly(ValueError, msg):
            call(check=True)
        assert call(check=False).item() == pytest.approx(want, rel=1e-7)
    with raises_exactly(ValueError, msg):
        pitorch.pi_objective(t(R), t(Da))


# --- predictive_information: the singularity tests ----------------------------------------------------------


@pytest.mark.parametrize("n, tau", [(1, 1), (1, 2), (2, 1), (2, 2), (3, 1), (3, 2)])
def test_singular_conditional_covariance_is_refused_naming_tau(n, tau):
    """A noise D that misses a direction R never mixes into (here R = ½ 1, D = diag(1, …, 1, 0); for n = 1 and
    n = 2 also D = 0) makes Σ_{τ|0} singular: the PI is infinite, and the error says so for that τ."""
    R = 0.5 * torch.eye(n, dtype=F64)
    D = torch.diag(torch.tensor([1.0] * (n - 1) + [0.0], dtype=F64))
    with raises_exactly(ValueError, singular_conditional_message(tau)):
        pitorch.predictive_information(R, D, tau)
    if n <= 2:
        with raises_exactly(ValueError, singular_conditional_message(tau)):
            pitorch.predictive_information(R, torch.zeros(n, n, dtype=F64), tau)


def test_the_two_by_two_singularity_test_is_det_over_scale_above_16_eps():
    """n = 2 (closed form): Σ_{τ|0} counts as singular iff |Σ_c| ≤ 16 eps (|c00| + |c11|)², a test invariant
    under scaling D. With R = r 1, Σ = D / (1 − r²) and the PI is −ln(1 − r²) for every accepted D."""
    r = 0.5
    R = r * torch.eye(2, dtype=F64)
    want = -math.log(1 - r ** 2)
    for D in (np.diag([1.0, 16.5 * EPS]), np.diag([1.0, 1e-8]), 1e10 * np.diag([1.0, 1e-8])):
        assert pitorch.predictive_information(R, t(D)).item() == pytest.approx(want, rel=1e-12)
    c = 1 - 10 * EPS    # rank one up to rounding: |D| = 20 eps < 16 eps (1 + 1)^2
    for D in (1e10 * np.diag([1.0, 1e-15]), 1e-10 * np.diag([1.0, 1e-15]), np.diag([1.0, 15.5 * EPS]),
              np.array([[1.0, c], [c, 1.0]])):
        with raises_exactly(ValueError, singular_conditional_message(1)):
            pitorch.predictive_information(R, t(D))


def test_the_cholesky_singularity_test_is_pivot_ratio_above_16_n_eps():
    """n ≥ 3 (Cholesky): a pivot d_i with d_i² ≤ 16 n eps · max_j d_j² is singular to rounding (the bound itself
    included), also for a rank-four batch; with R = ½ 1 the PI of an accepted D is −(n/2) ln(3/4)."""
    R3 = 0.5 * torch.eye(3, dtype=F64)
    want = -1.5 * math.log(0.75)
    assert pitorch.predictive_information(R3, t(np.diag([1.0, 1.0, 49.5 * EPS]))).item() == pytest.approx(
        want, rel=1e-12)
    for R in (R3, R3.expand(1, 1, 3, 3)):
        with raises_exactly(ValueError, singular_conditional_message(1)):
            pitorch.predictive_information(R, t(np.diag([1.0, 1.0, 30 * EPS])))
    with raises_exactly(ValueError, singular_conditional_message(1)):   # d² = 2^-46 = 16 · 4 · eps exactly
        pitorch.predictive_information(0.5 * torch.eye(4, dtype=F64), t(np.diag([1.0, 1.0, 1.0, 2.0 ** -46])))


def test_check_false_never_turns_an_indefinite_d_into_a_number():
    """With check=False an indefinite D is not validated, but its failed Cholesky factorization still raises."""
    with raises_exactly(ValueError, singular_conditional_message(1)):
        pitorch.predictive_information(0.5 * torch.eye(3, dtype=F64), t(np.diag([1.0, 1.0, -0.5])), check=False)


def test_sigma_singular_to_rounding_is_refused():
    """Σ_{τ|0} = D is accepted (pivot ratio 1e-12) while Σ = diag(1/(1 − 0.999²), 1, 1e-12) is singular to
    rounding (ratio 2e-15 < 48 eps)."""
    R = torch.diag(torch.tensor([0.999, 0.0, 0.0], dtype=F64))
    D = torch.diag(torch.tensor([1.0, 1.0, 1e-12], dtype=F64))
    with raises_exactly(ValueError, "Sigma is singular: the noise D never reaches some direction of the state "
                                    "space ((R, D) is not controllable), so the stationary distribution is "
                                    "degenerate and the predictive information does not exist"):
        pitorch.predictive_information(R, D)


# --- pi_objective --------------------------------------------------------------------------------------------


def test_pi_objective_subtracts_damping_times_trace_per_batch_element():
    """K = I − λ tr Σ (Eq. 37), for λ = 1 too, elementwise over a batch of R."""
    Rs = np.stack([stable(3, 14), stable(3, 15, radius=0.6)])
    D = spd(3, 16)
    for damping in (1, 1.0, 0.25):
        got = pitorch.pi_objective(t(Rs), t(D), damping, 2)
        assert got.shape == (2,)
        np.testing.assert_allclose(got.numpy(), [objective_np(R, D, damping, 2) for R in Rs], rtol=1e-10)


@pytest.mark.parametrize("damping", [True, float("inf"), "x", -0.5])
def test_damping_errors_name_the_value(damping):
    msg = f"damping must be a finite number >= 0, got {damping!r}"
    R, D = 0.5 * torch.eye(2, dtype=F64), torch.eye(2, dtype=F64)
    with raises_exactly(ValueError, msg):
        pitorch.pi_objective(R, D, damping)
    with raises_exactly(ValueError, msg):
        pitorch.pi_objective_grad(R, D, damping)
