"""LinearForwardModel(estimator="lpz"), LpzRobots' clipped model step, against a NumPy reading of its equations."""

import numpy as np
import pytest
import torch

from pitorch.models import LinearForwardModel

F64 = torch.float64


def numpy_lpz(A, S, b, A_native, s, a, s_next, eps, d, ca, learn_world):
    xi = s_next - (a @ A.T + s @ S.T + b)
    y = a + ca * xi @ np.linalg.pinv(A).T
    B = len(s)
    A = A + np.clip(eps * xi.T @ y / B, -0.1, 0.1)
    A = A + np.clip(d * (A_native - A) ** 3, -0.1, 0.1)
    b = b + np.clip(eps * xi.mean(0) - d * b, -0.1, 0.1)
    if learn_world:
        S = S + np.clip(eps * xi.T @ s / B - 10 * d * S, -0.1, 0.1)
    return A, S, b, xi


@pytest.mark.parametrize("learn_world,ca,eps", [(True, 0.01, 0.1), (False, 0.0, 0.1), (True, 0.5, 3.0)])
def test_lpz_step_equals_its_equations(learn_world, ca, eps):
    """Three steps from a model away from its native A (the damping acts), the last with a rate that the clip
    cuts (eps = 3)."""
    g = torch.Generator().manual_seed(1)
    n, m, B = 3, 2, 4
    A0 = torch.eye(n, m, dtype=F64)
    model = LinearForwardModel(n, m, estimator="lpz", lr=eps, damping=0.05, cause_aware=ca, learn_world=learn_world,
                               A0=A0, S0=0.05 * torch.eye(n, dtype=F64))
    model.A.add_(0.4 * torch.randn(n, m, dtype=F64, generator=g))
    A, S, b = model.A.numpy().copy(), model.S.numpy().copy(), model.b.numpy().copy()
    for _ in range(3):
        s, a, s_next = (torch.randn(B, k, dtype=F64, generator=g) for k in (n, m, n))
        xi = model.learn(s, a, s_next)
        A, S, b, ref_xi = numpy_lpz(A, S, b, A0.numpy(), s.numpy(), a.numpy(), s_next.numpy(), eps, 0.05, ca,
                                    learn_world)
        np.testing.assert_allclose(xi.numpy(), ref_xi, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(model.A.numpy(), A, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(model.S.numpy(), S, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(model.b.numpy(), b, rtol=1e-12, atol=1e-14)
    assert not learn_world or not np.allclose(S, 0.05 * np.eye(n))


def test_lpz_members_equal_their_single_models():
    g = torch.Generator().manual_seed(2)
    singles = [LinearForwardModel(2, 2, estimator="lpz", cause_aware=0.01) for _ in range(3)]
    from pitorch.train.stacking import stack_modules

    stacked = stack_modules([LinearForwardModel(2, 2, estimator="lpz", cause_aware=0.01) for _ in range(3)])
    for _ in range(5):
        s, a, s_next = (torch.randn(3, 4, 2, dtype=F64, generator=g) for _ in range(3))
        stacked.learn(s, a, s_next)
        for k, one in enumerate(singles):
            one.learn(s[k], a[k], s_next[k])
    for k, one in enumerate(singles):
        torch.testing.assert_close(stacked.A[k], one.A, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(stacked.S[k], one.S, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("kwargs,message", [
    ({"estimator": "lms"}, "estimator must be 'rls', 'sgd' or 'lpz'"),
    ({"damping": -1.0}, "damping must be"),
    ({"cause_aware": float("nan")}, "cause_aware must be"),
])
def test_bad_lpz_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LinearForwardModel(2, 2, **kwargs)
