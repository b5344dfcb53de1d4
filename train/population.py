"""Populations: P independent learners (seeds, grid points) run as one batched program.

A population is built from the P single runs it stands for: each member's :class:`train.loop.Setup` is built
exactly as ``python -m train`` builds that run (its own config, its own seeded generator), and the P set-ups
are then *stacked*: every parameter and buffer of the world, the controller and the forward model gets a
leading member dimension P, the member generators become a list (member k draws its noise from its own
generator, in the order and the shapes of its single run), and the rule becomes its batched counterpart
(:class:`MemberGradientRule`, :class:`MemberHebbianRule`, :class:`MemberTiPIRule`,
:class:`MemberLinearizedPIRule`), whose optimizers take one learning rate (and damping) per member and whose
guard accepts, shrinks or rejects each member's step on its own (:class:`MemberStepGuard`). The loop then
runs all members with one set of tensor operations per step: that is the whole speed-up. Member k's numbers
equal those of the single run with its seed and config to rounding (``tests/test_population.py``).

Members can be stacked only where they share their structure (sizes, the estimator, the schedule, the
logging cadence...). :func:`groups` splits a member list into such batches by the config fields that are
not per-member values (a config class lists those in ``MEMBER_FIELDS``); each batch runs as one program.
"""

from __future__ import annotations

import copy
import itertools
import math
from dataclasses import dataclass

import torch

import pitorch
from pitorch.checks import per_member
from pitorch.info import pi_objective_grad_members
from pitorch.optim import DEP, HebbianPI, MetricGradient, PullbackGradient, TiPI

from .config import ConfigError, apply_overrides, to_dict
from .diagnostics import dominant_frequencies, member_diagnostics
from .loop import Loop, Setup
from .rules import DEPRule, FixedRule, GradientRule, HebbianRule, LinearizedPIRule, TiPIRule, _OptimizerRule

__all__ = ["Member", "parse_seeds", "parse_grid", "make_members", "groups", "stack_setups", "PopulationLoop",
           "MemberStepGuard", "MemberLoggers"]

BASE_MEMBER_FIELDS = ("seed",)
"""Config fields that may differ between the members of one batched population in every experiment."""


# ---- the member list ---------------------------------------------------------------------------------------

@dataclass
class Member:
    """One learner of a population: its name (its directory), the config values that set it apart (grid
    values and seed) and its full config."""

    name: str
    overrides: dict
    cfg: object


def parse_seeds(text: str) -> list[int]:
    """``"1:16"`` (1 to 16, both included), ``"1,4,9"``, or a mix such as ``"1:3,10"``."""
    seeds: list[int] = []
    try:
        for part in str(text).split(","):
            part = part.strip()
            if not part:
                continue
            if ":" in part:
                lo, hi = (int(x) for x in part.split(":"))
                if hi < lo:
                    raise ValueError
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise ConfigError(f"--seeds must look like 1:16 (both ends included) or 1,4,9, got {text!r}") from None
    if not seeds or any(x < 0 for x in seeds) or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds must name distinct seeds >= 0, got {text!r}")
    return seeds


def parse_grid(items: list[str]) -> dict[str, list[str]]:
    """``["lr=0.5,1,2", "damping=0.05,0.1"]`` → ``{"lr": ["0.5", "1", "2"], "damping": ["0.05", "0.1"]}``."""
    grid: dict[str, list[str]] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--grid expects key=v1,v2,..., got {item!r}")
        key, values = item.split("=", 1)
        key = key.strip()
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not vals:
            raise ConfigError(f"--grid {key} names no values: {item!r}")
        if key in grid:
            raise ConfigError(f"--grid {key} is given twice")
        if key == "seed":
            raise ConfigError("seeds are not a grid axis: use --seeds 1:16")
        grid[key] = vals
    return grid


def _label(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def make_members(cfg, *, population: int | None = None, seeds: list[int] | None = None,
                 grid: dict[str, list[str]] | None = None) -> list[Member]:
    """The members of ``--population P`` (seeds cfg.seed … cfg.seed + P − 1), ``--seeds`` and ``--grid``:
    one member per grid point and seed, each with its config validated (a bad grid value is a ConfigError
    naming the key and the value)."""
    if population is not None and (isinstance(population, bool) or not isinstance(population, int)
                                   or population < 1):
        raise ConfigError(f"--population must be an integer >= 1, got {population!r}")
    if seeds is None:
        seeds = list(range(cfg.seed, cfg.seed + (population or 1)))
    elif population is not None and population != len(seeds):
        raise ConfigError(f"--population {population} does not match the {len(seeds)} seeds of --seeds; give one "
                          f"of them")
    grid = grid or {}
    keys = list(grid)
    members = []
    for values in itertools.product(*(grid[k] for k in keys)):
        point = apply_overrides(cfg, dict(zip(keys, values, strict=True)))
        for seed in seeds:
            mcfg = apply_overrides(point, {"seed": seed})
            overrides = {k: getattr(mcfg, k) for k in keys} | {"seed": seed}
            name = ",".join(f"{k}={_label(v)}" for k, v in overrides.items())
            members.append(Member(name, overrides, mcfg))
    return members


def member_fields(cfg) -> set[str]:
    return set(BASE_MEMBER_FIELDS) | set(getattr(type(cfg), "MEMBER_FIELDS", ()))


def groups(members: list[Member]) -> list[list[int]]:
    """Indices of the members that can be stacked into one batched program: those whose configs agree in
    every field that is not a per-member value (``MEMBER_FIELDS``), in the order of their first member."""
    out: dict[tuple, list[int]] = {}
    for k, m in enumerate(members):
        free = member_fields(m.cfg)
        key = tuple(sorted((f, repr(v)) for f, v in to_dict(m.cfg).items() if f not in free))
        out.setdefault(key, []).append(k)
    return list(out.values())


# ---- stacking modules ------------------------------------------------------------------------------------------

_PLAIN = (int, float, str, bool, type(None), tuple, torch.dtype)


def _plain_attributes(module) -> dict:
    return {k: v for k, v in vars(module).items() if isinstance(v, _PLAIN) and not k.startswith("_")
            and k != "training"}


def stack_modules(modules: list[torch.nn.Module]) -> torch.nn.Module:
    """One module of the members' class whose parameters and buffers are the members' stacked along a new
    leading dimension P; ``generator`` becomes the list of the members' generators and ``members`` = P.

    Raises ValueError where the members differ in a non-tensor attribute (a structural difference that
    :func:`groups` should have kept apart)."""
    first = modules[0]
    free = set(getattr(type(first), "member_attributes", ()))
    plain = {k: v for k, v in _plain_attributes(first).items() if k not in free}
    for k, mod in enumerate(modules[1:], 1):
        if type(mod) is not type(first):
            raise ValueError(f"member {k} has a {type(mod).__name__}, member 0 a {type(first).__name__}")
        other = {a: v for a, v in _plain_attributes(mod).items() if a not in free}
        diff = sorted(a for a in set(plain) | set(other) if plain.get(a) != other.get(a))
        if diff:
            raise ValueError(f"members 0 and {k} of a population differ in {', '.join(diff)} of their "
                             f"{type(first).__name__}: such members cannot be stacked into one batched program")
    out = copy.copy(first)
    out.__dict__ = dict(first.__dict__)
    out._parameters, out._buffers, out._modules = {}, {}, {}
    out._non_persistent_buffers_set = set(first._non_persistent_buffers_set)
    for name, p in first._parameters.items():
        if p is None:
            out._parameters[name] = None
            continue
        stacked = torch.stack([mod._parameters[name].detach() for mod in modules])
        out._parameters[name] = torch.nn.Parameter(stacked, requires_grad=p.requires_grad)
    for name, b in first._buffers.items():
        out._buffers[name] = None if b is None else torch.stack([mod._buffers[name] for mod in modules])
    for name in free:
        setattr(out, name, tuple(getattr(mod, name) for mod in modules))
    if "generator" in first.__dict__:
        out.generator = [mod.generator for mod in modules]
    out.members = len(modules)
    return out


class BodyStack:
    """The members' own bodies (:class:`models.GymWorld`, each with its environments, seed and noise generator)
    behind one world interface with a leading member dimension: ``step(a)`` with a (P, B, m) steps member k's
    bodies with a[k] and returns the stacked sensors (P, B, n). The physics is per body anyway (a vector env
    steps its bodies one by one too); what the population batches is the controller, the model and the rule.
    A member's measures of behaviour (speed, paths, the clip) are its own world's."""

    def __init__(self, worlds):
        self.worlds = list(worlds)
        first = self.worlds[0]
        self.members = len(self.worlds)
        self.batch, self.n_sensors, self.n_motors = first.batch, first.n_sensors, first.n_motors
        self.dt = getattr(first, "dt", None)

    @property
    def state(self) -> torch.Tensor:
        return torch.stack([w.state for w in self.worlds])

    @state.setter
    def state(self, value: torch.Tensor) -> None:
        for w, v in zip(self.worlds, value, strict=True):
            w.state = v

    @property
    def done(self):
        import numpy as np

        done = np.stack([w.done for w in self.worlds])
        if done.any():
            k = int(np.argwhere(done)[0, 0])
            raise RuntimeError(f"member {k}'s body ended its episode (terminated or truncated): a population cannot "
                               f"leave one member's transition out of its batched model update; run it alone")
        return None

    def reset(self) -> torch.Tensor:
        return torch.stack([w.reset() for w in self.worlds])

    def step(self, a: torch.Tensor) -> torch.Tensor:
        return torch.stack([w.step(ak) for w, ak in zip(self.worlds, a, strict=True)])

    def state_dict(self) -> dict:
        return {"members": [w.state_dict() for w in self.worlds]}

    def load_state_dict(self, state: dict) -> None:
        for w, st in zip(self.worlds, state["members"], strict=True):
            w.load_state_dict(st)

    def close(self) -> None:
        for w in self.worlds:
            w.close()


def stack_worlds(worlds):
    """Tensor worlds (:class:`models.LinearWorld`) stacked as modules; bodies kept as a :class:`BodyStack`."""
    if all(isinstance(w, torch.nn.Module) and not hasattr(w, "envs") for w in worlds):
        return stack_modules(worlds)
    return BodyStack(worlds)


def _stack_tensor(values) -> torch.Tensor:
    return torch.tensor([float(v) for v in values], dtype=torch.float64)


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
        P = self._R_before.shape[0]
        zeros = torch.zeros(P, dtype=torch.int64)
        active = torch.ones(P, dtype=torch.bool) if self.active is None else self.active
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
        super().__init__(opt, _MemberSchedule(opt, rules[0].scheduler, _bases(rules)))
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
        dK, ok = pi_objective_grad_members(torch.nan_to_num(R), D, self.damping)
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
            for p in self.guard.params:
                if p.grad is not None:
                    ok &= all_finite_rows(p.grad.reshape(P, -1).unsqueeze(-1))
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
        super().__init__(opt, _MemberSchedule(opt, rules[0].scheduler, _bases(rules)))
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
        super().__init__(opt, _MemberSchedule(opt, rules[0].scheduler, _bases(rules)))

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
        super().__init__(opt, _MemberSchedule(opt, r0.scheduler, _bases(rules)))
        self.inner = LinearizedPIRule.__new__(LinearizedPIRule)
        self.inner.optimizer, self.inner.scheduler = opt, None
        self.inner.controller, self.inner.model = controller, model
        inner = self.inner
        inner.tau, inner.window, inner.clip_C, inner.clip_h = r0.tau, r0.window, r0.clip_C, r0.clip_h
        self.inner.recent = []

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


def stack_setups(setups: list[Setup]) -> Setup:
    """One :class:`Setup` whose world, controller, model and rule run the P members' set-ups at once."""
    world = stack_worlds([su.world for su in setups])
    controller = stack_modules([su.controller for su in setups])
    model = stack_modules([su.model for su in setups])
    param_map = {}
    for su in setups[:1]:
        for name, p in su.controller.named_parameters():
            param_map[id(p)] = getattr(controller, name)
    rules = [su.rule for su in setups]
    kind = _same(rules, type, "the rule")
    if kind is FixedRule:
        rule = FixedRule()
    elif kind is GradientRule:
        rule = MemberGradientRule(rules, controller, model, param_map)
    elif kind is HebbianRule:
        rule = MemberHebbianRule(rules, controller, model, param_map)
    elif kind is TiPIRule:
        rule = MemberTiPIRule(rules, controller, model, param_map)
    elif kind is LinearizedPIRule:
        rule = MemberLinearizedPIRule(rules, controller, model, world, param_map)
    elif kind is DEPRule:
        rule = MemberDEPRule(rules, controller, param_map)
    else:
        raise ConfigError(f"populations do not support the {kind.__name__} yet")
    return Setup(world, controller, model, rule, setups[0].generator,
                 extra_scalars=None, figures=None, info={"members": setups})


# ---- the loop ------------------------------------------------------------------------------------------------

class MemberLoggers:
    """One :class:`train.tensorboard.RunLogger` per member, flushed and closed together."""

    def __init__(self, loggers):
        self.loggers = list(loggers)

    def flush(self) -> None:
        for lg in self.loggers:
            lg.flush()

    def close(self) -> None:
        for lg in self.loggers:
            lg.close()


class PopulationLoop(Loop):
    """:class:`train.loop.Loop` over a stacked :class:`Setup`: the same steps, with every per-run quantity
    (the online PI estimate, the prediction error, the guard counters, the rings behind the spectrum and the
    phase portrait, the trajectory) kept per member, and each member's scalars logged to its own logger."""

    def __init__(self, setup: Setup, run_dir, cfg, member_cfgs, *, progress: bool = True, on_log=None):
        super().__init__(setup, run_dir, cfg, progress=progress)
        self.on_log = on_log   # on_log(step, rows): each logging step's scalars of the members (a study reports them)
        P = self.members = setup.controller.members
        n = setup.model.n_sensors
        dtype, device = setup.model.D.dtype, setup.model.D.device
        from pitorch.estimators import OnlineGaussianPI

        from .diagnostics import PHASE_STEPS, SPECTRUM_STEPS, Ring

        self.member_cfgs = member_cfgs
        self.pi_estimate = OnlineGaussianPI(n, tau=1, decay=cfg.pi_decay, dtype=dtype, device=device, members=P)
        self._phase = Ring(PHASE_STEPS, (P, n), dtype, device)
        self._recent = Ring(SPECTRUM_STEPS, (P, min(setup.world.batch, 8), n), dtype, device)
        self.err_sum = torch.zeros(P, dtype=dtype, device=device)
        self.trajectories: list[list[dict]] = [[] for _ in range(P)]
        self.member_extras = [su.extra_scalars for su in setup.info["members"]]

    def _account(self, xi: torch.Tensor) -> None:
        self.err_sum += (xi * xi).sum(-1).mean(-1)
        self.err_count += 1

    def _push(self, s: torch.Tensor) -> None:
        self._phase.push(s[:, 0].detach())
        self._recent.push(s[:, :self._recent.buf.shape[2]].detach())

    def state_dict(self) -> dict:
        out = super().state_dict()
        out["generator"] = [su.generator.get_state() for su in self.setup.info["members"]]
        out["trajectories"] = [list(t) for t in self.trajectories]
        out["guards"] = {k: (v.cpu() if isinstance(v, torch.Tensor) else v) for k, v in self.guards.items()}
        return out

    def load_state_dict(self, state: dict) -> None:
        gens = state["generator"]
        state = dict(state, generator=self.setup.generator.get_state())
        super().load_state_dict(state)
        for g, st in zip((su.generator for su in self.setup.info["members"]), gens, strict=True):
            g.set_state(st)
        self.trajectories = [list(t) for t in state["trajectories"]]
        self.trajectory = self.trajectories[0]

    def _log(self, logger: MemberLoggers) -> None:
        su = self.setup
        values = member_diagnostics(su.world, su.controller, su.model, su.world.state)
        values["info/pi_estimate"] = self.pi_estimate.value()
        if self.err_count:
            values["model/prediction_error"] = self.err_sum / self.err_count
        self.err_sum.zero_()
        self.err_count = 0
        optimizer = getattr(su.rule, "optimizer", None)
        if optimizer is not None and "lr" in optimizer.param_groups[0]:
            lr = optimizer.param_groups[0]["lr"]
            values["controller/lr"] = lr if isinstance(lr, torch.Tensor) else torch.full((self.members,), float(lr))
        if isinstance(su.world, BodyStack) and hasattr(su.world.worlds[0], "distance"):
            values["world/distance"] = torch.tensor([float(w.distance.mean()) for w in su.world.worlds])
        freq = dominant_frequencies(self._recent.buf[:self._recent.count], self._recent.count)
        if freq is not None:
            values["sensors/dominant_frequency"] = freq
        host = {k: v.detach().cpu().to(torch.float64).tolist() for k, v in values.items()}
        guards = {tag: (v.tolist() if isinstance(v, torch.Tensor) else [v] * self.members)
                  for tag, v in self.guards.items()}
        C = su.controller.C.detach().cpu() if self.global_step % self.cfg.histogram_every == 0 else None
        for k in range(self.members):
            row = {tag: float(v[k]) for tag, v in host.items()}
            row = {tag: v for tag, v in row.items() if not math.isnan(v)}   # e.g. a PI that does not exist
            for tag, v in guards.items():   # a counter appears once it counts, as in a single run
                if v[k] > 0:
                    row[tag] = float(v[k])
            extra = self.member_extras[k]
            if extra is not None:
                row.update({t: float(v) for t, v in extra(self.member_view(k)).items()})
            bad = [tag for tag, v in row.items() if not math.isfinite(v)]
            if bad:
                tag = "guard/nonfinite_scalars"
                counts = self.guards.setdefault(tag, torch.zeros(self.members, dtype=torch.int64))
                counts[k] += len(bad)
                row = {t: v for t, v in row.items() if t not in bad}
                row[tag] = float(counts[k])
            logger.loggers[k].scalars(self.global_step, row)
            self.trajectories[k].append({"step": self.global_step, **row})
            if C is not None:
                logger.loggers[k].histogram("controller/C", C[k], self.global_step)
        self.trajectory = self.trajectories[0]
        if self.on_log is not None:
            self.on_log(self.global_step, [t[-1] for t in self.trajectories])

    def member_view(self, k: int) -> MemberView:
        """Member k as its single run's loop, for the member's own ``extra_scalars`` and ``figures`` (written
        for one run): its single-run modules get member k's current state first (:func:`member_slice`)."""
        su, single = self.setup, self.setup.info["members"][k]
        for stacked, one in ((su.world, single.world), (su.controller, single.controller), (su.model, single.model)):
            if not isinstance(stacked, BodyStack):   # a member's bodies are its own world already
                member_slice(stacked, one, k)
        return MemberView(self, k)


class MemberView:
    """What a member's ``extra_scalars(loop)`` and ``figures(loop)`` read of the population loop, as a single
    run's loop: its set-up, its phase portrait, its spectrum window, its trajectory and the step."""

    def __init__(self, loop: PopulationLoop, k: int):
        self.setup = loop.setup.info["members"][k]
        self.cfg = loop.member_cfgs[k]
        self.global_step = loop.global_step
        self.phase = loop.phase[:, k]
        self.recent = loop.recent[:, k]
        self.trajectory = loop.trajectories[k]


def member_slice(stacked: torch.nn.Module, single: torch.nn.Module, k: int) -> None:
    """Copy member k's parameters and buffers of a stacked module into ``single`` (its own single-run module),
    so that the member's ``extra_scalars`` and ``figures``, written for one run, see member k's state."""
    with torch.no_grad():
        for name, p in single.named_parameters(recurse=False):
            p.copy_(getattr(stacked, name)[k])
        for name, b in single.named_buffers(recurse=False):
            sb = getattr(stacked, name)
            if b is not None and sb is not None:
                if b.shape != sb[k].shape:
                    setattr(single, name, sb[k].clone())
                else:
                    b.copy_(sb[k])
