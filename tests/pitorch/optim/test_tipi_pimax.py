"""pitorch.optim.TiPI beside a literal reading of LpzRobots' PiMax loop (:mod:`lpz_port`), with the forward model
held fixed, on the same sensor stream (the training loop's TiPI beside the port, the model learning, is in
tests/train/test_loop_order.py)."""

import numpy as np
import pytest
import torch
from lpz_port import pimax_loop
from tipi_references import F64, as_np, problem

from pitorch.optim.tipi import TiPI


def tipi_loop(C, h, model, sensors, *, tau, lr, impl, **kw):
    Cp, hp = torch.nn.Parameter(C.clone()), torch.nn.Parameter(h.clone())
    opt = TiPI([Cp, hp], lr, model=model, tau=tau, impl=impl, **kw)
    for s in sensors:
        opt.step(s)
    return Cp.detach().numpy(), hp.detach().numpy()


@pytest.mark.parametrize("impl", ["torch", "numpy"])
@pytest.mark.parametrize("tau", [2, 3])
def test_tipi_runs_as_pimax_cpp(tau, impl):
    """τ = 2: TiPI is pimax.cpp's loop to rounding. τ = 3: so it is with the two documented τ ≥ 3 conventions
    switched into the port, and without them the two part (the conventions are real, and this test sees them)."""
    C, h, model, sensors = problem(m=2, n=3, T=40, seed=3)
    kw = dict(tau=tau, lr=5.0)                 # a rate at which C moves by ~1e-3 per step: g′'s C matters
    got = tipi_loop(C, h, model, sensors, impl=impl, **kw)
    want = pimax_loop(C, h, model, sensors, current_L=tau > 2, start_C=tau > 2, **kw)
    for x, w in zip(got, want, strict=True):
        np.testing.assert_allclose(x, w, rtol=1e-11, atol=1e-13)
    assert np.abs(got[0] - as_np(C)).max() > 1e-2        # C moved: the agreement is not that of a still C
    if tau > 2:
        literal = pimax_loop(C, h, model, sensors, **kw)
        assert np.abs(literal[0] - got[0]).max() > 1e-9


@pytest.mark.parametrize("impl", ["torch", "numpy"])
@pytest.mark.parametrize("tau", [2, 3])
def test_recompute_g_false_takes_the_emitted_actions_g_prime(tau, impl):
    """``recompute_g=False`` (g′ = 1.05 − a² of the emitted actions, whose C is one update older) is the port with
    that g′; and it parts from pimax.cpp's by more than rounding on the same stream, so the test above can tell
    the two apart."""
    C, h, model, sensors = problem(m=2, n=3, T=40, seed=3)
    kw = dict(tau=tau, lr=5.0)
    port = dict(current_L=tau > 2, start_C=tau > 2)
    got = tipi_loop(C, h, model, sensors, impl=impl, recompute_g=False, **kw)
    old = pimax_loop(C, h, model, sensors, emitted_g=True, **port, **kw)
    for x, w in zip(got, old, strict=True):
        np.testing.assert_allclose(x, w, rtol=1e-11, atol=1e-13)
    new = pimax_loop(C, h, model, sensors, **port, **kw)
    assert np.abs(new[0] - old[0]).max() > 1e-7


def test_recompute_g_must_be_a_bool():
    C, h, model, _ = problem()
    with pytest.raises(ValueError, match="Invalid recompute_g flag: 1"):
        TiPI([torch.nn.Parameter(C), torch.nn.Parameter(h)], model=model, recompute_g=1)


@pytest.mark.parametrize("flag", [True, False])
def test_a_state_dict_carries_recompute_g_and_one_made_before_it_resumes_its_own_convention(flag):
    """A state_dict's recompute_g is the one restored (torch restores a group's hyperparameters with it); a
    state_dict saved before the flag existed was made with g′ of the emitted actions, and resumes with it."""
    C, h, model, sensors = problem()
    Cp, hp = torch.nn.Parameter(C.clone()), torch.nn.Parameter(h.clone())
    opt = TiPI([Cp, hp], model=model, recompute_g=flag)
    opt.step(sensors[0])
    saved = opt.state_dict()
    other = TiPI([Cp, hp], model=model, recompute_g=not flag)
    other.load_state_dict(saved)
    assert other.param_groups[0]["recompute_g"] is flag
    del saved["param_groups"][0]["recompute_g"]
    other.load_state_dict(saved)
    assert other.param_groups[0]["recompute_g"] is False


def test_the_buffered_z_of_lag_one_is_the_current_controllers():
    """After a step, ``state["z"][1]`` is C s_{t−1} + h with the C, h that the step started from, and
    ``state["z"][0]`` is C s_t + h with them (the pre-activation of the action emitted at t)."""
    C, h, model, sensors = problem(m=2, n=3, T=6, seed=1)
    Cp, hp = torch.nn.Parameter(C.clone()), torch.nn.Parameter(h.clone())
    opt = TiPI([Cp, hp], 5.0, model=model, tau=2, impl="torch")
    for k, s in enumerate(sensors):
        C_before, h_before = Cp.detach().clone(), hp.detach().clone()
        opt.step(s)
        z = opt.state[Cp]["z"]
        torch.testing.assert_close(z[0], s @ C_before.T + h_before, rtol=0, atol=1e-15)
        if k >= 1:
            torch.testing.assert_close(z[1], sensors[k - 1] @ C_before.T + h_before, rtol=0, atol=1e-15)
    assert not torch.equal(Cp.detach(), C.to(F64))
