"""pitorch.rules: each closed-form direction (Eq. 36-53) against its equation written out in NumPy,
SciPy's discrete Lyapunov solver or central finite differences of the closed-form PI; error messages in full.
All float64, fixed seeds."""

import numpy as np
import pytest
import scipy.linalg
import torch
from rule_references import F32, F64, I2, fd_grad, full, np_objective, np_r_space, rot, t

from pitorch import rules

# ---- pitorch.rules -----------------------------------------------------------------------------------------

def test_gamma_from_damping_values_and_boundaries():
    """γ = 1 − 2·damping·σ² at damping = 0 (allowed, γ = 1) and inside; damping < 0, σ² = 0 and γ = 0 (no
    fixed point) raise with the documented messages, which print 2·damping·σ²."""
    assert rules.gamma_from_damping(0.0) == 1.0
    assert rules.gamma_from_damping(0.1, 2.0) == pytest.approx(0.6, abs=1e-15)
    for damping, sigma2 in [(-1.0, 1.0), (0.1, 0.0)]:
        with pytest.raises(ValueError, match=full(f"damping must be >= 0 and sigma2 > 0, got damping={damping!r}, "
                                                  f"sigma2={sigma2!r}")):
            rules.gamma_from_damping(damping, sigma2)
    for damping, sigma2, shown in [(0.5, 1.0, "1"), (0.25, 4.0, "2")]:
        with pytest.raises(ValueError, match=full(f"2 * damping * sigma2 = {shown} >= 1: the damped rule has no "
                                                  f"fixed point R R^T = gamma 1 with gamma > 0")):
            rules.gamma_from_damping(damping, sigma2)


_BAD = torch.zeros(2, 3, dtype=F64)


_R = torch.tensor(rot(0.5, 0.3), dtype=F64)


@pytest.mark.parametrize("call, name", [
    (lambda: rules.r_space_gradient(_BAD), "R"),
    (lambda: rules.naive_rule(_BAD, I2), "R"),
    (lambda: rules.consistent_rule(_BAD, I2), "R"),
    (lambda: rules.anisotropic_rule(_BAD, I2, I2), "R"),
    (lambda: rules.anisotropic_rule_corrected(_BAD, I2, I2), "R"),
    (lambda: rules.anisotropic_rule_corrected(_R, _BAD, I2), "D"),
    (lambda: rules.covariance_rule(I2, _BAD, I2), "R"),
    (lambda: rules.covariance_rule(_BAD, _R, I2), "Sigma"),
    (lambda: rules.stochastic_rule(torch.zeros(4, 2, dtype=F64), _BAD, I2), "R"),
], ids=["r_space", "naive", "consistent", "aniso", "aniso_corr-R", "aniso_corr-D", "cov-R", "cov-Sigma", "stoch"])
def test_rules_name_a_non_square_matrix(call, name):
    """A non-square R, D or Σ is refused with a message that names it."""
    with pytest.raises(ValueError, match=full(f"{name} must be square in its last two dimensions, got shape (2, 3)")):
        call()


@pytest.mark.parametrize("call", [lambda: rules.naive_rule(_R, torch.ones(2, dtype=F64)),
                                  lambda: rules.backproject(torch.ones(2, dtype=F64), I2)], ids=["check_V", "bp"])
def test_rules_name_a_vector_V(call):
    with pytest.raises(ValueError, match=full("V must have shape (..., n, n) with at least 2 dimensions, got shape "
                                              "(2,)")):
        call()


def test_r_space_gradient_of_a_batch_is_the_finite_difference_gradient_of_the_pi():
    """A batch (2, 3, 2, 2) of normal R = c U(φ): each matrix's direction (undamped and damped, σ² = 1) is the
    central finite-difference gradient of K = ½ ln det Σ − d tr Σ (SciPy's Lyapunov solver), Eq. 42, 64; the
    naive rule is Vᵀ times it, with V (2, 2) broadcast over the batch."""
    cs, phis = [0.3, 0.6], [0.2, 0.9, 2.0]
    Rb = np.array([[rot(c, p) for p in phis] for c in cs])
    V = np.array([[1.0, 0.4], [0.0, 1.3]])
    for damping in (0.0, 0.1):
        gamma = 1 - 2 * damping if damping else None
        got = rules.r_space_gradient(t(Rb), gamma)
        naive = rules.naive_rule(t(Rb), t(V), gamma)
        assert got.shape == naive.shape == (2, 3, 2, 2)
        for i in range(2):
            for j in range(3):
                want = fd_grad(lambda R, d=damping: np_objective(R, d), Rb[i, j])
                np.testing.assert_allclose(got[i, j].numpy(), want, rtol=1e-6, atol=1e-8)
                np.testing.assert_allclose(naive[i, j].numpy(), V.T @ np_r_space(Rb[i, j], gamma), rtol=1e-12)


def test_rules_with_more_sensors_than_motors():
    """V (3, 2), R (3, 3): the naive rule is Vᵀ (1 − RRᵀ)⁻¹ R, the consistent one the pseudo-inverse V⁺ times it
    (NumPy's pinv); V's rows must match R (named message)."""
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    R = Q @ np.diag([0.5, -0.3, 0.2]) @ Q.T
    V = np.array([[1.0, 0.2], [0.3, 0.9], [0.5, -0.4]])
    np.testing.assert_allclose(rules.naive_rule(t(R), t(V)).numpy(), V.T @ np_r_space(R), rtol=1e-12)
    np.testing.assert_allclose(rules.consistent_rule(t(R), t(V)).numpy(), np.linalg.pinv(V) @ np_r_space(R),
                               rtol=1e-10)
    with pytest.raises(ValueError, match=full("V must have 3 rows (one per sensor) to match R of shape (3, 3), got "
                                              "shape (2, 2)")):
        rules.naive_rule(t(R), I2)


def test_check_V_counts_the_rows_of_a_batched_R_in_its_last_axis():
    """R (2, 3, 2, 2), a batch of 2-sensor loops: V needs 2 rows, not 3 (the batch size)."""
    Rb = t(np.array([[rot(0.5, p) for p in (0.1, 0.2, 0.3)]] * 2))
    with pytest.raises(ValueError, match=full("V must have 2 rows (one per sensor) to match R of shape (2, 3, 2, 2), "
                                              "got shape (3, 2)")):
        rules.naive_rule(Rb, torch.ones(3, 2, dtype=F64))


def test_backproject_batched_least_squares_and_singular_message():
    """A stack of tall V (2, 3, 2): each is V⁺ X (NumPy's pinv); a singular square V raises the named message."""
    rng = np.random.default_rng(1)
    V = rng.standard_normal((2, 3, 2))
    X = rng.standard_normal((2, 3, 4))
    got = rules.backproject(t(V), t(X)).numpy()
    for k in range(2):
        np.testing.assert_allclose(got[k], np.linalg.pinv(V[k]) @ X[k], rtol=1e-10)
    with pytest.raises(ValueError, match=r"^V is singular: the backprojection V\^-1 s does not exist \(.+\)$"):
        rules.backproject(torch.zeros(2, 2, dtype=F64), I2)


def test_anisotropic_rule_corrected_takes_a_float32_D():
    """V⁻¹ D⁻¹ R Σ with Σ = RΣRᵀ + D (SciPy), D given in float32 next to a float64 R: D is used in R's dtype."""
    R = rot(0.8, 0.4)
    D = np.diag([1.5, 0.5])
    V = np.array([[1.0, 0.3], [0.1, 1.2]])
    Sigma = scipy.linalg.solve_discrete_lyapunov(R, D)
    got = rules.anisotropic_rule_corrected(t(R), t(D, F32), t(V))
    assert got.dtype == F64
    np.testing.assert_allclose(got.numpy(), np.linalg.solve(V, np.linalg.solve(D, R @ Sigma)), rtol=1e-9)


class TestStochasticRule:
    """Eq. 52, 53: mean over the samples of ã s̃ᵀ, s̃ = Rᵀ s, ã = V⁻¹ s (default) or Vᵀ s, against NumPy."""

    R = rot(0.6, 0.7)
    V = np.array([[1.0, 0.5], [-0.2, 0.8]])

    def want(self, s, backprojection=True):
        s = s.reshape(-1, 2)
        a = s @ np.linalg.inv(self.V).T if backprojection else s @ self.V
        return a.T @ (s @ self.R) / s.shape[0]

    def test_default_is_the_backprojection_and_N_is_not_n(self):
        s = np.random.default_rng(2).standard_normal((5, 2))
        np.testing.assert_allclose(rules.stochastic_rule(t(s), t(self.R), t(self.V)).numpy(), self.want(s),
                                   rtol=1e-12)
        np.testing.assert_allclose(rules.stochastic_rule(t(s), t(self.R), t(self.V), backprojection=False).numpy(),
                                   self.want(s, False), rtol=1e-12)

    def test_one_sample_and_leading_dimensions(self):
        """A single sample (n,) is one outer product; s (4, 3, 2) is the mean over all 12 samples."""
        one = np.array([0.3, -1.1])
        np.testing.assert_allclose(rules.stochastic_rule(t(one), t(self.R), t(self.V)).numpy(), self.want(one),
                                   rtol=1e-12)
        s = np.random.default_rng(3).standard_normal((4, 3, 2))
        np.testing.assert_allclose(rules.stochastic_rule(t(s), t(self.R), t(self.V)).numpy(), self.want(s),
                                   rtol=1e-12)

    def test_float32_samples_and_a_batched_R(self):
        """float32 samples are used in R's dtype; a batch of R (2, 3, 2, 2) gives one direction per R."""
        s32 = np.random.default_rng(4).standard_normal((6, 2)).astype(np.float32)
        got = rules.stochastic_rule(t(s32, F32), t(self.R), t(self.V))
        assert got.dtype == F64
        np.testing.assert_allclose(got.numpy(), self.want(s32.astype(np.float64)), rtol=1e-12)
        Rb = np.array([[rot(c, p) for p in (0.1, 0.5, 1.0)] for c in (0.3, 0.6)])
        s = s32.astype(np.float64)
        got = rules.stochastic_rule(t(s), t(Rb), t(self.V)).numpy()
        assert got.shape == (2, 3, 2, 2)
        a = s @ np.linalg.inv(self.V).T
        for i in range(2):
            for j in range(3):
                np.testing.assert_allclose(got[i, j], a.T @ (s @ Rb[i, j]) / 6, rtol=1e-12)

    @pytest.mark.parametrize("s, got", [(torch.zeros(5, 3, dtype=F64), "(5, 3)"), (torch.tensor(1.0, dtype=F64), "()"),
                                        ([[0.0, 1.0]], "list")], ids=["wrong-n", "scalar", "list"])
    def test_bad_samples_are_named(self, s, got):
        with pytest.raises(ValueError, match=full(f"s must be a tensor of shape (..., 2), got {got}")):
            rules.stochastic_rule(s, t(self.R), t(self.V))

    def test_bad_samples_for_a_batched_R_name_n(self):
        Rb = t(np.array([[rot(0.5, p) for p in (0.1, 0.2, 0.3)]] * 2))
        with pytest.raises(ValueError, match=full("s must be a tensor of shape (..., 2), got (5, 3)")):
            rules.stochastic_rule(torch.zeros(5, 3, dtype=F64), Rb, t(self.V))

    def test_non_finite_samples_are_named(self):
        s = torch.zeros(3, 2, dtype=F64)
        s[1, 0] = float("nan")
        with pytest.raises(ValueError, match=full("s must be finite, found nan at index (1, 0)")):
            rules.stochastic_rule(s, t(self.R), t(self.V))
