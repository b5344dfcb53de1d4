"""The rules that update a controller once per loop step: ``step(s_t, a_t, s_{t+1})`` returns guard counters.

* :class:`GradientRule` — gradient ascent on K = I − λ tr Σ of the model's loop (Eq. 37): the naive rule with
  ``torch.optim.SGD`` (Eq. 36, 38), the consistent one with :class:`pitorch.optim.PullbackGradient` (Eq. 43, 44);
* :class:`HebbianRule` — the local rule (Eq. 52, 53);
* :class:`TiPIRule`, :class:`DEPRule` — the nonlinear rules (docs/design.md);
* :class:`LinearizedPIRule` — the time-local PI of the linearized tanh loop by autograd;
* :class:`FixedRule` — no learning (the baselines).

The guarded rules put a :class:`train.guard.StepGuard` on their optimizer (hooks around ``optimizer.step``);
each rule owns its learning-rate scheduler and steps it once per update.
"""

from __future__ import annotations

from typing import Protocol

import torch

import pitorch
from pitorch.checks import all_finite

from .guard import StepGuard

__all__ = ["Rule", "GradientRule", "HebbianRule", "TiPIRule", "DEPRule", "LinearizedPIRule", "FixedRule",
           "linearized_loop"]


class Rule(Protocol):
    """Updates the controller once per loop step from the model; returns guard counters to log."""

    def step(self, s: torch.Tensor, a: torch.Tensor, s_next: torch.Tensor) -> dict[str, int]: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


class _OptimizerRule:
    """An optimizer and its optional learning-rate scheduler, saved and restored together."""

    def __init__(self, optimizer, scheduler=None):
        self.optimizer, self.scheduler = optimizer, scheduler

    def _schedule(self) -> None:
        if self.scheduler is not None:
            self.scheduler.step()

    def state_dict(self) -> dict:
        out = {"optimizer": self.optimizer.state_dict()}
        if self.scheduler is not None:
            out["scheduler"] = self.scheduler.state_dict()
        return out

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        if self.scheduler is not None:
            self.scheduler.load_state_dict(state["scheduler"])


def _guard(optimizer, controller, model, max_radius, max_delta, retries) -> StepGuard:
    return StepGuard(optimizer, lambda: model.closed_loop(controller.C), max_radius=max_radius,
                     max_delta=max_delta, retries=retries)


class GradientRule(_OptimizerRule):
    r"""Gradient ascent on K = I − damping · tr Σ (Eq. 37) of the *model's* loop R̂ = T̂ + V̂ C with D̂.

    Any torch optimizer whose steps are proportional to its learning rate does the step
    (``torch.optim.SGD``: the naive rule, Eq. 36, 38; :class:`pitorch.optim.PullbackGradient` with
    ``response=lambda: model.V``: the consistent rule, Eq. 43, 44). The PI grows without bound towards spectral
    radius 1 (the paper: the rule holds "as long as all eigenvalues of RRᵀ are less than one"), so undamped ascent
    meets the :class:`train.guard.StepGuard` instead of NaN. A step is skipped (``guard/unstable_model``) where
    the learned model itself has no stationary state.
    """

    def __init__(self, optimizer, controller, model, *, damping: float = 0.0, tau: int = 1,
                 max_radius: float = 0.995, max_delta: float = 0.05, retries: int = 6, scheduler=None):
        super().__init__(optimizer, scheduler)
        self.controller, self.model = controller, model
        self.damping, self.tau = damping, tau
        self.guard = _guard(optimizer, controller, model, max_radius, max_delta, retries)
        self.params = self.guard.params

    def objective(self) -> torch.Tensor:
        R = self.model.closed_loop(self.controller.C)
        # the model's D̂ is symmetric positive definite by construction: skip the input validation (the
        # stability check still runs); a non-finite value is caught below
        return pitorch.pi_objective(R, self.model.D, damping=self.damping, tau=self.tau, check=False)

    def _gradient(self) -> dict[str, int] | None:
        """Set the parameters' gradients of −K; a dict of counters where the step must be skipped."""
        self.optimizer.zero_grad()
        try:
            if self.tau == 1:
                # ∂K/∂R by the hand-written adjoint (no autograd graph through the Lyapunov solve), then
                # ∂K/∂C = V̂ᵀ ∂K/∂R (Eq. 61) and through C(p) by autograd (c and φ of a rotation controller)
                C = self.controller.C
                _, dK_dR = pitorch.pi_objective_grad(self.model.closed_loop(C.detach()), self.model.D,
                                                     self.damping, check=False, value=False)
                grad_C = -(self.model.V.mT @ dK_dR)
                if not all_finite(grad_C):
                    return {"guard/unstable_model": 1}
                if C.is_leaf and C.requires_grad:   # a LinearController's C: set the gradient, no autograd
                    C.grad = grad_C if C.grad is None else C.grad + grad_C
                else:
                    C.backward(grad_C)
                    if not self._grads_finite():
                        return {"guard/unstable_model": 1}
            else:
                loss = -self.objective()
                if not bool(torch.isfinite(loss)):
                    return {"guard/unstable_model": 1}
                loss.backward()
                if not self._grads_finite():
                    return {"guard/unstable_model": 1}
        except (pitorch.UnstableDynamicsError, ValueError):
            return {"guard/unstable_model": 1}
        return None

    def step(self, s, a, s_next) -> dict[str, int]:
        skipped = self._gradient()
        if skipped is None:
            self.optimizer.step()       # the guard's hooks run around it
        self._schedule()
        return skipped if skipped is not None else dict(self.guard.outcome)

    def _grads_finite(self) -> bool:
        return all(p.grad is None or all_finite(p.grad) for p in self.params)


class HebbianRule(_OptimizerRule):
    """The local rule (Eq. 52, 53): :class:`pitorch.optim.HebbianPI` fed with each step's sensor batch s_{t+1},
    guarded like :class:`GradientRule`."""

    def __init__(self, optimizer, controller, model, *, max_radius: float = 0.995, max_delta: float = 0.05,
                 retries: int = 6, scheduler=None):
        super().__init__(optimizer, scheduler)
        self.guard = _guard(optimizer, controller, model, max_radius, max_delta, retries)

    def step(self, s, a, s_next) -> dict[str, int]:
        self.optimizer.step(s_next)
        self._schedule()
        return dict(self.guard.outcome)


class TiPIRule(_OptimizerRule):
    """The TiPI rule (Martius, Der, Ay 2013) driving a tanh controller: :class:`pitorch.optim.TiPI` is fed the
    sensor batch s_t the controller acted on, and an optional learning-rate ``scheduler`` is stepped after each
    update. TiPI clips its own steps, so no guard is added."""

    def step(self, s, a, s_next) -> dict[str, int]:
        self.optimizer.step(s)
        self._schedule()
        return {}


class DEPRule(_OptimizerRule):
    """Differential extrinsic plasticity (:class:`pitorch.optim.DEP`) driving a :class:`models.DEPController`:
    after each world step it is fed the new sensors s_{t+1} and the motor values a_t that led to them. DEP
    rewrites C from its window every step, so there is no learning rate to schedule and no guard."""

    def __init__(self, optimizer):
        super().__init__(optimizer, None)

    def step(self, s, a, s_next) -> dict[str, int]:
        self.optimizer.step(s_next, a)
        return {}


class FixedRule:
    """No learning: the baselines (the initial controller, a fixed random controller)."""

    def step(self, s, a, s_next) -> dict[str, int]:
        return {}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


def linearized_loop(controller, model, s: torch.Tensor) -> torch.Tensor:
    r"""R_b = Â diag(g′(z_b)) C + Ŝ at the states s_b (B, n), z = C s + h, g′ = 1 − tanh²: (B, n, n).

    The tanh loop's linear response at each state (the nonlinear counterpart of Eq. 10), differentiable in
    the controller's C and h."""
    C, h, A, S = controller.C, controller.h, model.A, model.S
    if C.ndim == 3:   # a population's stacked members: s (P, N, n) gives R (P, N, n, n)
        h, C, A, S = h.unsqueeze(-2), C.unsqueeze(-3), A.unsqueeze(-3), S.unsqueeze(-3)
        z = s @ controller.C.mT + h
    else:
        z = s @ C.mT + h
    gp = 1 - torch.tanh(z) ** 2
    return S + (A * gp.unsqueeze(-2)) @ C


class LinearizedPIRule(_OptimizerRule):
    r"""The generic alternative to TiPI from the linear machinery: ascent on the mean over recent states of the
    time-local PI of the loop linearized at each state, ½ ln|Σ_{τ|0}(R_b, D̂)| − ½ ln|D̂|
    (:func:`pitorch.time_local_pi`), R_b = Â diag(g′(z_b)) C + Ŝ (:func:`linearized_loop`), differentiated by
    autograd in C and h, stepped with :class:`pitorch.optim.PullbackGradient` whose response is the effective
    motor response Â diag(⟨g′⟩) (its (VᵀV)⁻¹ is TiPI's 1/g′² metric when Â = 1).

    The stationary PI (Eq. 18) would not do: it does not exist where the linearization is unstable, which is
    exactly where a bounded tanh loop oscillates. For the same reason there is no stability guard: the
    time-local PI exists for every R; the steps are clipped elementwise like TiPI's instead (±``clip_C`` for C,
    ±``clip_h`` for h), so that the comparison with TiPI is one of directions.
    """

    def __init__(self, optimizer, controller, model, *, tau: int = 2, window: int = 4, clip_C: float = 0.015,
                 clip_h: float = 0.05, scheduler=None):
        super().__init__(optimizer, scheduler)
        self.controller, self.model = controller, model
        self.tau, self.window, self.clip_C, self.clip_h = tau, window, clip_C, clip_h
        self.recent: list[torch.Tensor] = []

    def step(self, s, a, s_next) -> dict[str, int]:
        self.recent = (self.recent + [s.detach()])[-self.window:]
        states = torch.cat(self.recent, -2)
        C, h = self.controller.C, self.controller.h
        before = C.detach().clone(), h.detach().clone()
        self.optimizer.zero_grad()
        R = linearized_loop(self.controller, self.model, states)
        D = self.model.D if self.model.D.ndim == 2 else self.model.D.unsqueeze(-3)
        # the mean over states of each member (and the sum over the members of a population: independent grads)
        (-pitorch.time_local_pi(R, D, self.tau).mean(-1).sum()).backward()
        self.optimizer.step()
        with torch.no_grad():
            C.copy_(before[0] + (C - before[0]).clamp(-self.clip_C, self.clip_C))
            h.copy_(before[1] + (h - before[1]).clamp(-self.clip_h, self.clip_h))
        self._schedule()
        return {}

    def state_dict(self) -> dict:
        return super().state_dict() | {"recent": [x.cpu() for x in self.recent]}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        device = self.model.D.device
        self.recent = [x.to(device) for x in state["recent"]]
