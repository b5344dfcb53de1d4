"""The loop's numerical guard, as torch optimizer step hooks (see the README's Reliability section).

A controller step must keep the *model's* loop R̂ = T̂ + V̂ C stable (spectral radius < ``max_radius``) and
move it by at most ``max_delta`` (‖ΔR̂‖_F). :class:`StepGuard` registers two hooks on the optimizer:
``register_step_pre_hook`` snapshots the parameters and R̂ before the step, ``register_step_post_hook`` checks
R̂ after it and, if the step is not acceptable, scales it back by halves (up to ``retries`` times) or undoes
it. Halving the step is the same as halving the learning rate only for steps proportional to it, so the
guard refuses optimizers with momentum or running moments at construction.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

import pitorch

__all__ = ["StepGuard"]


def _check_proportional(optimizer) -> None:
    for k, group in enumerate(optimizer.param_groups):
        momentum = group.get("momentum", 0) or 0
        if momentum != 0 or group.get("nesterov", False):
            raise ValueError(f"the guard scales a step back by halves, which is valid only for steps proportional "
                             f"to the learning rate; param group {k} has momentum = {momentum}")
        if "betas" in group:
            raise ValueError(f"the guard scales a step back by halves, which is valid only for steps proportional "
                             f"to the learning rate; param group {k} keeps running moments (betas = "
                             f"{group['betas']}), as {type(optimizer).__name__} does")


class StepGuard:
    """Snapshot before each ``optimizer.step``, check after it, shrink or undo (module docstring).

    Args:
        optimizer: a torch optimizer whose steps are proportional to its learning rate (SGD without momentum,
            :class:`pitorch.optim.MetricGradient`, ``PullbackGradient``, ``HebbianPI``).
        closed_loop: a zero-argument callable returning R̂ for the current parameters, e.g.
            ``lambda: model.closed_loop(controller.C)``.
        max_radius, max_delta, retries: the limits (defaults 0.995, 0.05, 6).

    After each step, ``outcome`` is ``{}`` (accepted), ``{"guard/shrunk": 1}`` or ``{"guard/rejected": 1}``.
    """

    def __init__(self, optimizer, closed_loop: Callable[[], torch.Tensor], *, max_radius: float = 0.995,
                 max_delta: float = 0.05, retries: int = 6):
        _check_proportional(optimizer)
        if not 0 < max_radius <= 1:
            raise ValueError(f"max_radius must be in (0, 1], got {max_radius!r}")
        if not max_delta > 0:
            raise ValueError(f"max_delta must be > 0, got {max_delta!r}")
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise ValueError(f"retries must be an integer >= 0, got {retries!r}")
        self.optimizer, self.closed_loop = optimizer, closed_loop
        self.max_radius, self.max_delta, self.retries = max_radius, max_delta, retries
        self.params = [p for g in optimizer.param_groups for p in g["params"]]
        self.outcome: dict[str, int] = {}
        self._before: list[torch.Tensor] = []
        self._R_before: torch.Tensor | None = None
        self._handles = (optimizer.register_step_pre_hook(self._snapshot),
                         optimizer.register_step_post_hook(self._check))

    @torch.no_grad()
    def _acceptable(self) -> bool:
        R = self.closed_loop()
        return bool((pitorch.spectral_radius(R) < self.max_radius)
                    & (torch.linalg.matrix_norm(R - self._R_before) <= self.max_delta))   # one host synchronisation

    @torch.no_grad()
    def _snapshot(self, optimizer, args, kwargs) -> None:
        self._R_before = self.closed_loop().detach().clone()   # closed_loop may return a view of a parameter
        self._before = [p.detach().clone() for p in self.params]
        self.outcome = {}

    @torch.no_grad()
    def _check(self, optimizer, args, kwargs) -> None:
        if self._acceptable():
            return
        delta = [p.detach() - b for p, b in zip(self.params, self._before, strict=True)]
        for _ in range(self.retries):
            delta = [0.5 * d for d in delta]
            for p, b, d in zip(self.params, self._before, delta, strict=True):
                p.copy_(b + d)
            if self._acceptable():
                self.outcome = {"guard/shrunk": 1}
                return
        for p, b in zip(self.params, self._before, strict=True):
            p.copy_(b)
        self.outcome = {"guard/rejected": 1}

    def remove(self) -> None:
        """Unregister the hooks."""
        for h in self._handles:
            h.remove()
