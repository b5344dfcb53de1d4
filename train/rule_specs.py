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


@dataclass
class TiPIRule:
    """The TiPI rule (Martius, Der, Ay 2013) driving a tanh controller: :class:`pitorch.optim.TiPI`, fed the
    sensor batch s_t the controller acted on. TiPI clips its own steps: no guard. ``before_model``: step before
    the forward model learns the step's transition (LpzRobots' ``pimax.cpp`` order) instead of after it."""

    optimizer: torch.optim.Optimizer
    schedule: Callable[[int], float] | None = None
    before_model: bool = False


@dataclass
class DEPRule:
    """Differential extrinsic plasticity (:class:`pitorch.optim.DEP`) driving a :class:`models.DEPController`:
    fed the new sensors s_{t+1} and the motor values a_t that led to them. DEP rewrites C from its window every
    step: no learning rate to schedule, no guard."""

    optimizer: torch.optim.Optimizer


@dataclass
class SoxRule:
    """Homeokinesis (:class:`pitorch.optim.Sox`) driving a tanh controller: fed the transition (s_t, a_t,
    s_{t+1}) before the forward model learns it. Sox clips its own steps: no guard."""

    optimizer: torch.optim.Optimizer
    schedule: Callable[[int], float] | None = None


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
