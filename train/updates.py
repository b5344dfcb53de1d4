"""The loop's controller updates: ``step(s_t, a_t, s_{t+1})`` once per loop step, for P ≥ 1 members at once.

Each class is built by :func:`train.stacking.stack_setups` from the P members' records
(:mod:`train.rule_specs`) and the stacked controller and model, whose tensors carry a leading member
dimension P (a single run is P = 1). Learning rates and dampings are (P,) tensors, one per member; the guard
(:class:`train.guard.StepGuard`) accepts, shrinks or rejects each member's step on its own; ``step`` returns the
guard's counters as (P,) tensors.

* :class:`GradientUpdate` — gradient ascent on K = I − λ tr Σ of each member's model loop (Eq. 37): SGD (the
  naive rule, Eq. 36, 38) or the pull-back rule (Eq. 43, 44);
* :class:`HebbianUpdate` — the local rule (Eq. 52, 53);
* :class:`TiPIUpdate`, :class:`DEPUpdate`, :class:`SoxUpdate` — the nonlinear rules (docs/rules.md);
* :class:`LinearizedPIUpdate` — the time-local PI of the linearized tanh loop by autograd;
* :class:`NoUpdate` — no learning (the baselines).
"""

from __future__ import annotations

import functools

import torch

import pitorch
from pitorch.info import pi_objective_grad_small
from pitorch.lyapunov import KRONECKER_MAX_N
from pitorch.members import per_member
from pitorch.optim import DEP, HebbianPI, MetricGradient, PullbackGradient, Sox, TiPI
from pitorch.train.guard import StepGuard
from pitorch.train.schedule import Schedule, same_factor
from pitorch.xp import matmul

__all__ = ["GradientUpdate", "HebbianUpdate", "TiPIUpdate", "DEPUpdate", "SoxUpdate", "LinearizedPIUpdate", "NoUpdate",
           "all_finite_rows", "linearized_loop", "mean_gprime"]


def _per_member(values, like: torch.Tensor) -> torch.Tensor:
    return torch.tensor([float(v) for v in values], dtype=torch.float64, device="cpu").to(like)


def _same(specs, get, what: str):
    values = [get(r) for r in specs]
    if any(v != values[0] for v in values[1:]):
        raise ValueError(f"the members' rules differ in {what} ({values}): such members cannot be stacked")
    return values[0]


def _bases(specs) -> list[torch.Tensor]:
    """Per param group, the members' base rates (before any schedule), read from their records, as a (P,)
    tensor."""
    if hasattr(specs[0], "groups"):
        return [torch.tensor([float(r.groups[g]["lr"]) for r in specs], dtype=torch.float64)
                for g in range(len(specs[0].groups))]
    return [torch.tensor([float(r.lr) for r in specs], dtype=torch.float64)]


def _groups(specs, param_map, bases) -> list[dict]:
    """The members' param groups with their parameters replaced by the stacked ones, each with the members'
    rates."""
    _same(specs, lambda r: len(r.groups), "their number of parameter groups")
    return [{"params": [param_map[id(p)] for p in group["params"]], "lr": base}
            for group, base in zip(specs[0].groups, bases, strict=True)]


def _params(specs, param_map) -> list:
    return [param_map[id(p)] for p in specs[0].params]


def _schedule(optimizer, specs, bases) -> Schedule:
    """The members' schedule over their base rates."""
    return Schedule(optimizer, same_factor([r.schedule for r in specs]), bases)


def all_finite_rows(x: torch.Tensor) -> torch.Tensor:
    """(P,): whether member k's block x[k] is finite."""
    return torch.isfinite(x).flatten(1).all(1)


def step_function(optimizer, guard: StepGuard | None = None):
    """The optimizer's ``step``, chosen once, when the update is built: without ``torch.optim``'s wrapper (its
    profiler range and hook dispatch, about 45 µs a call on a CPU: a third of TiPI's own step for one robot) where
    no step hook is registered, on the optimizer or on every optimizer, or where the only hooks are ``guard``'s
    (:class:`train.guard.StepGuard`'s snapshot and check, then called around the step directly, in the order the
    wrapper calls them); the wrapped ``step`` otherwise. The loop's optimizers are built here and held by no one
    else, so no hook can arrive later unseen but a global one."""
    from torch.optim import optimizer as _torch_optimizer

    raw = getattr(type(optimizer).step, "__wrapped__", None)
    if raw is None or _torch_optimizer._global_optimizer_pre_hooks or _torch_optimizer._global_optimizer_post_hooks:
        return optimizer.step
    if not optimizer._optimizer_step_pre_hooks and not optimizer._optimizer_step_post_hooks:
        return functools.partial(raw, optimizer)
    if guard is not None and guard.optimizer is optimizer and guard.is_the_only_hook():
        return guard.around(functools.partial(raw, optimizer))
    return optimizer.step


class _OptimizerUpdate:
    """An optimizer and its schedule, saved and restored together; ``_step`` is its step (:func:`step_function`),
    chosen here: a subclass registers its optimizer's hooks (a guard) before calling this."""

    def __init__(self, optimizer, schedule: Schedule | None, guard: StepGuard | None = None):
        self.optimizer, self.schedule = optimizer, schedule
        self._step = step_function(optimizer, guard)

    def state_dict(self) -> dict:
        out = {"optimizer": self.optimizer.state_dict()}
        if self.schedule is not None:
            out["schedule"] = self.schedule.state_dict()
        return out

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        if self.schedule is not None:
            self.schedule.load_state_dict(state["schedule"])


def _guard(optimizer, controller, model, spec) -> StepGuard:
    return StepGuard(optimizer, lambda: model.closed_loop(controller.C), max_radius=spec.max_radius,
                     max_delta=spec.max_delta, retries=spec.retries)


class GradientUpdate(_OptimizerUpdate):
    """K = I − λ_k tr Σ of each member's model loop R̂ = T̂ + V̂ C, its exact gradient by the hand-written adjoint
    (:func:`pitorch.pi_objective_grad`, no autograd graph through the Lyapunov solve), ∂K/∂C = V̂ᵀ ∂K/∂R
    (Eq. 61) and through C(p) by autograd (c and φ of a rotation controller), stepped by SGD
    (:class:`pitorch.optim.MetricGradient`, Euclidean) or the pull-back rule with one rate per member, under
    the guard. The PI grows without bound towards spectral radius 1, so undamped ascent meets the guard instead
    of NaN. A member whose model loop has no stationary state skips its step (``guard/unstable_model``)."""

    def __init__(self, specs, controller, model, world, param_map):
        pullback = _same(specs, lambda r: r.pullback, "the rule (pull-back or not)")
        bases = _bases(specs)
        params = _groups(specs, param_map, bases)
        if not pullback:
            opt = MetricGradient(params, check_finite=False)
        else:
            reg, rcond = _same(specs, lambda r: (r.regularization, r.rcond), "the pull-back metric's regularization")
            opt = PullbackGradient(params, response=lambda: model.V, regularization=reg, rcond=rcond,
                                   check_finite=False)
        self.guard = _guard(opt, controller, model, specs[0])   # before the step is chosen: its hooks
        super().__init__(opt, _schedule(opt, specs, bases), self.guard)
        self.controller, self.model = controller, model
        self.damping = _per_member((r.damping for r in specs), model.D)

    def _gradient(self) -> torch.Tensor:
        """Set each member's gradient of −K; returns the mask (P,) of members that can step. The gradients of a
        member that cannot step are zeroed, after all of them are computed (each member's block depends on its own
        parameters only), and only where such a member exists: on the CPU one host check decides."""
        for p in self.guard.params:   # zero_grad(set_to_none=True), without torch.optim's profiler range
            p.grad = None
        C = self.controller.C
        R = self.model.closed_loop(C.detach())
        self.guard.closed_loop_now(R)   # the guard's snapshot before the step is this R̂
        D = self.model.D
        P = R.shape[0]
        finite = all_finite_rows(R)
        if R.shape[-1] <= KRONECKER_MAX_N:   # one batched LU of 1 − R ⊗ R for all members
            _, dK, ok = pi_objective_grad_small(torch.nan_to_num(R), D, self.damping)
        else:   # Lyapunov solves, member by member below
            dK, ok = torch.zeros_like(R), torch.zeros_like(finite)
        ok &= finite
        if not bool(ok.all()):   # the general path computes the gradient or says that it does not exist
            for k in (finite & ~ok).nonzero().flatten().tolist():
                try:
                    dK[k] = pitorch.pi_objective_grad(R[k], D[k], float(self.damping[k]), check=False,
                                                      value=False)[1]
                    ok[k] = True
                except (pitorch.UnstableDynamicsError, ValueError):
                    pass
            dK = torch.where(per_member(ok, dK).to(torch.bool), dK, torch.zeros_like(dK))
        grad_C = -matmul(self.model.V.mT, dK)
        if C.is_leaf and C.requires_grad:   # a LinearController's C: set the gradient, no autograd
            C.grad = grad_C
            grads = [C]
        else:   # a scalar's backward: with an explicit gradient torch's backward imports SymPy at its first call
            (C * grad_C).sum().backward()
            grads = [p for p in self.guard.params if p.grad is not None]
        # a member steps only if all its gradients are finite (one test of all of them, member by member)
        if grads:
            ok &= all_finite_rows(torch.cat([p.grad.reshape(P, -1) for p in grads], 1))
        if R.device.type != "cpu" or not bool(ok.all()):
            for p in grads:
                p.grad = torch.where(per_member(ok, p.grad).to(torch.bool), p.grad, torch.zeros_like(p.grad))
        return ok

    def step(self, s, a, s_next) -> dict[str, torch.Tensor]:
        ok = self._gradient()
        self.guard.active = ok
        self._step()
        self.schedule.step()
        return dict(self.guard.outcome) | {"guard/unstable_model": (~ok).to(torch.int64)}


class HebbianUpdate(_OptimizerUpdate):
    """:class:`pitorch.optim.HebbianPI` with one rate and one damping per member, each member's own V̂, T̂ and
    sensor batch s_{t+1}, under the guard."""

    def __init__(self, specs, controller, model, world, param_map):
        r0 = specs[0]
        _same(specs, lambda r: (r.backprojection, r.maximize, r.world), "backprojection, maximize or the world model")
        damping = _per_member((r.damping for r in specs), model.D)
        bases = _bases(specs)
        opt = HebbianPI(_groups(specs, param_map, bases), response=lambda: model.V,
                        world=(lambda: model.T) if r0.world else None, backprojection=r0.backprojection,
                        damping=damping, maximize=r0.maximize, check_finite=False)
        self.guard = _guard(opt, controller, model, r0)   # before the step is chosen: its hooks
        super().__init__(opt, _schedule(opt, specs, bases), self.guard)

    def step(self, s, a, s_next) -> dict[str, torch.Tensor]:
        self._step(s_next)
        self.schedule.step()
        return dict(self.guard.outcome)


def _model_rule(kind, specs, model, param_map):
    """The members' TiPI or Sox as one optimizer over the stacked C, h and model, built here once from the
    records (their settings must agree; one rate per member), and its schedule."""
    settings = _same(specs, lambda r: r.settings, f"{kind.__name__}'s settings")
    bases = _bases(specs)
    # TiPI's and Sox's own finiteness tests cover the forward model's A, S, b too, which the loop does not test:
    # they stay as the records set them, and TiPI's and Sox's records keep them on, so a diverging model stops the
    # run with its named error before C turns NaN
    opt = kind(_params(specs, param_map), lr=bases[0], model=model, **settings)
    return opt, _schedule(opt, specs, bases)


class TiPIUpdate(_OptimizerUpdate):
    """:class:`pitorch.optim.TiPI` over the members, one ε_C per member, each member's own model, window and
    Σ, in the records' ``order`` (:data:`train.loop.ORDERS`). In ``"lpzrobots"`` order (pimax.cpp's) it is fed
    s_{t+1}, on which the controller has just emitted a_{t+1}, before the model learns (s_t, a_t, s_{t+1}): ξ_{t+1}
    and A are the model's before it learns the transition ξ_{t+1} measures. In the other orders it is fed s_t,
    the sensors the step's action acted on."""

    def __init__(self, specs, controller, model, world, param_map):
        super().__init__(*_model_rule(TiPI, specs, model, param_map))
        self.order = _same(specs, lambda r: r.order, "the order of the rule and the model")
        self._new_sensors = self.order == "lpzrobots"

    def step(self, s, a, s_next) -> dict:
        self._step(s_next if self._new_sensors else s)
        self.schedule.step()
        return {}


class SoxUpdate(_OptimizerUpdate):
    """:class:`pitorch.optim.Sox` over the members, one ε_C per member, each member's own model, fed the
    transition (s_t, a_t, s_{t+1}) in the records' ``order`` (:data:`train.loop.ORDERS`; ``"lpzrobots"``: sox.cpp's,
    the next action emitted first, ξ and the loop's Jacobian the model's before its update)."""

    def __init__(self, specs, controller, model, world, param_map):
        super().__init__(*_model_rule(Sox, specs, model, param_map))
        self.order = _same(specs, lambda r: r.order, "the order of the rule and the model")

    def step(self, s, a, s_next) -> dict:
        self._step(s, a, s_next)
        self.schedule.step()
        return {}


def mean_gprime(controller, s: torch.Tensor) -> torch.Tensor:
    """⟨g′(C s + h)⟩ over each member's batch, (P, m)."""
    with torch.no_grad():
        return controller.derivative(s.to(controller.C.dtype)).mean(-2)


def linearized_loop(controller, model, s: torch.Tensor) -> torch.Tensor:
    r"""R_b = Â diag(g′(z_b)) C + Ŝ at each member's states s (P, N, n), z = C s + h, g′ = 1 − tanh²:
    (P, N, n, n).

    The tanh loop's linear response at each state (the nonlinear counterpart of Eq. 10), differentiable in
    the controller's C and h."""
    C, h, A, S = controller.C, controller.h, model.A, model.S
    z = s @ C.mT + h.unsqueeze(-2)
    gp = 1 - torch.tanh(z) ** 2
    return S.unsqueeze(-3) + (A.unsqueeze(-3) * gp.unsqueeze(-2)) @ C.unsqueeze(-3)


class LinearizedPIUpdate(_OptimizerUpdate):
    r"""The generic alternative to TiPI from the linear machinery: ascent on the mean over recent states of the
    time-local PI of the loop linearized at each state, ½ ln|Σ_{τ|0}(R_b, D̂)| − ½ ln|D̂|
    (:func:`pitorch.time_local_pi`), R_b from :func:`linearized_loop`, differentiated by autograd in C and h,
    stepped with :class:`pitorch.optim.PullbackGradient` whose response is the effective motor response
    Â diag(⟨g′⟩) (its (VᵀV)⁻¹ is TiPI's 1/g′² metric when Â = 1). The sum over the members has each member's
    gradient in its own block.

    The stationary PI (Eq. 18) would not do: it does not exist where the linearization is unstable, which is
    exactly where a bounded tanh loop oscillates. For the same reason there is no stability guard: the
    time-local PI exists for every R; the steps are clipped elementwise like TiPI's instead (±``clip_C`` for C,
    ±``clip_h`` for h), so that the comparison with TiPI is one of directions.
    """

    def __init__(self, specs, controller, model, world, param_map):
        r0 = specs[0]
        _same(specs, lambda r: (r.tau, r.window, r.clip_C, r.clip_h, r.regularization),
              "tau, window, clips or regularization")
        bases = _bases(specs)
        opt = PullbackGradient(_params(specs, param_map), lr=bases[0],
                               response=lambda: model.A * mean_gprime(controller, world.state).unsqueeze(-2),
                               regularization=r0.regularization)
        super().__init__(opt, _schedule(opt, specs, bases))
        self.controller, self.model = controller, model
        self.tau, self.window, self.clip_C, self.clip_h = r0.tau, r0.window, r0.clip_C, r0.clip_h
        self.recent: list[torch.Tensor] = []

    def step(self, s, a, s_next) -> dict:
        self.recent = (self.recent + [s.detach()])[-self.window:]
        states = torch.cat(self.recent, -2)
        C, h = self.controller.C, self.controller.h
        before = C.detach().clone(), h.detach().clone()
        self.optimizer.zero_grad()
        R = linearized_loop(self.controller, self.model, states)
        (-pitorch.time_local_pi(R, self.model.D.unsqueeze(-3), self.tau).mean(-1).sum()).backward()
        self._step()
        with torch.no_grad():
            C.copy_(before[0] + (C - before[0]).clamp(-self.clip_C, self.clip_C))
            h.copy_(before[1] + (h - before[1]).clamp(-self.clip_h, self.clip_h))
        self.schedule.step()
        return {}

    def state_dict(self) -> dict:
        return super().state_dict() | {"recent": [x.cpu() for x in self.recent]}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.recent = [x.to(self.model.D.device) for x in state["recent"]]


class DEPUpdate(_OptimizerUpdate):
    """:class:`pitorch.optim.DEP` over the members, each member's C from its own window."""

    def __init__(self, specs, controller, model, world, param_map):
        def rest(r):
            return {k: v for k, v in r.settings.items() if k != "inverse_model"}

        settings = _same(specs, rest, "DEP's settings")
        M = specs[0].settings.get("inverse_model")
        for r in specs[1:]:
            other = r.settings.get("inverse_model")
            if (other is None) != (M is None) or (M is not None and not torch.equal(other, M)):
                raise ValueError("the members' DEP rules differ in their inverse model: they cannot be stacked")
        super().__init__(DEP(_params(specs, param_map), inverse_model=M, **settings), None)

    def step(self, s, a, s_next) -> dict:
        self._step(s_next, a)
        return {}


class NoUpdate:
    """No learning: the baselines (the initial controller, a fixed random controller)."""

    def __init__(self, specs=None, controller=None, model=None, world=None, param_map=None):
        pass

    def step(self, s, a, s_next) -> dict:
        return {}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
