"""pitorch.info against references written out from the definitions (issue 17: tests that catch a wrong formula).

The stationary covariance Σ comes from the linear system (1 − R ⊗ R) vec Σ = vec D (Eq. 14), the PI from the
joint covariance of (s_{t+τ}, s_t) and numpy log-determinants (Eq. 18, 55), gradients from central finite
differences of that reference in float64. The edge cases are the documented ones: the rounding thresholds of
the singularity tests, the messages that name the argument and the value, dtype promotion, batch shapes.
"""

import math
import re

import numpy as np
import pytest
import torch

import pitorch
from pitorch.info import conditional_covariance, pi_objective_grad_members

F64 = torch.float64
EPS = torch.finfo(F64).eps


def _t(x, dtype=F64):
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
    torch.testing.assert_close(conditional_covariance(_t(R), _t(D)), _t(D), rtol=0, atol=0)
    torch.testing.assert_close(conditional_covariance(_t(R), _t(D), 3), _t(cond_np(R, D, 3)), rtol=1e-13, atol=0)
    Rs = np.stack([R, 0.5 * R, -R])[None]                 # (1, 3, 2, 2)
    Ds = np.stack([D, 2.0 * D, np.eye(2)])[None]
    got_r, got_d = conditional_covariance(_t(Rs), _t(D), 3), conditional_covariance(_t(R), _t(Ds), 3)
    assert got_r.shape == got_d.shape == (1, 3, 2, 2)
    for j in range(3):
        torch.testing.assert_close(got_r[0, j], _t(cond_np(Rs[0, j], D, 3)), rtol=1e-13, atol=1e-15)
        torch.testing.assert_close(got_d[0, j], _t(cond_np(R, Ds[0, j], 3)), rtol=1e-13, atol=1e-15)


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
    got = pitorch.time_local_pi(_t(Rs), _t(D), 3)
    assert got.shape == (2, 1)
    for i in range(2):
        want = 0.5 * (np.linalg.slogdet(cond_np(Rs[i, 0], D, 3))[1] - np.linalg.slogdet(D)[1])
        assert got[i, 0].item() == pytest.approx(want, rel=1e-12)


def test_time_local_pi_float64_R_with_float32_D_is_computed_in_float64():
    R = stable(2, 5)
    D32 = torch.tensor([[1.0, 0.3], [0.3, 0.5]], dtype=torch.float32)
    v = pitorch.time_local_pi(_t(R), D32, 3)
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


# --- predictive_information: values, dtypes, batches --------------------------------------------------------


@pytest.mark.parametrize("n", [2, 3])
def test_pi_of_a_rank_four_batch_equals_the_definition(n):
    """R of shape (2, 1, n, n): the size of a batch dimension never selects the n ≤ 2 closed form or the
    n = 1 branch (PI from the joint covariance of (s_{t+τ}, s_t))."""
    Rs = np.stack([stable(n, 6), stable(n, 7, radius=0.95)])[:, None]
    D = spd(n, 8)
    for tau in (1, 2):
        got = pitorch.predictive_information(_t(Rs), _t(D), tau)
        assert got.shape == (2, 1)
        for i in range(2):
            assert got[i, 0].item() == pytest.approx(pi_np(Rs[i, 0], D, tau), rel=1e-10)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_pi_mixed_dtypes_promote_to_float64(n):
    """A float32 R with a float64 D, and a float64 R with a float32 D (τ = 1 and 2), give the float64 PI of the
    same numbers."""
    R, D = stable(n, 9), spd(n, 10)
    R32, D32 = _t(R, torch.float32), _t(D, torch.float32)
    for tau in (1, 2):
        v = pitorch.predictive_information(R32, _t(D), tau)
        assert v.dtype == F64
        assert v.item() == pytest.approx(pi_np(R32.double().numpy(), D, tau), rel=1e-10)
        v = pitorch.predictive_information(_t(R), D32, tau)
        assert v.dtype == F64
        assert v.item() == pytest.approx(pi_np(R, D32.double().numpy(), tau), rel=1e-10)


def test_pi_is_invariant_under_scaling_the_noise():
    """Eq. 18 is a ratio of determinants: PI(R, s D) = PI(R, D) for every s > 0 (here s = 1e±30, n = 3), also
    in a batch whose members differ in scale by 1e20; the singularity test is relative to each matrix."""
    R, D = stable(3, 11), spd(3, 12)
    for tau in (1, 2):
        want = pi_np(R, D, tau)
        for s in (1e-30, 1e30):
            assert pitorch.predictive_information(_t(R), _t(s * D), tau).item() == pytest.approx(want, rel=1e-9)
        both = pitorch.predictive_information(_t(R), _t(np.stack([1e-20 * D, D])), tau)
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
    for call in (lambda **kw: pitorch.predictive_information(_t(R), _t(Da), **kw),
                 lambda **kw: pitorch.pi_objective(_t(R), _t(Da), 0.0, 1, **kw),
                 lambda **kw: pitorch.pi_objective_grad(_t(R), _t(Da), 0.0, method="doubling", **kw)[0]):
        with raises_exactly(ValueError, msg):
            call(check=True)
        assert call(check=False).item() == pytest.approx(want, rel=1e-7)
    with raises_exactly(ValueError, msg):
        pitorch.pi_objective(_t(R), _t(Da))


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
        assert pitorch.predictive_information(R, _t(D)).item() == pytest.approx(want, rel=1e-12)
    c = 1 - 10 * EPS    # rank one up to rounding: |D| = 20 eps < 16 eps (1 + 1)^2
    for D in (1e10 * np.diag([1.0, 1e-15]), 1e-10 * np.diag([1.0, 1e-15]), np.diag([1.0, 15.5 * EPS]),
              np.array([[1.0, c], [c, 1.0]])):
        with raises_exactly(ValueError, singular_conditional_message(1)):
            pitorch.predictive_information(R, _t(D))


def test_the_cholesky_singularity_test_is_pivot_ratio_above_16_n_eps():
    """n ≥ 3 (Cholesky): a pivot d_i with d_i² ≤ 16 n eps · max_j d_j² is singular to rounding (the bound itself
    included), also for a rank-four batch; with R = ½ 1 the PI of an accepted D is −(n/2) ln(3/4)."""
    R3 = 0.5 * torch.eye(3, dtype=F64)
    want = -1.5 * math.log(0.75)
    assert pitorch.predictive_information(R3, _t(np.diag([1.0, 1.0, 49.5 * EPS]))).item() == pytest.approx(
        want, rel=1e-12)
    for R in (R3, R3.expand(1, 1, 3, 3)):
        with raises_exactly(ValueError, singular_conditional_message(1)):
            pitorch.predictive_information(R, _t(np.diag([1.0, 1.0, 30 * EPS])))
    with raises_exactly(ValueError, singular_conditional_message(1)):   # d² = 2^-46 = 16 · 4 · eps exactly
        pitorch.predictive_information(0.5 * torch.eye(4, dtype=F64), _t(np.diag([1.0, 1.0, 1.0, 2.0 ** -46])))


def test_check_false_never_turns_an_indefinite_d_into_a_number():
    """With check=False an indefinite D is not validated, but its failed Cholesky factorization still raises."""
    with raises_exactly(ValueError, singular_conditional_message(1)):
        pitorch.predictive_information(0.5 * torch.eye(3, dtype=F64), _t(np.diag([1.0, 1.0, -0.5])), check=False)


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
        got = pitorch.pi_objective(_t(Rs), _t(D), damping, 2)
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


# --- pi_objective_grad ---------------------------------------------------------------------------------------


def test_pi_objective_grad_default_is_the_undamped_pi_and_its_gradient():
    R, D = stable(2, 17), spd(2, 18)
    K, grad = pitorch.pi_objective_grad(_t(R), _t(D))
    assert K.item() == pytest.approx(pi_np(R, D), rel=1e-12)
    np.testing.assert_allclose(grad.numpy(), fd_grad(lambda X: pi_np(X, D), R), rtol=1e-6, atol=1e-8)


def test_pi_objective_grad_of_one_R_against_a_batch_of_D():
    """R (2, 2) with D (3, 2, 2): the batched general path, element by element against finite differences."""
    R = stable(2, 19)
    Ds = np.stack([spd(2, 20), spd(2, 21), np.eye(2)])
    K, grad = pitorch.pi_objective_grad(_t(R), _t(Ds), 0.3)
    assert K.shape == (3,) and grad.shape == (3, 2, 2)
    for j in range(3):
        assert K[j].item() == pytest.approx(objective_np(R, Ds[j], 0.3), rel=1e-10)
        np.testing.assert_allclose(grad[j].numpy(), fd_grad(lambda X, Dj=Ds[j]: objective_np(X, Dj, 0.3), R), rtol=1e-6,
                                   atol=1e-8)


def test_pi_objective_grad_of_a_rank_four_batch():
    Rs = np.stack([stable(3, 22), stable(3, 23, radius=0.5)])[:, None]   # (2, 1, 3, 3)
    D = spd(3, 24)
    K, grad = pitorch.pi_objective_grad(_t(Rs), _t(D), 0.2)
    assert K.shape == (2, 1) and grad.shape == (2, 1, 3, 3)
    for i in range(2):
        assert K[i, 0].item() == pytest.approx(objective_np(Rs[i, 0], D, 0.2), rel=1e-10)
        np.testing.assert_allclose(grad[i, 0].numpy(), fd_grad(lambda X: objective_np(X, D, 0.2), Rs[i, 0]),
                                   rtol=1e-6, atol=1e-8)


def test_pi_objective_grad_float32_R_with_float64_D():
    R32, D = _t(stable(2, 25), torch.float32), spd(2, 26)
    R = R32.double().numpy()
    K, grad = pitorch.pi_objective_grad(R32, _t(D), 0.1)
    assert K.dtype == grad.dtype == F64
    assert K.item() == pytest.approx(objective_np(R, D, 0.1), rel=1e-10)
    np.testing.assert_allclose(grad.numpy(), fd_grad(lambda X: objective_np(X, D, 0.1), R), rtol=1e-6, atol=1e-8)


def test_pi_objective_grad_validates_r_and_d_on_the_unbatched_path():
    with raises_exactly(ValueError, "R must be square in its last two dimensions, got shape (2, 3)"):
        pitorch.pi_objective_grad(torch.zeros(2, 3, dtype=F64), torch.zeros(2, 3, dtype=F64))
    D = torch.tensor([[1.0, float("nan")], [0.0, 1.0]], dtype=F64)
    with raises_exactly(ValueError, "D must be finite, found nan at index (0, 1)"):
        pitorch.pi_objective_grad(0.5 * torch.eye(2, dtype=F64), D)


def test_pi_objective_grad_member_damping_errors_and_float32_members():
    """A negative member damping is refused in torch.optim's wording; float32 members with a float64 damping
    tensor keep float32 (K and the gradient, also of pi_objective_grad_members) and match float64 references."""
    Rs = np.stack([stable(2, 27), stable(2, 28, radius=0.5)])
    Ds = np.stack([spd(2, 29), spd(2, 30)])
    lam = torch.tensor([0.1, 0.7], dtype=F64)
    with raises_exactly(ValueError, "Invalid damping: every member's value must be finite and >= 0.0, got "
                                    "[0.1, -1.0]"):
        pitorch.pi_objective_grad(_t(Rs), _t(Ds), torch.tensor([0.1, -1.0], dtype=F64))
    R32, D32 = _t(Rs, torch.float32), _t(Ds, torch.float32)
    K, grad = pitorch.pi_objective_grad(R32, D32, lam)
    grad_m, ok = pi_objective_grad_members(R32, D32, lam)
    assert K.dtype == grad.dtype == grad_m.dtype == torch.float32 and ok.tolist() == [True, True]
    for k in range(2):
        Rk, Dk, lk = R32[k].double().numpy(), D32[k].double().numpy(), float(lam[k])
        assert K[k].item() == pytest.approx(objective_np(Rk, Dk, lk), rel=1e-4)
        want = fd_grad(lambda X, Dk=Dk, lk=lk: objective_np(X, Dk, lk), Rk)
        np.testing.assert_allclose(grad[k].numpy(), want, rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(grad_m[k].numpy(), want, rtol=1e-3, atol=1e-4)


def test_pi_objective_grad_members_flags_only_the_member_whose_solve_is_not_finite():
    """A member at the stability boundary (R = 1: 1 − R ⊗ R singular, its solve gives NaN) is flagged alone; the
    stable members beside it keep their gradients (against finite differences)."""
    Rs = np.stack([stable(2, 36), np.eye(2), stable(2, 37, radius=0.5)])
    D = spd(2, 38)
    lam = torch.tensor([0.2, 0.2, 0.0], dtype=F64)
    grad, ok = pi_objective_grad_members(_t(Rs), _t(np.stack([D] * 3)), lam)
    assert ok.tolist() == [True, False, True]
    for k in (0, 2):
        np.testing.assert_allclose(grad[k].numpy(), fd_grad(lambda X, lk=float(lam[k]): objective_np(X, D, lk), Rs[k]),
                                   rtol=1e-6, atol=1e-8)


def test_float32_fast_paths_use_no_identity_of_the_default_dtype(monkeypatch):
    """With a cold identity cache and torch's default dtype float64, float32 loops (the unbatched fast path and
    pi_objective_grad_members) still compute in float32 and match the float64 finite-difference reference."""
    import pitorch.checks

    monkeypatch.setattr(pitorch.checks, "_EYES", {})
    R32, D32 = _t(stable(3, 34), torch.float32), _t(spd(3, 35), torch.float32)
    R, D = R32.double().numpy(), D32.double().numpy()
    want = fd_grad(lambda X: objective_np(X, D, 0.1), R)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(F64)
    try:
        K, grad = pitorch.pi_objective_grad(R32, D32, 0.1)
        grad_m, ok = pi_objective_grad_members(R32[None], D32[None], torch.tensor([0.1], dtype=torch.float32))
    finally:
        torch.set_default_dtype(previous)
    assert K.dtype == grad.dtype == grad_m.dtype == torch.float32 and ok.tolist() == [True]
    assert K.item() == pytest.approx(objective_np(R, D, 0.1), rel=1e-4)
    np.testing.assert_allclose(grad.numpy(), want, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(grad_m[0].numpy(), want, rtol=1e-3, atol=1e-4)


# --- whitened_operator ---------------------------------------------------------------------------------------


def _whitened_np(R, D, tau):
    lam, V = np.linalg.eigh(sigma_np(R, D))
    half = V @ np.diag(np.sqrt(lam)) @ V.T
    return np.linalg.solve(half, np.linalg.matrix_power(np.asarray(R, dtype=np.float64), tau) @ half)


def test_whitened_operator_default_tau_one_and_mixed_dtypes():
    """W = Σ^−½ R Σ^½ with symmetric square roots (Eq. 26); default τ = 1; a float32 R with a float64 D."""
    R, D = stable(3, 31), spd(3, 32)
    torch.testing.assert_close(pitorch.whitened_operator(_t(R), _t(D)), _t(_whitened_np(R, D, 1)), rtol=1e-9,
                               atol=1e-11)
    R32 = _t(R, torch.float32)
    W = pitorch.whitened_operator(R32, _t(D), 2)
    assert W.dtype == F64
    torch.testing.assert_close(W, _t(_whitened_np(R32.double().numpy(), D, 2)), rtol=1e-9, atol=1e-11)


def test_whitened_operator_of_a_singular_sigma_is_refused():
    """R = ½ 1, D = diag(1, 0): Σ = diag(4/3, 0) has no inverse square root."""
    with raises_exactly(ValueError, "Sigma is numerically singular (smallest eigenvalue 0): its square root and "
                                    "the whitened operator do not exist in this precision"):
        pitorch.whitened_operator(0.5 * torch.eye(2, dtype=F64), torch.diag(torch.tensor([1.0, 0.0], dtype=F64)))


# --- isotropic_pi --------------------------------------------------------------------------------------------


def _normal(n, seed, radius):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return Q @ np.diag(radius * rng.uniform(-1, 1, n)) @ Q.T


@pytest.mark.parametrize("shape", [(3,), (2, 1)])
def test_isotropic_pi_batched_equals_eq25(shape):
    """−½ ln|1 − R Rᵀ| (Eq. 25) elementwise over batches (3,) and (2, 1) of 3 × 3 normal R."""
    count = math.prod(shape)
    Rs = np.stack([_normal(3, 33 + i, 0.9) for i in range(count)])
    got = pitorch.isotropic_pi(_t(Rs.reshape(*shape, 3, 3)))
    assert got.shape == shape
    want = [-0.5 * np.linalg.slogdet(np.eye(3) - R @ R.T)[1] for R in Rs]
    np.testing.assert_allclose(got.reshape(-1).numpy(), want, rtol=1e-12)


def test_isotropic_pi_errors_name_r_the_spectral_radius_and_the_batch_index():
    with raises_exactly(ValueError, "R must have shape (..., n, n) with at least 2 dimensions, got shape (2,)"):
        pitorch.isotropic_pi(torch.ones(2, dtype=F64))
    with raises_exactly(ValueError, "R must be finite, found nan at index (0, 1)"):
        pitorch.isotropic_pi(torch.tensor([[0.5, float("nan")], [0.0, 0.5]], dtype=F64))
    marginal = torch.diag(torch.tensor([1.0, 0.5], dtype=F64))           # ρ = 1 exactly
    with raises_exactly(pitorch.UnstableDynamicsError, unstable_message(1)) as info:
        pitorch.isotropic_pi(marginal)
    assert info.value.index == () and info.value.spectral_radius == 1.0
    eye = torch.eye(2, dtype=F64)
    batch = torch.stack([0.5 * eye, marginal, 1.5 * eye, 2.5 * eye])   # first offending member: index 1, ρ = 1
    with raises_exactly(pitorch.UnstableDynamicsError, unstable_message(1, " at batch index (1,)")) as info:
        pitorch.isotropic_pi(batch)
    assert info.value.index == (1,) and info.value.spectral_radius == 1.0
    R = np.array([[0.5, 3.0], [0.0, 0.4]])                                # ρ < 1, not normal, ‖R‖₂ > 1
    smax = np.linalg.svd(R, compute_uv=False)[0]
    with raises_exactly(ValueError, f"1 - R R^T must be positive definite for Eq. 25, but the largest singular "
                                    f"value of R is {smax:.6g} >= 1 (R is not normal; use predictive_information)"):
        pitorch.isotropic_pi(_t(R))


def test_pi_objective_grad_solves_its_adjoint_with_the_method_asked_for():
    """A batched R = r·1 (n = 3) with r = 1 − 1e-15, too close to 1 for the doubling: with method="kronecker"
    the forward and the adjoint Lyapunov solves are Kronecker solves, and the gradient of PI = −(n/2) ln(1 − r²)
    (D = 1, τ = 1) is r / (1 − r²) · 1 (to the ≈ 5 % that rounding of 1 − r² allows)."""
    r = 1 - 1e-15
    R, D = (r * torch.eye(3, dtype=F64))[None], torch.eye(3, dtype=F64)[None]
    _, grad = pitorch.pi_objective_grad(R, D, method="kronecker")
    np.testing.assert_allclose(grad[0].numpy(), np.eye(3) * r / (1 - r * r), rtol=0.1)
