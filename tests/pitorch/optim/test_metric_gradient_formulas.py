"""pitorch.optim.metric_gradient (MetricGradient, PullbackGradient, metric_gradient_step) against the step
written out in NumPy, for one learner and for stacked members; the constructor's messages in full."""

import numpy as np
import pytest
import torch
from rule_references import F64, full, t

from pitorch.metrics import Euclidean, Pullback, SingularMetricError
from pitorch.optim import MetricGradient, PullbackGradient
from pitorch.optim.metric_gradient import metric_gradient_step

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
