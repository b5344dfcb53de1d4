"""train.guard.StepGuard: the loop's numerical guard as optimizer step hooks, for one learner (a 2-D C) and
for members (a leading P), each member decided on its own."""

import pytest
import torch

from pitorch.train.guard import StepGuard

F64 = torch.float64


def _sgd(C, lr=1.0, **kw):
    return torch.optim.SGD([C], lr=lr, **kw)


def _outcome(guard) -> dict:
    """The guard's counters of one learner as ints, the zeros left out."""
    return {k: int(v) for k, v in guard.outcome.items() if int(v)}


def test_accepts_a_small_step_untouched():
    C = torch.nn.Parameter(0.5 * torch.eye(2, dtype=F64))
    opt = _sgd(C)
    guard = StepGuard(opt, lambda: C, max_delta=0.1)
    C.grad = -0.01 * torch.ones(2, 2, dtype=F64)
    opt.step()
    assert _outcome(guard) == {}
    torch.testing.assert_close(C.detach(), 0.5 * torch.eye(2, dtype=F64) + 0.01, rtol=0, atol=0)


def test_shrinks_by_halves_until_acceptable():
    """A step to spectral radius 1.3 is halved until ρ < 0.995 and ‖ΔR‖ <= max_delta: 0.8 + 0.5/2^k."""
    C = torch.nn.Parameter(0.8 * torch.eye(2, dtype=F64))
    opt = _sgd(C)
    guard = StepGuard(opt, lambda: C, max_delta=0.5)
    C.grad = -0.5 * torch.eye(2, dtype=F64)
    opt.step()
    assert _outcome(guard) == {"guard/shrunk": 1}
    # 0.8 + 0.25 = 1.05 (unstable), 0.8 + 0.125 = 0.925: stable and ‖ΔR‖_F = 0.177 <= 0.5
    torch.testing.assert_close(C.detach(), 0.925 * torch.eye(2, dtype=F64), rtol=0, atol=1e-15)


def test_rejects_when_no_halving_is_acceptable():
    C = torch.nn.Parameter(0.8 * torch.eye(2, dtype=F64))
    opt = _sgd(C)
    guard = StepGuard(opt, lambda: C, max_delta=1e-6, retries=3)
    C.grad = -torch.eye(2, dtype=F64)
    opt.step()
    assert _outcome(guard) == {"guard/rejected": 1}
    assert torch.equal(C.detach(), 0.8 * torch.eye(2, dtype=F64))
    guard.remove()
    C.grad = -torch.eye(2, dtype=F64)
    opt.step()                                    # no hooks any more: the step goes through
    assert torch.equal(C.detach(), 1.8 * torch.eye(2, dtype=F64))


@pytest.mark.parametrize("make,match", [
    (lambda C: torch.optim.SGD([C], lr=0.1, momentum=0.9), "momentum = 0.9"),
    (lambda C: torch.optim.Adam([C], lr=0.1), "running moments"),
])
def test_refuses_steps_not_proportional_to_the_rate(make, match):
    C = torch.nn.Parameter(torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match=match):
        StepGuard(make(C), lambda: C)


def test_members_are_decided_one_by_one():
    """Three members (P, 2, 2): a small step accepted, a step to spectral radius 1.3 halved twice, an impossible
    max_delta... is the same for all, so member 2's step is made inactive instead: untouched, not counted."""
    C0 = torch.stack([0.5 * torch.eye(2, dtype=F64), 0.8 * torch.eye(2, dtype=F64), 0.3 * torch.eye(2, dtype=F64)])
    C = torch.nn.Parameter(C0.clone())
    opt = _sgd(C)
    guard = StepGuard(opt, lambda: C, max_delta=0.5)
    guard.active = torch.tensor([True, True, False])
    C.grad = torch.stack([-0.01 * torch.ones(2, 2, dtype=F64), -0.5 * torch.eye(2, dtype=F64),
                          torch.zeros(2, 2, dtype=F64)])
    opt.step()
    assert guard.outcome["guard/shrunk"].tolist() == [0, 1, 0]
    assert guard.outcome["guard/rejected"].tolist() == [0, 0, 0]
    torch.testing.assert_close(C[0].detach(), 0.5 * torch.eye(2, dtype=F64) + 0.01, rtol=0, atol=0)
    torch.testing.assert_close(C[1].detach(), 0.925 * torch.eye(2, dtype=F64), rtol=0, atol=1e-15)
    assert torch.equal(C[2].detach(), C0[2])


def test_members_shrunk_rejected_and_accepted_together_are_each_their_run_alone():
    """Member 0 halved twice, member 1 undone after every halving failed (0.99 + 1/2^k stays above 0.995 for
    k <= 3), member 2 accepted, in one step of three members: each ends where its own step as one learner
    (the guard's unmasked path) ends, to the bit, with the same counters."""
    starts = [0.8, 0.99, 0.3]
    steps = [0.5, 1.0, 0.01]
    C = torch.nn.Parameter(torch.stack([c * torch.eye(2, dtype=F64) for c in starts]))
    opt = _sgd(C)
    guard = StepGuard(opt, lambda: C, max_delta=0.5, retries=3)
    C.grad = torch.stack([-d * torch.eye(2, dtype=F64) for d in steps])
    opt.step()
    assert guard.outcome["guard/shrunk"].tolist() == [1, 0, 0]
    assert guard.outcome["guard/rejected"].tolist() == [0, 1, 0]
    for k, (c, d) in enumerate(zip(starts, steps, strict=True)):
        alone = torch.nn.Parameter(c * torch.eye(2, dtype=F64))
        opt_k = _sgd(alone)
        guard_k = StepGuard(opt_k, lambda alone=alone: alone, max_delta=0.5, retries=3)
        alone.grad = -d * torch.eye(2, dtype=F64)
        opt_k.step()
        assert torch.equal(C[k].detach(), alone.detach()), k
        assert {key: int(v[k]) for key, v in guard.outcome.items()} == \
            {key: int(v) for key, v in guard_k.outcome.items()}, k
    assert torch.equal(C[1].detach(), 0.99 * torch.eye(2, dtype=F64))


def test_a_closed_loop_handed_to_the_guard_is_its_snapshot_once():
    """closed_loop_now(R) stands in for closed_loop() at the next snapshot only: a step of ‖ΔC‖ = 0.02 measured
    from a handed R̂ = 0 is 0.5 away and rejected; the next step, measured from C itself again, stands."""
    C = torch.nn.Parameter(0.5 * torch.eye(2, dtype=F64))
    opt = _sgd(C)
    guard = StepGuard(opt, lambda: C, max_delta=0.1, retries=2)
    guard.closed_loop_now(torch.zeros(2, 2, dtype=F64))
    C.grad = -0.01 * torch.ones(2, 2, dtype=F64)
    opt.step()
    assert _outcome(guard) == {"guard/rejected": 1}
    assert torch.equal(C.detach(), 0.5 * torch.eye(2, dtype=F64))
    opt.step()
    assert _outcome(guard) == {}
    torch.testing.assert_close(C.detach(), 0.5 * torch.eye(2, dtype=F64) + 0.01, rtol=0, atol=0)
    for bad, got in ((torch.zeros(1, 2, 2, dtype=F64), r"\(2, 2\), got \(1, 2, 2\)"), ([[0.0]], r"\(2, 2\), got list")):
        with pytest.raises(ValueError, match=r"R must be the closed loop R̂ of shape " + got):
            guard.closed_loop_now(bad)


def test_rule_records_name_a_bad_group_rate_or_setting_where_they_are_made():
    """A record builds no optimizer, so it checks what it is given: parameter groups with a rate each, a rate
    >= 0, and only settings that its optimizer has (the update builds the optimizer, once, from them)."""
    from pitorch.models import LinearController
    from pitorch.train.rule_specs import DEPRule, GradientRule, TiPIRule

    ctrl = LinearController(0.3 * torch.eye(2, dtype=F64))
    with pytest.raises(ValueError, match="group 0 must be a dict with the keys 'params' and 'lr'"):
        GradientRule([{"params": [ctrl.C], "lr": 0.1, "momentum": 0.5}])
    with pytest.raises(ValueError, match="Invalid learning rate"):
        GradientRule([{"params": [ctrl.C], "lr": -0.1}])
    with pytest.raises(ValueError, match="groups must be a non-empty list"):
        GradientRule({"params": [ctrl.C], "lr": 0.1})
    C, h = torch.zeros(2, 2, dtype=F64), torch.zeros(2, dtype=F64)
    with pytest.raises(ValueError, match="momentum: not a setting of TiPI"):
        TiPIRule([C, h], settings={"momentum": 0.5})
    with pytest.raises(ValueError, match="lr: not a setting of DEP"):
        DEPRule([C, h], settings={"lr": 0.5})
    assert not hasattr(TiPIRule([C, h], settings={"tau": 3}), "optimizer")


@pytest.mark.parametrize("kw, match", [
    ({"max_radius": 0.0}, "max_radius must be in"), ({"max_delta": 0.0}, "max_delta must be > 0"),
    ({"retries": -1}, "retries must be an integer"), ({"retries": True}, "retries must be an integer"),
])
def test_limits_are_checked_by_the_guard_and_the_rule_records(kw, match):
    from pitorch.train.rule_specs import HebbianRule

    C = torch.nn.Parameter(torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match=match):
        StepGuard(_sgd(C), lambda: C, **kw)
    with pytest.raises(ValueError, match=match):
        HebbianRule([{"params": [C], "lr": 0.1}], **kw)


def _shrinking_problem():
    C = torch.nn.Parameter(0.8 * torch.eye(2, dtype=F64))
    opt = torch.optim.SGD([C], lr=1.0)
    guard = StepGuard(opt, lambda: C, max_delta=0.5)
    return C, opt, guard


def test_the_loops_guarded_step_skips_torchs_wrapper_and_runs_the_guard_around_the_step():
    """train.updates.step_function with the guard as the optimizer's only hooks: the guard's snapshot and check
    called directly around the undecorated step (no profiler range, no hook dispatch), with the numbers and the
    outcome of the wrapped step."""
    from pitorch.train.updates import step_function

    C, opt, guard = _shrinking_problem()
    step = step_function(opt, guard)
    assert step != opt.step                       # not torch's wrapped step
    C.grad = -0.5 * torch.eye(2, dtype=F64)
    step()
    assert _outcome(guard) == {"guard/shrunk": 1}
    C2, opt2, guard2 = _shrinking_problem()
    C2.grad = -0.5 * torch.eye(2, dtype=F64)
    opt2.step()                                   # the wrapped step, the guard as hooks
    assert torch.equal(C.detach(), C2.detach()) and _outcome(guard2) == _outcome(guard)


def test_another_hook_keeps_torchs_wrapped_step():
    from pitorch.train.updates import step_function

    C, opt, guard = _shrinking_problem()
    seen = []
    handle = opt.register_step_post_hook(lambda *a: seen.append("post"))
    step = step_function(opt, guard)
    assert step == opt.step
    C.grad = -0.5 * torch.eye(2, dtype=F64)
    step()
    assert seen == ["post"] and _outcome(guard) == {"guard/shrunk": 1}
    handle.remove()
    assert step_function(opt, guard) != opt.step
    assert step_function(opt) == opt.step         # hooks that are not the given guard's: the wrapped step
