"""pitorch.metrics (Euclidean, Pullback, TwoSided, RightInvariant) against their gradients written out with
NumPy solves (Eq. 72, 73), for one learner and for stacked members; messages in full."""

import math

import numpy as np
import pytest
import torch
from conftest import foreign_defaults
from estimator_references import F32, F64, full

from pitorch.metrics import Euclidean, Pullback, RightInvariant, SingularMetricError, TwoSided

# ================================================================================ pitorch.metrics

V3 = torch.tensor([[1.0, 0.5, 0.0], [0.0, 1.2, 0.3], [0.2, 0.0, 0.8]], dtype=F64)


def _rand(*shape, seed=0, dtype=F64):
    return torch.randn(*shape, dtype=F64, generator=torch.Generator().manual_seed(seed)).to(dtype)


def _spd(n, seed):
    X = _rand(n, n, seed=seed)
    return X @ X.T + 0.5 * torch.eye(n, dtype=F64)


def test_metric_repr_is_the_class_name():
    assert repr(Euclidean()) == "Euclidean()" and repr(TwoSided()) == "TwoSided()"
    assert repr(RightInvariant()) == "RightInvariant()"


@pytest.mark.parametrize("bad, message", [
    ("V", "response V must be a tensor or a zero-argument callable returning one, got str"),
    (lambda: None, "response V must be a tensor or a zero-argument callable returning one, got NoneType"),
    (torch.eye(2, dtype=torch.int64), "response V must have a floating dtype, got torch.int64"),
    (torch.ones(2, dtype=F64), "response V must be a matrix, or a stack of matrices (P, ·, ·) one per member, got "
                               "shape (2,)"),
    (torch.tensor([[1.0, math.nan], [0.0, 1.0]], dtype=F64), "response V must be finite, found nan at index (0, 1)"),
])
def test_pullback_response_messages(bad, message):
    """The response V is checked (a tensor or callable, floating, 2-D, finite), the message naming it."""
    with pytest.raises(ValueError, match=full(message)):
        Pullback(bad).gradient(torch.ones(2, 2, dtype=F64), torch.zeros(2, 2, dtype=F64))


def test_pullback_one_response_does_not_fit_a_stacked_parameter():
    """A 2-D V is one learner's: a stacked (P, m, n) parameter beside it is named, not broadcast."""
    with pytest.raises(ValueError, match=full("response V of shape (2, 2) does not fit a parameter of shape "
                                               "(3, 2, 2): V must have 3 columns (one per motor)")):
        Pullback(torch.eye(2, dtype=F64)).gradient(torch.ones(3, 2, 2, dtype=F64), torch.zeros(3, 2, 2, dtype=F64))


@pytest.mark.parametrize("bad, message", [
    (1.0, "Invalid rcond: 1.0"), (1.5, "Invalid rcond: 1.5"), (-0.1, "Invalid rcond: -0.1"), ("x", "Invalid rcond: x"),
])
def test_pullback_rcond_must_be_in_0_1(bad, message):
    with pytest.raises(ValueError, match=full(message)):
        Pullback(V3, rcond=bad)


def test_pullback_rcond_zero_accepts_any_nonsingular_v():
    """rcond = 0 is allowed: only a failed Cholesky factorization (or a zero pivot) counts as singular."""
    V = torch.diag(torch.tensor([1.0, 1e-7], dtype=F64))
    e = _rand(2, 2, seed=1)
    np.testing.assert_allclose(Pullback(V, rcond=0.0).gradient(e, e).numpy(),
                               np.linalg.solve((V.T @ V).numpy(), e.numpy()), rtol=1e-12)


def test_pullback_wide_v_message_and_regularized_solve():
    """V with fewer sensors than motors: refused with its own message at δ = 0; with δ = 1 the solve
    (VᵀV + 1)⁻¹ ∇."""
    V = torch.tensor([[1.0, 0.0, 2.0], [0.0, 1.0, 1.0]], dtype=F64)      # 2 sensors, 3 motors
    e = _rand(3, 2, seed=2)
    with pytest.raises(SingularMetricError, match=full(
            "response V of shape (2, 3) has fewer sensors than motors: V^T V is singular; set regularization > 0")):
        Pullback(V).gradient(e, e)
    want = np.linalg.solve(V.numpy().T @ V.numpy() + np.eye(3), e.numpy())
    np.testing.assert_allclose(Pullback(V, regularization=1.0).gradient(e, e).numpy(), want, rtol=1e-12)


def test_pullback_singularity_test_is_pivot_ratio_at_most_rcond():
    """V counts as singular when its smallest Cholesky pivot of VᵀV is <= rcond times the largest (pivots 2 and
    1e-3 here: ratio 5e-4), even though the factorization succeeds; the message gives V's singular values.
    Equality counts (ratio 0.5 at rcond 0.5); just below the ratio the gradient is the solve."""
    V = torch.diag(torch.tensor([2.0, 1e-3], dtype=F64))
    e = _rand(2, 2, seed=3)
    with pytest.raises(SingularMetricError, match=full(
            "response V is singular: smallest singular value 0.001, largest 2 (V^T V has no Cholesky factor with "
            "pivots above rcond = 0.001 times the largest); set regularization > 0 to use (V^T V + delta 1)^-1")):
        Pullback(V, rcond=1e-3).gradient(e, e)
    half = torch.diag(torch.tensor([1.0, 0.5], dtype=F64))
    with pytest.raises(SingularMetricError):
        Pullback(half, rcond=0.5).gradient(e, e)
    np.testing.assert_allclose(Pullback(half, rcond=0.49).gradient(e, e).numpy(),
                               np.diag([1.0, 4.0]) @ e.numpy(), rtol=1e-14)


def test_pullback_regularized_ignores_torchs_default_device_and_dtype():
    """(VᵀV + δ1)⁻¹ ∇ for a float32 V and a float64 gradient, single and per member: the same values, dtype and
    device when torch's default device is meta and its default dtype float64 (the identity follows V)."""
    V = V3.to(F32)
    e = _rand(3, 2, seed=4)
    Vs = torch.stack([V, 2 * V])
    es = torch.stack([e, -e])

    def call():
        return (Pullback(V, regularization=0.1).gradient(e, e),
                Pullback(Vs, regularization=0.1).gradient(es, es))

    want = call()
    with foreign_defaults(F64):
        got = call()
    for w, x in zip(want, got, strict=True):
        assert x.device == w.device and x.dtype == w.dtype == F64
        assert torch.equal(x, w)


@pytest.mark.parametrize("shape", [(2, 3, 2), (2, 3), (2, 1), (2, 3, 1)])
def test_pullback_members_is_each_members_solve(shape):
    """Members (a leading P): member k's gradient is (V_kᵀV_k)⁻¹ ∇_k (NumPy solve) with its own V_k (4 sensors,
    m = shape[1] motors), for matrix parameters (P, m, n) and vector parameters (P, m) (columns), shapes kept; also with
    δ > 0 ((V_kᵀV_k + δ1)⁻¹), and for a float32 V with a float64 gradient (the result in the gradient's dtype)."""
    P, m = shape[0], shape[1]
    Vs = _rand(P, 4, m, seed=5) + torch.eye(4, m, dtype=F64)
    e = _rand(*shape, seed=6)
    for delta in (0.0, 0.3):
        for V in (Vs, Vs.to(F32)):
            got = Pullback(V, regularization=delta).gradient(e, e)
            assert got.shape == e.shape and got.dtype == F64
            for k in range(P):
                Vk = V[k].double().numpy()
                H = Vk.T @ Vk + delta * np.eye(m)
                ek = e[k].numpy()
                want = np.linalg.solve(H, ek[:, None])[:, 0] if len(shape) == 2 else np.linalg.solve(H, ek)
                tol = 1e-12 if V.dtype == F64 else 1e-4       # float32 V: VᵀV is formed in float32
                np.testing.assert_allclose(got[k].numpy(), want, rtol=tol, atol=tol)


def test_pullback_members_shape_message():
    """V must be (P, n, m) for a stacked parameter (P, m, …): a wrong P alone, or a wrong m alone, is refused."""
    e = torch.ones(2, 3, 4, dtype=F64)
    for V in (torch.ones(3, 5, 3, dtype=F64), torch.ones(2, 5, 4, dtype=F64)):
        with pytest.raises(ValueError, match=full(
                f"response V of shape {tuple(V.shape)} does not fit a stacked parameter of shape (2, 3, 4): V must "
                f"have shape (P = 2, n, m = 3)")):
            Pullback(V).gradient(e, e)


def test_pullback_members_singular_member_is_named():
    """Member 1 singular (an exact rank-1 V, or a pivot ratio <= rcond, or exactly rcond) and member 0 regular:
    the message names member 1; members that differ only by scale are judged each by its own pivots."""
    e = _rand(2, 2, 2, seed=7)
    good = torch.tensor([[1.0, 0.2], [0.0, 1.0]], dtype=F64)
    message = ("response V of member 1 is singular (V^T V has no Cholesky factor with pivots above rcond = {:g} "
               "times the largest); set regularization > 0")
    cases = [(torch.tensor([[1.0, 2.0], [2.0, 4.0]], dtype=F64), 1e-10),
             (torch.diag(torch.tensor([2.0, 1e-3], dtype=F64)), 1e-3),
             (torch.diag(torch.tensor([1.0, 0.5], dtype=F64)), 0.5)]
    for bad, rcond in cases:
        with pytest.raises(SingularMetricError, match=full(message.format(rcond))):
            Pullback(torch.stack([good, bad]), rcond=rcond).gradient(e, e)
    scaled = torch.stack([torch.eye(2, dtype=F64), 100 * torch.eye(2, dtype=F64)])
    got = Pullback(scaled, rcond=0.05).gradient(e, e)
    np.testing.assert_allclose(got.numpy(), torch.stack([e[0], e[1] / 1e4]).numpy(), rtol=1e-14, atol=0)


def test_two_sided_factors_are_called_with_the_parameter():
    """Callable factors H(p), G(p) are evaluated at the parameter p: grad = H(p)⁻¹ ∇ G(p)⁻¹ (NumPy solves)."""
    p = _rand(2, 3, seed=8)
    e = _rand(2, 3, seed=9)
    metric = TwoSided(lambda q: q @ q.T + torch.eye(2, dtype=F64), lambda q: q.T @ q + torch.eye(3, dtype=F64))
    pn, en = p.numpy(), e.numpy()
    want = np.linalg.solve(pn @ pn.T + np.eye(2), en) @ np.linalg.inv(pn.T @ pn + np.eye(3))
    np.testing.assert_allclose(metric.gradient(e, p).numpy(), want, rtol=1e-12)


def test_two_sided_float32_factors_with_a_float64_gradient():
    """H, G in float32 are used in the gradient's dtype: H⁻¹ ∇ G⁻¹ in float64 of the float32 values."""
    H, G = _spd(2, 10).to(F32), _spd(3, 11).to(F32)
    e = _rand(2, 3, seed=12)
    want = np.linalg.solve(H.double().numpy(), e.numpy()) @ np.linalg.inv(G.double().numpy())
    got = TwoSided(H, G).gradient(e, e)
    assert got.dtype == F64
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12)


@pytest.mark.parametrize("metric, egrad, message", [
    (TwoSided(torch.eye(3, dtype=F64)), torch.ones(2, 3, dtype=F64),
     "H must have shape (2, 2) for a parameter of shape (2, 3), got (3, 3)"),
    (TwoSided(G=torch.eye(2, dtype=F64)), torch.ones(2, 3, dtype=F64),
     "G must have shape (3, 3) for a parameter of shape (2, 3), got (2, 2)"),
    (TwoSided(G=torch.eye(1, dtype=F64)), torch.ones(3, dtype=F64),
     "a right factor G needs a matrix parameter, got a vector"),
    (TwoSided(torch.eye(2, dtype=torch.int64)), torch.ones(2, 3, dtype=F64),
     "H must have a floating dtype, got torch.int64"),
    (TwoSided(G=lambda p: torch.full((3, 3), math.inf, dtype=F64)), torch.ones(2, 3, dtype=F64),
     "G must be finite, found inf at index (0, 0)"),
    (TwoSided(G=torch.ones(3, dtype=F64)), torch.ones(2, 3, dtype=F64),
     "G must be a matrix, or a stack of matrices (P, ·, ·) one per member, got shape (3,)"),
    (TwoSided(torch.eye(2, dtype=F64)), torch.ones(2, 2, 2, dtype=F64),
     "matrix metrics act on matrix or vector parameters, got shape (2, 2, 2)"),
])
def test_two_sided_messages(metric, egrad, message):
    with pytest.raises(ValueError, match=full(message)):
        metric.gradient(egrad, egrad)


def test_two_sided_matrix_with_one_column_keeps_its_shape():
    """A (3, 1) matrix parameter stays (3, 1) (only a vector parameter is squeezed back)."""
    H = _spd(3, 13)
    e = _rand(3, 1, seed=14)
    got = TwoSided(H).gradient(e, e)
    assert got.shape == (3, 1)
    np.testing.assert_allclose(got.numpy(), np.linalg.solve(H.numpy(), e.numpy()), rtol=1e-12)


def test_two_sided_members():
    """Members (a leading P): without factors the gradient is ∇ itself; stacked factors H (P, m, m), G (P, n, n)
    give member k H_k⁻¹ ∇_k G_k⁻¹ (NumPy solves); a 2-D factor beside a stacked gradient is refused."""
    e = _rand(3, 2, 2, seed=15)
    assert TwoSided().gradient(e, e) is e
    A = _rand(3, 2, 2, seed=18)
    H = A @ A.mT + torch.eye(2, dtype=F64)
    G = A.mT @ A + 2 * torch.eye(2, dtype=F64)
    got = TwoSided(H, G).gradient(e, e)
    for k in range(3):
        want = np.linalg.solve(H[k].numpy(), e[k].numpy()) @ np.linalg.inv(G[k].numpy())
        np.testing.assert_allclose(got[k].numpy(), want, rtol=1e-12)
    vec = _rand(3, 2, seed=19)
    got = TwoSided(H).gradient(vec, vec)
    for k in range(3):
        np.testing.assert_allclose(got[k].numpy(), np.linalg.solve(H[k].numpy(), vec[k].numpy()), rtol=1e-12)
    with pytest.raises(ValueError, match=full("matrix metrics act on matrix or vector parameters, got shape "
                                               "(3, 2, 2)")):
        TwoSided(torch.eye(2, dtype=F64)).gradient(e, e)
    with pytest.raises(ValueError, match=full("H must have shape (3, 2, 2) for a parameter of shape (3, 2, 2), got "
                                               "(2, 2, 2)")):
        TwoSided(H[:2]).gradient(e, e)


def test_right_invariant_members_is_each_members_gradient():
    """A stack W (P, n, n) is P members: member k gets ∇_k W_kᵀW_k at its own W_k; a stack of non-square
    matrices, or a stack of gradients beside one W, is refused."""
    from pitorch.optim.metric_gradient import metric_gradient_step
    W = _rand(3, 2, 2, seed=16) + 2 * torch.eye(2, dtype=F64)
    e = _rand(3, 2, 2, seed=17)
    got = RightInvariant().gradient(e, W)
    for k in range(3):
        np.testing.assert_allclose(got[k].numpy(), e[k].numpy() @ W[k].numpy().T @ W[k].numpy(), rtol=1e-13)
    msg = "RightInvariant needs a square matrix parameter (n, n), or a stack (P, n, n) of P members, got shape "
    with pytest.raises(ValueError, match=full(msg + "(3, 2, 3)")):
        RightInvariant().gradient(torch.ones(3, 2, 3, dtype=F64), torch.ones(3, 2, 3, dtype=F64))
    with pytest.raises(ValueError, match=full(msg + "(2, 2, 2, 2)")):
        RightInvariant().gradient(torch.ones(2, 2, 2, 2, dtype=F64), torch.ones(2, 2, 2, 2, dtype=F64))
    with pytest.raises(ValueError, match=full(msg + "(2, 2)")):   # a stack of gradients, one W
        RightInvariant().gradient(torch.ones(3, 2, 2, dtype=F64), torch.ones(2, 2, dtype=F64))
    p = W.clone()
    metric_gradient_step([p], [e], RightInvariant(), 0.1, maximize=False)   # MetricGradient's step
    np.testing.assert_allclose(p.numpy(), (W - 0.1 * got).numpy(), rtol=1e-14, atol=1e-14)
