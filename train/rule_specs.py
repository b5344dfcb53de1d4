"""What an experiment's builder says a member learns with: one record per kind of rule, holding the member's own
optimizer (its parameters, learning rate and settings) and the rule's options.

A record does not step anything. :func:`train.stacking.stack_setups` reads the P members' records and builds the
one batched rule of :mod:`train.updates` that steps all of them (a single run is a population of one): that
is where the step is written, once. The records check their options when they are made, so that a bad value
is named where the builder wrote it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from pitorch.train.guard import check_limits, check_proportional

__all__ = ["GradientRule", "HebbianRule", "TiPIRule", "DEPRule", "SoxRule", "LinearizedPIRule", "FixedRule"]


@dataclass
class _Guarded:
    optimizer: torch.optim.Optimizer
    max_radius: float = 0.995
    max_delta: float = 0.05
    retries: int = 6
    schedule: Callable[[int], float] | None = None

    def __post_init__(self):
        check_proportional(self.optimizer)
        check_limits(self.max_radius, self.max_delta, self.retries)


@dataclass
class GradientRule(_Guarded):
    r"""Gradient ascent on K = I − damping · tr Σ (Eq. 37) of the *model's* loop R̂ = T̂ + V̂ C with D̂, by
    ``torch.optim.SGD`` (the naive rule, Eq. 36, 38) or :class:`pitorch.optim.PullbackGradient` (the
    consistent rule, Eq. 43, 44), under the step guard. ``tau`` = 1 (the stationary PI) is the only lag the
    loop runs: its exact gradient has a hand-written adjoint."""

    damping: float = 0.0
    tau: int = 1

    def __post_init__(self):
        super().__post_init__()
        if self.tau != 1:
            raise ValueError(f"the loop's gradient rule supports tau = 1 (the exact adjoint gradient) only, got "
                             f"tau = {self.tau!r}")
        kind = type(self.optimizer)
        from pitorch.optim import PullbackGradient

        if kind not in (torch.optim.SGD, PullbackGradient):
            raise ValueError(f"the loop's gradient rule steps with torch.optim.SGD or PullbackGradient, got "
                             f"{kind.__name__}")


@dataclass
class HebbianRule(_Guarded):
    """The local rule (Eq. 52, 53): :class:`pitorch.optim.HebbianPI` fed each step's sensor batch s_{t+1},
    under the step guard."""


RULE_ORDERS = ("lpzrobots", "rule_first", "model_first")
"""The orders a model-reading rule can take in the loop (``train.loop.ORDERS``)."""


def _check_order(order) -> None:
    if order not in RULE_ORDERS:
        raise ValueError(f"order must be one of {', '.join(RULE_ORDERS)}, got {order!r}")


@dataclass
class TiPIRule:
    """The TiPI rule (Martius, Der, Ay 2013) driving a tanh controller: :class:`pitorch.optim.TiPI`. TiPI clips
    its own steps: no guard. ``order`` (:data:`train.loop.ORDERS`): ``"lpzrobots"`` (default, ``pimax.cpp``'s)
    feeds TiPI the new sensors s_{t+1} after the controller has emitted a_{t+1} on them and before the model
    learns the transition that ended there; ``"rule_first"`` and ``"model_first"`` feed it s_t, before or after
    the model learns (s_t, a_t, s_{t+1}) (the model has then learned the transition ending at s_t already)."""

    optimizer: torch.optim.Optimizer
    schedule: Callable[[int], float] | None = None
    order: str = "lpzrobots"

    def __post_init__(self):
        _check_order(self.order)


@dataclass
class DEPRule:
    """Differential extrinsic plasticity (:class:`pitorch.optim.DEP`) driving a :class:`models.DEPController`:
    fed the new sensors s_{t+1} and the motor values a_t that led to them. DEP rewrites C from its window every
    step: no learning rate to schedule, no guard."""

    optimizer: torch.optim.Optimizer


@dataclass
class SoxRule:
    """Homeokinesis (:class:`pitorch.optim.Sox`) driving a tanh controller: fed the transition (s_t, a_t,
    s_{t+1}); Sox clips its own steps: no guard. ``order`` (:data:`train.loop.ORDERS`): ``"lpzrobots"`` (default,
    ``sox.cpp``'s) after the controller has emitted a_{t+1} on s_{t+1} and before the model learns the transition;
    ``"rule_first"`` before the model learns it, the next action after the update (this library's order before
    it took sox.cpp's); ``"model_first"`` after the model has learned it."""

    optimizer: torch.optim.Optimizer
    schedule: Callable[[int], float] | None = None
    order: str = "lpzrobots"

    def __post_init__(self):
        _check_order(self.order)


@dataclass
class LinearizedPIRule:
    r"""Ascent on the mean over the last ``window`` states of the time-local PI of the loop linearized at each
    state (:class:`train.updates.LinearizedPIUpdate`), stepped by the member's
    :class:`pitorch.optim.PullbackGradient` and clipped elementwise to ±``clip_C`` (C) and ±``clip_h`` (h)."""

    optimizer: torch.optim.Optimizer
    tau: int = 2
    window: int = 4
    clip_C: float = 0.015
    clip_h: float = 0.05
    schedule: Callable[[int], float] | None = None


@dataclass
class FixedRule:
    """No learning: the baselines (the initial controller, a fixed random controller)."""
