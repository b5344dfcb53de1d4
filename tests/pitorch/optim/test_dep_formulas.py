"""pitorch.optim.DEP against its equations written out in NumPy (the window sum, the row normalization, the
bias step), for one learner and for stacked members; the constructor's and the step's messages in full."""

import numpy as np
import pytest
import torch
from conftest import foreign_defaults
from rule_references import F32, F64, full, np_dep_norm, np_dep_raw, np_dep_run, t

from pitorch.optim import DEP, dep_matrix, dep_normalize

# ---- pitorch.optim.dep ---------------------------------------------------------------------------------------

def _walk(T, B, n, seed):
    return list(np.cumsum(0.3 * np.random.default_rng(seed).standard_normal((T, B, n)), 0))


def _dep_run(opt, xs, ys, dtype=F64):
    for x, y in zip(xs, ys, strict=True):
        opt.step(t(x, dtype), None if y is None else t(y, dtype))


@pytest.mark.parametrize("B", [1, 5], ids=["numpy-path", "torch-path"])
def test_dep_defaults_are_the_documented_ones(B):
    """DEP([C, h]) with no hyperparameters is κ = 10, τ = 20, θ = 5, r_b = 2e-5, M = eye(m, n): C, h and the
    window length τ + θ + 1 after 40 steps against the NumPy reference."""
    m, n = 2, 3
    xs, ys = _walk(40, B, n, seed=0), list(np.random.default_rng(1).uniform(-1, 1, (40, B, m)))
    C, h = torch.zeros(m, n, dtype=F64), torch.full((m,), 0.3, dtype=F64)
    opt = DEP([C, h])
    _dep_run(opt, xs, ys)
    C_ref, h_ref = np_dep_run(xs, ys, np.eye(m, n), 10.0, 20, 5, 2e-5, [0.3, 0.3])
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(h.numpy(), h_ref, rtol=1e-14)
    assert opt.window.shape == (26, B, n)


@pytest.mark.parametrize("B", [2, 5], ids=["numpy-path", "torch-path"])
def test_dep_smallest_allowed_hyperparameters(B):
    """κ = 0.5 (any κ > 0), τ = 3 (one term) and θ = 1 are allowed and follow the formula."""
    xs, ys = _walk(12, B, 2, seed=2), list(np.random.default_rng(3).uniform(-1, 1, (12, B, 2)))
    C, h = torch.zeros(2, 2, dtype=F64), torch.zeros(2, dtype=F64)
    _dep_run(DEP([C, h], kappa=0.5, tau=3, time_dist=1, bias_rate=0.01), xs, ys)
    C_ref, h_ref = np_dep_run(xs, ys, np.eye(2), 0.5, 3, 1, 0.01, [0.0, 0.0])
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(h.numpy(), h_ref, rtol=1e-14)


@pytest.mark.parametrize("B", [2, 5], ids=["numpy-path", "torch-path"])
def test_dep_without_bias_or_without_y_prev(B):
    """[C] alone takes the C step and ignores y_prev; [C, h] without y_prev leaves h unchanged."""
    xs = _walk(15, B, 2, seed=4)
    ys = list(np.ones((15, B, 2)))
    C_ref, _ = np_dep_run(xs, [None] * 15, np.eye(2), 2.0, 6, 2, 0.0, [0.0, 0.0])
    C = torch.zeros(2, 2, dtype=F64)
    _dep_run(DEP([C], kappa=2.0, tau=6, time_dist=2), xs, ys)
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-10, atol=1e-13)
    C, h = torch.zeros(2, 2, dtype=F64), torch.tensor([0.2, -0.1], dtype=F64)
    _dep_run(DEP([C, h], kappa=2.0, tau=6, time_dist=2), xs, [None] * 15)
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-10, atol=1e-13)
    assert h.tolist() == [0.2, -0.1]


def test_dep_float32_sensors_and_motors_in_a_float64_learner():
    """The NumPy path: float32 x and y_prev are used in C's dtype (float64): the window is float64 and C, h
    match the float64 reference on the same (float32-rounded) values to rounding of float64."""
    B = 3
    xs = [x.astype(np.float32) for x in _walk(14, B, 2, seed=5)]
    ys = [y.astype(np.float32) for y in np.random.default_rng(6).uniform(-1, 1, (14, B, 2))]
    C, h = torch.zeros(2, 2, dtype=F64), torch.tensor([0.1, -0.3], dtype=F64)
    opt = DEP([C, h], kappa=1.5, tau=5, time_dist=2, bias_rate=0.01)
    _dep_run(opt, xs, ys, F32)
    assert opt.window.dtype == F64
    C_ref, h_ref = np_dep_run([x.astype(np.float64) for x in xs], [y.astype(np.float64) for y in ys], np.eye(2),
                              1.5, 5, 2, 0.01, [0.1, -0.3])
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(h.numpy(), h_ref, rtol=1e-15, atol=0)


def test_dep_inverse_model_is_used_in_C_dtype():
    """A float32 inverse model next to a float64 C (the torch path, B = 5): M is cast to float64."""
    M32 = np.array([[1.0, 0.1], [-0.3, 0.7]], dtype=np.float32)
    xs = _walk(12, 5, 2, seed=7)
    C = torch.zeros(2, 2, dtype=F64)
    opt = DEP([C], kappa=2.0, tau=5, time_dist=2, inverse_model=t(M32, F32))
    assert opt.inverse_model.dtype == F64
    _dep_run(opt, xs, [None] * 12)
    C_ref, _ = np_dep_run(xs, [None] * 12, M32.astype(np.float64), 2.0, 5, 2, 0.0, [0, 0])
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-10, atol=1e-13)


def test_dep_inverse_model_follows_C_device():
    """inverse_model is moved to C's device (here the storage-less ``meta`` device stands in for a GPU)."""
    C = torch.zeros(2, 2, dtype=F64, device="meta")
    assert DEP([C], inverse_model=torch.eye(2, dtype=F64)).inverse_model.device == C.device


def test_dep_under_meta_default_device_and_float32_default_dtype():
    """The torch path (B = 5) makes every temporary (M's identity, the lag indices, the zero start) on x's device
    and in its dtype: under torch's default device ``meta`` and default dtype float32 the step still gives the
    NumPy reference, and a too short window is a CPU float64 zero matrix."""
    xs, ys = _walk(11, 5, 2, seed=8), list(np.random.default_rng(9).uniform(-1, 1, (11, 5, 2)))
    xt, yt = [t(x) for x in xs], [t(y) for y in ys]
    C, h = torch.zeros(2, 2, dtype=F64), torch.zeros(2, dtype=F64)
    M = torch.eye(2, dtype=F64)
    with foreign_defaults(F32):
        opt = DEP([C, h], kappa=2.0, tau=5, time_dist=2, bias_rate=0.01)
        for x, y in zip(xt, yt, strict=True):
            opt.step(x, y)
        short = dep_matrix(torch.stack(xt[:4]), M, 5, 2)
    C_ref, h_ref = np_dep_run(xs, ys, np.eye(2), 2.0, 5, 2, 0.01, [0.0, 0.0])
    np.testing.assert_allclose(C.numpy(), C_ref, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(h.numpy(), h_ref, rtol=1e-14)
    assert short.device.type == "cpu" and short.dtype == F64 and short.shape == (2, 2) and not short.any()


def test_dep_matrix_and_normalize_of_a_population():
    """A window (L, P, B, n) with P ≠ B: one C per member (the NumPy formula on each member's window), zeros of
    shape (P, m, n) while it is too short; dep_normalize of a stack normalizes each member's rows."""
    P, B, m, n, tau, theta = 3, 2, 2, 3, 5, 2
    X = np.cumsum(np.random.default_rng(10).standard_normal((12, P, B, n)), 0)
    M = np.array([[1.0, 0.2, 0.0], [0.0, 0.8, -0.4]])
    got = dep_matrix(t(X), t(M), tau, theta)
    assert got.shape == (P, m, n)
    for p in range(P):
        np.testing.assert_allclose(got[p].numpy(), np_dep_raw(X[:, p], M, tau, theta), rtol=1e-12, atol=1e-14)
    short = dep_matrix(t(X[:4]), t(M), tau, theta)
    assert short.shape == (P, m, n) and not short.any()
    assert dep_matrix(t(X[:4, 0]), t(M), tau, theta).shape == (m, n)
    normed = dep_normalize(got, t(M), 3.0).numpy()
    for p in range(P):
        np.testing.assert_allclose(normed[p], np_dep_norm(got[p].numpy(), M, 3.0), rtol=1e-12)


def test_dep_members_match_each_members_formula():
    """Members (a leading P): C (P, m, n), h (P, m) with P = 3 ≠ m = 2; each member's C and h follow the NumPy reference
    on its own window and motor values."""
    P, B, m, n = 3, 2, 2, 3
    xs = list(np.cumsum(0.3 * np.random.default_rng(11).standard_normal((14, P, B, n)), 0))
    ys = list(np.random.default_rng(12).uniform(-1, 1, (14, P, B, m)))
    C, h = torch.zeros(P, m, n, dtype=F64), torch.zeros(P, m, dtype=F64)
    opt = DEP([C, h], kappa=2.0, tau=6, time_dist=2, bias_rate=0.01)
    assert opt.impl == "torch"
    _dep_run(opt, xs, ys)
    for p in range(P):
        C_ref, h_ref = np_dep_run([x[p] for x in xs], [y[p] for y in ys], np.eye(m, n), 2.0, 6, 2, 0.01, [0, 0])
        np.testing.assert_allclose(C[p].numpy(), C_ref, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(h[p].numpy(), h_ref, rtol=1e-13)
    assert DEP([torch.zeros(2, 2)]).impl == "numpy" and DEP([torch.zeros(1, 2, 2)]).impl == "numpy"


def _C(*shape):
    return torch.zeros(*shape, dtype=F64)


@pytest.mark.parametrize("params, kwargs, message", [
    ([_C(2, 2)], {"impl": "yes"}, "Invalid impl: 'yes' (expected one of 'auto', 'torch', 'numpy')"),
    ([_C(2, 2, 2)], {"impl": "numpy"}, "Invalid impl: 'numpy' runs one learner (C of shape (m, n) or (1, m, n)) on "
                                       "the CPU in float32 or float64; got C of shape (2, 2, 2), torch.float64 on cpu"),
    ([_C(2, 2)], {"tau": 3.5}, "Invalid tau: 3.5 (must be an integer >= 3: the sum has tau - 2 terms)"),
    ([_C(2, 2)], {"time_dist": 1.5}, "Invalid time_dist: 1.5 (must be an integer >= 1)"),
    ([_C(2, 2)], {"regularization": -1.0}, "Invalid regularization: -1.0 (expected a number >= 0.0)"),
    ([_C(2, 2)], {"check_finite": "no"}, "Invalid check_finite flag: 'no'"),
    ([{"params": [_C(2, 2)]}, {"params": [_C(2)]}], {}, "DEP takes one parameter group [C, h] (or [C]) of a DEP "
                                                        "controller"),
    ([_C(2, 2), _C(2), _C(2)], {}, "DEP takes one parameter group [C, h] (or [C]) of a DEP controller"),
    ([_C(3)], {}, "the first parameter must be the controller matrix C (m, n), or (P, m, n) for P members, got "
                  "shape (3,)"),
    ([_C(2, 2, 2, 2)], {}, "the first parameter must be the controller matrix C (m, n), or (P, m, n) for P members, "
                           "got shape (2, 2, 2, 2)"),
    ([_C(2, 2), _C(3)], {}, "the second parameter must be the bias h of shape (2,), got (3,)"),
    ([_C(2, 2)], {"inverse_model": [[1.0, 0.0], [0.0, 1.0]]}, "inverse_model must be a tensor of shape (2, 2), got "
                                                              "<class 'list'>"),
    ([_C(2, 2)], {"inverse_model": torch.eye(3)}, "inverse_model must be a tensor of shape (2, 2), got (3, 3)"),
])
def test_dep_constructor_errors(params, kwargs, message):
    with pytest.raises(ValueError, match=full(message)):
        DEP(params, **kwargs)


def test_dep_numpy_path_errors():
    """The NumPy backend raises the torch backend's messages."""
    opt = DEP([_C(2, 2), _C(2)])
    with pytest.raises(ValueError, match=full("x must be finite, found NaN or inf in the sensor values")):
        opt.step(torch.full((2, 2), float("nan"), dtype=F64))
    opt.step(torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match=full("x must keep its batch shape (2, 2), got (3, 2)")):
        opt.step(torch.zeros(3, 2, dtype=F64))


@pytest.mark.parametrize("impl", ["numpy", "torch"])
def test_a_copied_or_unpickled_dep_steps_on_as_the_original(impl):
    """copy.deepcopy and pickle of a DEP in mid-run give an optimizer that steps on exactly as the original, on
    each backend (torch.optim's __getstate__ alone loses the inverse model and the implementation)."""
    import copy
    import pickle

    gen = torch.Generator().manual_seed(5)
    C, h = torch.zeros(2, 3, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
    opt = DEP([C, h], kappa=2.0, tau=5, time_dist=2, bias_rate=0.1, impl=impl)
    xs = torch.randn(20, 1, 3, dtype=torch.float64, generator=gen)
    y = torch.full((1, 2), 0.3, dtype=torch.float64)
    for x in xs[:8]:
        opt.step(x, y)
    copies = [copy.deepcopy(opt), pickle.loads(pickle.dumps(opt))]
    for x in xs[8:]:
        for o in (opt, *copies):
            o.step(x, y)
    assert float(C.abs().sum()) > 0
    for o in copies:
        C2, h2 = o.param_groups[0]["params"]
        assert o.impl == impl
        torch.testing.assert_close(C2, C, rtol=0, atol=0)
        torch.testing.assert_close(h2, h, rtol=0, atol=0)
