"""The pieces of a run: a world, a controller, a forward model and a rule, and what the loop needs of each."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import torch

if TYPE_CHECKING:
    from pitorch.train.rule_specs import RuleRecord

__all__ = ["Setup", "World", "ForwardModel", "Update"]


class Update(Protocol):
    """A batched rule of :mod:`train.updates`: updates the controller once per loop step from the model; returns
    guard counters (P,) to log."""

    def step(self, s: torch.Tensor, a: torch.Tensor, s_next: torch.Tensor) -> dict[str, torch.Tensor]: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


class World(Protocol):
    """What the loop needs of a world: a batch of B bodies or linear worlds."""

    batch: int
    state: torch.Tensor

    def reset(self) -> torch.Tensor: ...

    def step(self, a: torch.Tensor) -> torch.Tensor: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


class ForwardModel(Protocol):
    """What the loop needs of a forward model (:class:`models.LinearForwardModel`)."""

    n_sensors: int
    D: torch.Tensor

    def learn(self, s: torch.Tensor, a: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor: ...

    def closed_loop(self, C: torch.Tensor) -> torch.Tensor: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


@dataclass
class Setup:
    """The pieces of one run: a member's as its experiment builds it, or the P members' stacked
    (:mod:`train.stacking`). ``extra_scalars(loop)`` may add experiment-specific scalars at log steps;
    ``figures(loop)`` may return {tag: matplotlib figure} at the end (both are a member's, called with its
    :class:`train.stacking.MemberView`)."""

    world: World
    controller: torch.nn.Module
    model: ForwardModel
    rule: RuleRecord | Update   # a member's record (train.rule_specs); the loop's set-up holds the batched update
    generator: torch.Generator
    extra_scalars: Callable[[object], dict[str, float]] | None = None
    figures: Callable[[object], dict] | None = None
    info: dict = field(default_factory=dict)
