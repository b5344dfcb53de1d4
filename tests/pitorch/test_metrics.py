"""pitorch.metrics: the defining property of the gradient (Eq. 66) for each metric of the class Eq. 72, 73."""

import pytest
import torch

from pitorch.metrics import Euclidean, Pullback, RightInvariant, SingularMetricError, TwoSided

F64 = torch.float64
g = torch.Generator().manual_seed(0)


def spd(n, seed):
    X = torch.randn(n, n, dtype=F64, generator=torch.Generator().manual_seed(seed))
    return X @ X.T + 0.5 * torch.eye(n, dtype=F64)


V = torch.tensor([[1.0, 0.5, 0.0], [0.0, 1.2, 0.3], [0.2, 0.0, 0.8]], dtype=F64)
W = torch.randn(3, 3, dtype=F64, generator=g) + 2 * torch.eye(3, dtype=F64)
H3, G3 = spd(3, 1), spd(3, 2)

METRICS = {  # name: (metric, H, G) with g(X, Y) = Tr(G Xᵀ H Y)
    "euclidean": (Euclidean(), torch.eye(3, dtype=F64), torch.eye(3, dtype=F64)),
    "pullback": (Pullback(V), V.T @ V, torch.eye(3, dtype=F64)),
    "right_invariant": (RightInvariant(), torch.eye(3, dtype=F64), torch.linalg.inv(W) @ torch.linalg.inv(W).T),
    "two_sided": (TwoSided(H3, G3), H3, G3),
    "two_sided_callable": (TwoSided(lambda p: H3, lambda p: G3), H3, G3),
}


@pytest.mark.parametrize("name", list(METRICS))
def test_gradient_definition_eq66(name):
    """g_p(grad_g f, w) = D_p f[w] = Tr(∇ᵀ w) for every direction w."""
    metric, H, G = METRICS[name]
    egrad = torch.randn(3, 3, dtype=F64, generator=g)
    rgrad = metric.gradient(egrad, W)
    for _ in range(5):
        w = torch.randn(3, 3, dtype=F64, generator=g)
        lhs = torch.trace(G @ rgrad.T @ H @ w)
        assert lhs.item() == pytest.approx(torch.trace(egrad.T @ w).item(), rel=1e-10, abs=1e-12)


def test_two_sided_is_eq73():
    egrad = torch.randn(3, 3, dtype=F64, generator=g)
    expect = torch.linalg.inv(H3) @ egrad @ torch.linalg.inv(G3)
    torch.testing.assert_close(TwoSided(H3, G3).gradient(egrad, W), expect)


def test_right_invariant_is_grad_WtW():
    egrad = torch.randn(3, 3, dtype=F64, generator=g)
    torch.testing.assert_close(RightInvariant().gradient(egrad, W), egrad @ W.T @ W)


def test_pullback_square_is_V_inverse_of_R_gradient():
    """∇_C = Vᵀ ∂K/∂R (Eq. 61), so (VᵀV)⁻¹ ∇_C = V⁻¹ ∂K/∂R (Eq. 43)."""
    dK_dR = torch.randn(3, 3, dtype=F64, generator=g)
    got = Pullback(V).gradient(V.T @ dK_dR, W)
    torch.testing.assert_close(got, torch.linalg.solve(V, dK_dR))


def test_pullback_tall_V_least_squares():
    Vt = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]], dtype=F64)  # 3 sensors, 2 motors
    C = torch.zeros(2, 3, dtype=F64)
    dK_dR = torch.randn(3, 3, dtype=F64, generator=g)
    got = Pullback(Vt).gradient(Vt.T @ dK_dR, C)
    torch.testing.assert_close(got, torch.linalg.pinv(Vt) @ dK_dR)


def test_pullback_vector_parameter_is_a_column():
    h = torch.zeros(3, dtype=F64)
    e = torch.randn(3, dtype=F64, generator=g)
    torch.testing.assert_close(Pullback(V).gradient(e, h), torch.linalg.solve(V.T @ V, e))


def test_pullback_callable_is_reevaluated():
    box = {"V": V}
    metric = Pullback(lambda: box["V"])
    e = torch.randn(3, 3, dtype=F64, generator=g)
    a = metric.gradient(e, W)
    box["V"] = 2 * V
    torch.testing.assert_close(metric.gradient(e, W), a / 4)


@pytest.mark.parametrize("Vs", [torch.tensor([[1.0, 2.0], [2.0, 4.0]], dtype=F64),
                                torch.zeros(2, 2, dtype=F64),
                                torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=F64)])
def test_singular_response(Vs):
    C = torch.zeros(Vs.shape[1], Vs.shape[0], dtype=F64)
    e = torch.ones_like(C)
    with pytest.raises(SingularMetricError, match="singular"):
        Pullback(Vs).gradient(e, C)
    out = Pullback(Vs, regularization=1e-3).gradient(e, C)
    H = Vs.T @ Vs + 1e-3 * torch.eye(Vs.shape[1], dtype=F64)
    torch.testing.assert_close(out, torch.linalg.solve(H, e))


def test_bad_inputs():
    with pytest.raises(ValueError, match="does not fit"):
        Pullback(V).gradient(torch.ones(2, 3, dtype=F64), torch.zeros(2, 3, dtype=F64))
    with pytest.raises(ValueError, match="must be finite"):
        Pullback(torch.tensor([[float("nan"), 0.0], [0.0, 1.0]], dtype=F64)).gradient(
            torch.ones(2, 2, dtype=F64), torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match="tensor or a zero-argument callable"):
        Pullback("V").gradient(torch.ones(2, 2, dtype=F64), torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match="Invalid regularization"):
        Pullback(V, regularization=-1.0)
    with pytest.raises(ValueError, match="H must have shape"):
        TwoSided(H3).gradient(torch.ones(2, 2, dtype=F64), torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match="square matrix"):
        RightInvariant().gradient(torch.ones(2, 3, dtype=F64), torch.zeros(2, 3, dtype=F64))
