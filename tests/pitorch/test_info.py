"""predictive_information, whitened_operator, pi_objective, isotropic_pi against numpy/scipy and the paper."""

import math

import numpy as np
import pytest
import scipy.linalg as sl
import torch
from conftest import random_spd, random_stable
from hypothesis import given, settings
from hypothesis import strategies as st

import pitorch
from pitorch.oscillator import anisotropic_noise, rotation


def numpy_pi(R, D, tau=1):
    """Eq. 55 computed independently: scipy's Lyapunov solver and numpy log-determinants."""
    S = sl.solve_discrete_lyapunov(R, D)
    Rt = np.linalg.matrix_power(R, tau)
    return 0.5 * (np.linalg.slogdet(S)[1] - np.linalg.slogdet(S - Rt @ S @ Rt.T)[1])


def _rot(c, phi):
    return (c * rotation(torch.tensor(phi, dtype=torch.float64))).numpy()


CASES = {
    "scalar_0.5": (np.array([[0.5]]), np.array([[1.0]])),
    "paper_random_world_c0.9_m0.8_phi_pi/2": (_rot(0.9, math.pi / 2), anisotropic_noise(0.8).numpy()),
    "paper_random_world_c0.7_m0.5_phi0.3": (_rot(0.7, 0.3), anisotropic_noise(0.5).numpy()),
    "paper_resonance": (_rot(0.4, 1.0) + _rot(0.5, 1.2), np.eye(2)),
    "non_normal": (np.array([[0.5, 3.0], [0.0, 0.4]]), np.diag([1.0, 2.0])),
    "random_n5": (random_stable(5, 0.9, 0), random_spd(5, 1)),
    "random_n16": (random_stable(16, 0.95, 2), random_spd(16, 3)),
    "near_boundary": (random_stable(3, 0.999, 4), random_spd(3, 5)),
}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("tau", [1, 2, 3, 4])
def test_pi_matches_numpy(name, tau):
    R, D = CASES[name]
    got = pitorch.predictive_information(torch.tensor(R), torch.tensor(D), tau=tau).item()
    assert got == pytest.approx(numpy_pi(R, D, tau), rel=1e-10, abs=1e-10)


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("tau", [1, 2, 4])
def test_whitened_operator(name, tau):
    """−½ ln|1 − W Wᵀ| (Eq. 26, 56) equals the PI; W = Σ^-½ R^τ Σ^½ is similar to R^τ (Eq. 57)."""
    R, D = (torch.tensor(x) for x in CASES[name])
    W = pitorch.whitened_operator(R, D, tau=tau)
    n = R.shape[-1]
    via_w = -0.5 * torch.logdet(torch.eye(n, dtype=W.dtype) - W @ W.mT)
    pi = pitorch.predictive_information(R, D, tau=tau)
    assert via_w.item() == pytest.approx(pi.item(), rel=1e-8, abs=1e-9)
    S = sl.solve_discrete_lyapunov(R.numpy(), D.numpy())
    half = sl.sqrtm(S).real
    expect = np.linalg.solve(half, np.linalg.matrix_power(R.numpy(), tau) @ half)
    np.testing.assert_allclose(W.numpy(), expect, rtol=1e-8, atol=1e-10)


def test_eq18_is_entropy_difference():
    """For τ = 1 the PI is ½ ln|Σ| − ½ ln|D| (Eq. 18)."""
    R, D = CASES["random_n5"]
    S = sl.solve_discrete_lyapunov(R, D)
    expect = 0.5 * (np.linalg.slogdet(S)[1] - np.linalg.slogdet(D)[1])
    assert pitorch.predictive_information(torch.tensor(R), torch.tensor(D)).item() == pytest.approx(expect)


@pytest.mark.parametrize("n", [1, 2, 3, 6])
def test_isotropic_pi_equals_exact_for_normal_R(n):
    """Eq. 25: for normal R and D = σ² 1 the PI is −½ ln|1 − R Rᵀ|, independent of σ²."""
    R = torch.tensor(random_stable(n, 0.9, n, normal=True))
    iso = pitorch.isotropic_pi(R)
    for sigma2 in [0.01, 1.0, 7.0]:
        exact = pitorch.predictive_information(R, sigma2 * torch.eye(n, dtype=torch.float64))
        assert exact.item() == pytest.approx(iso.item(), rel=1e-10)


def test_isotropic_pi_is_not_exact_for_non_normal_R():
    R = torch.tensor([[0.5, 0.6], [0.0, 0.4]], dtype=torch.float64)
    exact = pitorch.predictive_information(R, torch.eye(2, dtype=torch.float64))
    # Eq. 23 (not Eq. 25) holds: ½ ln|Σ_k R^k R^kᵀ|
    M = sl.solve_discrete_lyapunov(R.numpy(), np.eye(2))
    assert exact.item() == pytest.approx(0.5 * np.linalg.slogdet(M)[1], rel=1e-10)
    assert abs(pitorch.isotropic_pi(R).item() - exact.item()) > 1e-3


def test_isotropic_pi_errors():
    with pytest.raises(pitorch.UnstableDynamicsError, match="spectral radius"):
        pitorch.isotropic_pi(torch.tensor([[1.1, 0.0], [0.0, 0.2]], dtype=torch.float64))
    with pytest.raises(ValueError, match="singular value"):
        pitorch.isotropic_pi(torch.tensor([[0.5, 3.0], [0.0, 0.4]], dtype=torch.float64))


def test_pi_objective():
    """K = I − λ tr Σ (Eq. 37)."""
    R, D = (torch.tensor(x) for x in CASES["random_n5"])
    S = pitorch.lyapunov(R, D)
    K = pitorch.pi_objective(R, D, damping=0.3, tau=2)
    expect = pitorch.predictive_information(R, D, tau=2) - 0.3 * torch.trace(S)
    assert K.item() == pytest.approx(expect.item(), rel=1e-12)
    assert pitorch.pi_objective(R, D).item() == pytest.approx(pitorch.predictive_information(R, D).item())


def test_batched_output_shape_and_values():
    phi = torch.linspace(0, math.pi, 7, dtype=torch.float64).reshape(7, 1)
    R = 0.9 * rotation(phi)  # (7, 1, 2, 2)
    D = torch.stack([anisotropic_noise(0.0), anisotropic_noise(0.8)])  # (2, 2, 2)
    pi = pitorch.predictive_information(R, D, tau=2)
    assert pi.shape == (7, 2)
    for i in range(7):
        for j in range(2):
            assert pi[i, j].item() == pytest.approx(
                pitorch.predictive_information(R[i, 0], D[j], tau=2).item(), rel=1e-12)


def _sym(X):
    return X @ X.mT + 0.5 * torch.eye(X.shape[-1], dtype=X.dtype)


@pytest.mark.parametrize("tau", [1, 3])
def test_gradcheck_pi(tau):
    g = torch.Generator().manual_seed(3)
    R = (0.3 * torch.randn(2, 3, 3, dtype=torch.float64, generator=g)).requires_grad_()
    X = torch.randn(3, 3, dtype=torch.float64, generator=g).requires_grad_()
    assert torch.autograd.gradcheck(lambda R, X: pitorch.pi_objective(R, _sym(X), 0.1, tau), (R, X))


def test_float32():
    R, D = CASES["paper_random_world_c0.9_m0.8_phi_pi/2"]
    pi = pitorch.predictive_information(torch.tensor(R, dtype=torch.float32), torch.tensor(D, dtype=torch.float32))
    assert pi.dtype == torch.float32
    assert pi.item() == pytest.approx(numpy_pi(R, D), rel=1e-5)


@pytest.mark.parametrize("tau", [0, -1, 1.5, True, "2"])
def test_bad_tau(tau):
    with pytest.raises(ValueError, match="tau must be an integer"):
        pitorch.predictive_information(0.5 * torch.eye(2), torch.eye(2), tau=tau)


@pytest.mark.parametrize("damping", [-0.1, float("nan"), float("inf"), "x"])
def test_bad_damping(damping):
    with pytest.raises(ValueError, match="damping"):
        pitorch.pi_objective(0.5 * torch.eye(2), torch.eye(2), damping=damping)


def test_errors_propagate():
    with pytest.raises(pitorch.UnstableDynamicsError, match="spectral radius"):
        pitorch.predictive_information(1.01 * torch.eye(2), torch.eye(2))
    with pytest.raises(ValueError, match="D must be positive semi-definite"):
        pitorch.predictive_information(0.5 * torch.eye(2), -torch.eye(2))
    with pytest.raises(ValueError, match="singular for tau = 1"):   # PSD, singular: the PI is infinite
        pitorch.predictive_information(0.5 * torch.eye(2), torch.diag(torch.tensor([1.0, 0.0])))


@st.composite
def _loop_and_conjugation(draw):
    n = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 10_000))
    rho = draw(st.floats(0.05, 0.99))
    rng = np.random.default_rng(seed)
    Q = rng.standard_normal((n, n))
    # regular and not too ill-conditioned
    U, _, Vt = np.linalg.svd(Q)
    Q = U @ np.diag(rng.uniform(0.3, 3.0, n)) @ Vt
    return random_stable(n, rho, seed), random_spd(n, seed + 1), Q, draw(st.integers(1, 3))


@settings(max_examples=60, deadline=None)
@given(_loop_and_conjugation())
def test_invariance_under_regular_transformations(case):
    """PI(Q R Q⁻¹, Q D Qᵀ) = PI(R, D) for regular Q (Eq. 19): the PI of Q s_t equals that of s_t."""
    R, D, Q, tau = case
    pi = pitorch.predictive_information(torch.tensor(R), torch.tensor(D), tau=tau).item()
    R2 = Q @ R @ np.linalg.inv(Q)
    D2 = Q @ D @ Q.T
    D2 = 0.5 * (D2 + D2.T)
    pi2 = pitorch.predictive_information(torch.tensor(R2), torch.tensor(D2), tau=tau).item()
    assert pi2 == pytest.approx(pi, rel=1e-7, abs=1e-9)


@pytest.mark.parametrize("name", ["paper_random_world_c0.9_m0.8_phi_pi/2", "non_normal", "random_n5"])
@pytest.mark.parametrize("tau", [1, 2, 3, 6])
def test_time_local_pi(name, tau):
    """I(S_t; S_t−1 | S_t−τ) = ½ ln|Σ_{τ|0}| − ½ ln|D| (Eq. 12, 16), 0 for τ = 1, → Eq. 18 as τ → ∞."""
    R, D = CASES[name]
    cond = sum(np.linalg.matrix_power(R, k) @ D @ np.linalg.matrix_power(R, k).T for k in range(tau))
    expect = 0.5 * (np.linalg.slogdet(cond)[1] - np.linalg.slogdet(D)[1])
    got = pitorch.time_local_pi(torch.tensor(R), torch.tensor(D), tau).item()
    assert got == pytest.approx(expect, rel=1e-10, abs=1e-12)
    far = pitorch.time_local_pi(torch.tensor(R), torch.tensor(D), 400).item()
    assert far == pytest.approx(numpy_pi(R, D), rel=1e-8)


def test_time_local_pi_exists_for_unstable_R_and_is_differentiable():
    R = torch.tensor([[1.2, 0.3], [-0.4, 0.9]], dtype=torch.float64, requires_grad=True)
    D = torch.diag(torch.tensor([0.5, 1.5], dtype=torch.float64))
    with pytest.raises(pitorch.UnstableDynamicsError):
        pitorch.predictive_information(R, D)
    v = pitorch.time_local_pi(R, D, 3)
    assert torch.isfinite(v) and v.item() > 0
    assert torch.autograd.gradcheck(lambda R: pitorch.time_local_pi(R, D, 3), (R,))
    with pytest.raises(ValueError, match="overflows"):
        pitorch.time_local_pi(torch.tensor([[1e100]], dtype=torch.float64), torch.eye(1, dtype=torch.float64), 5)


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("damping", [0.0, 0.3])
def test_pi_objective_grad_equals_autograd(name, damping):
    """The hand-written adjoint gradient ∂K/∂R = 2ΛRΣ, Λ = RᵀΛR + ½Σ⁻¹ − λ1, equals autograd."""
    R, D = (torch.tensor(x) for x in CASES[name])
    K, grad = pitorch.pi_objective_grad(R, D, damping)
    Rg = R.clone().requires_grad_()
    K_ref = pitorch.pi_objective(Rg, D, damping=damping)
    (g_ref,) = torch.autograd.grad(K_ref, Rg)
    assert K.item() == pytest.approx(K_ref.item(), rel=1e-12)
    torch.testing.assert_close(grad, g_ref, rtol=1e-8, atol=1e-10)
    assert grad.grad_fn is None


def test_pi_objective_grad_batched_and_errors():
    R = torch.stack([torch.tensor(CASES["random_n5"][0]), 0.5 * torch.eye(5, dtype=torch.float64)])
    D = torch.tensor(CASES["random_n5"][1])
    K, g = pitorch.pi_objective_grad(R, D, 0.1)
    assert K.shape == (2,) and g.shape == (2, 5, 5)
    torch.testing.assert_close(g[1], pitorch.pi_objective_grad(R[1], D, 0.1)[1])
    with pytest.raises(ValueError, match="damping"):
        pitorch.pi_objective_grad(R, D, -1.0)
    with pytest.raises(pitorch.UnstableDynamicsError):
        pitorch.pi_objective_grad(1.5 * torch.eye(2, dtype=torch.float64), torch.eye(2, dtype=torch.float64))


@pytest.mark.parametrize("n", [1, 2, 3])
def test_pi_objective_grad_small_equals_autograd_member_by_member(n):
    """The population's batched gradient (``pitorch.info.pi_objective_grad_small``, one batched LU of
    1 − R ⊗ R): member k's gradient is ∂K_k/∂R_k of K_k = PI(R_k, D_k) − λ_k tr Σ_k (Eq. 18, 37) by autograd
    through ``pi_objective``, one member at a time; a member whose loop is unstable is flagged, not returned."""
    from pitorch.info import pi_objective_grad_small

    g = torch.Generator().manual_seed(n)
    X = torch.randn(4, n, n, dtype=torch.float64, generator=g)
    R = 0.7 * X / torch.linalg.eigvals(X).abs().amax(-1)[:, None, None]
    R[3] = 1.2 * torch.eye(n, dtype=torch.float64)                  # unstable
    Y = torch.randn(4, n, n, dtype=torch.float64, generator=g)
    D = torch.eye(n, dtype=torch.float64) + 0.2 * Y @ Y.mT
    damping = torch.tensor([0.0, 0.1, 0.4, 0.1], dtype=torch.float64)
    K, grad, ok = pi_objective_grad_small(R, D, damping, value=True)
    assert grad.shape == (4, n, n) and ok.tolist() == [True, True, True, False]
    for k in range(3):
        Rk = R[k].clone().requires_grad_()
        (want,) = torch.autograd.grad(pitorch.pi_objective(Rk, D[k], damping=damping[k].item()), Rk)
        torch.testing.assert_close(grad[k], want, rtol=1e-8, atol=1e-10)
        torch.testing.assert_close(K[k], pitorch.pi_objective(R[k], D[k], damping=damping[k].item()),
                                   rtol=1e-10, atol=1e-12)
