"""Tests that kill mutants which the rest of the suite let survive (docs/mutation.md).

Each test names, in its docstring, the independent computation it compares with. They are fast (well under a
second each) and run with the other fast tests and in ``make mutation``.
"""

import copy
import pickle

import numpy as np
import pytest
import torch

import pitorch
import pitorch.small as small

small_paths = small

# --- pitorch.small -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("rows, cols, expected", [(4, 8, True), (1, 1, True), (5, 8, False), (4, 9, False),
                                                  (0, 0, True), (5, 9, False)])
def test_fits_is_the_documented_size_limit(rows, cols, expected):
    """fits() against its docstring, written out: rows <= SMALL_ROWS (4) and cols <= SMALL_DIM (8), at and one
    past each limit."""
    assert (small.SMALL_ROWS, small.SMALL_DIM) == (4, 8)
    assert small.fits(torch.zeros(2, 2, dtype=torch.float64), rows, cols) is expected
    assert small.fits(torch.zeros(2, 2, dtype=torch.float32), rows, cols) is expected


@pytest.mark.parametrize("make", [lambda: torch.zeros(2, 2, dtype=torch.float16),
                                  lambda: torch.zeros(2, 2, dtype=torch.bfloat16),
                                  lambda: torch.zeros(2, 2, dtype=torch.int64),
                                  lambda: torch.zeros(2, 2, dtype=torch.complex128),
                                  lambda: torch.zeros(2, 2, dtype=torch.float64, device="meta")],
                         ids=["float16", "bfloat16", "int64", "complex128", "meta-device"])
def test_fits_and_one_learner_refuse_other_dtypes_and_devices(make):
    """Only CPU float64/float32 tensors take the NumPy path (the module docstring); a meta-device tensor stands
    in for a non-CPU device (it has no storage, so NumPy could not view it)."""
    x = make()
    assert small.fits(x, 1, 2) is False
    assert small.one_learner(x) is False


@pytest.mark.parametrize("shape, expected", [((8, 8), True), ((2, 3), True), ((1, 2, 3), True), ((2, 3, 3), False),
                                             ((3,), False), ((1, 1, 2, 2), False)])
def test_one_learner_is_a_matrix_or_a_stack_of_one(shape, expected):
    """one_learner() against its docstring: a 2-d matrix, or a stack (1, m, n) of one member; not a stack of
    several members, a vector, or a deeper stack."""
    for dtype in (torch.float64, torch.float32):
        assert small.one_learner(torch.zeros(shape, dtype=dtype)) is expected


@pytest.mark.parametrize("make, impl", [
    (lambda: __import__("models").TanhController(torch.eye(2, dtype=torch.float64)), "numpy"),
    (lambda: __import__("models").TanhController(torch.eye(9, dtype=torch.float64)), "torch"),
    (lambda: __import__("models").TanhController(torch.eye(2, dtype=torch.float64)).float(), "numpy"),
    (lambda: __import__("models").TanhController(torch.eye(2, dtype=torch.float64)).to("meta"), "torch"),
    (lambda: __import__("models").DEPController(torch.zeros(2, 3, dtype=torch.float64)), "numpy"),
    (lambda: __import__("models").LinearController(torch.eye(2, dtype=torch.float64)), "torch"),
    (lambda: __import__("models").LinearForwardModel(2, 2, estimator="sgd"), "numpy"),
    (lambda: __import__("models").LinearForwardModel(2, 2, estimator="rls"), "torch"),
    (lambda: __import__("models").LinearForwardModel(9, 2, estimator="sgd"), "torch"),
    (lambda: __import__("models").LinearForwardModel(2, 2, estimator="sgd").to("meta"), "torch"),
])
def test_modules_choose_their_implementation_once_at_construction_and_after_a_move(make, impl):
    """The controllers' forward and the SGD model's learn choose NumPy for one small learner on the CPU, at
    construction and again after .to() (meta stands in for another device); a tanh controller without a small C,
    a linear controller and RLS stay with torch."""
    assert make().impl == impl


def test_stacking_chooses_the_implementation_anew():
    """A member's NumPy choice is made again for its stack: one member stays NumPy, several members go to torch."""
    from models import TanhController
    from train.stacking import stack_modules

    one = [TanhController(torch.eye(2, dtype=torch.float64))]
    assert stack_modules(one).impl == "numpy"
    assert stack_modules(one * 3).impl == "torch"


def test_views_are_numpy_views_cached_per_tensor_and_storage():
    """Views.get against numpy_view and plain identity checks: the arrays share the tensors' memory, a second
    call with the same tensors returns the same arrays, and a different tensor on the same storage (a transpose),
    a replaced tensor or new storage gives fresh views."""
    x = torch.arange(6.0, dtype=torch.float64).reshape(2, 3)
    y = torch.zeros(3, dtype=torch.float64)
    v = small.Views()
    assert v.get() == ()
    ax, ay = v.get(x, y)
    x[0, 0] = 7.0
    assert ax[0, 0] == 7.0 and np.shares_memory(ax, small.numpy_view(x))
    bx, by = v.get(x, y)
    assert bx is ax and by is ay                           # cached
    (t,) = v.get(x.T)                                      # same storage, another tensor: its own view
    np.testing.assert_array_equal(t, x.T.numpy())
    z = torch.ones(2, 3, dtype=torch.float64)
    (az,) = v.get(z)
    np.testing.assert_array_equal(az, np.ones((2, 3)))
    x.data = torch.full((2, 3), 5.0, dtype=torch.float64)  # new storage for the same tensor object
    (cx,) = v.get(x)
    np.testing.assert_array_equal(cx, np.full((2, 3), 5.0))


def test_views_are_not_copied_or_pickled():
    """A copied or unpickled Views starts empty and then views its own tensors (checked against numpy's
    shares_memory). This found a bug at commit 763a334: Views.__getstate__ returned None, and the pickle protocol
    skips __setstate__ for a false state, so the copy had no _key and copy.deepcopy(OnlineGaussianPI) followed by
    update() raised AttributeError."""
    x = torch.ones(2, dtype=torch.float64)
    v = small.Views()
    v.get(x)
    for w in (copy.deepcopy(v), pickle.loads(pickle.dumps(v))):
        assert w._key == () and w._arrays == ()
        x2 = torch.zeros(2, dtype=torch.float64)
        (a,) = w.get(x2)
        assert np.shares_memory(a, x2.numpy())


# --- pitorch.optim.tipi_update: stacked members ------------------------------------------------------------


def _tipi_buffers(P, tau, B, m, n, seed):
    g = torch.Generator().manual_seed(seed)
    F64 = torch.float64
    C = 0.9 * torch.eye(m, n, dtype=F64) + 0.3 * torch.randn(P, m, n, dtype=F64, generator=g)
    h = 0.1 * torch.randn(P, m, dtype=F64, generator=g)
    A = torch.eye(n, m, dtype=F64) + 0.2 * torch.randn(P, n, m, dtype=F64, generator=g)
    S = 0.1 * torch.randn(P, n, n, dtype=F64, generator=g)
    s = 0.4 * torch.randn(tau, P, B, n, dtype=F64, generator=g)
    z = s @ C.mT.unsqueeze(0) + h.unsqueeze(-2)
    xi = 0.05 * torch.randn(tau, P, B, n, dtype=F64, generator=g)
    Sigma = 0.01 * torch.eye(n, dtype=F64).expand(P, n, n).clone() + 0.002
    return C, h, A, S, s, torch.tanh(z), z, xi, Sigma


@pytest.mark.parametrize("tau", [2, 3])
def test_tipi_update_of_stacked_members_equals_each_member_alone(tau):
    """tipi_update on P stacked members (C of shape (P, m, n)), with one ε_C per member (one of them 0), against
    P separate single-learner calls with that member's float ε_C (the single-learner path is itself checked
    against the literal rule in tests/pitorch/optim/test_tipi.py). ε_C = 0 must switch the member's whole update
    off, damping included; a float ε_C for the stack must equal the same ε_C per member."""
    from pitorch.optim.tipi import tipi_update
    P, B, m, n = 3, 2, 2, 3
    bufs = _tipi_buffers(P, tau, B, m, n, seed=tau)
    C, h, A, S, s, a, z, xi, Sigma = bufs
    hyper = dict(damping=0.05, native=1.1, sense=0.8, bias_factor=0.7, clip_C=0.01, clip_h=0.02)
    lrs = torch.tensor([3.0, 0.0, 20.0], dtype=torch.float64)
    dC, dh, Sig, ds = tipi_update(*bufs, lr=lrs, **hyper)
    dCf, dhf, Sigf, dsf = tipi_update(*bufs, lr=3.0, **hyper)
    for p in range(P):
        one = (C[p], h[p], A[p], S[p], s[:, p], a[:, p], z[:, p], xi[:, p], Sigma[p])
        rC, rh, rS, rds = tipi_update(*one, lr=float(lrs[p]), **hyper)
        torch.testing.assert_close(dC[p], rC, rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(dh[p], rh, rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(Sig[p], rS, rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(ds[p], rds, rtol=1e-12, atol=1e-15)
        fC, fh, _, _ = tipi_update(*one, lr=3.0, **hyper)
        torch.testing.assert_close(dCf[p], fC, rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(dhf[p], fh, rtol=1e-12, atol=1e-15)
    assert torch.count_nonzero(dC[1]) == 0 and torch.count_nonzero(dh[1]) == 0
    assert torch.count_nonzero(dC[0]) == m * n and torch.count_nonzero(dh[2]) == m


def test_tipi_update_buffer_errors_name_the_buffer_and_what_it_got():
    """The argument checks of tipi_update against the messages written out by hand: the buffer's name, the shape
    it must have, and what it got (a shape, or the type of a non-tensor)."""
    from pitorch.optim.tipi import tipi_update
    C, h, A, S, s, a, z, xi, Sigma = (x[:, 0] if i in (4, 5, 6, 7) else x[0]
                                      for i, x in enumerate(_tipi_buffers(1, 2, 1, 2, 2, seed=0)))
    args = dict(C=C, h=h, A=A, S=S, s=s, a=a, z=z, xi=xi, Sigma=Sigma)
    cases = [("h", [0.0, 0.0], "h must be a tensor of shape (2,), got list"),
             ("h", h[:1], "h must be a tensor of shape (2,), got (1,)"),
             ("S", S[:1], "S must be a tensor of shape (2, 2), got (1, 2)"),
             ("a", a[:, :, :1], "a must be a tensor of shape (2, 1, 2), got (2, 1, 1)"),
             ("z", z.unsqueeze(0), "z must be a tensor of shape (2, 1, 2), got (1, 2, 1, 2)"),
             ("Sigma", Sigma[:1], "Sigma must be a tensor of shape (2, 2), got (1, 2)"),
             ("s", s[:1], "s must be a tensor of shape (tau, B, 2) with tau >= 2, got (1, 1, 2)"),
             ("s", "x", "s must be a tensor of shape (tau, B, 2) with tau >= 2, got str")]
    for name, value, message in cases:
        with pytest.raises(ValueError) as info:
            tipi_update(**{**args, name: value})
        assert str(info.value) == message
    with pytest.raises(ValueError) as info:
        tipi_update(**args, lr=torch.tensor([0.1]))
    assert str(info.value) == "lr: one rate per member needs stacked members (C of shape (P, m, n))"
    Ps = _tipi_buffers(2, 2, 1, 2, 2, seed=0)
    with pytest.raises(ValueError) as info:
        tipi_update(*Ps[:4], Ps[4][0], *Ps[5:])
    assert str(info.value) == "s must be a tensor of shape (tau, 2, B, 2) with tau >= 2, got (2, 1, 2)"


# --- pitorch.optim.tipi_numpy: the small path's checks and constants ---------------------------------------


class _ModelObject:
    """A forward model object (A, S, b attributes), as models.forward.LinearForwardModel exposes them."""

    def __init__(self, n=2, m=2, dtype=torch.float64):
        self.A = torch.eye(n, m, dtype=dtype)
        self.S = 0.1 * torch.eye(n, dtype=dtype)
        self.b = torch.zeros(n, dtype=dtype)


def _small_tipi(dtype=torch.float64, model=None):
    from pitorch.optim import TiPI
    C = torch.nn.Parameter(torch.tensor([[0.8, -0.3], [0.2, 0.9]], dtype=dtype))
    h = torch.nn.Parameter(torch.tensor([0.1, -0.2], dtype=dtype))
    opt = TiPI([C, h], model=_ModelObject(dtype=dtype) if model is None else model)
    return C, h, opt


def test_small_path_checks_the_action_with_its_documented_tolerance_and_message():
    """TiPI.step(s, a) on the small (NumPy) path against the action computed here, tanh(C s + h), and the
    documented acceptance test (|a − tanh(C s + h)| <= 1e-5 + 1e-5 |tanh(C s + h)| elementwise): an a within it,
    also in float32, is accepted; one off by more is refused, with the largest deviation in the message."""
    C, h, opt = _small_tipi()
    s = torch.tensor([[0.4, -0.7]], dtype=torch.float64)
    act = torch.tanh(s @ C.detach().T + h.detach())
    assert bool((act.abs() > 0.2).all())
    opt.step(s, a=act + 9e-6)                         # inside 1e-5 + 1e-5 |act|, outside 1e-8 + 1e-5 |act|
    opt.step(s, a=(act + 1e-6).to(torch.float32))     # another dtype, converted before the comparison
    assert opt._np_buffers is not None, "the small path was not taken"
    act = torch.tanh(s @ C.detach().T + h.detach())
    bad = act.clone()
    bad[0, 1] = 0.5 * act[0, 1]                       # off by half of |act|: far outside the tolerance
    with pytest.raises(ValueError) as info:
        opt.step(s, a=bad)
    err = float((bad - act).abs().max())
    assert str(info.value) == (f"Invalid a: it differs from tanh(C s + h) by up to {err:.3g}; pass the noiseless "
                               f"controller output computed with the current C, h (or omit a)")
    with pytest.raises(ValueError) as info:
        opt.step(s, a=act[:, :1])
    assert str(info.value) == "Invalid a: expected a tensor of shape (1, 2), got (1, 1)"
    with pytest.raises(ValueError) as info:
        opt.step(s, a=act.tolist())
    assert str(info.value) == "Invalid a: expected a tensor of shape (1, 2), got list"


@pytest.mark.parametrize("name", ["A", "S", "b"])
def test_small_path_names_the_non_finite_model_matrix(name):
    """The small path's model check against the matrix made non-finite here: the message names exactly that
    matrix (A, S or b, as the model object calls it), on the first step and on a later step that reuses the
    cached views."""
    C, h, opt = _small_tipi()
    _, _, fresh = _small_tipi(model=opt.model)
    s = torch.tensor([[0.4, -0.7]], dtype=torch.float64)
    opt.step(s)
    assert opt._np_buffers is not None, "the small path was not taken"
    getattr(opt.model, name).view(-1)[-1] = float("nan")
    with pytest.raises(ValueError) as info:
        opt.step(s)
    assert str(info.value) == f"model {name} must be finite, found NaN or inf"
    with pytest.raises(ValueError) as info:
        fresh.step(s)
    assert str(info.value) == f"model {name} must be finite, found NaN or inf"


@pytest.mark.parametrize("dtype, code", [(np.float64, "d"), (np.float32, "s")])
def test_tipi_numpy_constants_are_built_in_the_learners_dtype(dtype, code):
    """constants() against the values written out: λ 1 with λ = 1e-4 (LpzRobots' pimax.cpp, learn():
    lambda = 0.0001), native · eye(m, n), LAPACK's gesv of the learner's precision (typecode d or s), all in the
    learner's dtype, and the key it was built from."""
    from pitorch.optim.tipi_numpy import constants
    np_dtype = np.dtype(dtype)
    const = constants({"native": 1.3}, 2, 3, np_dtype)     # TiPI passes C's NumPy dtype
    assert const["key"] == (1.3, 2, 3, np_dtype)
    assert const["ridge"].dtype == np_dtype and const["native"].dtype == np_dtype
    np.testing.assert_array_equal(const["ridge"], np.eye(3, dtype=np_dtype) * np_dtype.type(1e-4))
    np.testing.assert_array_equal(const["native"], 1.3 * np.eye(2, 3, dtype=np_dtype))
    assert const["gesv"].typecode == code


# --- pitorch.info ------------------------------------------------------------------------------------------


def _stable(P, n, seed, radius=0.7):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(P, n, n, dtype=torch.float64, generator=g)
    R = radius * X / torch.linalg.eigvals(X).abs().amax(-1)[:, None, None]
    Y = torch.randn(P, n, n, dtype=torch.float64, generator=g)
    D = torch.eye(n, dtype=torch.float64) + 0.2 * Y @ Y.mT
    return R, D


@pytest.mark.parametrize("method", ["auto", "doubling"])
def test_pi_objective_grad_with_one_damping_per_member_equals_autograd_member_by_member(method):
    """pitorch.pi_objective_grad with a tensor of dampings (one per member, R and D of shape (P, n, n)): member
    k's K_k and ∂K_k/∂R_k against K_k = PI(R_k, D_k) − λ_k tr Σ_k (Eq. 18, 37) evaluated by pitorch.pi_objective
    with a float damping and differentiated by autograd, one member at a time; value=False returns no K."""
    R, D = _stable(3, 3, seed=5)
    damping = torch.tensor([0.0, 0.3, 1.5], dtype=torch.float64)
    K, grad = pitorch.pi_objective_grad(R, D, damping, method=method)
    assert K.shape == (3,) and grad.shape == (3, 3, 3)
    for k in range(3):
        Rk = R[k].clone().requires_grad_()
        want_K = pitorch.pi_objective(Rk, D[k], damping=float(damping[k]))
        (want_g,) = torch.autograd.grad(want_K, Rk)
        assert float(K[k]) == pytest.approx(want_K.item(), rel=1e-12, abs=1e-12)
        torch.testing.assert_close(grad[k], want_g, rtol=1e-8, atol=1e-10)
    none, grad2 = pitorch.pi_objective_grad(R, D, damping, method=method, value=False)
    assert none is None
    torch.testing.assert_close(grad2, grad, rtol=0, atol=0)
    none, _ = pitorch.pi_objective_grad(R[0], D[0], 0.3, method=method, value=False)
    assert none is None
    with pytest.raises(ValueError) as info:
        pitorch.pi_objective_grad(R[0], D[0], damping)
    assert str(info.value) == "damping: one value per member needs R of shape (P = 3, n, n), got (3, 3)"
    with pytest.raises(ValueError) as info:
        pitorch.pi_objective_grad(R[:2], D[:2], damping)
    assert str(info.value) == "damping: one value per member needs R of shape (P = 3, n, n), got (2, 3, 3)"
    with pytest.raises(ValueError) as info:
        pitorch.pi_objective_grad(R[0].tolist(), D[0], damping)
    assert str(info.value) == "damping: one value per member needs R of shape (P = 3, n, n), got list"


def _time_local_pi_plain(R, D, tau):
    """½ ln|Σ_{τ|0}| − ½ ln|D| with Σ_{τ|0} = Σ_{k<τ} R^k D R^kᵀ (Eq. 12, 16), summed term by term in NumPy."""
    R, D = np.asarray(R, dtype=np.float64), np.asarray(D, dtype=np.float64)
    Sig = np.zeros_like(D)
    Rk = np.eye(len(R))
    for _ in range(tau):
        Sig += Rk @ D @ Rk.T
        Rk = R @ Rk
    return 0.5 * (np.linalg.slogdet(Sig)[1] - np.linalg.slogdet(D)[1])


def test_time_local_pi_mixes_dtypes_broadcasts_and_accepts_an_ill_conditioned_d():
    """time_local_pi against the plain sum of Eq. 12 in NumPy (float64): a float32 R with a float64 D is
    computed in float64; a batch of R against one D and one R against a batch of D broadcast, also for τ = 1
    (PI 0 for every element); a float32 D with condition number 1e6 (beyond 1/(16 n eps) = 2.6e5, but positive
    definite) is accepted, not declared singular."""
    R = torch.tensor([[0.5, 0.2], [-0.1, 0.7]], dtype=torch.float32)
    D = torch.tensor([[1.0, 0.3], [0.3, 0.5]], dtype=torch.float64)
    v = pitorch.time_local_pi(R, D, tau=3)
    assert v.dtype == torch.float64
    assert float(v) == pytest.approx(_time_local_pi_plain(R.double(), D, 3), rel=1e-12)
    v = pitorch.time_local_pi(D.to(torch.float32), R.double() @ R.double().mT + torch.eye(2, dtype=torch.float64), 2)
    assert v.dtype == torch.float64
    Rs = torch.stack([R.double(), 0.5 * R.double(), -R.double()])
    Ds = torch.stack([D, 2.0 * D, torch.eye(2, dtype=torch.float64)])
    for tau in (1, 2, 4):
        got_r, got_d = pitorch.time_local_pi(Rs, D, tau), pitorch.time_local_pi(R.double(), Ds, tau)
        assert got_r.shape == got_d.shape == (3,)
        for i in range(3):
            assert float(got_r[i]) == pytest.approx(_time_local_pi_plain(Rs[i], D, tau), rel=1e-12, abs=1e-14)
            assert float(got_d[i]) == pytest.approx(_time_local_pi_plain(R.double(), Ds[i], tau), rel=1e-12,
                                                    abs=1e-14)
    Dill = torch.diag(torch.tensor([1.0, 1e-6], dtype=torch.float32))
    v = pitorch.time_local_pi(R, Dill, tau=3)
    assert float(v) == pytest.approx(_time_local_pi_plain(R.double(), Dill.double(), 3), rel=1e-4)


# --- pitorch.estimators ------------------------------------------------------------------------------------


@pytest.mark.parametrize("tau, decay", [(1, 1.0), (2, 0.9)])
def test_online_gaussian_pi_members_equal_independent_estimators(tau, decay):
    """OnlineGaussianPI(members=P) against P separate OnlineGaussianPI, each fed its member's rows (the single
    estimator is itself checked against the batch estimate and the β^age-weighted covariance in
    tests/pitorch/test_estimators.py): the same moments and values, for a float32 input converted to the module's
    float64, before and after a state_dict round trip into a fresh estimator (whose history starts empty)."""
    from pitorch import OnlineGaussianPI
    P, B, n, T = 3, 5, 2, 14
    g = torch.Generator().manual_seed(tau)
    data = torch.randn(T, P, B, n, dtype=torch.float64, generator=g)
    data[..., 1] += 0.6 * torch.roll(data[..., 0], 1, 0)
    pop = OnlineGaussianPI(n, tau=tau, decay=decay, members=P)
    singles = [OnlineGaussianPI(n, tau=tau, decay=decay) for _ in range(P)]
    for t in range(T):
        pop.update(data[t].to(torch.float32))
        for p in range(P):
            singles[p].update(data[t, p].to(torch.float32).double())
    fresh = OnlineGaussianPI(n, tau=tau, decay=decay, members=P)
    fresh.load_state_dict(pop.state_dict())
    for est in (pop, fresh):
        assert est.steps == T and est.batch_size == B and est.history.shape == (tau, P, B, n)
        for p in range(P):
            torch.testing.assert_close(est.cov[p], singles[p].cov, rtol=1e-12, atol=1e-14)
            torch.testing.assert_close(est.mean[p], singles[p].mean, rtol=1e-12, atol=1e-14)
            assert float(est.value()[p]) == pytest.approx(float(singles[p].value()), rel=1e-10)
    extra = pop.get_extra_state()
    assert extra == {"steps": T, "batch_size": B, "n": n, "tau": tau, "members": P}
    nxt = torch.randn(P, B, n, dtype=torch.float64, generator=g)
    pop.update(nxt)
    fresh.update(nxt)
    torch.testing.assert_close(fresh.cov, pop.cov, rtol=1e-13, atol=1e-15)


def test_online_gaussian_pi_members_shape_errors():
    """The members' input check against the messages written out: the shape (P, B, n) it needs and what it
    got (a shape, or the type of a non-tensor), for each axis that can be wrong."""
    from pitorch import OnlineGaussianPI
    est = OnlineGaussianPI(2, members=3)
    want = "s must have shape (P = 3, B, 2) with B >= 1, got "
    for bad, got in [(torch.zeros(3, 4), "(3, 4)"), (torch.zeros(2, 4, 2), "(2, 4, 2)"),
                     (torch.zeros(3, 4, 1), "(3, 4, 1)"), (torch.zeros(3, 0, 2), "(3, 0, 2)"),
                     (torch.zeros(3, 4, 2, 1), "(3, 4, 2, 1)"), ([[0.0]], "list")]:
        with pytest.raises(ValueError) as info:
            est.update(bad)
        assert str(info.value) == want + got
    est.update(torch.zeros(3, 1, 2))   # B = 1 is a batch
    assert est.batch_size == 1


def test_online_gaussian_pi_single_state_dict_round_trip_and_reset():
    """A single estimator's state_dict loaded into a fresh one (empty history of another shape) continues with
    the same numbers as the original (compared value by value); reset() forgets everything, after which a new
    batch size is accepted and the estimate equals that of a new estimator fed the same data."""
    from pitorch import OnlineGaussianPI
    g = torch.Generator().manual_seed(3)
    data = torch.randn(12, 6, 2, dtype=torch.float64, generator=g)
    est = OnlineGaussianPI(2, tau=2, decay=0.95)
    for t in range(10):
        est.update(data[t])
    fresh = OnlineGaussianPI(2, tau=2, decay=0.95)
    fresh.load_state_dict(est.state_dict())
    assert fresh.history.shape == (2, 6, 2)
    for t in (10, 11):
        est.update(data[t])
        fresh.update(data[t])
    torch.testing.assert_close(fresh.cov, est.cov, rtol=0, atol=0)
    est.reset()
    assert est.steps == 0 and est.batch_size is None and est.history.shape == (2, 0, 2)
    other = OnlineGaussianPI(2, tau=2, decay=0.95)
    for t in range(8):
        est.update(data[t, :3])
        other.update(data[t, :3])
    torch.testing.assert_close(est.cov, other.cov, rtol=0, atol=0)
    assert float(est.value()) == float(other.value())


@pytest.mark.parametrize("where", ["first", "last"])
def test_ksg_refuses_a_sensor_constant_in_only_one_of_the_two_windows(where):
    """ksg_pi with standardize=True must refuse a coordinate whose standard deviation is 0 in x = s_t or in
    y = s_{t+τ} alone (a series constant except at its last or first sample): dividing by that deviation is
    what the check exists to prevent (computed here: the std of the window is exactly 0)."""
    from pitorch import ksg_pi
    g = torch.Generator().manual_seed(0)
    s = torch.randn(40, 2, dtype=torch.float64, generator=g)
    s[:, 1] = 0.0
    s[-1 if where == "first" else 0, 1] = 1.0          # only y (resp. x) sees the one non-zero sample
    x, y = s[:-1].numpy(), s[1:].numpy()
    assert (x[:, 1].std() == 0) == (where == "first") and (y[:, 1].std() == 0) == (where == "last")
    with pytest.raises(ValueError) as info:
        ksg_pi(s, k=3)
    assert str(info.value) == ("samples have a constant sensor: its standard deviation is 0, so it cannot be "
                               "standardized (drop it, or pass standardize=False)")


# --- pitorch.optim.tipi_numpy: the small path follows replaced tensors and changed hyperparameters ----------


def _replacing_run(use_small: bool, monkeypatch, steps=36):
    """TiPI (m = 2 motors, n = 3 sensors, τ = 3, one robot) on a model object, through the small path or the
    torch path; along the way the model's A, S and b, then C's and h's storage, are replaced, native changes,
    and every other step passes the noiseless action a."""
    from pitorch.optim import TiPI
    monkeypatch.setattr(small_paths, "SMALL_ROWS", 4 if use_small else 0)
    F64 = torch.float64
    g = torch.Generator().manual_seed(7)
    C = torch.nn.Parameter(0.8 * torch.eye(2, 3, dtype=F64) + 0.3 * torch.randn(2, 3, dtype=F64, generator=g))
    h = torch.nn.Parameter(0.1 * torch.randn(2, dtype=F64, generator=g))
    model = _ModelObject(n=3, m=2)
    model.A = model.A + 0.2 * torch.randn(3, 2, dtype=F64, generator=g)
    opt = TiPI([C, h], model=model, tau=3, lr=0.5, damping=1e-2, impl="numpy" if use_small else "torch")
    for t in range(steps):
        s = 0.5 * torch.randn(1, 3, dtype=F64, generator=g)
        a = torch.tanh(s @ C.detach().T + h.detach()) if t % 2 else None
        opt.step(s, a=a)
        if t == 8:
            model.A = model.A + 0.1 * torch.randn(3, 2, dtype=F64, generator=g)
        elif t == 12:
            model.S = model.S + 0.05 * torch.randn(3, 3, dtype=F64, generator=g)
        elif t == 16:
            model.b = model.b + 0.05 * torch.randn(3, dtype=F64, generator=g)
        elif t == 20:
            C.data = C.data.clone()
        elif t == 24:
            h.data = h.data + 0.01
        elif t == 28:
            opt.param_groups[0]["native"] = 1.6
    assert (opt._np_buffers is not None) == use_small, "the step did not take the path asked for"
    return C.detach().clone(), h.detach().clone(), opt.state[C]["Sigma"].clone()


def test_small_path_follows_replaced_model_tensors_parameters_and_native(monkeypatch):
    """The small (NumPy) path against the torch path (pitorch.optim.tipi_update, checked against the literal rule
    in tests/pitorch/optim/test_tipi.py) on a run in which the model's A, S, b are replaced by new tensors, C and h
    get new storage, and the group's native changes: the cached NumPy views and constants must follow each change, so
    the two runs agree to rounding."""
    C1, h1, S1 = _replacing_run(True, monkeypatch)
    C2, h2, S2 = _replacing_run(False, monkeypatch)
    torch.testing.assert_close(C1, C2, rtol=1e-11, atol=1e-13)
    torch.testing.assert_close(h1, h2, rtol=1e-11, atol=1e-13)
    torch.testing.assert_close(S1, S2, rtol=1e-11, atol=1e-13)
