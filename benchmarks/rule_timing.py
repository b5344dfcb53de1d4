"""One controller update of the linear loop (the ``stationary`` experiment's gradient rule with PullbackGradient)
against the same step in plain NumPy/SciPy (:class:`benchmarks.loops.NumpyLinearLoop`): that the two take the
same step (:func:`rule_agreement`), and what the step and each of its parts cost (:func:`rule_breakdown`)."""

from __future__ import annotations

import numpy as np
import torch

import pitorch

from .loops import NumpyLinearLoop, make_config, torch_pieces
from .timing import interleaved, num_threads, ratio

__all__ = ["rule_agreement", "rule_breakdown"]


def rule_agreement(n: int = 3, B: int = 64, seed: int = 0) -> dict:
    """One rule step of the NumPy loop and of the loop's gradient rule from the same state: max |ΔC difference|.

    Both start from the same C, Â, b̂, D̂ (the torch model after a few learning steps), so this checks that the
    NumPy reference computes the same step as pitorch (same mathematics, not just the same speed).
    """
    cfg = make_config(n, B, warmup=0)
    su = torch_pieces(cfg, seed)
    s = su.world.reset()
    for _ in range(20):
        with torch.no_grad():
            a = su.controller(s)
            s_next = su.world.step(a)
        su.model.learn(s, a, s_next)
        s = s_next
    nl = NumpyLinearLoop(cfg, seed)
    nl.C = su.controller.C.detach()[0].numpy().copy()
    nl.A = su.model.A[0].numpy().copy()
    nl.S = su.model.S[0].numpy().copy()
    nl.b = su.model.b[0].numpy().copy()
    nl.D = su.model.D[0].numpy().copy()
    C0 = nl.C.copy()
    nl.rule()
    su.rule.step(s, a, s)
    dC_torch = su.controller.C.detach()[0].numpy() - C0
    dC_numpy = nl.C - C0
    return {"n": n, "max_abs_diff": float(np.abs(dC_torch - dC_numpy).max()),
            "max_abs_step": float(np.abs(dC_torch).max()), "numpy_guards": dict(nl.guards)}


def rule_breakdown(ns=(2, 8), B: int = 64, *, learn_steps: int = 150, repeats: int = 5, min_time: float = 0.02,
                   threads: int | None = None, seed: int = 0) -> dict:
    """Microseconds of one controller update (B-independent: one n × n problem) and of its parts, torch vs NumPy.

    Each timed call restores C first, so every call takes the same step from the same state.
    """
    with num_threads(threads):
        return {"rows": [_rule_row(n, B, learn_steps, repeats, min_time, seed) for n in ns]}


def _rule_row(n: int, B: int, learn_steps: int, repeats: int, min_time: float, seed: int) -> dict:
    cfg = make_config(n, B, warmup=0)
    su = torch_pieces(cfg, seed)
    s = su.world.reset()
    for _ in range(learn_steps):
        with torch.no_grad():
            a = su.controller(s)
            s_next = su.world.step(a)
        su.model.learn(s, a, s_next)
        s = s_next
    rule, C = su.rule, su.controller.C
    C0 = C.detach().clone()
    R0 = su.model.closed_loop(C0)
    damping = float(rule.damping[0])
    nl = NumpyLinearLoop(cfg, seed)
    nl.C, nl.A = C0[0].numpy().copy(), su.model.A[0].numpy().copy()
    nl.S, nl.b, nl.D = su.model.S[0].numpy().copy(), su.model.b[0].numpy().copy(), su.model.D[0].numpy().copy()

    def objective():
        return pitorch.pi_objective(su.model.closed_loop(C), su.model.D, damping=damping, check=False).sum()
    nC0 = nl.C.copy()

    def torch_rule():
        with torch.no_grad():
            C.copy_(C0)
        rule.step(s, a, s)

    def objective_fwd():
        with torch.no_grad():
            return objective()

    def objective_fwd_bwd():
        rule.optimizer.zero_grad()
        (-objective()).backward()

    def objective_grad():   # what GradientUpdate uses past n = 4: the hand-written adjoint, no value of K
        return pitorch.pi_objective_grad(R0[0], su.model.D[0], damping, check=False, value=False)

    def optimizer_step():   # the optimizer's step with the guard's hooks around it (train.guard.StepGuard)
        with torch.no_grad():
            C.copy_(C0)
        C.grad = torch.zeros_like(C)
        rule.optimizer.step()

    def guard():
        rule.guard._R_before = R0
        return rule.guard._acceptable()

    def numpy_rule():
        nl.C = nC0
        nl.rule()

    res = interleaved({"torch_rule": torch_rule, "objective_fwd": objective_fwd,
                       "objective_fwd_bwd": objective_fwd_bwd, "objective_grad": objective_grad,
                       "optimizer_step": optimizer_step, "guard": guard,
                       "numpy_rule": numpy_rule, "numpy_gradient": nl.gradient}, repeats=repeats, min_time=min_time)
    with torch.no_grad():
        C.copy_(C0)
    row = {"n": n, **{k: v.median for k, v in res.items()}}
    row["torch_over_numpy"] = ratio(row["torch_rule"], row["numpy_rule"])
    return row
