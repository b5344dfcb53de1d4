"""pitorch.info: pi_objective_grad (the adjoint), whitened_operator (Eq. 26) and isotropic_pi against central
finite differences and NumPy; messages in full."""

import math

import numpy as np
import pytest
import torch
from info_references import (
    F64,
    fd_grad,
    objective_np,
    pi_np,
    raises_exactly,
    sigma_np,
    spd,
    stable,
    t,
    unstable_message,
)

import pitorch
from pitorch.info import pi_objective_grad_small

# --- pi_objective_grad ---------------------------------------------------------------------------------------


def test_pi_objective_grad_default_is_the_undamped_pi_and_its_gradient():
    R, D = stable(2, 17), spd(2, 18)
    K, grad = pitorch.pi_objective_grad(t(R), t(D))
    assert K.item() == pytest.approx(pi_np(R, D), rel=1e-12)
    np.testing.assert_allclose(grad.numpy(), fd_grad(lambda X: pi_np(X, D), R), rtol=1e-6, atol=1e-8)


def test_pi_objective_grad_of_one_R_against_a_batch_of_D():
    """R (2, 2) with D (3, 2, 2): the batched general path, element by element against finite differences."""
    R = stable(2, 19)
    Ds = np.stack([spd(2, 20), spd(2, 21), np.eye(2)])
    K, grad = pitorch.pi_objective_grad(t(R), t(Ds), 0.3)
    assert K.shape == (3,) and grad.shape == (3, 2, 2)
    for j in range(3):
        assert K[j].item() == pytest.approx(objective_np(R, Ds[j], 0.3), rel=1e-10)
        np.testing.assert_allclose(grad[j].numpy(), fd_grad(lambda X, Dj=Ds[j]: objective_np(X, Dj, 0.3), R), rtol=1e-6,
                                   atol=1e-8)


def test_pi_objective_grad_of_a_rank_four_batch():
    Rs = np.stack([stable(3, 22), stable(3, 23, radius=0.5)])[:, None]   # (2, 1, 3, 3)
    D = spd(3, 24)
    K, grad = pitorch.pi_objective_grad(t(Rs), t(D), 0.2)
    assert K.shape == (2, 1) and grad.shape == (2, 1, 3, 3)
    for i in range(2):
        assert K[i, 0].item() == pytest.approx(objective_np(Rs[i, 0], D, 0.2), rel=1e-10)
        np.testing.assert_allclose(grad[i, 0].numpy(), fd_grad(lambda X: objective_np(X, D, 0.2), Rs[i, 0]),
                                   rtol=1e-6, atol=1e-8)


def test_pi_objective_grad_float32_R_with_float64_D():
    R32, D = t(stable(2, 25), torch.float32), spd(2, 26)
    R = R32.double().numpy()
    K, grad = pitorch.pi_objective_grad(R32, t(D), 0.1)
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
    tensor keep float32 (K and the gradient, also of pi_objective_grad_small) and match float64 references."""
    Rs = np.stack([stable(2, 27), stable(2, 28, radius=0.5)])
    Ds = np.stack([spd(2, 29), spd(2, 30)])
    lam = torch.tensor([0.1, 0.7], dtype=F64)
    with raises_exactly(ValueError, "Invalid damping: every member's value must be finite and >= 0.0, got "
                                    "[0.1, -1.0]"):
        pitorch.pi_objective_grad(t(Rs), t(Ds), torch.tensor([0.1, -1.0], dtype=F64))
    R32, D32 = t(Rs, torch.float32), t(Ds, torch.float32)
    K, grad = pitorch.pi_objective_grad(R32, D32, lam)
    K_m, grad_m, ok = pi_objective_grad_small(R32, D32, lam, value=True)
    assert K.dtype == grad.dtype == K_m.dtype == grad_m.dtype == torch.float32 and ok.tolist() == [True, True]
    for k in range(2):
        Rk, Dk, lk = R32[k].double().numpy(), D32[k].double().numpy(), float(lam[k])
        assert K[k].item() == pytest.approx(objective_np(Rk, Dk, lk), rel=1e-4)
        assert K_m[k].item() == pytest.approx(objective_np(Rk, Dk, lk), rel=1e-4)
        want = fd_grad(lambda X, Dk=Dk, lk=lk: objective_np(X, Dk, lk), Rk)
        np.testing.assert_allclose(grad[k].numpy(), want, rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(grad_m[k].numpy(), want, rtol=1e-3, atol=1e-4)


def test_pi_objective_grad_small_flags_only_the_member_whose_solve_is_not_finite():
    """A member at the stability boundary (R = 1: 1 − R ⊗ R singular, its solve gives NaN) is flagged alone; the
    stable members beside it keep their gradients (against finite differences)."""
    Rs = np.stack([stable(2, 36), np.eye(2), stable(2, 37, radius=0.5)])
    D = spd(2, 38)
    lam = torch.tensor([0.2, 0.2, 0.0], dtype=F64)
    _, grad, ok = pi_objective_grad_small(t(Rs), t(np.stack([D] * 3)), lam)
    assert ok.tolist() == [True, False, True]
    for k in (0, 2):
        np.testing.assert_allclose(grad[k].numpy(), fd_grad(lambda X, lk=float(lam[k]): objective_np(X, D, lk), Rs[k]),
                                   rtol=1e-6, atol=1e-8)


def test_float32_fast_paths_use_no_identity_of_the_default_dtype(monkeypatch):
    """With a cold identity cache and torch's default dtype float64, float32 loops (the unbatched fast path and
    pi_objective_grad_small over members) still compute in float32 and match the float64 finite-difference reference."""
    import pitorch.checks

    monkeypatch.setattr(pitorch.checks, "_EYES", {})
    R32, D32 = t(stable(3, 34), torch.float32), t(spd(3, 35), torch.float32)
    R, D = R32.double().numpy(), D32.double().numpy()
    want = fd_grad(lambda X: objective_np(X, D, 0.1), R)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(F64)
    try:
        K, grad = pitorch.pi_objective_grad(R32, D32, 0.1)
        _, grad_m, ok = pi_objective_grad_small(R32[None], D32[None], torch.tensor([0.1], dtype=torch.float32))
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
    torch.testing.assert_close(pitorch.whitened_operator(t(R), t(D)), t(_whitened_np(R, D, 1)), rtol=1e-9,
                               atol=1e-11)
    R32 = t(R, torch.float32)
    W = pitorch.whitened_operator(R32, t(D), 2)
    assert W.dtype == F64
    torch.testing.assert_close(W, t(_whitened_np(R32.double().numpy(), D, 2)), rtol=1e-9, atol=1e-11)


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
    got = pitorch.isotropic_pi(t(Rs.reshape(*shape, 3, 3)))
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
        pitorch.isotropic_pi(t(R))


def test_pi_objective_grad_solves_its_adjoint_with_the_method_asked_for():
    """A batched R = r·1 (n = 3) with r = 1 − 1e-15, too close to 1 for the doubling: with method="kronecker"
    the forward and the adjoint Lyapunov solves are Kronecker solves, and the gradient of PI = −(n/2) ln(1 − r²)
    (D = 1, τ = 1) is r / (1 − r²) · 1 (to the ≈ 5 % that rounding of 1 − r² allows)."""
    r = 1 - 1e-15
    R, D = (r * torch.eye(3, dtype=F64))[None], torch.eye(3, dtype=F64)[None]
    _, grad = pitorch.pi_objective_grad(R, D, method="kronecker")
    np.testing.assert_allclose(grad[0].numpy(), np.eye(3) * r / (1 - r * r), rtol=0.1)
