"""What an experiment's builder says a member learns with: one record per kind of rule, holding the member's
parameters, its learning rate and the rule's hyperparameters and options. A record builds nothing.

Three things are called a rule here, and they are kept apart by name:

* the **formulas** (:mod:`pitorch.rules`, :mod:`pitorch.optim`): what a step computes;
* the **records** of this module: which formulas a member learns with, with which settings;
* the **updates** (:mod:`train.updates`): the one batched optimizer that steps all P members of a population.

:func:`train.stacking.stack_setups` reads the P members' records and builds the update once, over the stacked
parameters, with one learning rate per member (a single run is a population of one): the optimizer is made
there and nowhere else. The records check their options when they are made, so that a bad value is named where
the builder wrote it; the optimizer checks the values of its settings when the update builds it.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from pitorch.checks import check_lr
from pitorch.train.guard import check_limits

__all__ = ["GradientRule", "HebbianRule", "TiPIRule", "DEPRule", "SoxRule", "LinearizedPIRule", "FixedRule",
           "RuleRecord"]


def _check_params(params, what: str) -> list:
    params = list(params)
    if not params or not all(isinstance(p, torch.Tensor) for p in params):
        raise ValueError(f"{what}: params must be a non-empty list of the member's tensors, got {params!r}")
    return params


def _check_groups(groups) -> list[dict]:
    """Parameter groups as torch.optim takes them, each ``{"params": [...], "lr": rate}``."""
    if isinstance(groups, dict) or not isinstance(groups, (list, tuple)) or not groups:
        raise ValueError(f"groups must be a non-empty list of {{'params': [...], 'lr': rate}}, got {groups!r}")
    out = []
    for k, g in enumerate(groups):
        if not isinstance(g, dict) or set(g) != {"params", "lr"}:
            raise ValueError(f"group {k} must be a dict with the keys 'params' and 'lr', got {g!r}")
        out.append({"params": _check_params(g["params"], f"group {k}"), "lr": check_lr(g["lr"])})
    return out


def _check_settings(kind, settings: dict, taken: tuple[str, ...]) -> dict:
    """``settings`` must be keyword arguments of the optimizer ``kind`` that the update does not set itself
    (``taken``); their values are checked by ``kind`` when the update builds it."""
    if not isinstance(settings, dict):
        raise ValueError(f"settings must be a dict of {kind.__name__}'s keyword arguments, got {settings!r}")
    known = [name for name in inspect.signature(kind.__init__).parameters if name not in ("self", *taken)]
    unknown = sorted(set(settings) - set(known))
    if unknown:
        raise ValueError(f"{', '.join(unknown)}: not a setting of {kind.__name__} (its settings: "
                         f"{', '.join(known)})")
    return dict(settings)


@dataclass
class _Guarded:
    groups: list[dict]
    max_radius: float = 0.995
    max_delta: float = 0.05
    retries: int = 6
    schedule: Callable[[int], float] | None = None

    def __post_init__(self):
        self.groups = _check_groups(self.groups)
        check_limits(self.max_radius, self.max_delta, self.retries)


@dataclass
class GradientRule(_Guarded):
    r"""Gradient ascent on K = I − damping · tr Σ (Eq. 37) of the *model's* loop R̂ = T̂ + V̂ C with D̂, under the
    step guard: plain gradient steps (the naive rule, Eq. 36, 38) or, with ``pullback``, the consistent rule of
    :class:`pitorch.optim.PullbackGradient` (Eq. 43, 44) with its ``regularization`` and ``rcond``. ``groups``
    are the member's parameter groups with their rates. ``tau`` = 1 (the stationary PI) is the only lag the loop
    runs: its exact gradient has a hand-written adjoint."""

    pullback: bool = False
    regularization: float = 0.0
    rcond: float = 1e-10
    damping: float = 0.0
    tau: int = 1

    def __post_init__(self):
        super().__post_init__()
        if self.tau != 1:
            raise ValueError(f"the loop's gradient rule supports tau = 1 (the exact adjoint gradient) only, got "
                             f"tau = {self.tau!r}")
        if not isinstance(self.pullback, bool):
            raise ValueError(f"pullback must be True or False, got {self.pullback!r}")


@dataclass
class HebbianRule(_Guarded):
    """The local rule (Eq. 52, 53): :class:`pitorch.optim.HebbianPI` fed each step's sensor batch s_{t+1},
    under the step guard, reading the model's V̂ (and T̂ with ``world``)."""

    backprojection: bool = True
    maximize: bool = True
    world: bool = False
    damping: float = 0.0


RULE_ORDERS = ("lpzrobots", "rule_first", "model_first")
"""The orders a model-reading rule can take in the loop (``train.loop.ORDERS``)."""


def _check_order(order) -> None:
    if order not in RULE_ORDERS:
        raise ValueError(f"order must be one of {', '.join(RULE_ORDERS)}, got {order!r}")


@dataclass
class TiPIRule:
    """The TiPI rule (Martius, Der, Ay 2013) driving a tanh controller: :class:`pitorch.optim.TiPI` over
    ``params`` ([C, h]) with ε_C = ``lr`` and the other keyword arguments of TiPI in ``settings``. TiPI clips its
    own steps: no guard. ``order`` (:data:`train.loop.ORDERS`): ``"lpzrobots"`` (default, ``pimax.cpp``'s)
    feeds TiPI the new sensors s_{t+1} after the controller has emitted a_{t+1} on them and before the model
    learns the transition that ended there; ``"rule_first"`` and ``"model_first"`` feed it s_t, before or after
    the model learns (s_t, a_t, s_{t+1}) (the model has then learned the transition ending at s_t already)."""

    params: list
    lr: float = 0.1
    settings: dict = field(default_factory=dict)
    schedule: Callable[[int], float] | None = None
    order: str = "lpzrobots"

    def __post_init__(self):
        from pitorch.optim import TiPI

        self.params = _check_params(self.params, "TiPIRule")
        self.lr = check_lr(self.lr)
        self.settings = _check_settings(TiPI, self.settings, ("params", "lr", "model", "impl"))
        _check_order(self.order)


@dataclass
class DEPRule:
    """Differential extrinsic plasticity (:class:`pitorch.optim.DEP`) driving a :class:`models.DEPController`:
    fed the new sensors s_{t+1} and the motor values a_t that led to them, over ``params`` ([C, h]) with DEP's
    keyword arguments in ``settings`` (κ, τ, θ, the bias rate, the inverse model M). DEP rewrites C from its
    window every step: no learning rate to schedule, no guard."""

    params: list
    settings: dict = field(default_factory=dict)

    def __post_init__(self):
        from pitorch.optim import DEP

        self.params = _check_params(self.params, "DEPRule")
        self.settings = _check_settings(DEP, self.settings, ("params", "impl"))


@dataclass
class SoxRule:
    """Homeokinesis (:class:`pitorch.optim.Sox`) driving a tanh controller over ``params`` ([C, h]) with
    ε_C = ``lr`` and Sox's other keyword arguments in ``settings``: fed the transition (s_t, a_t, s_{t+1}); Sox
    clips its own steps: no guard. ``order`` (:data:`train.loop.ORDERS`): ``"lpzrobots"`` (default,
    ``sox.cpp``'s) after the controller has emitted a_{t+1} on s_{t+1} and before the model learns the
    transition; ``"rule_first"`` before the model learns it, the next action after the update (this library's
    order before it took sox.cpp's); ``"model_first"`` after the model has learned it."""

    params: list
    lr: float = 0.1
    settings: dict = field(default_factory=dict)
    schedule: Callable[[int], float] | None = None
    order: str = "lpzrobots"

    def __post_init__(self):
        from pitorch.optim import Sox

        self.params = _check_params(self.params, "SoxRule")
        self.lr = check_lr(self.lr)
        self.settings = _check_settings(Sox, self.settings, ("params", "lr", "model"))
        _check_order(self.order)


@dataclass
class LinearizedPIRule:
    r"""Ascent on the mean over the last ``window`` states of the time-local PI of the loop linearized at each
    state (:class:`train.updates.LinearizedPIUpdate`), stepped by :class:`pitorch.optim.PullbackGradient` over
    ``params`` ([C, h]) at rate ``lr`` with its ``regularization``, clipped elementwise to ±``clip_C`` (C) and
    ±``clip_h`` (h)."""

    params: list
    lr: float = 0.01
    regularization: float = 1e-3
    tau: int = 2
    window: int = 4
    clip_C: float = 0.015
    clip_h: float = 0.05
    schedule: Callable[[int], float] | None = None

    def __post_init__(self):
        self.params = _check_params(self.params, "LinearizedPIRule")
        self.lr = check_lr(self.lr)


@dataclass
class FixedRule:
    """No learning: the baselines (the initial controller, a fixed random controller)."""


RuleRecord = GradientRule | HebbianRule | TiPIRule | DEPRule | SoxRule | LinearizedPIRule | FixedRule
"""Any rule record: what :class:`train.setup.Setup`'s ``rule`` holds for a member."""
