"""pitorch.optim.TiPI steps against the rule written out in NumPy: members, hooks and closures, the sensor
batch and the action, the buffers, the state and reset, for each implementation."""

import numpy as np
import pytest
import torch
from tipi_references import F32, F64, INF, MODEL, make_opt, problem, ref_run, took

from pitorch.optim import TiPI

# -- TiPI: members --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("lr", ["per-member", "one-float"])
def test_members_equal_the_rule_member_by_member(lr):
    """P = 2 stacked learners (m = 2, n = 4, B = 3, τ = 3, each with its own model, b ≠ 0): each member's C, h,
    Σ and buffers against the loop written out for it alone; a float ε_C is every member's."""
    P, m, n, B, T, tau = 2, 2, 4, 3, 6, 3
    probs = [problem(m=m, n=n, B=B, T=T, seed=10 + p) for p in range(P)]
    lrs = [2.0, 0.0] if lr == "per-member" else [2.0, 2.0]
    Cs = torch.stack([p[0] for p in probs])
    hs = torch.stack([p[1] for p in probs])
    model = tuple(torch.stack([p[2][i] for p in probs]) for i in range(3))
    Cp, hp = torch.nn.Parameter(Cs.clone()), torch.nn.Parameter(hs.clone())
    opt = TiPI([Cp, hp], model=model, tau=tau, damping=0.01,
               lr=torch.tensor(lrs, dtype=F64) if lr == "per-member" else 2.0)
    assert opt.impl == "torch"
    for t in range(T):
        opt.step(torch.stack([p[3][t] for p in probs]))
        if t == 0:                                           # the buffers as made, before the first update
            assert {k: tuple(v.shape) for k, v in opt.state[Cp].items()} == {
                "s": (tau, P, B, n), "a": (tau, P, B, m), "z": (tau, P, B, m), "xi": (tau, P, B, n),
                "delta_s": (P, B, n), "Sigma": (P, n, n), "step": ()}
    state = opt.state[Cp]
    assert tuple(state["s"].shape) == (tau, P, B, n) and tuple(state["xi"].shape) == (tau, P, B, n)
    assert tuple(state["a"].shape) == tuple(state["z"].shape) == (tau, P, B, m)
    assert tuple(state["delta_s"].shape) == (P, B, n) and tuple(state["Sigma"].shape) == (P, n, n)
    for k, (C, h, mod, sensors) in enumerate(probs):
        rC, rh, rSigma, rxi = ref_run(C, h, mod, sensors, tau=tau, damping=0.01, lr=lrs[k])
        np.testing.assert_allclose(Cp[k].detach().numpy(), rC, rtol=1e-11, atol=1e-14)
        np.testing.assert_allclose(hp[k].detach().numpy(), rh, rtol=1e-11, atol=1e-14)
        np.testing.assert_allclose(state["Sigma"][k].numpy(), rSigma, rtol=1e-11, atol=1e-15)
        np.testing.assert_allclose(state["xi"][:, k].numpy(), rxi, rtol=1e-11, atol=1e-14)
    if lr == "per-member":
        assert torch.equal(Cp[1].detach(), Cs[1]), "ε_C = 0 switches that member off, damping included"


# -- TiPI.step: hooks, closure, the sensor batch, the action ---------------------------------------------------------

def test_step_runs_each_kind_of_hook_alone_and_returns_the_closures_value():
    """A pre hook alone, a post hook alone, a global pre hook alone each run; step returns the closure's value
    (None without one), and checks a, with and without hooks."""
    from torch.optim.optimizer import register_optimizer_step_pre_hook

    C, h, opt = make_opt(torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64), MODEL)
    s = torch.tensor([[0.3, -0.2]], dtype=F64)
    bad = torch.ones(1, 2, dtype=F64)
    calls = []
    assert opt.step(s) is None
    assert opt.step(s, closure=lambda: 2.5) == 2.5
    # a post hook does not run after a step that raised
    for name, register, runs in (("pre", opt.register_step_pre_hook, 2), ("post", opt.register_step_post_hook, 1),
                                 ("global pre", register_optimizer_step_pre_hook, 2)):
        handle = register(lambda *args, name=name: calls.append(name))
        try:
            assert opt.step(s, closure=lambda: 1.5) == 1.5
            with pytest.raises(ValueError, match=r"^Invalid a: it differs from tanh\(C s \+ h\) by up to "):
                opt.step(s, bad)
        finally:
            handle.remove()
        assert calls.count(name) == runs, name
    assert opt.step(s, closure=lambda: 3.5) == 3.5
    with pytest.raises(ValueError, match=r"^Invalid a: it differs from tanh\(C s \+ h\) by up to "):
        opt.step(s, bad)


def test_sensors_are_taken_in_the_controllers_dtype(path):
    """s of another dtype is converted to C's first: float32 s for a float64 C gives the steps of its float64
    values; a float64 s beyond float32's range is non-finite for a float32 C and refused; NaN is refused."""
    B = 1 if path == "small" else 3
    C, h, model, sensors = problem(B=B, T=5)
    f32 = [s.float() for s in sensors]
    Cp, hp, opt = make_opt(C, h, model, lr=2.0)
    for s in f32:
        opt.step(s)
    took(opt, path)
    rC, rh, _, _ = ref_run(C, h, model, [s.double() for s in f32], lr=2.0)
    np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(hp.detach().numpy(), rh, rtol=1e-12, atol=1e-14)
    message = "Invalid s: it must be finite, found NaN or inf in the sensor batch"
    _, _, opt32 = make_opt(C.float(), h.float(), tuple(x.float() for x in model))
    huge = torch.full((B, 2), 1e39, dtype=F64)
    nan = torch.full((B, 2), float("nan"), dtype=F64)
    for bad, o in ((huge, opt32), (nan, opt)):
        with pytest.raises(ValueError) as info:
            o.step(bad)
        assert str(info.value) == message


def test_action_is_checked_on_the_torch_path_and_compared_in_the_controllers_dtype(path):
    """a is compared with tanh(C s + h) after conversion to C's dtype: a float64 a beyond float32's range is
    inf for a float32 controller, and the message says so."""
    B = 1 if path == "small" else 5
    C = torch.nn.Parameter(torch.tensor([[0.8, -0.3], [0.2, 0.9]], dtype=F32))
    h = torch.nn.Parameter(torch.tensor([0.1, -0.2], dtype=F32))
    opt = TiPI([C, h], model=tuple(x.float() for x in MODEL))
    s = torch.full((B, 2), 0.4, dtype=F32)
    a = torch.tanh(s.double() @ C.detach().double().T + h.detach().double())
    opt.step(s, a)
    a[0, 0] = 1e39
    with pytest.raises(ValueError) as info:
        opt.step(s, a)
    assert str(info.value) == ("Invalid a: it differs from tanh(C s + h) by up to inf; pass the noiseless controller "
                               "output computed with the current C, h (or omit a)")
    took(opt, path)
    C, h, model, sensors = problem(m=2, n=3, B=B, T=2)           # m ≠ n: a is (B, m)
    Cp, hp, opt = make_opt(C, h, model)
    s = sensors[0]
    opt.step(s, torch.tanh(s @ C.T + h))
    with pytest.raises(ValueError) as info:
        opt.step(s, s)
    assert str(info.value) == f"Invalid a: expected a tensor of shape ({B}, 2), got ({B}, 3)"
    took(opt, path)


@pytest.mark.parametrize("impl", ["torch", "numpy"])
def test_every_hyperparameter_is_used_by_each_implementation(impl):
    """Each implementation (B = 5) with ε_Σ, native, and the clips of ΔC, Δh, the damping and δs_t away from their
    defaults, each clip active: the rule written out with the same values."""
    hyper = dict(lr=40.0, tau=3, sense=0.7, damping=3.0, native=0.8, metric=False, cov_rate=0.3, bias_factor=0.6,
                 clip_C=0.004, clip_h=0.003, clip_damp=0.002, clip_delta=0.05, impl=impl)
    C, h, model, sensors = problem(m=2, n=3, B=5, T=6, seed=4)
    Cp, hp, opt = make_opt(C, h, model, **hyper)
    for s in sensors:
        opt.step(s)
    took(opt, "small" if impl == "numpy" else "torch")
    del hyper["impl"]
    rC, rh, rSigma, rxi = ref_run(C, h, model, sensors, **hyper)
    np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(hp.detach().numpy(), rh, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(opt.state[Cp]["Sigma"].numpy(), rSigma, rtol=1e-12, atol=1e-15)
    for name in ("clip_C", "clip_h", "clip_damp", "clip_delta"):     # each clip is active: the run without it differs
        uC, uh, _, _ = ref_run(C, h, model, sensors, **{**hyper, name: INF})
        assert not (np.allclose(uC, rC, rtol=1e-9, atol=0) and np.allclose(uh, rh, rtol=1e-9, atol=0)), name


# -- TiPI: buffers, state and reset ---------------------------------------------------------------------------------

def test_first_step_buffers_a_zero_prediction_error(path):
    """ξ_0 = 0 (no previous step), with b ≠ 0; ξ_1 = s_1 − (A a_0 + S s_0 + b); an int64 step counter on the CPU."""
    B = 1 if path == "small" else 5
    C, h, (A, S, b), sensors = problem(B=B, T=2)
    Cp, hp, opt = make_opt(C, h, (A, S, b))
    opt.step(sensors[0])
    took(opt, path)
    state = opt.state[Cp]
    assert state["step"].dtype == torch.int64 and state["step"].device.type == "cpu"
    assert torch.count_nonzero(state["xi"]) == 0
    opt.step(sensors[1])
    a0 = np.tanh(sensors[0].numpy() @ C.numpy().T + h.numpy())
    want = sensors[1].numpy() - (a0 @ A.numpy().T + sensors[0].numpy() @ S.numpy().T + b.numpy())
    np.testing.assert_allclose(opt.state[Cp]["xi"][0].numpy(), want, rtol=1e-13, atol=1e-15)
    assert torch.count_nonzero(opt.state[Cp]["xi"][1]) == 0


def test_reset_buffers_leaves_only_sigma(path):
    """reset_buffers forgets s, a, z, ξ, δs and the step count (twice in a row too) and keeps Σ."""
    B = 1 if path == "small" else 5
    C, h, model, sensors = problem(B=B, T=4)
    Cp, hp, opt = make_opt(C, h, model)
    for s in sensors:
        opt.step(s)
    took(opt, path)
    Sigma = opt.state[Cp]["Sigma"].clone()
    opt.reset_buffers()
    opt.reset_buffers()
    assert set(opt.state[Cp]) == {"Sigma"}
    assert torch.equal(opt.state[Cp]["Sigma"], Sigma)


def test_a_changed_tau_is_named_with_the_buffers_window(path):
    B = 1 if path == "small" else 5
    C, h, model, sensors = problem(B=B, T=2)
    Cp, hp, opt = make_opt(C, h, model, tau=3)
    opt.step(sensors[0])
    opt.param_groups[0]["tau"] = 2
    with pytest.raises(ValueError) as info:
        opt.step(sensors[1])
    assert str(info.value) == (f"Invalid s: the buffers hold tau=3 steps of B={B} robots, got B={B} with tau=2; "
                               f"call reset_buffers() to start a new window")
    took(opt, path)


def test_small_path_updates_the_state_tensors_in_place():
    """After its first private copy the small path writes into the state's tensors: a reference kept to
    state[C]["Sigma"] (or s) follows the steps, as the docstring says."""
    C, h, model, sensors = problem(B=1, T=8)
    Cp, hp, opt = make_opt(C, h, model, lr=2.0)
    opt.step(sensors[0])
    took(opt, "small")
    held = {k: opt.state[Cp][k] for k in ("Sigma", "s", "xi")}
    for s in sensors[1:]:
        opt.step(s)
    for k, x in held.items():
        assert opt.state[Cp][k] is x, k
    _, _, rSigma, rxi = ref_run(C, h, model, sensors, lr=2.0)
    np.testing.assert_allclose(held["Sigma"].numpy(), rSigma, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(held["xi"].numpy(), rxi, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_singular_sigma_raises_linalg_error(path, dtype):
    """Σ + λ 1 singular (Σ = −λ 1 in C's dtype, ε_Σ = 0 so that it stays): torch.linalg.LinAlgError on both
    paths, formed in C's dtype (in float32, f32(−1e-4) + f32(1e-4) is exactly 0); the small path's message names
    Σ and NumPy's reason (its LAPACK gesv found a zero pivot)."""
    B = 1 if path == "small" else 5
    C, h, model, sensors = problem(B=B, T=3)
    Cp, hp, opt = make_opt(C.to(dtype), h.to(dtype), tuple(x.to(dtype) for x in model), cov_rate=0.0)
    Sigma = np.diag(np.full(2, -1e-4, dtype=np.dtype(str(dtype).split(".")[1])))
    opt.state[Cp]["Sigma"] = torch.from_numpy(Sigma.copy())
    opt.step(sensors[0].to(dtype))
    opt.step(sensors[1].to(dtype))
    with pytest.raises(torch.linalg.LinAlgError) as info:
        opt.step(sensors[2].to(dtype))
    took(opt, path)
    if path == "small":
        assert str(info.value) == f"TiPI: Sigma + 0.0001 * 1 is singular (Singular matrix); Sigma = {Sigma.tolist()}"
