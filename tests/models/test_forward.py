"""models.forward.LinearForwardModel: construction, predict and closed_loop, the RLS and SGD updates written
out in NumPy as the module docstring states them, and a stacked model (one member or many); messages in full."""

import numpy as np
import pytest
import torch
from conftest import foreign_defaults
from oscillator_references import F32, F64, NU

from pitorch.models import LinearForwardModel

# ======================================= models.forward =======================================


def _ridge_np(xs, ys, lam, delta, W0):
    """W = (Σ_t λ^(T−1−t) X_tᵀ X_t + δ 1)⁻¹ (Σ_t λ^(T−1−t) X_tᵀ Y_t + δ W0): RLS with forgetting, written out."""
    T, p = len(xs), W0.shape[0]
    lhs, rhs = delta * np.eye(p), delta * W0
    for t, (x, y) in enumerate(zip(xs, ys, strict=True)):
        lhs = lhs + lam ** (T - 1 - t) * x.T @ x
        rhs = rhs + lam ** (T - 1 - t) * x.T @ y
    return np.linalg.solve(lhs, rhs)


def _noise_np(D, xi, r):
    """D ← (1 − r) D + r (ξᵀξ / B + ν 1), symmetrized."""
    Dn = (1 - r) * D + r * (xi.T @ xi / xi.shape[0] + NU * np.eye(D.shape[0]))
    return 0.5 * (Dn + Dn.T)


def _data(g, B, n, m, dtype=F64):
    s = torch.randn(B, n, dtype=F64, generator=g)
    a = torch.randn(B, m, dtype=F64, generator=g)
    M = torch.linspace(-0.5, 0.5, n * (n + m), dtype=F64).reshape(n, n + m)
    s_next = torch.cat([s, a], 1) @ M.T + 0.3 + 0.1 * torch.randn(B, n, dtype=F64, generator=g)
    return s.to(dtype), a.to(dtype), s_next.to(dtype)


# --- construction -------------------------------------------------------------------------------------------

CTOR = [
    (dict(n_motors=0), "n_motors must be an integer >= 1, got 0"),
    (dict(dtype=torch.int64), "dtype must be a floating torch.dtype, got torch.int64"),
    (dict(dtype="float64"), "dtype must be a floating torch.dtype, got 'float64'"),
    (dict(ridge=0.0), "ridge must be a finite number with 0.0 < ridge, got 0.0"),
    (dict(ridge=-1.0), "ridge must be a finite number with 0.0 < ridge, got -1.0"),
    (dict(noise_rate=1.5), "noise_rate must be a finite number with 0.0 < noise_rate <= 1.0, got 1.5"),
    (dict(noise_init=0.0), "noise_init must be a finite number with 0.0 < noise_init, got 0.0"),
    (dict(S0=torch.eye(3, dtype=F64)), "S0 must have shape (2, 2), got (3, 3)"),
    (dict(b0=[0.0, float("nan")]), "b0 must be finite, found nan at index (1,)"),
]


@pytest.mark.parametrize("kw,msg", CTOR, ids=[next(iter(k)) + str(i) for i, (k, _) in enumerate(CTOR)])
def test_constructor_refuses_bad_arguments_in_full(kw, msg):
    kw = {"n_sensors": 2, "n_motors": 2, **kw}
    with pytest.raises(ValueError) as info:
        LinearForwardModel(kw.pop("n_sensors"), kw.pop("n_motors"), **kw)
    assert str(info.value) == msg


@pytest.mark.parametrize("dtype", [F64, F32])
def test_b0_from_python_floats_has_the_models_precision(dtype):
    """Fixed bug: b0 = [0.1, −0.2] used to go through torch's default dtype (float32) before the model's float64,
    so b was 0.10000000149…; now b0 is exactly the nearest value of the model's dtype, as A0 and S0 are."""
    model = LinearForwardModel(2, 2, b0=[0.1, -0.2], A0=[[0.1, 0.0], [0.0, 0.3]], dtype=dtype)
    want = np.array([0.1, -0.2], dtype=np.float64 if dtype == F64 else np.float32)
    np.testing.assert_array_equal(model.b.numpy(), want)
    assert model.b.dtype == dtype
    np.testing.assert_array_equal(model.prior.numpy()[-1], want)
    np.testing.assert_array_equal(model.A.numpy(), np.array([[0.1, 0.0], [0.0, 0.3]], dtype=want.dtype))


def test_noise_rate_one_is_allowed():
    """r ∈ (0, 1]: r = 1 replaces D by the last step's ⟨ξ ξᵀ⟩ + ν 1."""
    model = LinearForwardModel(2, 2, noise_rate=1.0)
    s, a, s_next = _data(torch.Generator().manual_seed(0), 6, 2, 2)
    xi = model.learn(s, a, s_next).numpy()
    np.testing.assert_allclose(model.D.numpy(), xi.T @ xi / 6 + NU * np.eye(2), rtol=1e-13, atol=1e-16)


def test_state_follows_the_given_device_and_dtype_not_torchs_defaults():
    """Built and stepped (RLS and SGD) with torch's default device `meta` and the other default float: every
    buffer on the CPU in the model's dtype (b0 given as Python floats too), and the same numbers as under the usual
    defaults. n = 3, m = 5 makes p = 9, a size whose cached identity no other test makes first."""
    def run(dtype, estimator, batches):
        model = LinearForwardModel(3, 5, estimator=estimator, dtype=dtype, device="cpu", b0=[0.1, -0.2, 0.3])
        for batch in batches:
            model.learn(*batch)
        return {k: v.clone() for k, v in model.state_dict().items()}

    for dtype in (F32, F64):
        g = torch.Generator().manual_seed(1)
        batches = [_data(g, 8, 3, 5, dtype) for _ in range(4)]
        for estimator in ("rls", "sgd"):
            with foreign_defaults(F64 if dtype == F32 else F32):
                got = run(dtype, estimator, batches)
            want = run(dtype, estimator, batches)
            assert sorted(got) == sorted(want)
            for k, w in want.items():
                x = got[k]
                assert x.device.type == "cpu" and x.dtype == w.dtype, (k, x.device, x.dtype)
                assert x.dtype == (torch.int64 if k == "n_updates" else dtype)
                torch.testing.assert_close(x, w, rtol=0, atol=0, msg=k)


# --- predict, forward, closed_loop ---------------------------------------------------------------------------


def _model_np(model):
    return model.A.numpy(), model.S.numpy(), model.b.numpy()


def _some_model(n=3, m=2, **kw):
    g = torch.Generator().manual_seed(5)
    return LinearForwardModel(n, m, A0=torch.randn(n, m, dtype=F64, generator=g),
                              S0=0.3 * torch.randn(n, n, dtype=F64, generator=g),
                              b0=torch.randn(n, dtype=F64, generator=g), **kw)


def test_predict_and_call_match_the_formula_and_keep_the_batch_last_layout():
    """ŝ = A a + S s + b against NumPy, through predict and through model(s, a); for batch-last inputs (the layout
    of the package's worlds and controllers, models.tensors.affine) the result is stored batch-last as well."""
    model = _some_model()
    A, S, b = _model_np(model)
    g = torch.Generator().manual_seed(6)
    s = torch.randn(3, 5, dtype=F64, generator=g).mT      # (5, 3), batch-last
    a = torch.randn(2, 5, dtype=F64, generator=g).mT
    want = a.numpy() @ A.T + s.numpy() @ S.T + b
    for out in (model.predict(s, a), model(s, a)):
        assert out.shape == (5, 3) and out.mT.is_contiguous()
        np.testing.assert_allclose(out.numpy(), want, rtol=1e-13, atol=1e-14)


def test_predict_and_call_check_a_as_well():
    model = _some_model()
    s = torch.zeros(4, 3, dtype=F64)
    for fn in (model.predict, model):
        with pytest.raises(ValueError) as info:
            fn(s, torch.zeros(4, 2, dtype=F32))
        assert str(info.value) == "a must have the model's dtype torch.float64, got torch.float32"
        with pytest.raises(ValueError) as info:
            fn(s, torch.zeros(4, 3, dtype=F64))
        assert str(info.value) == "a must have shape (B, 2), got (4, 3)"


def test_check_messages_for_non_tensors_and_wrong_ndim():
    model = _some_model()
    a = torch.zeros(4, 2, dtype=F64)
    with pytest.raises(ValueError) as info:
        model.predict([[0.0] * 3] * 4, a)
    assert str(info.value) == "s must have shape (B, 3), got list"
    with pytest.raises(ValueError) as info:
        model.learn(torch.zeros(4, 3, 1, dtype=F64), a, torch.zeros(4, 3, dtype=F64))
    assert str(info.value) == "s must have shape (B, 3), got (4, 3, 1)"


def test_predict_broadcasts_over_leading_dimensions_without_checks():
    """With check=False the formula broadcasts like torch's matmul: K candidate actions (K, B, m) for the same
    states (B, n), a (T, B, ·) stack of batches through one model, and one unbatched transition, against NumPy."""
    model = _some_model(check=False)
    A, S, b = _model_np(model)
    g = torch.Generator().manual_seed(7)
    s = torch.randn(4, 3, dtype=F64, generator=g)
    a = torch.randn(6, 4, 2, dtype=F64, generator=g)
    out = model.predict(s, a)
    assert out.shape == (6, 4, 3)
    for k in range(6):
        np.testing.assert_allclose(out[k].numpy(), a[k].numpy() @ A.T + s.numpy() @ S.T + b, rtol=1e-13,
                                   atol=1e-14)
    ss = torch.randn(5, 4, 3, dtype=F64, generator=g)
    out = model.predict(ss, a[:5])
    assert out.shape == (5, 4, 3)
    for k in range(5):
        np.testing.assert_allclose(out[k].numpy(), a[k].numpy() @ A.T + ss[k].numpy() @ S.T + b, rtol=1e-13,
                                   atol=1e-14)
    out = model.predict(s[0], a[0, 0])     # one unbatched transition, (n,) and (m,)
    assert out.shape == (3,)
    np.testing.assert_allclose(out.numpy(), A @ a[0, 0].numpy() + S @ s[0].numpy() + b, rtol=1e-13, atol=1e-14)


def test_closed_loop_takes_a_controller_object():
    """R̂ = Ŝ + Â C for C a matrix and for an object with a .C attribute (a controller)."""
    model = _some_model()
    A, S, _ = _model_np(model)
    C = torch.tensor([[0.3, -0.1, 0.2], [0.0, 0.5, -0.4]], dtype=F64)

    class Controller:
        pass

    ctrl = Controller()
    ctrl.C = C
    for arg in (C, ctrl):
        np.testing.assert_allclose(model.closed_loop(arg).numpy(), S + A @ C.numpy(), rtol=1e-14, atol=1e-15)


# --- RLS ------------------------------------------------------------------------------------------------------


def test_rls_defaults_are_the_documented_ridge_and_forgetting():
    """The default model (λ = 0.999, δ = 1e-3, r = 0.01, D₀ = 0.01 · 1) after 6 steps of B = 2 against the
    weighted ridge regression and the noise update written out."""
    n, m, B = 2, 2, 2
    model = LinearForwardModel(n, m)
    g = torch.Generator().manual_seed(2)
    W0 = np.vstack([np.eye(n, m).T, np.zeros((n, n)), np.zeros((1, n))])
    xs, ys, D = [], [], 0.01 * np.eye(n)
    for _ in range(6):
        s, a, s_next = _data(g, B, n, m)
        A, S, b = _model_np(model)
        xi_want = s_next.numpy() - (a.numpy() @ A.T + s.numpy() @ S.T + b)
        xi = model.learn(s, a, s_next)
        np.testing.assert_allclose(xi.numpy(), xi_want, rtol=1e-12, atol=1e-13)
        D = _noise_np(D, xi_want, 0.01)
        xs.append(np.hstack([a.numpy(), s.numpy(), np.ones((B, 1))]))
        ys.append(s_next.numpy())
    W = _ridge_np(xs, ys, 0.999, 1e-3, W0)
    np.testing.assert_allclose(model.A.numpy(), W[:m].T, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(model.S.numpy(), W[m:m + n].T, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(model.b.numpy(), W[-1], rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(model.D.numpy(), D, rtol=1e-12, atol=1e-15)


def test_rls_without_learn_world_regresses_s_next_minus_S0_s():
    """learn_world=False: x = [a; 1], y = s_next − S0 s (S stays S0), the weighted ridge regression written out."""
    n, m, B, lam, delta = 2, 2, 3, 0.9, 0.5
    S0 = np.array([[0.6, -0.3], [0.2, 0.4]])
    model = LinearForwardModel(n, m, learn_world=False, S0=S0, forgetting=lam, ridge=delta, b0=[0.1, -0.2])
    W0 = np.vstack([np.eye(n, m).T, [[0.1, -0.2]]])
    g = torch.Generator().manual_seed(3)
    xs, ys = [], []
    for _ in range(8):
        s, a, s_next = _data(g, B, n, m)
        model.learn(s, a, s_next)
        xs.append(np.hstack([a.numpy(), np.ones((B, 1))]))
        ys.append(s_next.numpy() - s.numpy() @ S0.T)
    W = _ridge_np(xs, ys, lam, delta, W0)
    np.testing.assert_array_equal(model.S.numpy(), S0)
    np.testing.assert_allclose(model.A.numpy(), W[:m].T, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(model.b.numpy(), W[-1], rtol=1e-10, atol=1e-12)


# --- SGD ------------------------------------------------------------------------------------------------------


def _sgd_np(A, S, b, D, s, a, y, lr, r, learn_world=True):
    """ξ = y − (A a + S s + b); A += ε ⟨ξ aᵀ⟩, S += ε ⟨ξ sᵀ⟩, b += ε ⟨ξ⟩; then the noise update."""
    B = s.shape[0]
    xi = y - (a @ A.T + s @ S.T + b)
    A = A + lr * xi.T @ a / B
    if learn_world:
        S = S + lr * xi.T @ s / B
    b = b + lr * xi.mean(0)
    return A, S, b, _noise_np(D, xi, r), xi


@pytest.mark.parametrize("B", [3, 4, 7])
@pytest.mark.parametrize("learn_world", [True, False])
def test_sgd_step_is_the_documented_update(B, learn_world):
    """SGD at batch B (3 and 4 on the NumPy small path, 7 on the torch path) against the update written out."""
    n, m, lr, r = 3, 2, 0.2, 0.3
    model = _some_model(n, m, estimator="sgd", lr=lr, noise_rate=r, learn_world=learn_world)
    A, S, b = (x.copy() for x in _model_np(model))
    D = 0.01 * np.eye(n)
    g = torch.Generator().manual_seed(B)
    for _ in range(5):
        s, a, s_next = _data(g, B, n, m)
        xi = model.learn(s, a, s_next)
        A, S, b, D, xi_want = _sgd_np(A, S, b, D, s.numpy(), a.numpy(), s_next.numpy(), lr, r, learn_world)
        np.testing.assert_allclose(xi.numpy(), xi_want, rtol=1e-12, atol=1e-13)
    for got, want in zip(_model_np(model), (A, S, b), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(model.D.numpy(), D, rtol=1e-12, atol=1e-15)
    assert int(model.n_updates) == 5


SMALL = [  # (estimator, n, m, B, dtype, takes the NumPy path): one learner's small CPU batch of the model's dtype
    ("sgd", 2, 2, 1, F64, True),
    ("sgd", 3, 2, 4, F32, True),
    ("sgd", 8, 8, 2, F64, True),
    ("sgd", 2, 2, 1025, F64, False),  # B > SMALL_ROWS = 1024
    ("sgd", 9, 2, 1, F64, False),     # n > SMALL_DIM = 8
    ("rls", 2, 2, 1, F64, False),     # RLS always in torch
]


@pytest.mark.parametrize("estimator,n,m,B,dtype,small", SMALL)
def test_learn_takes_the_numpy_path_exactly_for_small_sgd_batches(estimator, n, m, B, dtype, small, monkeypatch):
    """The dispatch rule of LinearForwardModel._small (pitorch.small's limits), observed on the calls of the NumPy
    step; the error returned is the formula's either way."""
    calls = []
    numpy_step = LinearForwardModel._learn_sgd_numpy

    def spy(self, *args):
        calls.append(args[0].shape)
        return numpy_step(self, *args)

    monkeypatch.setattr(LinearForwardModel, "_learn_sgd_numpy", spy)
    model = LinearForwardModel(n, m, estimator=estimator, dtype=dtype)
    s, a, s_next = _data(torch.Generator().manual_seed(0), B, n, m, dtype)
    xi = model.learn(s, a, s_next)
    assert len(calls) == (1 if small else 0)
    want = s_next.double().numpy() - a.double().numpy() @ np.eye(n, m).T
    np.testing.assert_allclose(xi.double().numpy(), want, rtol=1e-6 if dtype == F32 else 1e-14, atol=1e-6)


# --- a population's stacked model (train.population.stack_modules stacks every buffer) ---------------------------


def _stack(members, **kw):
    """One model whose buffers are the members' stacked along a leading P (what stack_modules makes)."""
    out = LinearForwardModel(members[0].n_sensors, members[0].n_motors, check=False, **kw)
    for name in list(out._buffers):
        setattr(out, name, torch.stack([getattr(mod, name) for mod in members]))
    return out


@pytest.mark.parametrize("estimator", ["rls", "sgd"])
def test_stacked_model_updates_each_member_from_its_own_rows(estimator):
    """P = 3 members (different A0, S0, b0) stacked; (P, B, ·) batches: predict, ξ, A, S, b and D of member k are
    the single-learner formulas written out in NumPy on member k's rows (RLS: the weighted ridge regression; SGD:
    the update rule)."""
    P, n, m, B, lam, delta, lr, r = 3, 2, 2, 5, 0.9, 0.2, 0.1, 0.4
    kw = dict(estimator=estimator, forgetting=lam, ridge=delta, lr=lr, noise_rate=r)
    g = torch.Generator().manual_seed(11)
    inits = [(torch.randn(n, m, dtype=F64, generator=g), 0.3 * torch.randn(n, n, dtype=F64, generator=g),
              torch.randn(n, dtype=F64, generator=g)) for _ in range(P)]
    members = [LinearForwardModel(n, m, A0=A0, S0=S0, b0=b0, **kw) for A0, S0, b0 in inits]
    model = _stack(members, **kw)
    state = [[x.numpy().copy() for x in init] + [0.01 * np.eye(n)] for init in inits]
    W0 = [np.vstack([A0.numpy().T, S0.numpy().T, b0.numpy()[None]]) for A0, S0, b0 in inits]
    xs, ys = [[] for _ in range(P)], [[] for _ in range(P)]
    for _ in range(4):
        data = [_data(g, B, n, m) for _ in range(P)]
        s, a, s_next = (torch.stack(parts) for parts in zip(*data, strict=True))
        pred = model.predict(s, a)
        xi = model.learn(s, a, s_next)
        assert pred.shape == xi.shape == (P, B, n)
        for k in range(P):
            sk, ak, yk = (x.numpy() for x in data[k])
            A, S, b, D = state[k]
            np.testing.assert_allclose(pred[k].numpy(), ak @ A.T + sk @ S.T + b, rtol=1e-12, atol=1e-13)
            if estimator == "sgd":
                state[k][:4] = _sgd_np(A, S, b, D, sk, ak, yk, lr, r)[:4]
            else:
                xs[k].append(np.hstack([ak, sk, np.ones((B, 1))]))
                ys[k].append(yk)
                Wk = _ridge_np(xs[k], ys[k], lam, delta, W0[k])
                state[k] = [Wk[:m].T, Wk[m:m + n].T, Wk[-1], _noise_np(D, yk - (ak @ A.T + sk @ S.T + b), r)]
            np.testing.assert_allclose(xi[k].numpy(), yk - (ak @ A.T + sk @ S.T + b), rtol=1e-12, atol=1e-13)
    for k in range(P):
        for got, want in zip((model.A[k], model.S[k], model.b[k]), state[k][:3], strict=True):
            np.testing.assert_allclose(got.numpy(), want, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(model.D[k].numpy(), state[k][3], rtol=1e-12, atol=1e-14)
    assert model.n_updates.tolist() == [4] * P
