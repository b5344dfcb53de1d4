"""pitorch.optim.tipi, tipi_numpy, tipi_update: the contracts the mutation pass found untested (issue 17).

The reference is the rule of docs/design.md ("TiPI", steps 1-6; Martius, Der and Ay 2013; LpzRobots' pimax.cpp)
written out below in NumPy for B robots, one robot and one lag at a time, and the optimizer's loop around it
(buffer s, a = tanh(C s + h), z and ξ_t = s_t − (A a_{t−1} + S s_{t−1} + b), ξ = 0 at the first step; update C, h
once τ + 1 steps are in). The tests check against it the paths and arguments the other test files leave out
(stacked members, non-default hyperparameters on the torch path, mixed dtypes, model objects changed between
steps), and the exact wording of the errors.
"""

import re

import numpy as np
import pytest
import torch

import pitorch.small as small_paths
from pitorch.optim import TiPI
from pitorch.optim.tipi import tipi_update
from pitorch.optim.tipi_update import _check_buffer

F64, F32 = torch.float64, torch.float32
INF = float("inf")


# -- the rule written out -------------------------------------------------------------------------------------

def ref_update(C, h, A, S, s, a, z, xi, Sigma, *, lr=0.1, sense=1.0, damping=1e-5, native=1.2, metric=True,
               cov_rate=0.01, bias_factor=1.0, clip_C=0.015, clip_h=0.05, clip_damp=0.05, clip_delta=0.1):
    """Steps 1-6 for B robots (buffers (τ, B, ·), lag 0 = now): returns ΔC, Δh, Σ, δs_t."""
    tau, B = s.shape[:2]
    m, n = C.shape
    gp = 1.05 - np.tanh(z) ** 2

    def L(lag, b):                                       # L_{t−lag} = A diag(g′) C + S of robot b
        return A @ np.diag(gp[lag, b]) @ C + S

    ds = np.zeros((tau, B, n))
    du = np.zeros((tau, B, n))
    for b in range(B):
        ds[tau - 1, b] = xi[tau - 1, b]
        for lag in range(tau - 2, -1, -1):
            ds[lag, b] = L(lag + 1, b) @ ds[lag + 1, b] + xi[lag, b]
    ds[0] = np.clip(ds[0], -clip_delta, clip_delta)
    Sigma = Sigma + cov_rate * (sum(np.outer(x, x) for x in ds[0]) / B - Sigma)
    for b in range(B):
        du[1, b] = np.linalg.solve(Sigma + 1e-4 * np.eye(n), ds[0, b])
        for lag in range(2, tau):
            du[lag, b] = L(lag, b).T @ du[lag - 1, b]
    dC, dh = np.zeros((m, n)), np.zeros(m)
    if lr == 0:
        return dC, dh, Sigma, ds[0]
    eps = lr / (100 * (tau - 1))
    for lag in range(1, tau):
        XC, Xh = np.zeros((m, n)), np.zeros(m)
        for b in range(B):
            g = gp[lag, b]
            mu = g * (A.T @ du[lag, b])
            rho = 2 * sense * (C @ ds[lag, b]) * mu
            w = 1 / g ** 2 if metric else np.ones(m)
            XC += np.diag(w) @ (np.outer(mu, ds[lag, b]) - np.outer(rho * a[lag, b], s[lag, b]))
            Xh += w * rho * a[lag, b]
        dC += np.clip(eps * XC / B, -clip_C, clip_C)
        dh += np.clip(-eps * bias_factor * Xh / B, -clip_h, clip_h)
    if damping:
        dC += np.clip(damping * (native * np.eye(m, n) - (C + dC)) ** 3, -clip_damp, clip_damp)
    return dC, dh, Sigma, ds[0]


def _np(x):
    return (x.detach().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)).astype(np.float64)


def ref_run(C, h, model, sensors, *, tau=2, **hyper):
    """The optimizer's loop around :func:`ref_update` for a fixed model (A, S, b): C, h, Σ, ξ buffer at the end."""
    C, h, A, S, b = (_np(x) for x in (C, h, *model))
    m, n = C.shape
    B = sensors[0].shape[0]
    buf = {k: np.zeros((tau, B, d)) for k, d in (("s", n), ("a", m), ("z", m), ("xi", n))}
    Sigma = 0.01 * np.eye(n)
    for t, s in enumerate(sensors):
        s = _np(s)
        z = s @ C.T + h
        xi = s - (buf["a"][0] @ A.T + buf["s"][0] @ S.T + b) if t >= 1 else np.zeros_like(s)
        for k, new in (("s", s), ("a", np.tanh(z)), ("z", z), ("xi", xi)):
            buf[k] = np.concatenate([new[None], buf[k][:-1]])
        if t + 1 >= tau + 1:
            dC, dh, Sigma, _ = ref_update(C, h, A, S, buf["s"], buf["a"], buf["z"], buf["xi"], Sigma, **hyper)
            C, h = C + dC, h + dh
    return C, h, Sigma, buf["xi"]


def _problem(m=2, n=2, B=1, T=8, seed=0):
    """C (m, n), h, a model (A, S, b) with b ≠ 0, and T sensor batches (B, n), all float64."""
    g = torch.Generator().manual_seed(seed)
    C = 0.9 * torch.eye(m, n, dtype=F64) + 0.3 * torch.randn(m, n, dtype=F64, generator=g)
    h = 0.1 * torch.randn(m, dtype=F64, generator=g)
    A = torch.eye(n, m, dtype=F64) + 0.3 * torch.randn(n, m, dtype=F64, generator=g)
    S = 0.2 * torch.randn(n, n, dtype=F64, generator=g)
    b = 0.1 * torch.randn(n, dtype=F64, generator=g)
    sensors = [0.5 * torch.randn(B, n, dtype=F64, generator=g) for _ in range(T)]
    return C, h, (A, S, b), sensors


def _opt(C, h, model, **kw):
    Cp, hp = torch.nn.Parameter(C.clone()), torch.nn.Parameter(h.clone())
    return Cp, hp, TiPI([Cp, hp], model=model, **kw)


class _Model:
    """A forward model object with attributes A, S, b (as models.LinearForwardModel has)."""

    def __init__(self, A, S, b):
        self.A, self.S, self.b = A.clone(), S.clone(), b.clone()


@pytest.fixture(params=["small", "torch"])
def path(request, monkeypatch):
    """Run the optimizer on its NumPy path for one small learner, or on the torch path (size limit 0)."""
    monkeypatch.setattr(small_paths, "SMALL_ROWS", 4 if request.param == "small" else 0)
    monkeypatch.setitem(TiPI.__init__.__kwdefaults__, "impl", "numpy" if request.param == "small" else "torch")
    return request.param


def _took(opt, path):
    assert (opt._np_buffers is not None) == (path == "small"), "the step did not take the path asked for"


# -- tipi_update ----------------------------------------------------------------------------------------------

def test_tipi_update_takes_gp_in_place_of_the_tanh_of_z():
    """gp = g′(z) given: z is then not read (the optimizer passes 1.05 − a² of its buffered a = tanh z)."""
    C, h, (A, S, _), sensors = _problem(B=3, T=3)
    s = torch.stack(sensors)
    z = s @ C.T + h
    xi = 0.05 * torch.flip(s, [0])
    Sigma = 0.01 * torch.eye(2, dtype=F64)
    hyper = dict(lr=3.0, damping=0.01)
    got = tipi_update(C, h, A, S, s, torch.tanh(z), torch.zeros_like(z), xi, Sigma,
                      gp=1.05 - torch.tanh(z) ** 2, **hyper)
    want = ref_update(*(x.numpy() for x in (C, h, A, S, s, torch.tanh(z), z, xi, Sigma)), **hyper)
    for x, w in zip(got, want, strict=True):
        np.testing.assert_allclose(x.numpy(), w, rtol=1e-12, atol=1e-15)


def test_tipi_update_names_a_sensor_buffer_of_the_wrong_width():
    C, h, (A, S, _), _ = _problem()
    s = torch.zeros(2, 1, 3, dtype=F64)
    a = z = torch.zeros(2, 1, 2, dtype=F64)
    with pytest.raises(ValueError) as info:
        tipi_update(C, h, A, S, s, a, z, torch.zeros(2, 1, 2, dtype=F64), torch.eye(2, dtype=F64))
    assert str(info.value) == "s must be a tensor of shape (2, 1, 2), got (2, 1, 3)"


def test_check_buffer_writes_a_free_dimension_as_a_question_mark():
    x = torch.zeros(5, 3)
    assert _check_buffer(x, "q", (None, 3)) is x
    with pytest.raises(ValueError) as info:
        _check_buffer(torch.zeros(5, 2), "q", (None, 3))
    assert str(info.value) == "q must be a tensor of shape ('?', 3), got (5, 2)"


def test_tipi_update_and_the_torch_path_make_no_tensor_on_the_default_device(monkeypatch):
    """Σ + λ 1, C_native, Σ₀, the step counter and a missing b follow C (CPU), not torch's default device
    (``meta`` here): the same numbers as under the usual default."""
    monkeypatch.setattr(small_paths, "SMALL_ROWS", 0)
    monkeypatch.setitem(TiPI.__init__.__kwdefaults__, "impl", "torch")
    C, h, (A, S, _), sensors = _problem(B=2, T=4)
    s = torch.stack(sensors[:3])
    z = s @ C.T + h
    args = (C, h, A, S, s, torch.tanh(z), z, 0.05 * s, 0.01 * torch.eye(2, dtype=F64))
    want = ref_update(*(x.numpy() for x in args), damping=0.5)
    with torch.device("meta"):
        got = tipi_update(*args, damping=0.5)
        Cp, hp, opt = _opt(C, h, (A, S), damping=0.5)       # (A, S): b = 0 is made by the optimizer
        for x in sensors:
            opt.step(x)
    for x, w in zip(got, want, strict=True):
        np.testing.assert_allclose(x.numpy(), w, rtol=1e-12, atol=1e-15)
    rC, rh, rSigma, _ = ref_run(C, h, (A, S, torch.zeros(2, dtype=F64)), sensors, damping=0.5)
    np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(opt.state[Cp]["Sigma"].numpy(), rSigma, rtol=1e-12, atol=1e-15)
    assert opt.state[Cp]["step"].device.type == "cpu" and int(opt.state[Cp]["step"]) == 4


# -- TiPI: the documented defaults and the constructor's checks --------------------------------------------------

def test_constructor_keeps_the_documented_defaults():
    """The defaults of the docstring (LpzRobots' pimax.cpp): ε_C 0.1, τ 2, α 1, d 1e-5, native 1.2, the metric,
    ε_Σ 0.01, f_h 1 and the clip radii 0.015 (ΔC), 0.05 (Δh), 0.05 (damping), 0.1 (δs_t)."""
    C, h, model, _ = _problem()
    _, _, opt = _opt(C, h, model)
    group = {k: v for k, v in opt.param_groups[0].items() if k != "params"}
    want = dict(lr=0.1, tau=2, sense=1.0, damping=1e-5, native=1.2, metric=True, cov_rate=0.01, bias_factor=1.0,
                clip_C=0.015, clip_h=0.05, clip_damp=0.05, clip_delta=0.1)
    assert {k: group[k] for k in want} == want


def _params(C=None, h=None):
    C = torch.eye(2, dtype=F64) if C is None else C
    h = torch.zeros(C.shape[:-1], dtype=C.dtype) if h is None else h
    return [C, h]


MODEL = (torch.eye(2, dtype=F64), 0.1 * torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64))
STACKED = tuple(torch.stack([x, x]) for x in MODEL)


@pytest.mark.parametrize(("params", "kwargs", "message"), [
    (_params(), dict(impl="fused"), "Invalid impl: 'fused' (expected one of 'auto', 'torch', 'numpy')"),
    (_params(torch.eye(2, dtype=F64).expand(2, 2, 2).clone()), dict(impl="numpy", model=STACKED),
     "Invalid impl: 'numpy' runs one learner (C of shape (m, n) or (1, m, n)) on the CPU in float32 or float64; "
     "got C of shape (2, 2, 2), torch.float64 on cpu"),
    (_params(), dict(lr=torch.tensor([0.1, 0.2], dtype=F64)),
     "Invalid learning rate: one rate per member needs C of shape (P, m, n) with P = 2, got C of shape (2, 2)"),
    (_params(), dict(check_finite=1), "Invalid check_finite flag: 1"),
    (_params(), dict(bias_factor=-1.0), "Invalid bias_factor: -1.0 (expected a number >= 0.0)"),
    (_params(), dict(model=None), "Invalid model: TiPI needs model= (the forward model's A, S, b)"),
    (_params()[:1], {}, "Invalid params: TiPI needs params=[C, h] (one group, C of shape (m, n) then h of shape "
                        "(m,)), got parameter shapes [[(2, 2)]]"),
    (_params(torch.zeros(0, 2, dtype=F64)), {}, "Invalid params: the first parameter must be the controller matrix "
                                                "C of shape (m, n), or (P, m, n) for P members, got shape (0, 2) "
                                                "and dtype torch.float64"),
    (_params(torch.zeros(2, 0, dtype=F64)), {}, "Invalid params: the first parameter must be the controller matrix "
                                                "C of shape (m, n), or (P, m, n) for P members, got shape (2, 0) "
                                                "and dtype torch.float64"),
    (_params(torch.eye(2, dtype=torch.int64)), {}, "Invalid params: the first parameter must be the controller "
                                                   "matrix C of shape (m, n), or (P, m, n) for P members, got shape "
                                                   "(2, 2) and dtype torch.int64"),
    (_params(h=torch.zeros(2, dtype=F32)), {}, "Invalid params: the second parameter must be the bias h of shape "
                                               "(2,) with C's dtype torch.float64, got shape (2,) and dtype "
                                               "torch.float32"),
    (_params(torch.zeros(2, 2, 2, 2, dtype=F64)), dict(model=STACKED),
     "Invalid params: the first parameter must be the controller matrix C of shape (m, n), or (P, m, n) for P "
     "members, got shape (2, 2, 2, 2) and dtype torch.float64"),
    (_params(torch.zeros(2, 2, 0, dtype=F64)), dict(model=STACKED),
     "Invalid params: the first parameter must be the controller matrix C of shape (m, n), or (P, m, n) for P "
     "members, got shape (2, 2, 0) and dtype torch.float64"),
    (_params(torch.eye(2, dtype=F64).expand(2, 2, 2).clone(), torch.zeros(2, 3, dtype=F64)),
     dict(model=STACKED),
     "Invalid params: the second parameter must be the bias h of shape (P, 2,) with C's dtype torch.float64, got "
     "shape (2, 3) and dtype torch.float64"),
    (_params(torch.eye(2, dtype=F64).expand(2, 2, 2).clone()), dict(model=STACKED,
                                                                    lr=torch.tensor([0.1, -1.0], dtype=F64)),
     "Invalid learning rate: every member's value must be finite and >= 0.0, got [0.1, -1.0]"),
], ids=lambda x: re.sub(r"\W+", "-", str(x))[:40].strip("-") if isinstance(x, str) else None)
def test_constructor_errors_in_full(params, kwargs, message):
    kwargs = {"model": MODEL, **kwargs}
    with pytest.raises(ValueError) as info:
        TiPI(params, **kwargs)
    assert str(info.value) == message


def test_constructor_accepts_one_motor_one_sensor_and_a_full_covariance_rate():
    """C of shape (1, 2) and (2, 1) are controllers; ε_Σ = 1 is in [0, 1] and makes Σ the batch's ⟨δs_t δs_tᵀ⟩."""
    for m, n in ((1, 2), (2, 1)):
        C, h, model, sensors = _problem(m=m, n=n, T=4)
        Cp, hp, opt = _opt(C, h, model, cov_rate=1.0, lr=2.0)
        for s in sensors:
            opt.step(s)
        rC, rh, rSigma, _ = ref_run(C, h, model, sensors, cov_rate=1.0, lr=2.0)
        np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(hp.detach().numpy(), rh, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(opt.state[Cp]["Sigma"].numpy(), rSigma, rtol=1e-12, atol=1e-15)


# -- TiPI: the forward model ------------------------------------------------------------------------------------

class _OnlyA:
    def __init__(self):
        self.A = torch.eye(2, dtype=F64)

    def __repr__(self):
        return "OnlyA()"


class _NoBias:
    def __init__(self, A, S):
        self.A, self.S = A, S


@pytest.mark.parametrize(("model", "message"), [
    (_OnlyA(), "Invalid model: OnlyA() (expected an object with attributes A (or V), S (or T) and b, or a "
               "zero-argument callable returning (A, S, b))"),
    (lambda: torch.eye(3, dtype=F64), "Invalid model: it gave 1 matrices, expected (A, S, b) or (A, S)"),
    ((np.eye(2), MODEL[1], MODEL[2]), "model A must be a floating tensor, got ndarray"),
    ((MODEL[0], torch.eye(2, dtype=torch.int64), MODEL[2]), "model S must be a floating tensor, got torch.int64"),
    ((MODEL[0], MODEL[1], torch.tensor([0.0, float("nan")], dtype=F64)), "model b must be finite, found NaN or inf"),
    ((MODEL[0], torch.zeros(2, dtype=F64)), "model S must have shape (2, 2) for C of shape (2, 2), got (2,)"),
], ids=["no-S", "one-matrix", "A-ndarray", "S-int", "b-nan", "S-1d-no-b"])
def test_model_errors_in_full(model, message):
    with pytest.raises(ValueError) as info:
        TiPI(_params(), model=model)
    assert str(info.value) == message


def test_model_without_b_means_b_zero_and_other_dtypes_are_converted(path):
    """An object with A and S only: b = 0 (both paths); a float32 model for a float64 controller is converted
    to float64 (the rule in float64 on the float32 values)."""
    B = 1 if path == "small" else 3
    C, h, (A, S, b), sensors = _problem(B=B, T=5)
    for model, ref in (((_NoBias(A, S)), (A, S, 0 * b)), ((A.float(), S.float(), b.float()), None)):
        Cp, hp, opt = _opt(C, h, model, lr=2.0)
        for s in sensors:
            opt.step(s)
        _took(opt, path)
        ref = ref or tuple(x.float().double() for x in (A, S, b))
        rC, rh, rSigma, rxi = ref_run(C, h, ref, sensors, lr=2.0)
        np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(hp.detach().numpy(), rh, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(opt.state[Cp]["xi"].numpy(), rxi, rtol=1e-12, atol=1e-14)


def test_missing_b_is_made_in_the_controllers_dtype(monkeypatch):
    """A model (A, S) for a float32 controller under a float64 default dtype: b = 0 is float32 like C, so ξ and
    the other buffers stay float32 (torch path, where a float64 b would promote them)."""
    monkeypatch.setattr(small_paths, "SMALL_ROWS", 0)
    monkeypatch.setitem(TiPI.__init__.__kwdefaults__, "impl", "torch")
    C, h, (A, S, b), sensors = _problem(B=2, T=4)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(F64 if previous == F32 else F32)
    try:
        other = torch.get_default_dtype()
        Cp, hp, opt = _opt(C.float(), h.float(), (A.float(), S.float()))
        for s in sensors:
            opt.step(s.float())
    finally:
        torch.set_default_dtype(previous)
    assert other != F32
    assert {k: v.dtype for k, v in opt.state[Cp].items() if k != "step"} == dict.fromkeys(
        ("s", "a", "z", "xi", "delta_s", "Sigma"), F32)
    rC, rh, _, rxi = ref_run(C.float(), h.float(), (A.float(), S.float(), 0 * b), [s.float() for s in sensors])
    np.testing.assert_allclose(opt.state[Cp]["xi"].numpy(), rxi, rtol=1e-5, atol=1e-6)


def test_check_finite_false_skips_the_model_test(path):
    """check_finite=False: a model with NaN is accepted at construction and at every step (the NaN propagates)."""
    nan_A = MODEL[0].clone()
    nan_A[0, 1] = float("nan")
    B = 1 if path == "small" else 5
    C, h, opt = _opt(torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64), (nan_A, MODEL[1], MODEL[2]),
                     check_finite=False)
    for _ in range(2):
        opt.step(torch.full((B, 2), 0.3, dtype=F64))
    _took(opt, path)
    assert bool(torch.isnan(opt.state[C]["xi"][0]).any())


# -- TiPI: members --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("lr", ["per-member", "one-float"])
def test_members_equal_the_rule_member_by_member(lr):
    """P = 2 stacked learners (m = 2, n = 4, B = 3, τ = 3, each with its own model, b ≠ 0): each member's C, h,
    Σ and buffers against the loop written out for it alone; a float ε_C is every member's."""
    P, m, n, B, T, tau = 2, 2, 4, 3, 6, 3
    probs = [_problem(m=m, n=n, B=B, T=T, seed=10 + p) for p in range(P)]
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

    C, h, opt = _opt(torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64), MODEL)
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
    C, h, model, sensors = _problem(B=B, T=5)
    f32 = [s.float() for s in sensors]
    Cp, hp, opt = _opt(C, h, model, lr=2.0)
    for s in f32:
        opt.step(s)
    _took(opt, path)
    rC, rh, _, _ = ref_run(C, h, model, [s.double() for s in f32], lr=2.0)
    np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(hp.detach().numpy(), rh, rtol=1e-12, atol=1e-14)
    message = "Invalid s: it must be finite, found NaN or inf in the sensor batch"
    _, _, opt32 = _opt(C.float(), h.float(), tuple(x.float() for x in model))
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
    _took(opt, path)
    C, h, model, sensors = _problem(m=2, n=3, B=B, T=2)           # m ≠ n: a is (B, m)
    Cp, hp, opt = _opt(C, h, model)
    s = sensors[0]
    opt.step(s, torch.tanh(s @ C.T + h))
    with pytest.raises(ValueError) as info:
        opt.step(s, s)
    assert str(info.value) == f"Invalid a: expected a tensor of shape ({B}, 2), got ({B}, 3)"
    _took(opt, path)


@pytest.mark.parametrize("impl", ["torch", "numpy"])
def test_every_hyperparameter_is_used_by_each_implementation(impl):
    """Each implementation (B = 5) with ε_Σ, native, and the clips of ΔC, Δh, the damping and δs_t away from their
    defaults, each clip active: the rule written out with the same values."""
    hyper = dict(lr=40.0, tau=3, sense=0.7, damping=3.0, native=0.8, metric=False, cov_rate=0.3, bias_factor=0.6,
                 clip_C=0.004, clip_h=0.003, clip_damp=0.002, clip_delta=0.05, impl=impl)
    C, h, model, sensors = _problem(m=2, n=3, B=5, T=6, seed=4)
    Cp, hp, opt = _opt(C, h, model, **hyper)
    for s in sensors:
        opt.step(s)
    _took(opt, "small" if impl == "numpy" else "torch")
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
    C, h, (A, S, b), sensors = _problem(B=B, T=2)
    Cp, hp, opt = _opt(C, h, (A, S, b))
    opt.step(sensors[0])
    _took(opt, path)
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
    C, h, model, sensors = _problem(B=B, T=4)
    Cp, hp, opt = _opt(C, h, model)
    for s in sensors:
        opt.step(s)
    _took(opt, path)
    Sigma = opt.state[Cp]["Sigma"].clone()
    opt.reset_buffers()
    opt.reset_buffers()
    assert set(opt.state[Cp]) == {"Sigma"}
    assert torch.equal(opt.state[Cp]["Sigma"], Sigma)


def test_a_changed_tau_is_named_with_the_buffers_window(path):
    B = 1 if path == "small" else 5
    C, h, model, sensors = _problem(B=B, T=2)
    Cp, hp, opt = _opt(C, h, model, tau=3)
    opt.step(sensors[0])
    opt.param_groups[0]["tau"] = 2
    with pytest.raises(ValueError) as info:
        opt.step(sensors[1])
    assert str(info.value) == (f"Invalid s: the buffers hold tau=3 steps of B={B} robots, got B={B} with tau=2; "
                               f"call reset_buffers() to start a new window")
    _took(opt, path)


def test_small_path_updates_the_state_tensors_in_place():
    """After its first private copy the small path writes into the state's tensors: a reference kept to
    state[C]["Sigma"] (or s) follows the steps, as the docstring says."""
    C, h, model, sensors = _problem(B=1, T=8)
    Cp, hp, opt = _opt(C, h, model, lr=2.0)
    opt.step(sensors[0])
    _took(opt, "small")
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
    Σ and LAPACK's info (1: the first pivot is zero)."""
    B = 1 if path == "small" else 5
    C, h, model, sensors = _problem(B=B, T=3)
    Cp, hp, opt = _opt(C.to(dtype), h.to(dtype), tuple(x.to(dtype) for x in model), cov_rate=0.0)
    Sigma = np.diag(np.full(2, -1e-4, dtype=np.dtype(str(dtype).split(".")[1])))
    opt.state[Cp]["Sigma"] = torch.from_numpy(Sigma.copy())
    opt.step(sensors[0].to(dtype))
    opt.step(sensors[1].to(dtype))
    with pytest.raises(torch.linalg.LinAlgError) as info:
        opt.step(sensors[2].to(dtype))
    _took(opt, path)
    if path == "small":
        assert str(info.value) == f"TiPI: Sigma + 0.0001 * 1 is singular (LAPACK gesv info 1); Sigma = {Sigma.tolist()}"


# -- the small path's views of the model, C and h ---------------------------------------------------------------------

def test_small_path_follows_each_model_tensor_replaced():
    """A model object whose A, S, b are replaced between steps, by a new tensor or by a view of the same storage
    read differently (A.T, S.T, a stride-0 b): ξ_t of each step against s_t − (A a_{t−1} + S s_{t−1} + b)
    with the model as it is at that step."""
    C, h, (A, S, b), sensors = _problem(B=1, T=8, seed=3)
    model = _Model(A, S, b)
    Cp, hp, opt = _opt(C, h, model, lr=0.0)                  # lr 0: C, h stay, a_t = tanh(C s_t + h)
    changes = [lambda: setattr(model, "A", model.A.T), lambda: setattr(model, "S", model.S.T),
               lambda: setattr(model, "b", torch.as_strided(model.b, (2,), (0,))),
               lambda: setattr(model, "S", 0.5 * model.S), lambda: setattr(model, "A", model.A + 0.1),
               lambda: setattr(model, "b", model.b + 0.2), lambda: None]
    opt.step(sensors[0])
    for t, change in enumerate(changes, start=1):
        change()
        opt.step(sensors[t])
        a_prev = np.tanh(sensors[t - 1].numpy() @ C.numpy().T + h.numpy())
        want = sensors[t].numpy() - (a_prev @ model.A.numpy().T + sensors[t - 1].numpy() @ model.S.numpy().T
                                     + model.b.numpy())
        np.testing.assert_allclose(opt.state[Cp]["xi"][0].numpy(), want, rtol=1e-13, atol=1e-15, err_msg=str(t))
    _took(opt, "small")


@pytest.mark.parametrize(("name", "value", "message"), [
    ("A", torch.eye(2, dtype=torch.int64), "model A must be a floating tensor, got torch.int64"),
    ("A", [[1.0, 0.0], [0.0, 1.0]], "model A must be a floating tensor, got list"),
    ("ASb", torch.ones(2, 2, dtype=torch.int64), "model A must be a floating tensor, got torch.int64"),
    ("A", torch.zeros(3, 2, dtype=F64), "model A must have shape (2, 2) for C of shape (2, 2), got (3, 2)"),
    ("S", torch.zeros(2, 3, dtype=F64), "model S must have shape (2, 2) for C of shape (2, 2), got (2, 3)"),
    ("b", torch.zeros(3, dtype=F64), "model b must have shape (2,) for C of shape (2, 2), got (3,)"),
], ids=["A-int", "A-list", "all-int", "A-shape", "S-shape", "b-shape"])
def test_small_path_checks_a_model_object_changed_after_construction(name, value, message):
    C, h, model, sensors = _problem(B=1, T=2)
    obj = _Model(*model)
    Cp, hp, opt = _opt(C, h, obj)
    opt.step(sensors[0])
    for x in name:                                           # "ASb": all three, S (2, 2) and b (2,) of ints
        setattr(obj, x, value[0] if x == "b" and name == "ASb" else value)
    with pytest.raises(ValueError) as info:
        opt.step(sensors[1])
    assert str(info.value) == message
    _took(opt, "small")


class _VSb:
    def __init__(self, V, S, b):
        self.V, self.S, self.b = V, S, b


def test_small_path_takes_a_model_that_calls_a_V():
    """An object with V (for A), S and b, as the docstring allows, on the small path."""
    C, h, (A, S, b), sensors = _problem(B=1, T=5)
    Cp, hp, opt = _opt(C, h, _VSb(A, S, b), lr=2.0)
    for s in sensors:
        opt.step(s)
    _took(opt, "small")
    rC, rh, _, _ = ref_run(C, h, (A, S, b), sensors, lr=2.0)
    np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(hp.detach().numpy(), rh, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("which", ["C", "h"])
def test_small_path_follows_new_storage_of_c_or_h_alone(which):
    """C (or h) alone gets new storage between steps (``p.data = p.data.clone()``): the updates land in it."""
    C, h, model, sensors = _problem(B=1, T=8)
    Cp, hp, opt = _opt(C, h, model, lr=2.0, damping=0.01)
    for t, s in enumerate(sensors):
        opt.step(s)
        if t == 4:
            p = Cp if which == "C" else hp
            p.data = p.data.clone()
    _took(opt, "small")
    rC, rh, _, _ = ref_run(C, h, model, sensors, lr=2.0, damping=0.01)
    np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(hp.detach().numpy(), rh, rtol=1e-12, atol=1e-14)
