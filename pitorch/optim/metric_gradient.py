r"""Gradient descent under a metric on parameter space (Eq. 66, 72, 73); the pull-back rule (Eq. 65-71)."""

from __future__ import annotations

import torch

from ..checks import all_finite
from ..checks import check_lr as _check_lr
from ..members import check_member_values, per_member
from ..metrics import Euclidean, Metric, Pullback
from .base import Optimizer

__all__ = ["MetricGradient", "PullbackGradient", "metric_gradient_step"]


def metric_gradient_step(params: list[torch.Tensor], grads: list[torch.Tensor], metric: Metric, lr,
                         maximize: bool, check_finite: bool = True) -> None:
    r"""p ← p ∓ lr · grad_g f(p) for each parameter, grad_g = metric.gradient(∇f, p) (Eq. 66).

    Leading dimensions are members: a parameter stacked (P, …) holds P independent learners, the metric acts
    on each with its own factors (a stacked response V, for :class:`pitorch.metrics.Pullback`), and ``lr``
    may be a tensor (P,) of one rate per member."""
    rates = {}   # one rate per member, viewed for a parameter's number of dimensions (made once per step)
    for p, g in zip(params, grads, strict=True):
        if check_finite and not all_finite(g):
            raise ValueError(f"the gradient of a parameter of shape {tuple(p.shape)} is not finite "
                             f"(NaN or inf): refusing to step")
        d = metric.gradient(g, p)
        if d.dtype != p.dtype:
            d = d.to(p.dtype)
        if isinstance(lr, torch.Tensor):
            key = (p.ndim, p.dtype, p.device)
            if key not in rates:
                rates[key] = per_member(lr if maximize else -lr, p)
            p.add_(d * rates[key])
        else:
            p.add_(d, alpha=lr if maximize else -lr)


class MetricGradient(Optimizer):
    r"""Gradient descent under a Riemannian metric g on parameter space.

    .. math::
        p_{k+1} = p_k - \varepsilon\, \operatorname{grad}_g f(p_k), \qquad
        g_p(\operatorname{grad}_g f, w) = D_p f[w] \;\; \forall w \quad (\text{Eq. 66})

    With :class:`pitorch.metrics.Euclidean` this is plain SGD (the paper's naive rule, Eq. 36, 38); with
    :class:`pitorch.metrics.Pullback` it is the consistent rule (Eq. 43, 44; see :class:`PullbackGradient`);
    with a :class:`pitorch.metrics.TwoSided` metric, grad_g = H⁻¹ ∇ G⁻¹ (Eq. 73). The metric leaves the
    stationary points unchanged and changes only the path.

    Like ``torch.optim.SGD`` it minimizes the loss it is given; to ascend the PI pass
    ``-pitorch.pi_objective(...)`` or set ``maximize=True``.

    Args:
        params: iterable of parameters or parameter groups (matrices; vectors are treated as columns), or their
            stacks (P, …) of P members.
        lr: learning rate ε ≥ 0 (default 1e-2), or a tensor (P,) of one rate per member.
        metric: a :class:`pitorch.metrics.Metric` (default Euclidean). One metric per optimizer; it is
            not part of the state dict (it may hold a callable such as ``lambda: model.V``).
        maximize: ascend instead of descend (default False).
        check_finite: test the gradients for NaN/inf at every step (default True: a named ValueError, never a
            silent NaN); one host synchronisation per test on a GPU, so a caller that checks at its own
            boundary, as ``python -m train``'s loop does, passes False.

    Examples:
        >>> import torch, pitorch
        >>> from pitorch.metrics import Pullback
        >>> V = torch.tensor([[1.0, 0.5], [0.0, 1.2]], dtype=torch.float64)
        >>> C = torch.nn.Parameter(0.3 * torch.eye(2, dtype=torch.float64))
        >>> opt = MetricGradient([C], lr=0.05, metric=Pullback(V))
        >>> for _ in range(3):
        ...     opt.zero_grad()
        ...     loss = -pitorch.pi_objective(V @ C, torch.eye(2, dtype=torch.float64), damping=0.1)
        ...     loss.backward()
        ...     _ = opt.step()
    """

    def __init__(self, params, lr: float = 1e-2, metric: Metric | None = None, *, maximize: bool = False,
                 check_finite: bool = True):
        lr = check_member_values(lr, "learning rate") if isinstance(lr, torch.Tensor) and lr.ndim == 1 \
            else _check_lr(lr)
        if not isinstance(check_finite, bool):
            raise ValueError(f"Invalid check_finite flag: {check_finite!r}")
        metric = Euclidean() if metric is None else metric
        if not isinstance(metric, Metric):
            raise ValueError(f"Invalid metric: {metric!r} (expected a pitorch.metrics.Metric)")
        if not isinstance(maximize, bool):
            raise ValueError(f"Invalid maximize flag: {maximize!r}")
        super().__init__(params, dict(lr=lr, maximize=maximize, check_finite=check_finite))
        self.metric = metric

    @torch.no_grad()
    def step(self, closure=None):
        """Take one step; ``closure`` re-evaluates the model and returns the loss (optional)."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            grads = [p.grad for p in params]
            metric_gradient_step(params, grads, self.metric, group["lr"], group["maximize"],   # lr: see __init__
                                 group.get("check_finite", True))
        return loss


class PullbackGradient(MetricGradient):
    r"""The consistent rule: gradient under the pull-back metric of C ↦ R = V C + T (Eq. 65-71, 43, 44).

    .. math::
        \Delta C = -\varepsilon\, (V^\top V)^{-1} \nabla_C f = -\varepsilon\, V^{-1} \frac{\partial f}{\partial R}
        \quad (V \text{ square})

    so that ΔR = V ΔC is the Euclidean R-space gradient: for normal R and isotropic noise it keeps R normal
    (section "Consistency"), which the naive rule (plain SGD, Eq. 36, 38) does not. A V with more sensors
    than motors uses the least-squares form (VᵀV)⁻¹.

    Args:
        params: the controller matrix C (shape (m, n)) — or C and h of a tanh controller; or their stacks
            (P, m, n), (P, m) of P members.
        lr: learning rate ε, or a tensor (P,) of one rate per member.
        response: V (n × m), or a stack (P, n, m) of each member's, or a zero-argument callable returning the
            current V, e.g. ``lambda: model.V`` for a learned forward model (evaluated at every step).
        regularization: δ ≥ 0 to use (VᵀV + δ 1)⁻¹; with δ = 0 a singular V raises
            :class:`pitorch.metrics.SingularMetricError` (a ValueError).
        rcond: relative singular-value threshold for "singular" (default 1e-10).
        maximize: ascend instead of descend.
        check_finite: test the gradients for NaN/inf at every step (default True: a named ValueError, never a
            silent NaN); one host synchronisation per test on a GPU, so a caller that checks at its own
            boundary, as ``python -m train``'s loop does, passes False.

    Examples:
        The paper's consistent rule, ascent on K = I − λ tr Σ:

        >>> import torch, pitorch
        >>> V = torch.tensor([[1.0, 0.5], [0.0, 1.2]], dtype=torch.float64)
        >>> C = torch.nn.Parameter(torch.linalg.solve(V, 0.3 * torch.eye(2, dtype=torch.float64)))
        >>> opt = PullbackGradient([C], lr=0.05, response=V)
        >>> for _ in range(300):
        ...     opt.zero_grad()
        ...     (-pitorch.pi_objective(V @ C, torch.eye(2, dtype=torch.float64), damping=0.25)).backward()
        ...     _ = opt.step()
        >>> R = V @ C.detach()
        >>> bool(torch.linalg.matrix_norm(R @ R.T - R.T @ R) < 1e-12)  # R stays normal
        True
        >>> torch.allclose(R @ R.T, 0.5 * torch.eye(2, dtype=torch.float64))  # R Rᵀ = γ 1, γ = 1 − 2·0.25
        True
    """

    def __init__(self, params, lr: float = 1e-2, response=None, *, regularization: float = 0.0,
                 rcond: float = 1e-10, maximize: bool = False, check_finite: bool = True):
        if response is None:
            raise ValueError("Invalid response: PullbackGradient needs response=V (a tensor or a callable)")
        super().__init__(params, lr, Pullback(response, regularization, rcond), maximize=maximize,
                         check_finite=check_finite)
