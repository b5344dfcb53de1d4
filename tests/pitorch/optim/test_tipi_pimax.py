"""pitorch.optim.TiPI beside a literal reading of LpzRobots' PiMax loop (selforg/controller/pimax.cpp, the
equations of ``step``, ``stepNoLearning`` and ``learn`` at georgmartius/lpzrobots 89cc518), with the forward
model held fixed, on the same sensor stream.

The port below keeps pimax.cpp's ring buffers indexed by time: ``a_buf[t]`` the action emitted at t,
``gs_buf[t−1]`` = g′(C s_{t−1} + h) computed at step t with the C, h of step t, ``L_buf[t−1]`` = A diag(gs) C + S
formed at step t, ``xi_buf[t]``; the window's δs_{t−l} = L_buf[t−l−1] δs_{t−l−1} + ξ_{t−l}, and C, h are
incremented lag after lag. Two of pitorch's documented conventions (docs/rules.md, "TiPI") differ from it for
τ ≥ 3 only, and can be switched into the port: L formed from the current C with the buffered g′
(``current_L``), and ρ taken with the C of the start of the step at every lag (``start_C``). The one convention
of the fill is pitorch's: the buffers fill from step 1 and the controller learns from step τ on.
"""

import numpy as np
import pytest
import torch
from tipi_references import F64, as_np, problem

from pitorch.optim.tipi import TiPI


def _clip(x, r):
    return np.clip(x, -r, r)


def pimax_loop(C, h, model, sensors, *, tau, lr, sense=1.0, damping=1e-5, native=1.2, current_L=False,
               start_C=False, emitted_g=False):
    """C and h after pimax.cpp's loop over ``sensors`` (one robot, each (1, n)) with the model (A, S, b) fixed.
    ``emitted_g`` takes g′ as 1.05 − a² of the emitted actions instead (this library's former convention)."""
    C, h, A, S, b = (as_np(x) for x in (C, h, *model))
    m, n = C.shape
    s_buf, a_buf, xi_buf, gs_buf, L_buf = {}, {}, {}, {}, {}
    Sigma = 0.01 * np.eye(n)
    C_native = native * np.eye(m, n)
    eps = lr / (100.0 * (tau - 1))
    for t, s_t in enumerate(sensors):
        s_buf[t] = as_np(s_t)[0]
        a_buf[t] = np.tanh(C @ s_buf[t] + h)                     # stepNoLearning: a_t with the C, h of now
        if t == 0:
            continue
        s, a_tm1 = s_buf[t - 1], a_buf[t - 1]
        xi_buf[t] = s_buf[t] - (A @ a_tm1 + b + S @ s)           # learn(): ξ_t
        z = C @ s + h                                            # z_{t−1} with the C, h of now
        gs_buf[t - 1] = 1.05 - (a_tm1 ** 2 if emitted_g else np.tanh(z) ** 2)
        L_buf[t - 1] = A @ (C * gs_buf[t - 1][:, None]) + S
        if t < tau:
            continue

        def L(k, C=C):
            return A @ (C * gs_buf[k][:, None]) + S if current_L else L_buf[k]

        ds = {tau: np.zeros(n)}
        for lag in range(tau - 1, -1, -1):
            ds[lag] = (L(t - lag - 1) @ ds[lag + 1] if lag < tau - 1 else 0.0) + xi_buf[t - lag]
        ds[0] = _clip(ds[0], 0.1)
        Sigma = Sigma + (np.outer(ds[0], ds[0]) - Sigma) * 0.01
        du = {1: np.linalg.solve(Sigma + 1e-4 * np.eye(n), ds[0])}
        for lag in range(2, tau):
            du[lag] = L(t - lag).T @ du[lag - 1]
        C_start = C.copy()
        for lag in range(1, tau):
            al, sl, gs = a_buf[t - lag], s_buf[t - lag], gs_buf[t - lag]
            dmu = (A.T @ du[lag]) * gs
            epsrel = ((C_start if start_C else C) @ ds[lag]) * dmu * 2 * sense
            metric = 1.0 / gs ** 2
            C = C + _clip((np.outer(dmu, ds[lag]) - np.outer(epsrel * al, sl)) * metric[:, None] * eps, 0.015)
            h = h + _clip(epsrel * al * metric * (-eps), 0.05)
        C = C + _clip((C_native - C) ** 3 * damping, 0.05)
    return C, h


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
