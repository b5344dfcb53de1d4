r"""Sox: homeokinesis with a forward model (Der & Martius 2012, "The Playful Machine", ch. 5-6; LpzRobots' Sox).

The controller is y = g(C x + h) with g = tanh, the forward model x̂_{t+1} = A y_t + S x_t + b, as for TiPI.
Homeokinesis minimizes the **time-loop error**: the model's prediction error carried one step back through the
loop. At each step, with the last sensors x = x_{t−1}, the action y_c = y_{t−1} that was sent and the new sensors
x_f = x_t,

.. math::
    \xi = x_f - (A y_c + S x + b), \qquad L = A\,\operatorname{diag}(g'(z))\,C + S, \quad z = C x + h,

    v = L^{+} \xi, \qquad E = v^\top v,

with L⁺ the Moore-Penrose inverse, L⁺ = Lᵀ(L Lᵀ)⁻¹ for a loop Jacobian of full rank. A small v means that the
error of the prediction can be explained by a small change of the past state: the loop is predictable *and*
sensitive. With ξ held fixed, the exact gradient of E is (Der & Martius 2012, eq. 5.30-5.33)

.. math::
    -\tfrac12 \frac{\partial E}{\partial C} = \mu v^\top - (\rho \odot y)\, x^\top, \qquad
    -\tfrac12 \frac{\partial E}{\partial h} = -\rho \odot y,

    \chi = (L^{+})^\top v, \quad \mu = \operatorname{diag}(g')\, A^\top \chi, \quad
    \rho = 2\, \sigma\, \mu \odot (C v)

(σ = ``sense`` = 1; other values bend the step away from the gradient, as LpzRobots' "sense" does). The rule
steps C and h along it with rate ε_C, each step clipped elementwise, and pulls C weakly towards C_native:

.. math::
    C \mathrel{+}= \operatorname{clip}_{c}\!\big(\epsilon_C\, w\, (\mu v^\top - (\rho \odot y) x^\top)\big), \quad
    C \mathrel{+}= \operatorname{clip}_{c}\!\big(d\, (C_\text{native} - C)^{\circ 3}\big), \quad
    h \mathrel{+}= \operatorname{clip}_{c}\!\big(-\epsilon_C\, w\, (\rho \odot y)\big),

with w = 1 (the error E) or w = 0.1 / (E + 0.001) (``log_error``: the logarithmic error ln E, whose gradient is
the plain one over E; it does not vanish where the plain error is tiny, which is where torque bodies freeze
at their joint limits). For a batch of B bodies the steps are the batch means before the clip.

The model is learned by the forward model's own estimator, after the controller's step (LpzRobots' order:
the action y_t on x_t is emitted first, then ξ and L are the model's before it learns the transition);
``pitorch.models.LinearForwardModel(estimator="lpz")``
is LpzRobots' clipped model step.

* :func:`sox_direction` — μ vᵀ − (ρ ⊙ y) xᵀ, −ρ ⊙ y and E, a plain function of the loop (the formulas above);
* :class:`Sox` — the ``torch.optim.Optimizer`` that takes the step.
"""

from __future__ import annotations

import torch

from ..checks import all_finite, check_lr
from ..checks import check_hyperparameter as _number
from ..members import check_member_values, per_member
from .base import Optimizer
from .forward_model import model_fitting

__all__ = ["Sox", "sox_direction", "loop_pinv_solves", "RIDGE"]

RIDGE = 1e-12
"""Relative ridge added to L Lᵀ (times its mean diagonal) for a loop Jacobian L that is singular to working
precision; L⁺ is then the ridge-regularized inverse Lᵀ(L Lᵀ + λ 1)⁻¹."""


def loop_pinv_solves(L: torch.Tensor, xi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """v = L⁺ ξ and χ = (L⁺)ᵀ v for loop Jacobians L (…, n, n) and errors ξ (…, n), with L⁺ = Lᵀ (L Lᵀ)⁻¹ by one
    Cholesky factorization of L Lᵀ (a tiny ridge, :data:`RIDGE`, where that fails)."""
    M = L @ L.mT
    chol, info = torch.linalg.cholesky_ex(M)
    if bool((info != 0).any()):
        n = M.shape[-1]
        scale = M.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-300)
        bad = (info != 0).to(M.dtype) * scale * RIDGE
        chol = torch.linalg.cholesky(M + bad[..., None, None] * torch.eye(n, dtype=M.dtype, device=M.device))
    w = torch.cholesky_solve(xi.unsqueeze(-1), chol)            # (L Lᵀ)⁻¹ ξ
    v = (L.mT @ w).squeeze(-1)                                 # L⁺ ξ
    chi = torch.cholesky_solve((L @ v.unsqueeze(-1)), chol).squeeze(-1)   # (L⁺)ᵀ v = (L Lᵀ)⁻¹ L v
    return v, chi


def sox_direction(C, h, A, S, b, x, y_sent, x_next, sense: float = 1.0):
    r"""The homeokinetic step direction for each batch row, before its rate, weight and clip (module docstring).

    Args:
        C (…, m, n), h (…, m): the controller; A (…, n, m), S (…, n, n), b (…, n): the forward model.
        x (…, B, n): the sensors x_{t−1} the action was computed from; y_sent (…, B, m): the action sent;
            x_next (…, B, n): the sensors x_t that followed.
        sense: σ ≥ 0 (1: the exact gradient of E).

    Returns:
        (dC, dh, E): μ vᵀ − (ρ ⊙ y) xᵀ (…, B, m, n), −ρ ⊙ y (…, B, m) and E = vᵀ v (…, B), per row. At σ = 1,
        dC = −½ ∂E/∂C and dh = −½ ∂E/∂h with ξ held fixed.
    """
    xi = x_next - (y_sent @ A.mT + x @ S.mT + b.unsqueeze(-2))
    y = torch.tanh(x @ C.mT + h.unsqueeze(-2))
    gp = 1 - y * y                                                   # (…, B, m)
    L = S.unsqueeze(-3) + (A.unsqueeze(-3) * gp.unsqueeze(-2)) @ C.unsqueeze(-3)   # (…, B, n, n)
    v, chi = loop_pinv_solves(L, xi)
    mu = gp * (chi @ A)                                              # diag(g′) Aᵀ χ
    rho = 2 * sense * mu * (v @ C.mT)
    ry = rho * y
    dC = mu.unsqueeze(-1) * v.unsqueeze(-2) - ry.unsqueeze(-1) * x.unsqueeze(-2)
    return dC, -ry, (v * v).sum(-1)


class Sox(Optimizer):
    r"""Homeokinesis (Der & Martius 2012; LpzRobots' Sox) for a tanh controller y = tanh(C x + h), step by step.

    .. math::
        \Delta C = \operatorname{clip}_c\big(\epsilon_C w\, (\mu v^\top - (\rho\odot y) x^\top)\big), \qquad
        \Delta h = \operatorname{clip}_c\big(-\epsilon_C w\, (\rho\odot y)\big),

    descent on the time-loop error E = ‖L⁺ ξ‖² of the loop linearized by the forward model (module docstring).
    ``step(x, y, x_next)`` takes the sensors x_{t−1} (B, n), the action y_{t−1} (B, m) that was sent and the new
    sensors x_t (B, n); in LpzRobots' order (sox.cpp's ``step``) call it after the controller has emitted y_t on
    x_t and before the forward model learns the transition.

    Args:
        params: ``[C, h]`` of a tanh controller (C (m, n), h (m,)); (P, m, n) and (P, m) for P members.
        lr: ε_C ≥ 0 (default 0.1, LpzRobots' "epsC"); a (P,) tensor gives each member its own.
        model: the forward model: an object with attributes ``A`` (n, m), ``S`` (n, n) and ``b`` (n,) (such as
            ``pitorch.models.LinearForwardModel``), a zero-argument callable returning ``(A, S, b)``, or such a tuple;
            read at every step.
        sense: σ ≥ 0 (default 1: the exact gradient).
        damping: d ≥ 0 of C += clip(d (C_native − C)³) (default 1e-5).
        native: C_native = native · eye(m, n) (default 1.2).
        log_error: descend ln E instead of E, w = 0.1 / (E + 0.001) (default False).
        clip: the clip radius c > 0 of every step (default 0.05).
        check_finite: test the sensors and the model for NaN/inf at every step (default True: a named
            ValueError, never a silent NaN); ``python -m train``'s loop checks at its own boundary and passes
            False.

    Leading dimensions are members: C (P, m, n) and x (P, B, n) are P independent learners, each with its own
    model (A (P, n, m), ...).

    Examples:
        One robot; the world is the model's own prediction plus noise:

        >>> import torch
        >>> C = torch.nn.Parameter(torch.eye(2, dtype=torch.float64))
        >>> h = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
        >>> A, S, b = torch.eye(2, dtype=torch.float64), 0.05 * torch.eye(2, dtype=torch.float64), torch.zeros(2)
        >>> opt = Sox([C, h], model=(A, S, b))
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.zeros(1, 2, dtype=torch.float64)
        >>> for _ in range(20):
        ...     y = torch.tanh(x @ C.detach().T + h.detach())
        ...     x_next = y @ A.T + x @ S.T + 0.05 * torch.randn(1, 2, dtype=torch.float64, generator=g)
        ...     E = opt.step(x, y, x_next)
        ...     x = x_next
        >>> E.shape, int(opt.state[C]["step"])
        (torch.Size([]), 20)
    """

    def __init__(self, params, lr: float = 0.1, *, model=None, sense: float = 1.0, damping: float = 1e-5,
                 native: float = 1.2, log_error: bool = False, clip: float = 0.05, check_finite: bool = True):
        lr = check_member_values(lr, "learning rate") if isinstance(lr, torch.Tensor) and lr.ndim == 1 \
            else check_lr(lr)
        for name, flag in (("log_error", log_error), ("check_finite", check_finite)):
            if not isinstance(flag, bool):
                raise ValueError(f"Invalid {name} flag: {flag!r}")
        defaults = dict(lr=lr, sense=_number(sense, "sense", 0.0), damping=_number(damping, "damping", 0.0),
                        native=_number(native, "native"), log_error=log_error,
                        clip=_number(clip, "clip", 0.0, allow_inf=True, low_open=True))
        super().__init__(params, defaults)
        if len(self.param_groups) != 1 or len(self.param_groups[0]["params"]) != 2:
            shapes = [[tuple(p.shape) for p in g["params"]] for g in self.param_groups]
            raise ValueError(f"Invalid params: Sox needs params=[C, h] (one group, C of shape (m, n) then h of "
                             f"shape (m,)), got parameter shapes {shapes}")
        C, h = self.param_groups[0]["params"]
        if C.ndim not in (2, 3) or not C.is_floating_point():
            raise ValueError(f"Invalid params: the first parameter must be the controller matrix C of shape "
                             f"(m, n), or (P, m, n) for P members, got shape {tuple(C.shape)}")
        if tuple(h.shape) != tuple(C.shape[:-1]) or h.dtype != C.dtype:
            raise ValueError(f"Invalid params: the second parameter must be the bias h of shape "
                             f"{tuple(C.shape[:-1])} with C's dtype {C.dtype}, got shape {tuple(h.shape)} and "
                             f"dtype {h.dtype}")
        if isinstance(lr, torch.Tensor) and (C.ndim != 3 or lr.shape[0] != C.shape[0]):
            raise ValueError(f"Invalid learning rate: one rate per member needs C of shape (P, m, n) with P = "
                             f"{lr.shape[0]}, got C of shape {tuple(C.shape)}")
        if model is None:
            raise ValueError("Invalid model: Sox needs model= (the forward model's A, S, b)")
        self.model, self.check_finite = model, check_finite
        model_fitting(model, C, check_finite)   # fail early on a model that does not fit C

    def _batch(self, name: str, t, C: torch.Tensor, width: int) -> torch.Tensor:
        lead = tuple(C.shape[:-2])
        if not isinstance(t, torch.Tensor) or t.ndim != 2 + len(lead) or tuple(t.shape[:-2]) != lead or \
                t.shape[-1] != width or t.shape[-2] == 0:
            got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            want = ", ".join(map(str, lead + ("B", width)))
            raise ValueError(f"Invalid {name}: expected a tensor of shape ({want}), got {got}")
        t = t.detach().to(dtype=C.dtype, device=C.device)
        if self.check_finite and not all_finite(t):
            raise ValueError(f"Invalid {name}: it must be finite, found NaN or inf")
        return t

    @torch.no_grad()
    def step(self, x, y=None, x_next=None, closure=None):
        """One step from the transition (x_{t−1}, y_{t−1}, x_t); returns the time-loop error E, the batch mean
        (a (P,) tensor for members), of the loop before the step."""
        if closure is not None:
            with torch.enable_grad():
                closure()
        group = self.param_groups[0]
        C, h = group["params"]
        m, n = C.shape[-2:]
        x = self._batch("x", x, C, n)
        y = self._batch("y", y, C, m)
        x_next = self._batch("x_next", x_next, C, n)
        if x.shape[-2] != y.shape[-2] or x.shape[-2] != x_next.shape[-2]:
            raise ValueError(f"Invalid batch: x, y and x_next must have the same number of rows, got "
                             f"{x.shape[-2]}, {y.shape[-2]} and {x_next.shape[-2]}")
        A, S, b = model_fitting(self.model, C, self.check_finite)
        dC, dh, E = sox_direction(C, h, A, S, b, x, y, x_next, group["sense"])
        w = 0.1 / (E + 0.001) if group["log_error"] else torch.ones_like(E)
        lr = per_member(group["lr"], C)
        lr_h = per_member(group["lr"], h)
        c = group["clip"]
        C.add_(((w[..., None, None] * dC).mean(-3) * lr).clamp(-c, c))
        C.add_((group["damping"] * (group["native"] * torch.eye(m, n, dtype=C.dtype, device=C.device) - C) ** 3)
               .clamp(-c, c))
        h.add_(((w[..., None] * dh).mean(-2) * lr_h).clamp(-c, c))
        state = self.state[C]
        state["step"] = state.get("step", 0) + 1
        return E.mean(-1)
