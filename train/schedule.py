"""The controller's learning-rate schedule: group g's rate is base_g · factor(updates), with one base rate per
member (P,), stepped once per controller update.

The factor is a plain function of the number of updates (the cosine of :func:`cosine_factor`, or None for a
constant rate); it multiplies the base rate as ``torch.optim.lr_scheduler.LambdaLR`` does, in the same
floating-point order. Its state is the update count, saved in checkpoints with the rule.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

__all__ = ["Schedule", "cosine_factor", "same_factor"]

_PROBE = (0, 1, 2, 10, 100, 1000, 10**4, 10**5)


def cosine_factor(cfg) -> Callable[[int], float] | None:
    """The factor of ``cfg.lr_schedule``, or None for a constant rate.

    The cosine runs from 1 to ``lr_final`` over the *loop steps* after the warm-up, ``schedule_steps`` (or
    ``steps``) − ``warmup`` of them. It is stepped once per controller update, i.e. every ``update_every`` loop
    steps, so its k-th step stands for loop step k · update_every: after the last update of the run the rate is
    exactly ``lr_final`` · lr, whatever ``update_every``."""
    if cfg.lr_schedule != "cosine":
        return None
    total = max((cfg.schedule_steps or cfg.steps) - cfg.warmup, 1)
    final, every = cfg.lr_final, cfg.update_every

    def factor(updates: int) -> float:
        t = min(updates * every, total)
        return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * t / total))

    return factor


def same_factor(factors: list) -> Callable[[int], float] | None:
    """The members' common factor, checked on a few update counts (members with different schedules cannot
    run as one program)."""
    values = [None if f is None else [f(k) for k in _PROBE] for f in factors]
    if any(v != values[0] for v in values[1:]):
        raise ValueError(f"the members' rules differ in their learning-rate schedule ({values}): such members "
                         f"cannot be stacked")
    return factors[0]


class Schedule:
    """Sets ``optimizer.param_groups[g]["lr"] = bases[g] * factor(updates)``; ``bases[g]`` is a (P,) tensor of
    the members' base rates for group g."""

    def __init__(self, optimizer, factor: Callable[[int], float] | None, bases: list[torch.Tensor]):
        self.optimizer, self.factor, self.bases = optimizer, factor, bases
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
