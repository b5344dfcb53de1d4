"""Mutation-pass tests (docs/mutation.md) for the learning rules: pitorch.rules (the closed-form directions),
pitorch.optim.dep (DEP), pitorch.optim.hebbian (HebbianPI, single and stacked members) and
pitorch.optim.metric_gradient (MetricGradient, PullbackGradient, metric_gradient_step).

Every reference is the rule's equation written out in NumPy (or SciPy's discrete Lyapunov solver and central
finite differences of the closed-form PI), never another path of the same pitorch function. Error messages are
matched in full: the library promises errors that name the argument and the value. All float64, fixed seeds.
"""

import math
import re

import numpy as np
import pytest
import scipy.linalg
import torch
from conftest import foreign_defaults

from pitorch import rules
from pitorch.metrics import Euclidean, Pullback, SingularMetricError
from pitorch.optim import DEP, HebbianPI, MetricGradient, PullbackGradient, dep_matrix, dep_normalize
from pitorch.optim.metric_gradient import metric_gradient_step

F64, F32 = torch.float64, torch.float32


def t(a, dtype=F64):
    return torch.tensor(np.asarray(a), dtype=dtype)


def full(message):
    """A pytest ``match`` pattern for the whole message."""
    return "^" + re.escape(message) + "$"


def rot(c, phi):
    return c * np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])


# ---- numpy references: the equations written out ------------------------------------------------------------

def np_r_space(R, gamma=None):
    """(1 − RRᵀ)⁻¹ R, or (1 − RRᵀ)⁻² (γ − RRᵀ) R (Eq. 42, 64), one matrix."""
    n = R.shape[-1]
    Q = np.eye(n) - R @ R.T
    if gamma is None:
        return np.linalg.solve(Q, R)
    return np.linalg.solve(Q, np.linalg.solve(Q, (gamma * np.eye(n) - R @ R.T) @ R))


def np_objective(R, damping=0.0):
    """K = ½ ln det Σ − ½ ln det D − damping · tr Σ for D = 1, Σ = R Σ Rᵀ + 1 (SciPy's Lyapunov solver)."""
    Sigma = scipy.linalg.solve_discrete_lyapunov(R, np.eye(R.shape[0]))
    return 0.5 * np.linalg.slogdet(Sigma)[1] - damping * np.trace(Sigma)


def fd_grad(f, R, h=1e-6):
    """Central finite differences of a scalar function of a matrix."""
    g = np.zeros_like(R)
    for idx in np.ndindex(R.shape):
        E = np.zeros_like(R)
        E[idx] = h
        g[idx] = (f(R + E) - f(R - E)) / (2 * h)
    return g


def np_dep_raw(X, M, tau, theta):
    """C = Σ_{k=1}^{K} ⟨M ẋ_{t−k} ẋ_{t−k−θ}ᵀ⟩_batch, K = min(t − θ, τ) − 2, ẋ_u = x_u − x_{u−1}; X is the whole
    history (t + 1, B, n), oldest first (dep.py's module docstring)."""
    t_ = X.shape[0] - 1
    K = min(t_ - theta, tau) - 2
    C = np.zeros((M.shape[0], X.shape[-1]))
    for k in range(1, K + 1):
        now = X[t_ - k] - X[t_ - k - 1]
        past = X[t_ - k - theta] - X[t_ - k - theta - 1]
        for b in range(X.shape[1]):
            C += np.outer(M @ now[b], past[b]) / X.shape[1]
    return C


def np_dep_norm(C, M, kappa, reg=1e-12):
    """Each row scaled to κ / (‖(C Mᵀ)_i‖ + δ)."""
    return C * (kappa / (np.linalg.norm(C @ M.T, axis=-1, keepdims=True) + reg))


def np_dep_run(xs, ys, M, kappa, tau, theta, bias_rate, h0, reg=1e-12):
    """C and h after stepping DEP with xs[k] (B, n) and ys[k] (B, m) (None: no bias step): C is recomputed from
    the whole history, h ← h − clip(r_b ⟨y⟩, ±0.05) − 0.001 h on every step with a window of ≥ θ + 3 values."""
    h = np.array(h0, dtype=float)
    C = np.zeros((M.shape[0], xs[0].shape[-1]))
    for k in range(len(xs)):
        if k + 1 >= theta + 3:
            C = np_dep_norm(np_dep_raw(np.stack(xs[:k + 1]), M, tau, theta), M, kappa, reg)
            if ys[k] is not None:
                h = h - np.clip(bias_rate * ys[k].mean(0), -0.05, 0.05) - 0.001 * h
    return C, h


def np_hebbian(C, V, s, damping=0.0, backprojection=True, T=None):
    """The mean of ã s̃ᵀ minus the damping term: V⁻¹ (Σ̂ − λ/2 (Σ̂₁Σ̂₂ + Σ̂₂Σ̂₁)) R (least squares for tall V) or
    Vᵀ (…) R, Σ̂ = ⟨s sᵀ⟩, Σ̂₁, Σ̂₂ the same over the first and second half (hebbian.py's docstring)."""
    R = V @ C + (0 if T is None else T)
    s = s.reshape(-1, s.shape[-1])
    N = s.shape[0]
    Sig = s.T @ s / N
    if damping:
        a, b = s[:N // 2], s[N // 2:]
        S1, S2 = a.T @ a / len(a), b.T @ b / len(b)
        Sig = Sig - 0.5 * damping * (S1 @ S2 + S2 @ S1)
    X = Sig @ R
    return np.linalg.pinv(V) @ X if backprojection else V.T @ X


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
_I2 = torch.eye(2, dtype=F64)


@pytest.mark.parametrize("call, name", [
    (lambda: rules.r_space_gradient(_BAD), "R"),
    (lambda: rules.naive_rule(_BAD, _I2), "R"),
    (lambda: rules.consistent_rule(_BAD, _I2), "R"),
    (lambda: rules.anisotropic_rule(_BAD, _I2, _I2), "R"),
    (lambda: rules.anisotropic_rule_corrected(_BAD, _I2, _I2), "R"),
    (lambda: rules.anisotropic_rule_corrected(_R, _BAD, _I2), "D"),
    (lambda: rules.covariance_rule(_I2, _BAD, _I2), "R"),
    (lambda: rules.covariance_rule(_BAD, _R, _I2), "Sigma"),
    (lambda: rules.stochastic_rule(torch.zeros(4, 2, dtype=F64), _BAD, _I2), "R"),
], ids=["r_space", "naive", "consistent", "aniso", "aniso_corr-R", "aniso_corr-D", "cov-R", "cov-Sigma", "stoch"])
def test_rules_name_a_non_square_matrix(call, name):
    """A non-square R, D or Σ is refused with a message that names it."""
    with pytest.raises(ValueError, match=full(f"{name} must be square in its last two dimensions, got shape (2, 3)")):
        call()


@pytest.mark.parametrize("call", [lambda: rules.naive_rule(_R, torch.ones(2, dtype=F64)),
                                  lambda: rules.backproject(torch.ones(2, dtype=F64), _I2)], ids=["check_V", "bp"])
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
        rules.naive_rule(t(R), _I2)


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
        rules.backproject(torch.zeros(2, 2, dtype=F64), _I2)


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


# ---- pitorch.optim.dep ---------------------------------------------------------------------------------------

def _walk(T, B, n, seed):
    return list(np.cumsum(0.3 * np.random.default_rng(seed).standard_normal((T, B, n)), 0))


def _dep_run(opt, xs, ys, dtype=F64):
    for x, y in zip(xs, ys, strict=True):
        opt.step(t(x, dtype), None if y is None else t(y, dtype))


@pytest.mark.parametrize("B", [1, 5], ids=["numpy-path", "torch-path"])
def test_dep_defaults_are_the_documented_ones(B):
    """DEP([C, h]) with no hyperparameters is κ = 10, τ = 20, θ = 5, r_b = 2e-5, M = eye(m, n): C, h and the
    window length τ + θ + 1 after 40 steps against the NumPy reference."""
    m, n = 2, 3
    xs, ys = _walk(40, B, n, seed=0), list(np.random.default_rng(1).uniform(-1, 1, (40, B, m)))
    C, h = torch.zeros(m, n, dtype=F64), torch.full((m,), 0.3, dtype=F64)
    opt = DEP([C, h])
    _dep_run(opt, xs, ys)
    C_ref, h_ref = np_dep_run(xs, ys, np.eye(m, n), 10.0, 20, 5, 2e-5, [0.3, 0.3])
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(h.numpy(), h_ref, rtol=1e-14)
    assert opt.window.shape == (26, B, n)


@pytest.mark.parametrize("B", [2, 5], ids=["numpy-path", "torch-path"])
def test_dep_smallest_allowed_hyperparameters(B):
    """κ = 0.5 (any κ > 0), τ = 3 (one term) and θ = 1 are allowed and follow the formula."""
    xs, ys = _walk(12, B, 2, seed=2), list(np.random.default_rng(3).uniform(-1, 1, (12, B, 2)))
    C, h = torch.zeros(2, 2, dtype=F64), torch.zeros(2, dtype=F64)
    _dep_run(DEP([C, h], kappa=0.5, tau=3, time_dist=1, bias_rate=0.01), xs, ys)
    C_ref, h_ref = np_dep_run(xs, ys, np.eye(2), 0.5, 3, 1, 0.01, [0.0, 0.0])
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(h.numpy(), h_ref, rtol=1e-14)


@pytest.mark.parametrize("B", [2, 5], ids=["numpy-path", "torch-path"])
def test_dep_without_bias_or_without_y_prev(B):
    """[C] alone takes the C step and ignores y_prev; [C, h] without y_prev leaves h unchanged."""
    xs = _walk(15, B, 2, seed=4)
    ys = list(np.ones((15, B, 2)))
    C_ref, _ = np_dep_run(xs, [None] * 15, np.eye(2), 2.0, 6, 2, 0.0, [0.0, 0.0])
    C = torch.zeros(2, 2, dtype=F64)
    _dep_run(DEP([C], kappa=2.0, tau=6, time_dist=2), xs, ys)
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-10, atol=1e-13)
    C, h = torch.zeros(2, 2, dtype=F64), torch.tensor([0.2, -0.1], dtype=F64)
    _dep_run(DEP([C, h], kappa=2.0, tau=6, time_dist=2), xs, [None] * 15)
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-10, atol=1e-13)
    assert h.tolist() == [0.2, -0.1]


def test_dep_float32_sensors_and_motors_in_a_float64_learner():
    """The NumPy path: float32 x and y_prev are used in C's dtype (float64): the window is float64 and C, h
    match the float64 reference on the same (float32-rounded) values to rounding of float64."""
    B = 3
    xs = [x.astype(np.float32) for x in _walk(14, B, 2, seed=5)]
    ys = [y.astype(np.float32) for y in np.random.default_rng(6).uniform(-1, 1, (14, B, 2))]
    C, h = torch.zeros(2, 2, dtype=F64), torch.tensor([0.1, -0.3], dtype=F64)
    opt = DEP([C, h], kappa=1.5, tau=5, time_dist=2, bias_rate=0.01)
    _dep_run(opt, xs, ys, F32)
    assert opt.window.dtype == F64
    C_ref, h_ref = np_dep_run([x.astype(np.float64) for x in xs], [y.astype(np.float64) for y in ys], np.eye(2),
                              1.5, 5, 2, 0.01, [0.1, -0.3])
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(h.numpy(), h_ref, rtol=1e-15, atol=0)


def test_dep_inverse_model_is_used_in_C_dtype():
    """A float32 inverse model next to a float64 C (the torch path, B = 5): M is cast to float64."""
    M32 = np.array([[1.0, 0.1], [-0.3, 0.7]], dtype=np.float32)
    xs = _walk(12, 5, 2, seed=7)
    C = torch.zeros(2, 2, dtype=F64)
    opt = DEP([C], kappa=2.0, tau=5, time_dist=2, inverse_model=t(M32, F32))
    assert opt.inverse_model.dtype == F64
    _dep_run(opt, xs, [None] * 12)
    C_ref, _ = np_dep_run(xs, [None] * 12, M32.astype(np.float64), 2.0, 5, 2, 0.0, [0, 0])
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-10, atol=1e-13)


def test_dep_inverse_model_follows_C_device():
    """inverse_model is moved to C's device (here the storage-less ``meta`` device stands in for a GPU)."""
    C = torch.zeros(2, 2, dtype=F64, device="meta")
    assert DEP([C], inverse_model=torch.eye(2, dtype=F64)).inverse_model.device == C.device


def test_dep_under_meta_default_device_and_float32_default_dtype():
    """The torch path (B = 5) makes every temporary (M's identity, the lag indices, the zero start) on x's device
    and in its dtype: under torch's default device ``meta`` and default dtype float32 the step still gives the
    NumPy reference, and a too short window is a CPU float64 zero matrix."""
    xs, ys = _walk(11, 5, 2, seed=8), list(np.random.default_rng(9).uniform(-1, 1, (11, 5, 2)))
    xt, yt = [t(x) for x in xs], [t(y) for y in ys]
    C, h = torch.zeros(2, 2, dtype=F64), torch.zeros(2, dtype=F64)
    M = torch.eye(2, dtype=F64)
    with foreign_defaults(F32):
        opt = DEP([C, h], kappa=2.0, tau=5, time_dist=2, bias_rate=0.01)
        for x, y in zip(xt, yt, strict=True):
            opt.step(x, y)
        short = dep_matrix(torch.stack(xt[:4]), M, 5, 2)
    C_ref, h_ref = np_dep_run(xs, ys, np.eye(2), 2.0, 5, 2, 0.01, [0.0, 0.0])
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(h.numpy(), h_ref, rtol=1e-14)
    assert short.device.type == "cpu" and short.dtype == F64 and short.shape == (2, 2) and not short.any()


def test_dep_matrix_and_normalize_of_a_population():
    """A window (L, P, B, n) with P ≠ B: one C per member (the NumPy formula on each member's window), zeros of
    shape (P, m, n) while it is too short; dep_normalize of a stack normalizes each member's rows."""
    P, B, m, n, tau, theta = 3, 2, 2, 3, 5, 2
    X = np.cumsum(np.random.default_rng(10).standard_normal((12, P, B, n)), 0)
    M = np.array([[1.0, 0.2, 0.0], [0.0, 0.8, -0.4]])
    got = dep_matrix(t(X), t(M), tau, theta)
    assert got.shape == (P, m, n)
    for p in range(P):
        np.testing.assert_allclose(got[p].numpy(), np_dep_raw(X[:, p], M, tau, theta), rtol=1e-12, atol=1e-14)
    short = dep_matrix(t(X[:4]), t(M), tau, theta)
    assert short.shape == (P, m, n) and not short.any()
    assert dep_matrix(t(X[:4, 0]), t(M), tau, theta).shape == (m, n)
    normed = dep_normalize(got, t(M), 3.0).numpy()
    for p in range(P):
        np.testing.assert_allclose(normed[p], np_dep_norm(got[p].numpy(), M, 3.0), rtol=1e-12)


def test_dep_members_match_each_members_formula():
    """Members (a leading P): C (P, m, n), h (P, m) with P = 3 ≠ m = 2; each member's C and h follow the NumPy reference
    on its own window and motor values."""
    P, B, m, n = 3, 2, 2, 3
    xs = list(np.cumsum(0.3 * np.random.default_rng(11).standard_normal((14, P, B, n)), 0))
    ys = list(np.random.default_rng(12).uniform(-1, 1, (14, P, B, m)))
    C, h = torch.zeros(P, m, n, dtype=F64), torch.zeros(P, m, dtype=F64)
    opt = DEP([C, h], kappa=2.0, tau=6, time_dist=2, bias_rate=0.01)
    assert opt.impl == "torch"
    _dep_run(opt, xs, ys)
    for p in range(P):
        C_ref, h_ref = np_dep_run([x[p] for x in xs], [y[p] for y in ys], np.eye(m, n), 2.0, 6, 2, 0.01, [0, 0])
        np.testing.assert_allclose(C[p].numpy(), C_ref, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(h[p].numpy(), h_ref, rtol=1e-13)
    assert DEP([torch.zeros(2, 2)]).impl == "numpy" and DEP([torch.zeros(1, 2, 2)]).impl == "numpy"


def _C(*shape):
    return torch.zeros(*shape, dtype=F64)


@pytest.mark.parametrize("params, kwargs, message", [
    ([_C(2, 2)], {"impl": "yes"}, "Invalid impl: 'yes' (expected one of 'auto', 'torch', 'numpy')"),
    ([_C(2, 2, 2)], {"impl": "numpy"}, "Invalid impl: 'numpy' runs one learner (C of shape (m, n) or (1, m, n)) on "
                                       "the CPU in float32 or float64; got C of shape (2, 2, 2), torch.float64 on cpu"),
    ([_C(2, 2)], {"tau": 3.5}, "Invalid tau: 3.5 (must be an integer >= 3: the sum has tau - 2 terms)"),
    ([_C(2, 2)], {"time_dist": 1.5}, "Invalid time_dist: 1.5 (must be an integer >= 1)"),
    ([_C(2, 2)], {"regularization": -1.0}, "Invalid regularization: -1.0 (expected a number >= 0.0)"),
    ([_C(2, 2)], {"check_finite": "no"}, "Invalid check_finite flag: 'no'"),
    ([{"params": [_C(2, 2)]}, {"params": [_C(2)]}], {}, "DEP takes one parameter group [C, h] (or [C]) of a DEP "
                                                        "controller"),
    ([_C(2, 2), _C(2), _C(2)], {}, "DEP takes one parameter group [C, h] (or [C]) of a DEP controller"),
    ([_C(3)], {}, "the first parameter must be the controller matrix C (m, n), or (P, m, n) for P members, got "
                  "shape (3,)"),
    ([_C(2, 2, 2, 2)], {}, "the first parameter must be the controller matrix C (m, n), or (P, m, n) for P members, "
                           "got shape (2, 2, 2, 2)"),
    ([_C(2, 2), _C(3)], {}, "the second parameter must be the bias h of shape (2,), got (3,)"),
    ([_C(2, 2)], {"inverse_model": [[1.0, 0.0], [0.0, 1.0]]}, "inverse_model must be a tensor of shape (2, 2), got "
                                                              "<class 'list'>"),
    ([_C(2, 2)], {"inverse_model": torch.eye(3)}, "inverse_model must be a tensor of shape (2, 2), got (3, 3)"),
])
def test_dep_constructor_errors(params, kwargs, message):
    with pytest.raises(ValueError, match=full(message)):
        DEP(params, **kwargs)


def test_dep_numpy_path_errors():
    """The NumPy path (B ≤ 4) raises the torch path's messages."""
    opt = DEP([_C(2, 2), _C(2)])
    with pytest.raises(ValueError, match=full("x must be finite, found NaN or inf in the sensor values")):
        opt.step(torch.full((2, 2), float("nan"), dtype=F64))
    opt.step(torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match=full("x must keep its batch shape (2, 2), got (3, 2)")):
        opt.step(torch.zeros(3, 2, dtype=F64))


# ---- pitorch.optim.hebbian -----------------------------------------------------------------------------------

_VH = np.array([[1.0, 0.4], [-0.3, 0.9]])
_CH = np.array([[0.2, -0.1], [0.3, 0.25]])
_TH = np.array([[0.1, 0.2], [-0.2, 0.05]])


def _hebb_step(C0, s, dtype_s=F64, **kw):
    C = torch.nn.Parameter(t(C0))
    HebbianPI([C], **kw).step(t(s, dtype_s) if isinstance(s, np.ndarray) else s)
    return C.detach().numpy() - C0


def test_hebbian_default_learning_rate():
    """lr defaults to 1e-3: the step is 1e-3 times V⁻¹ ⟨s sᵀ⟩ R."""
    s = np.random.default_rng(20).standard_normal((5, 2))
    np.testing.assert_allclose(_hebb_step(_CH, s, response=t(_VH)), 1e-3 * np_hebbian(_CH, _VH, s), rtol=1e-10)


@pytest.mark.parametrize("backprojection", [True, False])
@pytest.mark.parametrize("damping", [0.0, 0.4])
def test_hebbian_step_with_a_world_and_halves(backprojection, damping):
    """R = V C + T with T given (a tensor, float32, or a callable); N = 6 samples, halves of 3 (N // 2)."""
    s = np.random.default_rng(21).standard_normal((6, 2))
    want = 0.05 * np_hebbian(_CH, _VH, s, damping, backprojection, _TH)
    for world in (t(_TH), lambda: t(_TH)):
        got = _hebb_step(_CH, s, lr=0.05, response=t(_VH), world=world, damping=damping, backprojection=backprojection)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-15)
    T32 = _TH.astype(np.float32)
    got = _hebb_step(_CH, s, lr=0.05, response=t(_VH), world=t(T32, F32), damping=damping,
                     backprojection=backprojection)
    np.testing.assert_allclose(got, 0.05 * np_hebbian(_CH, _VH, s, damping, backprojection, T32.astype(float)),
                               rtol=1e-10, atol=1e-15)


def test_hebbian_two_samples_suffice_for_damping_and_descent_negates():
    """N = 2 (halves of one sample each) is enough for damping; maximize=False negates the step."""
    s = np.array([[0.5, -1.0], [1.5, 0.3]])
    want = 0.1 * np_hebbian(_CH, _VH, s, 0.5)
    np.testing.assert_allclose(_hebb_step(_CH, s, lr=0.1, response=t(_VH), damping=0.5), want, rtol=1e-10)
    np.testing.assert_allclose(_hebb_step(_CH, s, lr=0.1, response=t(_VH), damping=0.5, maximize=False), -want,
                               rtol=1e-10)


def test_hebbian_float32_learner_casts_a_float64_world():
    """C, V and s in float32 with a float64 world T: T is used in C's dtype, the step is float32 and equals the
    float64 reference on the float32 values to float32 rounding."""
    s = np.random.default_rng(23).standard_normal((6, 2)).astype(np.float32)
    C = torch.nn.Parameter(t(_CH, F32))
    V32 = _VH.astype(np.float32)
    HebbianPI([C], lr=0.1, response=t(V32, F32), world=t(_TH), damping=0.2).step(t(s, F32))
    assert C.dtype == F32
    want = _CH.astype(np.float32) + 0.1 * np_hebbian(_CH.astype(np.float32).astype(float), V32.astype(float),
                                                     s.astype(float), 0.2, True, _TH.astype(np.float32).astype(float))
    np.testing.assert_allclose(C.detach().numpy(), want, rtol=1e-5, atol=1e-6)


def test_hebbian_sample_shapes_and_dtypes():
    """One sample (n,) is one outer product; (4, 3, 2) is the mean over 12 samples; float32 samples and a float32
    V are used in C's dtype."""
    one = np.array([0.7, -0.2])
    np.testing.assert_allclose(_hebb_step(_CH, one, lr=0.1, response=t(_VH)), 0.1 * np_hebbian(_CH, _VH, one),
                               rtol=1e-10)
    s = np.random.default_rng(22).standard_normal((4, 3, 2))
    np.testing.assert_allclose(_hebb_step(_CH, s, lr=0.1, response=t(_VH)), 0.1 * np_hebbian(_CH, _VH, s),
                               rtol=1e-10)
    s32 = s.reshape(-1, 2).astype(np.float32)
    np.testing.assert_allclose(_hebb_step(_CH, s32, F32, lr=0.1, response=t(_VH)),
                               0.1 * np_hebbian(_CH, _VH, s32.astype(float)), rtol=1e-10)
    V32 = _VH.astype(np.float32)
    np.testing.assert_allclose(_hebb_step(_CH, s32.astype(float), lr=0.1, response=t(V32, F32)),
                               0.1 * np_hebbian(_CH, V32.astype(float), s32.astype(float)), rtol=1e-10)


_P2 = [torch.nn.Parameter(torch.zeros(2, 2, dtype=F64))]


@pytest.mark.parametrize("kwargs, message", [
    ({"response": _I2, "check_finite": "no"}, "Invalid check_finite flag: 'no'"),
    ({}, "Invalid response: HebbianPI needs response=V (a tensor or a callable)"),
    ({"response": _I2, "damping": "0.1"}, "Invalid damping: 0.1"),
    ({"response": _I2, "damping": True}, "Invalid damping: True"),
    ({"response": _I2, "damping": float("inf")}, "Invalid damping: inf"),
    ({"response": _I2, "backprojection": 1}, "Invalid backprojection flag: 1"),
    ({"response": _I2, "lr": torch.tensor([0.1, -0.1], dtype=F64)},
     "Invalid learning rate: every member's value must be finite and >= 0.0, got [0.1, -0.1]"),
    ({"response": _I2, "damping": torch.tensor([-0.5], dtype=F64)},
     "Invalid damping: every member's value must be finite and >= 0.0, got [-0.5]"),
])
def test_hebbian_constructor_errors(kwargs, message):
    with pytest.raises(ValueError, match=full(message)):
        HebbianPI(_P2, **kwargs)


@pytest.mark.parametrize("kwargs, s, message", [
    ({"response": "V"}, torch.zeros(3, 2, dtype=F64),
     "response V must be a tensor or a zero-argument callable returning one, got str"),
    ({"response": _I2, "world": "T"}, torch.zeros(3, 2, dtype=F64),
     "world T must be a tensor or a zero-argument callable returning one, got str"),
    ({"response": _I2, "world": torch.eye(3, dtype=F64)}, torch.zeros(3, 2, dtype=F64),
     "world T must have shape (2, 2), got (3, 3)"),
    ({"response": _I2}, torch.zeros(5, 3, dtype=F64), "s must be a tensor of shape (..., 2), got (5, 3)"),
    ({"response": _I2}, [[0.0, 1.0]], "s must be a tensor of shape (..., 2), got list"),
    ({"response": _I2}, torch.tensor([[0.0, float("inf")]], dtype=F64),
     "s must be finite, found NaN or inf in the sensor batch"),
])
def test_hebbian_step_errors(kwargs, s, message):
    with pytest.raises(ValueError, match=full(message)):
        HebbianPI([torch.nn.Parameter(torch.zeros(2, 2, dtype=F64))], **kwargs).step(s)


class TestHebbianMembers:
    """Members (a leading P): C (P, m, n), V (P, n, m), T (P, n, n), s (P, B, n), with P = 3, m = 2, n = 3 (tall V:
    least squares), B = 6 (halves of 3): each member's step is the NumPy reference on its own values."""

    P, m, n, B = 3, 2, 3, 6
    rng = np.random.default_rng(30)
    C0 = 0.3 * rng.standard_normal((P, m, n))
    V = np.eye(n, m) + 0.3 * rng.standard_normal((P, n, m))
    T = 0.2 * rng.standard_normal((P, n, n))
    s = rng.standard_normal((P, B, n))

    def run(self, lr, damping, backprojection=True, maximize=True, world=True, s_dtype=F64, v_dtype=F64):
        C = torch.nn.Parameter(t(self.C0))
        opt = HebbianPI([C], lr=lr, response=t(self.V.astype(np.float32) if v_dtype == F32 else self.V, v_dtype),
                        world=t(self.T) if world else None, damping=damping, backprojection=backprojection,
                        maximize=maximize)
        s = self.s.astype(np.float32) if s_dtype == F32 else self.s
        opt.step(t(s, s_dtype))
        return C.detach().numpy() - self.C0

    def want(self, lrs, dampings, backprojection=True, sign=1.0, world=True, s32=False, v32=False):
        out = []
        for p in range(self.P):
            s = self.s[p].astype(np.float32).astype(float) if s32 else self.s[p]
            V = self.V[p].astype(np.float32).astype(float) if v32 else self.V[p]
            out.append(sign * lrs[p] * np_hebbian(self.C0[p], V, s, dampings[p], backprojection,
                                                  self.T[p] if world else None))
        return np.stack(out)

    @pytest.mark.parametrize("backprojection", [True, False])
    def test_per_member_rates_and_dampings(self, backprojection):
        lrs, damps = [0.01, 0.02, 0.05], [0.0, 0.3, 0.5]
        got = self.run(t(lrs), t(damps), backprojection)
        np.testing.assert_allclose(got, self.want(lrs, damps, backprojection), rtol=1e-10, atol=1e-15)

    def test_one_rate_one_damping_descent_and_no_world(self):
        got = self.run(0.02, 0.4, maximize=False, world=False)
        np.testing.assert_allclose(got, self.want([0.02] * 3, [0.4] * 3, sign=-1.0, world=False), rtol=1e-10,
                                   atol=1e-15)
        got = self.run(t([0.01, 0.02, 0.05]), 0.0, maximize=False)
        np.testing.assert_allclose(got, self.want([0.01, 0.02, 0.05], [0.0] * 3, sign=-1.0), rtol=1e-10, atol=1e-15)

    def test_float32_samples_and_response(self):
        got = self.run(0.02, 0.3, s_dtype=F32)
        np.testing.assert_allclose(got, self.want([0.02] * 3, [0.3] * 3, s32=True), rtol=1e-10, atol=1e-15)
        got = self.run(0.02, 0.3, v_dtype=F32)
        np.testing.assert_allclose(got, self.want([0.02] * 3, [0.3] * 3, v32=True), rtol=1e-10, atol=1e-15)

    def test_float32_stack_casts_a_float64_world(self):
        """C, V, s of the stack in float32 with a float64 T: T is used in C's dtype."""
        f = np.float32
        C = torch.nn.Parameter(t(self.C0.astype(f), F32))
        HebbianPI([C], lr=0.1, response=t(self.V.astype(f), F32), world=t(self.T), damping=0.2,
                  ).step(t(self.s.astype(f), F32))
        assert C.dtype == F32
        for p in range(self.P):
            c0, v, s = (a.astype(f).astype(float) for a in (self.C0[p], self.V[p], self.s[p]))
            want = c0 + 0.1 * np_hebbian(c0, v, s, 0.2, True, self.T[p].astype(f).astype(float))
            np.testing.assert_allclose(C[p].detach().numpy(), want, rtol=1e-5, atol=1e-6)

    def test_two_samples_suffice_for_damping(self):
        s = self.rng.standard_normal((self.P, 2, self.n))
        C = torch.nn.Parameter(t(self.C0))
        HebbianPI([C], lr=0.1, response=t(self.V), damping=t([0.2, 0.3, 0.4])).step(t(s))
        for p in range(self.P):
            np.testing.assert_allclose(C[p].detach().numpy() - self.C0[p],
                                       0.1 * np_hebbian(self.C0[p], self.V[p], s[p], [0.2, 0.3, 0.4][p]), rtol=1e-10)

    def err(self, message, s=None, response=None, world=None, damping=0.0):
        C = torch.nn.Parameter(t(self.C0))
        opt = HebbianPI([C], lr=0.1, response=t(self.V) if response is None else response, world=world,
                        damping=damping)
        with pytest.raises(ValueError, match=full(message)):
            opt.step(t(self.s) if s is None else s)

    def test_errors_name_the_argument(self):
        self.err("response V must be a tensor or a zero-argument callable returning one, got str", response="V")
        self.err("response V must have shape (3, 3, 2) for C of shape (3, 2, 3), got (3, 2)", response=t(self.V[0]))
        self.err("response V must have shape (3, 3, 2) for C of shape (3, 2, 3), got (2, 3, 2)",
                 response=t(self.V[:2]))
        self.err("world T must be a tensor or a zero-argument callable returning one, got str", world="T")
        self.err("world T must have shape (3, 3, 3), got (3, 3)", world=t(self.T[0]))
        self.err("world T must have shape (3, 3, 3), got (2, 3, 3)", world=t(self.T[:2]))
        self.err("s must be a tensor of shape (3, B, 3), got list", s=[[0.0]])
        self.err("s must be a tensor of shape (3, B, 3), got (3, 3)", s=torch.zeros(3, 3, dtype=F64))
        self.err("s must be a tensor of shape (3, B, 3), got (2, 6, 3)", s=torch.zeros(2, 6, 3, dtype=F64))
        self.err("s must be a tensor of shape (3, B, 3), got (3, 6, 2)", s=torch.zeros(3, 6, 2, dtype=F64))
        bad = t(self.s)
        bad[1, 2, 0] = float("nan")
        self.err("s must be finite, found NaN or inf in the sensor batch", s=bad)
        self.err("damping > 0 needs at least 2 samples per step, got 1", s=t(self.s[:, :1]), damping=0.1)


# ---- pitorch.optim.metric_gradient ---------------------------------------------------------------------------

_G = np.array([[0.5, -0.2, 0.1], [0.3, 0.4, -0.6]])
_VP = np.array([[1.0, 0.3], [0.2, 0.9], [-0.4, 0.5]])


def test_metric_gradient_step_defaults():
    """Called directly, metric_gradient_step tests finiteness by default (named message) and treats a parameter
    as one matrix: with Pullback(V) the step is −lr (VᵀV)⁻¹ ∇ (NumPy)."""
    p = torch.zeros(2, 3, dtype=F64)
    with pytest.raises(ValueError, match=full("the gradient of a parameter of shape (2, 3) is not finite (NaN or "
                                              "inf): refusing to step")):
        metric_gradient_step([p], [torch.full((2, 3), float("nan"), dtype=F64)], Euclidean(), 0.1, False)
    metric_gradient_step([p], [t(_G)], Pullback(t(_VP)), 0.1, False)
    np.testing.assert_allclose(p.numpy(), -0.1 * np.linalg.solve(_VP.T @ _VP, _G), rtol=1e-12)


def test_metric_gradient_step_refuses_unequal_lists():
    """Parameters and gradients must pair up (zip strict): a missing gradient is an error, not a skipped step."""
    with pytest.raises(ValueError, match="zip"):
        metric_gradient_step([torch.zeros(2), torch.zeros(2)], [torch.ones(2)], Euclidean(), 0.1, False)


def test_default_learning_rates_and_finiteness_flag():
    """lr defaults to 1e-2 (MetricGradient: −0.01 ∇, PullbackGradient: −0.01 (VᵀV)⁻¹ ∇); check_finite defaults to
    True, and False really skips the test (a NaN gradient is stepped into the parameter)."""
    p = torch.nn.Parameter(torch.zeros(2, 3, dtype=F64))
    p.grad = t(_G)
    MetricGradient([p]).step()
    np.testing.assert_allclose(p.detach().numpy(), -0.01 * _G, rtol=1e-15)
    q = torch.nn.Parameter(torch.zeros(2, 3, dtype=F64))
    q.grad = t(_G)
    PullbackGradient([q], response=t(_VP)).step()
    np.testing.assert_allclose(q.detach().numpy(), -0.01 * np.linalg.solve(_VP.T @ _VP, _G), rtol=1e-12)
    p.grad = torch.full((2, 3), float("nan"), dtype=F64)
    with pytest.raises(ValueError, match=full("the gradient of a parameter of shape (2, 3) is not finite (NaN or "
                                              "inf): refusing to step")):
        MetricGradient([p]).step()
    MetricGradient([p], check_finite=False).step()
    assert torch.isnan(p.detach()).all()


def test_pullback_gradient_passes_rcond_on():
    """rcond is the singularity threshold: V = diag(1, 0.1) (pivot ratio 0.1) is singular for rcond = 0.5 and
    not for the default 1e-10."""
    C = torch.nn.Parameter(torch.zeros(2, 2, dtype=F64))
    C.grad = torch.ones(2, 2, dtype=F64)
    V = torch.diag(torch.tensor([1.0, 0.1], dtype=F64))
    with pytest.raises(SingularMetricError):
        PullbackGradient([C], lr=0.1, response=V, rcond=0.5).step()
    PullbackGradient([C], lr=0.1, response=V).step()
    np.testing.assert_allclose(C.detach().numpy(), -0.1 * np.array([[1.0, 1.0], [100.0, 100.0]]), rtol=1e-12)


class TestPullbackMembers:
    """Members (a leading P): a stack of P = 3 parameters (2, 3) with V (P, 3, 2): each member steps by
    ∓lr_k (V_kᵀV_k)⁻¹ ∇_k
    (NumPy), with one rate per member or one for all, descending or ascending."""

    rng = np.random.default_rng(40)
    V = np.eye(3, 2) + 0.3 * rng.standard_normal((3, 3, 2))
    G = rng.standard_normal((3, 2, 3))

    def step(self, lr, maximize, cls=PullbackGradient):
        p = torch.nn.Parameter(torch.zeros(3, 2, 3, dtype=F64))
        p.grad = t(self.G)
        if cls is PullbackGradient:
            PullbackGradient([p], lr=lr, response=t(self.V), maximize=maximize).step()
        else:
            MetricGradient([p], lr=lr, metric=Pullback(t(self.V)), maximize=maximize).step()
        return p.detach().numpy()

    @pytest.mark.parametrize("cls", [PullbackGradient, MetricGradient])
    @pytest.mark.parametrize("maximize", [False, True])
    def test_rates_per_member_and_shared(self, maximize, cls):
        sign = 1.0 if maximize else -1.0
        lrs = [0.1, 0.2, 0.5]
        for lr, rates in ((t(lrs), lrs), (0.3, [0.3] * 3)):
            got = self.step(lr, maximize, cls)
            for k in range(3):
                np.testing.assert_allclose(got[k], sign * rates[k] * np.linalg.solve(self.V[k].T @ self.V[k],
                                                                                     self.G[k]), rtol=1e-12)


@pytest.mark.parametrize("cls, kwargs, message", [
    (MetricGradient, {"maximize": "yes"}, "Invalid maximize flag: 'yes'"),
    (MetricGradient, {"lr": torch.tensor([0.1, -0.2], dtype=F64)},
     "Invalid learning rate: every member's value must be finite and >= 0.0, got [0.1, -0.2]"),
    (PullbackGradient, {}, "Invalid response: PullbackGradient needs response=V (a tensor or a callable)"),
])
def test_metric_gradient_constructor_errors(cls, kwargs, message):
    with pytest.raises(ValueError, match=full(message)):
        cls([torch.nn.Parameter(torch.zeros(2, 2, dtype=F64))], **kwargs)
