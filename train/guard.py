"""The loop's numerical guard, as torch optimizer step hooks (docs/reliability.md).

A controller step must keep the *model's* loop R̂ = T̂ + V̂ C stable (spectral radius < ``max_radius``) and
move it by at most ``max_delta`` (‖ΔR̂‖_F). :class:`StepGuard` registers two hooks on the optimizer:
``register_step_pre_hook`` snapshots the parameters and R̂ before the step, ``register_step_post_hook`` checks
R̂ after it and, if the step is not acceptable, scales it back by halves (up to ``retries`` times) or undoes
it. Halving the step is the same as halving the learning rate only for steps proportional to it, so the
guard refuses optimizers with momentum or running moments at construction.

Leading dimensions are members: where R̂ has shape (P, n, n), each member's step is accepted, halved or undone
on its own, and every parameter carries the same leading P (a 2-D R̂ is one learner).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

import pitorch

__all__ = ["StepGuard", "check_proportional", "check_limits"]


def check_proportional(optimizer) -> None:
    """Raise ValueError unless every param group's step is proportional to its learning rate (no momentum, no
    running moments): the condition under which halving a step halves the rate."""
    for k, group in enumerate(optimizer.param_groups):
        momentum = group.get("momentum", 0) or 0
        if momentum != 0 or group.get("nesterov", False):
            raise ValueError(f"the guard scales a step back by halves, which is valid only for steps proportional "
                             f"to the learning rate; param group {k} has momentum = {momentum}")
        if "betas" in group:
            raise ValueError(f"the guard scales a step back by halves, which is valid only for steps proportional "
                             f"to the learning rate; param group {k} keeps running moments (betas = "
                             f"{group['betas']}), as {type(optimizer).__name__} does")


def check_limits(max_radius: float, max_delta: float, retries: int) -> None:
    """The guard's limits: a spectral radius in (0, 1], a step size > 0, an integer number of halvings >= 0."""
    if not 0 < max_radius <= 1:
        raise ValueError(f"max_radius must be in (0, 1], got {max_radius!r}")
    if not max_delta > 0:
        raise ValueError(f"max_delta must be > 0, got {max_delta!r}")
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"retries must be an integer >= 0, got {retries!r}")


def _broadcast(mask: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A member mask of shape ``lead`` viewed to broadcast over a parameter of shape (*lead, …)."""
    return mask.reshape(*mask.shape, *([1] * (like.ndim - mask.ndim)))


class StepGuard:
    """Snapshot before each ``optimizer.step``, check after it, shrink or undo, member by member (module
    docstring).

    Args:
        optimizer: a torch optimizer whose steps are proportional to its learning rate (SGD without momentum,
            :class:`pitorch.optim.MetricGradient`, ``PullbackGradient``, ``HebbianPI``).
        closed_loop: a zero-argument callable returning R̂ (…, n, n) for the current parameters, e.g.
            ``lambda: model.closed_loop(controller.C)``.
        max_radius, max_delta, retries: the limits (defaults 0.995, 0.05, 6).

    ``active`` (a bool tensor of R̂'s leading shape, or None for all) marks the members whose step is taken: a
    member whose gradient does not exist skips its step and is neither shrunk nor rejected. After each step,
    ``outcome`` holds ``guard/shrunk`` and ``guard/rejected``: int64 tensors of R̂'s leading shape (0-d for one
    learner), 1 where that member's step was halved or undone.
    """

    def __init__(self, optimizer, closed_loop: Callable[[], torch.Tensor], *, max_radius: float = 0.995,
                 max_delta: float = 0.05, retries: int = 6):
        check_proportional(optimizer)
        check_limits(max_radius, max_delta, retries)
        self.optimizer, self.closed_loop = optimizer, closed_loop
        self.max_radius, self.max_delta, self.retries = max_radius, max_delta, retries
        self.params = [p for g in optimizer.param_groups for p in g["params"]]
        self.active: torch.Tensor | None = None
        self.outcome: dict[str, torch.Tensor] = {}
        self._before: list[torch.Tensor] = []
        self._R_before: torch.Tensor | None = None
        self._R_now: torch.Tensor | None = None
        self._handles = (optimizer.register_step_pre_hook(self._snapshot),
                         optimizer.register_step_post_hook(self._check))

    def _acceptable(self) -> torch.Tensor:   # called inside _check's no_grad
        R = self.closed_loop()
        return (pitorch.spectral_radius(R) < self.max_radius) & \
            (torch.linalg.matrix_norm(R - self._R_before) <= self.max_delta)

    def closed_loop_now(self, R: torch.Tensor) -> None:
        """Hand the guard R̂ of the parameters as they stand, formed by the caller (a rule that needs it for its
        gradient): the next snapshot takes it instead of calling ``closed_loop``. The parameters must not change
        before that step. R must be a tensor of the closed loop's shape (that of the snapshots before it)."""
        if not isinstance(R, torch.Tensor) or R.ndim < 2 or \
                (self._R_before is not None and R.shape != self._R_before.shape):
            want = "(…, n, n)" if self._R_before is None else str(tuple(self._R_before.shape))
            got = tuple(R.shape) if isinstance(R, torch.Tensor) else type(R).__name__
            raise ValueError(f"R must be the closed loop R̂ of shape {want}, got {got}")
        self._R_now = R

    @torch.no_grad()
    def _snapshot(self, optimizer, args, kwargs) -> None:
        R, self._R_now = (self.closed_loop() if self._R_now is None else self._R_now), None
        self._R_before = R.detach().clone()   # closed_loop may return a view of a parameter
        self._before = [p.detach().clone() for p in self.params]

    @torch.no_grad()
    def _check(self, optimizer, args, kwargs) -> None:
        lead, device = self._R_before.shape[:-2], self._R_before.device
        pending = self._acceptable().logical_not_()
        if self.active is not None:
            pending &= self.active
        if not bool(pending.any()):   # one host synchronisation per check; every member's step stands
            shrunk, rejected = torch.zeros((2, *lead), dtype=torch.int64, device=device).unbind(0)
            self.outcome = {"guard/shrunk": shrunk, "guard/rejected": rejected}
            return
        first = pending.clone()
        # one member (or one learner) is pending as a whole: its steps are halved without masks, to the same numbers
        whole = pending.numel() == 1
        delta = [p.detach() - b for p, b in zip(self.params, self._before, strict=True)]
        for _ in range(self.retries):
            for i, (p, b) in enumerate(zip(self.params, self._before, strict=True)):
                if whole:
                    delta[i].mul_(0.5)
                    torch.add(b, delta[i], out=p)
                else:
                    mask = _broadcast(pending, p)
                    delta[i] = torch.where(mask, 0.5 * delta[i], delta[i])
                    p.copy_(torch.where(mask, b + delta[i], p))
            pending &= self._acceptable().logical_not_()   # a member whose halved step is acceptable stops here
            if not bool(pending.any()):
                break
        else:   # the steps still not acceptable after every halving are undone
            for p, b in zip(self.params, self._before, strict=True):
                p.copy_(b if whole else torch.where(_broadcast(pending, p), b, p))
        self.outcome = {"guard/shrunk": (first & ~pending).to(torch.int64), "guard/rejected": pending.to(torch.int64)}

    def is_the_only_hook(self) -> bool:
        """Whether this guard's snapshot and check are its optimizer's only step hooks."""
        opt = self.optimizer
        return list(opt._optimizer_step_pre_hooks.values()) == [self._snapshot] and \
            list(opt._optimizer_step_post_hooks.values()) == [self._check]

    def around(self, step: Callable):
        """``step`` (the optimizer's undecorated step, bound) with this guard's snapshot before it and its check
        after it, as ``torch.optim``'s wrapper calls the two hooks, without the wrapper's profiler range and hook
        dispatch; for an optimizer whose only hooks are this guard's (:meth:`is_the_only_hook`)."""
        opt = self.optimizer

        def guarded(*args, **kwargs):
            self._snapshot(opt, args, kwargs)
            out = step(*args, **kwargs)
            self._check(opt, args, kwargs)
            return out

        return guarded

    def remove(self) -> None:
        """Unregister the hooks."""
        for h in self._handles:
            h.remove()
