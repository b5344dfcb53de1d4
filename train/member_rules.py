"""The rules of a population's stacked members (:mod:`train.population`): the batched counterparts of
:mod:`train.rules`, built from the members' own rules, with one learning rate (and damping) per member, and the
guard that accepts, shrinks or rejects each member's step on its own."""

from __future__ import annotations

import torch

import pitorch
from pitorch.checks import per_member
from pitorch.info import pi_objective_grad_members
from pitorch.lyapunov import KRONECKER_MAX_N
from pitorch.optim import DEP, HebbianPI, MetricGradient, PullbackGradient, TiPI

from .rules import GradientRule, HebbianRule, LinearizedPIRule, TiPIRule, _OptimizerRule

__all__ = ["MemberStepGuard", "MemberGradientRule", "MemberHebbianRule", "MemberTiPIRule", "MemberLinearizedPIRule",
           "MemberDEPRule", "all_finite_rows"]


def _stack_tensor(values) -> torch.Tensor:
    return torch.tensor([float(v) for v in values], dtype=torch.float64, device="cpu")


# ---- the guard, member by member -----------------------------------------------------------------------------

class MemberStepGuard:
    """:class:`train.guard.StepGuard` for stacked members: each member's step is accepted, halved (up to
    ``retries`` times) or undone on its own, by the same limits (the spectral radius of its model loop below
    ``max_radius``, ‖ΔR̂‖_F ≤ ``max_delta``). ``active`` (P,) marks the members whose step is taken (a member
    whose model loop is unstable skips its step, as its single run does). After each step ``outcome`` holds
    per-member counts (P,) of ``guard/shrunk`` and ``guard/rejected``."""

    def __init__(self, optimizer, closed_loop, *, max_radius: float, max_delta: float, retries: int):
        from .guard import _check_proportional

        _check_proportional(optimizer)
        self.optimizer, self.closed_loop = optimizer, closed_loop
        self.max_radius, self.max_delta, self.retries = max_radius, max_delta, retries
        self.params = [p for g in optimizer.param_groups for p in g["params"]]
        self.active: torch.Tensor | None = None
        self.outcome: dict[str, torch.Tensor] = {}
        self._handles = (optimizer.register_step_pre_hook(self._snapshot),
                         optimizer.register_step_post_hook(self._check))

    @torch.no_grad()
    def _acceptable(self) -> torch.Tensor:
        R = self.closed_loop()
        return (pitorch.spectral_radius(R) < self.max_radius) & \
            (torch.linalg.matrix_norm(R - self._R_before) <= self.max_delta)

    @torch.no_grad()
    def _snapshot(self, optimizer, args, kwargs) -> None:
        self._R_before = self.closed_loop().detach().clone()
        self._before = [p.detach().clone() for p in self.params]

    @torch.no_grad()
    def _check(self, optimizer, args, kwargs) -> None:
        P, device = self._R_before.shape[0], self._R_before.device
        zeros = torch.zeros(P, dtype=torch.int64, device=device)
        active = torch.ones(P, dtype=torch.bool, device=device) if self.active is None else self.active
        pending = active & ~self._acceptable()
        shrunk = zeros.clone()
        if bool(pending.any()):
            delta = [p.detach() - b for p, b in zip(self.params, self._before, strict=True)]
            for _ in range(self.retries):
                for i, (p, b) in enumerate(zip(self.params, self._before, strict=True)):
                    mask = per_member(pending, p).to(torch.bool)
                    delta[i] = torch.where(mask, 0.5 * delta[i], delta[i])
                    p.copy_(torch.where(mask, b + delta[i], p))
                ok = pending & self._acceptable()
                shrunk |= ok.to(torch.int64)
                pending &= ~ok
                if not bool(pending.any()):
                    break
            for p, b in zip(self.params, self._before, strict=True):
                p.copy_(torch.where(per_member(pending, p).to(torch.bool), b, p))
        self.outcome = {"guard/shrunk": shrunk, "guard/rejected": pending.to(torch.int64)}


# ---- the rules, member by member -----------------------------------------------------------------------------

class _MemberSchedule:
    """The members' learning-rate schedule: group g's rate is base_g (P,) · factor(updates), the single runs'
    ``LambdaLR`` (base rate times the same factor, in the same floating-point order)."""

    def __init__(self, optimizer, scheduler, bases: list[torch.Tensor]):
        self.optimizer, self.bases = optimizer, bases
        self.factor = None if scheduler is None else scheduler.lr_lambdas[0]
        self.updates = 0
        self._apply()

    def _apply(self) -> None:
        for group, base in zip(self.optimizer.param_groups, self.bases, strict=True):
            group["lr"] = base if self.factor is None else base * self.factor(self.updates)

    def step(self) -> None:
        if self.factor is not None:
            self.updates += 1
            self._apply()

    def state_dict(self) -> dict:
        return {"updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.updates = int(state["updates"])
        self._apply()


class _MemberOptimizerRule:
    def __init__(self, optimizer, schedule):
        self.optimizer, self.schedule = optimizer, schedule

    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "schedule": self.schedule.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.schedule.load_state_dict(state["schedule"])


def _schedule_of(rules) -> object:
    """The members' common learning-rate schedule (their LambdaLR), checked to be the same factor for all."""
    probe = (0, 1, 2, 10, 100, 1000, 10**4, 10**5)
    _same(rules, lambda r: None if r.scheduler is None else [r.scheduler.lr_lambdas[0](k) for k in probe],
          "their learning-rate schedule")
    return rules[0].scheduler


def _bases(rules: list[_OptimizerRule]) -> list[torch.Tensor]:
    """Per param group, the members' base learning rates (before any schedule), (P,)."""
    out = []
    for g in range(len(rules[0].optimizer.param_groups)):
        out.append(_stack_tensor(r.optimizer.param_groups[g].get("initial_lr", r.optimizer.param_groups[g]["lr"])
                                 for r in rules))
    return out


def _same(rules, get, what: str):
    values = [get(r) for r in rules]
    if any(v != values[0] for v in values[1:]):
        raise ValueError(f"the members' rules differ in {what} ({values}): such members cannot be stacked")
    return values[0]


def _stacked_groups(rules, param_map):
    """The members' param groups with their parameters replaced by the stacked ones (lr set later)."""
    groups_ = []
    for group in rules[0].optimizer.param_groups:
        groups_.append({"params": [param_map[id(p)] for p in group["params"]], "lr": 0.0})
    return groups_


class MemberGradientRule(_MemberOptimizerRule):
    """:class:`train.rules.GradientRule` for stacked members: K = I − λ_k tr Σ of each member's model loop,
    its exact gradient (:func:`pitorch.pi_objective_grad` with one damping per member), stepped by SGD
    (:class:`pitorch.optim.MetricGradient`, Euclidean) or the pull-back rule with one rate per member, under
    :class:`MemberStepGuard`. A member whose model loop is unstable skips its step
    (``guard/unstable_model``), as its single run does."""

    def __init__(self, rules: list[GradientRule], controller, model, param_map):
        if _same(rules, lambda r: r.tau, "tau") != 1:
            raise ValueError("a population's gradient rule supports tau = 1 (the exact adjoint gradient) only")
        kind = _same(rules, lambda r: type(r.optimizer), "the optimizer")
        params = _stacked_groups(rules, param_map)
        if kind is torch.optim.SGD:
            opt = MetricGradient(params, lr=0.0, members=True, check_finite=False)
        elif kind is PullbackGradient:
            metric = rules[0].optimizer.metric
            opt = PullbackGradient(params, lr=0.0, response=lambda: model.V, regularization=metric.regularization,
                                   rcond=metric.rcond, members=True, check_finite=False)
        else:
            raise ValueError(f"a population's gradient rule supports SGD and PullbackGradient, got {kind.__name__}")
        super().__init__(opt, _MemberSchedule(opt, _schedule_of(rules), _bases(rules)))
        self.controller, self.model = controller, model
        self.damping = _stack_tensor(r.damping for r in rules).to(model.D)
        g0 = rules[0].guard
        self.guard = MemberStepGuard(opt, lambda: model.closed_loop(controller.C), max_radius=g0.max_radius,
                                     max_delta=g0.max_delta, retries=g0.retries)

    def _gradient(self) -> torch.Tensor:
        """Set each member's gradient of −K; returns the mask (P,) of members that can step."""
        self.optimizer.zero_grad()
        C = self.controller.C
        R = self.model.closed_loop(C.detach())
        D = self.model.D
        P = R.shape[0]
        finite = all_finite_rows(R)
        if R.shape[-1] <= KRONECKER_MAX_N:   # the single run's fast path, for all members at once
            dK, ok = pi_objective_grad_members(torch.nan_to_num(R), D, self.damping)
        else:   # the single run's general path (Lyapunov solves), member by member below
            dK, ok = torch.zeros_like(R), torch.zeros_like(finite)
        ok &= finite
        if not bool(ok.all()):   # as a single run: the general path computes the gradient or says it does not exist
            for k in (finite & ~ok).nonzero().flatten().tolist():
                try:
                    dK[k] = pitorch.pi_objective_grad(R[k], D[k], float(self.damping[k]), check=False,
                                                      value=False)[1]
                    ok[k] = True
                except (pitorch.UnstableDynamicsError, ValueError):
                    pass
        dK = torch.where(per_member(ok, dK).to(torch.bool), dK, torch.zeros_like(dK))
        grad_C = -(self.model.V.mT @ dK)
        ok &= all_finite_rows(grad_C)
        grad_C = torch.where(per_member(ok, grad_C).to(torch.bool), grad_C, torch.zeros_like(grad_C))
        if C.is_leaf and C.requires_grad:
            C.grad = grad_C
        else:
            C.backward(grad_C)
            grads = [p for p in self.guard.params if p.grad is not None]
            for p in grads:   # a member steps only if all its gradients are finite (as a single run)
                ok &= all_finite_rows(p.grad.reshape(P, -1).unsqueeze(-1))
            for p in grads:
                p.grad = torch.where(per_member(ok, p.grad).to(torch.bool), p.grad, torch.zeros_like(p.grad))
        return ok

    def step(self, s, a, s_next) -> dict[str, torch.Tensor]:
        ok = self._gradient()
        self.guard.active = ok
        self.optimizer.step()
        self.schedule.step()
        out = dict(self.guard.outcome)
        out["guard/unstable_model"] = (~ok).to(torch.int64)
        return out


def all_finite_rows(x: torch.Tensor) -> torch.Tensor:
    """(P,): whether member k's block x[k] is finite."""
    return torch.isfinite(x).flatten(1).all(1)


class MemberHebbianRule(_MemberOptimizerRule):
    """:class:`train.rules.HebbianRule` for stacked members: :class:`pitorch.optim.HebbianPI` with one rate
    and one damping per member, each member's own V̂, T̂ and sensor batch, under :class:`MemberStepGuard`."""

    def __init__(self, rules: list[HebbianRule], controller, model, param_map):
        g0 = rules[0].optimizer.param_groups[0]
        _same(rules, lambda r: (r.optimizer.param_groups[0]["backprojection"], r.optimizer.param_groups[0]["maximize"],
                                r.optimizer.world is not None), "backprojection, maximize or the world model")
        damping = _stack_tensor(r.optimizer.param_groups[0]["damping"] for r in rules).to(model.D)
        opt = HebbianPI(_stacked_groups(rules, param_map), lr=0.0, response=lambda: model.V,
                        world=(lambda: model.T) if rules[0].optimizer.world is not None else None,
                        backprojection=g0["backprojection"], damping=damping, maximize=g0["maximize"],
                        check_finite=False, members=True)
        super().__init__(opt, _MemberSchedule(opt, _schedule_of(rules), _bases(rules)))
        guard = rules[0].guard
        self.guard = MemberStepGuard(opt, lambda: model.closed_loop(controller.C), max_radius=guard.max_radius,
                                     max_delta=guard.max_delta, retries=guard.retries)

    def step(self, s, a, s_next) -> dict[str, torch.Tensor]:
        self.optimizer.step(s_next)
        self.schedule.step()
        return dict(self.guard.outcome)


class MemberTiPIRule(_MemberOptimizerRule):
    """:class:`train.rules.TiPIRule` for stacked members: :class:`pitorch.optim.TiPI` with ``members=True``,
    one ε_C per member, each member's own model, window and Σ."""

    def __init__(self, rules: list[TiPIRule], controller, model, param_map):
        keys = ("tau", "sense", "damping", "native", "metric", "cov_rate", "bias_factor", "clip_C", "clip_h",
                "clip_damp", "clip_delta")
        g0 = _same(rules, lambda r: {k: r.optimizer.param_groups[0][k] for k in keys}, "TiPI's settings")
        opt = TiPI([param_map[id(p)] for p in rules[0].optimizer.param_groups[0]["params"]], lr=0.0, model=model,
                   check_finite=rules[0].optimizer.check_finite, members=True, **g0)
        super().__init__(opt, _MemberSchedule(opt, _schedule_of(rules), _bases(rules)))

    def step(self, s, a, s_next) -> dict:
        self.optimizer.step(s)
        self.schedule.step()
        return {}


class MemberLinearizedPIRule(_MemberOptimizerRule):
    """:class:`train.rules.LinearizedPIRule` for stacked members: each member's time-local PI of its own
    linearized loop (the sum over members has each member's gradient in its own block), the pull-back step with
    its own response Â diag(⟨g′⟩) and rate, clipped elementwise as for one learner."""

    def __init__(self, rules: list[LinearizedPIRule], controller, model, world, param_map):
        r0 = rules[0]
        _same(rules, lambda r: (r.tau, r.window, r.clip_C, r.clip_h, r.optimizer.metric.regularization),
              "tau, window, clips or regularization")
        from .experiments.tanh import _mean_gprime

        opt = PullbackGradient(_stacked_groups(rules, param_map), lr=0.0,
                               response=lambda: model.A * _mean_gprime(controller, world.state).unsqueeze(-2),
                               regularization=r0.optimizer.metric.regularization, members=True)
        super().__init__(opt, _MemberSchedule(opt, _schedule_of(rules), _bases(rules)))
        # the single run's rule on the stacked modules steps the members (its schedule is this rule's)
        self.inner = LinearizedPIRule(opt, controller, model, tau=r0.tau, window=r0.window, clip_C=r0.clip_C,
                                      clip_h=r0.clip_h)

    def step(self, s, a, s_next) -> dict:
        self.inner.step(s, a, s_next)
        self.schedule.step()
        return {}

    def state_dict(self) -> dict:
        return super().state_dict() | {"recent": [x.cpu() for x in self.inner.recent]}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.inner.recent = [x.to(self.inner.model.D.device) for x in state["recent"]]


class MemberDEPRule(_MemberOptimizerRule):
    """:class:`train.rules.DEPRule` for stacked members: :class:`pitorch.optim.DEP` with ``members=True``, each
    member's C from its own window."""

    def __init__(self, rules, controller, param_map):
        keys = ("kappa", "tau", "time_dist", "bias_rate", "regularization")
        g0 = _same(rules, lambda r: {k: r.optimizer.param_groups[0][k] for k in keys}, "DEP's settings")
        for r in rules[1:]:
            if not torch.equal(r.optimizer.inverse_model, rules[0].optimizer.inverse_model):
                raise ValueError("the members' DEP rules differ in their inverse model: they cannot be stacked")
        opt = DEP([param_map[id(p)] for p in rules[0].optimizer.param_groups[0]["params"]],
                  inverse_model=rules[0].optimizer.inverse_model, check_finite=rules[0].optimizer.check_finite,
                  members=True, **g0)
        self.optimizer = opt

    def step(self, s, a, s_next) -> dict:
        self.optimizer.step(s_next, a)
        return {}

    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
