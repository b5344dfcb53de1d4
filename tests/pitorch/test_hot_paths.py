"""The hot-path implementations of issue 7 against the plain computations they replace: batch-last products,
the min/max finiteness test, the one-LU pi_objective_grad, the doubling's stopping rule, the loop's ring
buffers and the batch-last state of worlds and estimators."""

import tempfile

import numpy as np
import pytest
import scipy.linalg
import torch

import pitorch
from pitorch.checks import check_finite
from pitorch.lyapunov import _doubling
from pitorch.models import LinearController, LinearForwardModel, LinearWorld
from pitorch.models.tensors import affine
from pitorch.models.tensors import gaussian as _gaussian
from pitorch.online import OnlineGaussianPI

F64 = torch.float64


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _batch_last(x):
    return x.mT.contiguous().mT


def _stable(n, rho, seed, dtype=F64):
    M = torch.randn(n, n, dtype=F64, generator=_gen(seed))
    return (rho * M / torch.linalg.eigvals(M).abs().max()).to(dtype)


def _spd(n, seed, dtype=F64):
    W = torch.randn(n, n, dtype=F64, generator=_gen(seed))
    return (torch.eye(n, dtype=F64) + W @ W.mT / n).to(dtype)


# ---- affine: x Mᵀ (+ add) computed as (M xᵀ)ᵀ ---------------------------------------------------------------

@pytest.mark.parametrize("layout", ["row-major", "batch-last"])
@pytest.mark.parametrize("with_add", [False, True])
def test_affine_equals_the_plain_product_and_its_gradient(layout, with_add):
    g = _gen(0)
    x = torch.randn(7, 3, dtype=F64, generator=g)
    if layout == "batch-last":
        x = _batch_last(x)
    M = torch.randn(4, 3, dtype=F64, generator=g, requires_grad=True)
    add = torch.randn(7, 4, dtype=F64, generator=g) if with_add else None
    x = x.requires_grad_(True)
    out = affine(x, M, add)
    ref = x @ M.mT + (add if with_add else 0)
    assert out.shape == (7, 4)
    assert torch.allclose(out, ref, rtol=1e-14, atol=1e-14)
    assert out.mT.is_contiguous()   # stored batch-last
    w = torch.randn(7, 4, dtype=F64, generator=g)
    gx, gM = torch.autograd.grad((out * w).sum(), (x, M))
    rx, rM = torch.autograd.grad((ref * w).sum(), (x, M))
    assert torch.allclose(gx, rx, rtol=1e-14) and torch.allclose(gM, rM, rtol=1e-14)


def test_affine_falls_back_for_other_shapes():
    x = torch.randn(2, 5, 3, dtype=F64, generator=_gen(1))
    M = torch.randn(4, 3, dtype=F64, generator=_gen(2))
    assert torch.allclose(affine(x, M), x @ M.mT)
    assert torch.allclose(affine(x, M, torch.ones(2, 5, 4, dtype=F64)), x @ M.mT + 1)


@pytest.mark.parametrize("shapes", [((1, 2, 2), (1, 2, 2)), ((3, 5, 4096), (3, 4096, 7)),
                                    ((1, 2, 4096), (1, 4096, 2)), ((2, 3), (3, 4)), ((1, 2, 3), (3, 4)),
                                    ((4, 2, 3), (1, 3, 2)), ((2, 1, 2, 3), (2, 1, 3, 2))])
def test_matmul_equals_the_operator_to_the_bit_with_its_gradients(shapes):
    """pitorch.xp.matmul (torch.bmm for two 3-D stacks of one batch size, the operator otherwise) against a @ b:
    values and both gradients equal to the bit; the NumPy backend's against numpy.matmul."""
    from pitorch.xp import NUMPY, TORCH, matmul

    g = _gen(5)
    a0, b0 = (torch.randn(sh, dtype=F64, generator=g) for sh in shapes)
    a, b = a0.clone().requires_grad_(), b0.clone().requires_grad_()
    a2, b2 = a0.clone().requires_grad_(), b0.clone().requires_grad_()
    out, ref = matmul(a, b), a2 @ b2
    assert torch.equal(out, ref) and TORCH.matmul is matmul
    G = torch.randn(ref.shape, dtype=F64, generator=g)
    (out * G).sum().backward()
    (ref * G).sum().backward()
    assert torch.equal(a.grad, a2.grad) and torch.equal(b.grad, b2.grad)
    assert np.array_equal(NUMPY.matmul(a0.numpy(), b0.numpy()), a0.numpy() @ b0.numpy())


def test_batch_noise_is_batch_last_and_has_the_covariance():
    L = torch.linalg.cholesky(torch.tensor([[2.0, 0.6], [0.6, 0.5]], dtype=F64))
    z = _gaussian((200_000,), L, _gen(3))
    assert z.shape == (200_000, 2) and z.mT.is_contiguous()
    cov = torch.cov(z.mT)
    target = L @ L.mT
    # standard error of a covariance entry: sqrt((S_ii S_jj + S_ij²) / N) ≤ 0.0071 here; 5 of them
    assert (cov - target).abs().max() < 0.035
    # the draws are z Lᵀ for the generator's (B, n) normals, as for any other batch shape
    zz = torch.randn(5, 2, dtype=F64, generator=_gen(4))
    assert torch.allclose(_gaussian((5,), L, _gen(4)), zz @ L.mT, rtol=1e-15, atol=1e-16)
    assert torch.equal(_gaussian((1, 5), L, _gen(4))[0], zz @ L.mT)


# ---- worlds, controllers, forward model, estimator in batch-last layout ---------------------------------------

def test_world_state_stays_batch_last_and_steps_match_the_formula():
    world = LinearWorld.oscillator(0.6, 0.7, m=0.5, sigma2=0.1, batch=5, generator=_gen(5))
    assert world.state.mT.is_contiguous()
    world.reset()
    a = torch.randn(5, 2, dtype=F64, generator=_gen(6))   # a row-major action works as well
    s1 = world.step(a)
    assert s1.mT.is_contiguous() and world.state.mT.is_contiguous()
    world2 = LinearWorld.oscillator(0.6, 0.7, m=0.5, sigma2=0.1, batch=5, generator=_gen(5))
    s_ref = world2.reset()
    xi = world2.sample_noise()
    assert torch.allclose(s1, s_ref @ world2.T.mT + a @ world2.V.mT + xi, rtol=1e-13, atol=1e-14)
    # reset with a given (row-major) state: stored batch-last, equal values, a copy
    x = torch.randn(5, 2, dtype=F64, generator=_gen(7))
    world.reset(x)
    assert world.state.mT.is_contiguous() and torch.equal(world.state, x)
    x.add_(1)
    assert not torch.equal(world.state, x)
    # a loaded state keeps the layout (so a resumed run rounds like an uninterrupted one)
    fresh = LinearWorld.oscillator(0.6, 0.7, m=0.5, sigma2=0.1, batch=5)
    fresh.load_state_dict(world.state_dict())
    assert fresh.state.mT.is_contiguous() and torch.equal(fresh.state, world.state)


def test_controller_and_model_match_the_plain_formulas():
    g = _gen(8)
    C = torch.randn(2, 3, dtype=F64, generator=g)
    ctrl = LinearController(C, D2=0.3 * torch.eye(2, dtype=F64), generator=_gen(9))
    s = _batch_last(torch.randn(6, 3, dtype=F64, generator=g))
    a = ctrl(s)
    theta = torch.randn(6, 2, dtype=F64, generator=_gen(9)) @ torch.linalg.cholesky(0.3 * torch.eye(2, dtype=F64)).mT
    assert torch.allclose(a, s @ C.mT + theta, rtol=1e-13, atol=1e-14)
    model = LinearForwardModel(3, 2, learn_world=True)
    s_next = torch.randn(6, 3, dtype=F64, generator=g)
    pred = model.predict(s, a)
    assert torch.allclose(pred, a @ model.A.mT + s @ model.S.mT + model.b, rtol=1e-13, atol=1e-14)
    xi = model.learn(s, a, s_next)
    assert torch.equal(xi, s_next - pred)
    # the RLS sums equal the plain products xᵀx, xᵀy
    x = torch.cat([a, s, torch.ones(6, 1, dtype=F64)], 1)
    assert torch.allclose(model.Rxx, x.mT @ x, rtol=1e-13)
    assert torch.allclose(model.Rxy, x.mT @ s_next, rtol=1e-13)


def test_online_pi_history_is_batch_last_and_survives_a_state_dict():
    est = OnlineGaussianPI(2, tau=2, decay=0.9)
    g = _gen(10)
    xs = [torch.randn(16, 2, dtype=F64, generator=g) for _ in range(12)]
    for x in xs[:6]:
        est.update(_batch_last(x))
    assert est.history.shape == (2, 16, 2) and est.history[0].mT.is_contiguous()
    other = OnlineGaussianPI(2, tau=2, decay=0.9)
    other.load_state_dict(est.state_dict())
    assert other.history[0].mT.is_contiguous()
    for x in xs[6:]:
        est.update(x)
        other.update(x)
    assert torch.equal(est.cov, other.cov) and torch.equal(est.value(), other.value())
    # the same estimate as from row-major input
    ref = OnlineGaussianPI(2, tau=2, decay=0.9)
    for x in xs:
        ref.update(x)
    assert torch.allclose(ref.cov, est.cov, rtol=1e-12, atol=1e-15)


# ---- check_finite by min and max ------------------------------------------------------------------------------

@pytest.mark.parametrize("layout", ["row-major", "batch-last"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_check_finite_finds_and_names_the_bad_entry(layout, bad):
    x = torch.randn(50, 3, dtype=F64, generator=_gen(11))
    x[37, 2] = bad
    if layout == "batch-last":
        x = _batch_last(x)
    with pytest.raises(ValueError, match=r"x must be finite, found .* at index \(37, 2\)"):
        check_finite(x, "x")


def test_all_finite_agrees_with_isfinite():
    from pitorch.checks import all_finite

    g = _gen(13)
    big = torch.finfo(F64).max
    cases = [torch.randn(64, 3, dtype=F64, generator=g), torch.tensor([[big, -big]], dtype=F64),
             torch.zeros(0, 2, dtype=F64), torch.tensor([1, 2]), torch.tensor(float("nan"), dtype=torch.float32)]
    for bad in (float("nan"), float("inf"), -float("inf")):
        x = torch.randn(64, 3, dtype=F64, generator=g)
        x[5, 1] = bad
        cases += [x, _batch_last(x), x[:, :2]]
    for x in cases:
        assert all_finite(x) == bool(torch.isfinite(x).all()), x


def test_check_finite_accepts_extreme_finite_values_and_empty_tensors():
    big = torch.finfo(F64).max
    check_finite(torch.tensor([[big, -big]], dtype=F64), "x")   # max − min overflows: settled exactly
    check_finite(torch.zeros(0, 3, dtype=F64), "x")
    check_finite(torch.tensor([1, 2, 3]), "x")                    # integers are always finite
    with pytest.raises(ValueError, match="at index"):
        check_finite(torch.tensor([[big, float("nan")]], dtype=F64), "x")


# ---- pi_objective_grad: one LU for both Lyapunov equations ---------------------------------------------------

CASES = [  # (n, rho, damping, dtype, rtol)
    (1, 0.9, 0.0, F64, 1e-12), (2, 0.5, 0.1, F64, 1e-12), (2, 0.99, 0.0, F64, 1e-9), (3, 0.8, 0.2, F64, 1e-12),
    (5, 0.95, 0.05, F64, 1e-11), (8, 0.9, 0.1, F64, 1e-11), (2, 0.9, 0.1, torch.float32, 1e-4),
    (6, 0.7, 0.0, torch.float32, 1e-4),
]


@pytest.mark.parametrize(("n", "rho", "damping", "dtype", "rtol"), CASES)
def test_single_problem_gradient_equals_autograd_and_scipy(n, rho, damping, dtype, rtol):
    R, D = _stable(n, rho, seed=n), _spd(n, seed=n + 100)
    R, D = R.to(dtype), D.to(dtype)
    K, grad = pitorch.pi_objective_grad(R, D, damping)
    K0, grad0 = pitorch.pi_objective_grad(R, D, damping, value=False)
    assert K0 is None and torch.equal(grad0, grad)
    Rg = R.clone().requires_grad_(True)
    ref = pitorch.pi_objective(Rg, D, damping=damping, method="doubling")
    (ref_grad,) = torch.autograd.grad(ref, Rg)
    assert abs(K.item() - ref.item()) <= rtol * abs(ref.item()) + 10 * torch.finfo(dtype).eps
    assert torch.linalg.matrix_norm(grad - ref_grad) <= rtol * torch.linalg.matrix_norm(ref_grad)
    if dtype == F64:   # an independent value: SciPy's solver and log-determinants
        S = scipy.linalg.solve_discrete_lyapunov(R.numpy(), D.numpy())
        k = 0.5 * (np.linalg.slogdet(S)[1] - np.linalg.slogdet(D.numpy())[1]) - damping * np.trace(S)
        assert abs(K.item() - k) <= 1e-9 * abs(k) + 1e-12


def test_single_problem_errors_are_those_of_the_general_path():
    D = torch.eye(2, dtype=F64)
    with pytest.raises(pitorch.UnstableDynamicsError, match="spectral radius 1.2"):
        pitorch.pi_objective_grad(torch.diag(torch.tensor([1.2, 0.5], dtype=F64)), D)
    with pytest.raises(pitorch.UnstableDynamicsError):   # check=False still checks stability
        pitorch.pi_objective_grad(torch.diag(torch.tensor([-1.0, 0.5], dtype=F64)), D, check=False)
    with pytest.raises(ValueError, match="D must be positive definite"):
        pitorch.pi_objective_grad(0.5 * torch.eye(2, dtype=F64), -D)
    with pytest.raises(ValueError, match="R must be finite"):
        pitorch.pi_objective_grad(torch.tensor([[0.5, float("nan")], [0.0, 0.5]], dtype=F64), D)
    with pytest.raises(ValueError, match="value must be True or False, got 'no'"):
        pitorch.pi_objective_grad(0.5 * torch.eye(2, dtype=F64), D, value="no")


def test_batched_problems_take_the_general_path_and_agree():
    R = torch.stack([_stable(3, 0.9, seed=s) for s in range(4)])
    D = torch.stack([_spd(3, seed=s) for s in range(4)])
    K, grad = pitorch.pi_objective_grad(R, D, 0.1)
    for i in range(4):
        k, g = pitorch.pi_objective_grad(R[i], D[i], 0.1)
        assert torch.allclose(K[i], k, rtol=1e-12) and torch.allclose(grad[i], g, rtol=1e-10, atol=1e-13)


# ---- the doubling's stopping rule ------------------------------------------------------------------------------

@pytest.mark.parametrize(("rho", "steps"), [(0.5, 5), (0.9, 8), (0.95, 9), (0.999, 15)])
def test_doubling_stops_when_the_remainder_is_below_eps(rho, steps):
    """‖A_j‖_F⁴ < eps bounds the remainder A_{j+1} Σ A_{j+1}ᵀ; for R = ρ U(φ) the step count is the least j with
    (√2 ρ^(2^j))⁴ < eps, and Σ = 1/(1 − ρ²) is reached to rounding."""
    R = rho * pitorch.rotation(torch.tensor(1.0, dtype=F64))
    S, taken, converged = _doubling(R[None], torch.eye(2, dtype=F64)[None])
    expect = next(j + 1 for j in range(60) if (2 * rho ** (2 ** (j + 1))) ** 2 < torch.finfo(F64).eps)
    assert taken == steps == expect and bool(converged.all())
    exact = 1 / (1 - rho * rho)
    assert torch.allclose(S[0], exact * torch.eye(2, dtype=F64), rtol=2e-13 / (1 - rho))


def test_doubling_is_exact_for_non_normal_loops():
    for seed, rho in [(0, 0.6), (1, 0.95), (2, 0.99)]:
        R, D = _stable(6, rho, seed), _spd(6, seed)
        S = pitorch.lyapunov(R, D, method="doubling")
        ref = scipy.linalg.solve_discrete_lyapunov(R.numpy(), D.numpy())
        assert np.abs(S.numpy() - ref).max() <= 1e-11 * np.abs(ref).max()
        assert torch.linalg.matrix_norm(S - R @ S @ R.mT - D) <= 1e-12 * torch.linalg.matrix_norm(S)


# ---- spectral radius: LAPACK for a few matrices, closed form for a batch -------------------------------------

def test_spectral_radius_paths_agree():
    R = torch.stack([_stable(2, 0.3 + 0.05 * k, seed=k) for k in range(12)])
    R[3] = torch.tensor([[0.0, -0.7], [0.7, 0.0]], dtype=F64)   # a complex pair
    batched = pitorch.spectral_radius(R)                       # closed form (> 8 matrices)
    few = torch.cat([pitorch.spectral_radius(R[i:i + 3]) for i in range(0, 12, 3)])   # LAPACK
    single = torch.stack([pitorch.spectral_radius(R[i]) for i in range(12)])
    exact = torch.linalg.eigvals(R).abs().amax(-1)
    for x in (batched, few, single):
        assert torch.allclose(x, exact, rtol=1e-13)


# ---- the loop's ring buffers ------------------------------------------------------------------------------------

def test_ring_keeps_the_last_rows_oldest_first():
    from pitorch.train.diagnostics import Ring as _Ring

    ring = _Ring(5, (2,), F64, "cpu")
    rows = [torch.full((2,), float(k), dtype=F64) for k in range(13)]
    for k, r in enumerate(rows):
        ring.push(r)
        expect = torch.stack(rows[max(0, k - 4):k + 1])
        assert torch.equal(ring.value(), expect)
    other = _Ring(5, (2,), F64, "cpu")
    other.load(ring.value())
    other.push(rows[0])
    assert torch.equal(other.value(), torch.stack(rows[9:13] + rows[:1]))
    v = ring.value()
    ring.push(rows[0])
    assert torch.equal(v, torch.stack(rows[8:13]))   # a value is a copy, not a view of the buffer


def test_loop_windows_match_a_plain_record(tmp_path):
    from pitorch.train.diagnostics import PHASE_STEPS, SPECTRUM_DTYPE, SPECTRUM_STEPS, dominant_frequencies
    from pitorch.train.experiments import StationaryConfig, build_stationary
    from pitorch.train.loop import Loop
    from pitorch.train.tensorboard import RunLogger

    cfg = StationaryConfig(n=2, batch=64, steps=600, warmup=50, log_every=1000, checkpoint_every=1000)
    setup = build_stationary(cfg, {}, _gen(12))
    loop = Loop(setup, tmp_path, cfg, progress=False)
    seen = []
    step = loop.setup.world.step   # the member's world, stacked: (1, B, n)

    def recording(a, s=None):
        out = step(a, s)
        seen.append(out.detach().clone())
        return out

    loop.setup.world.step = recording
    logger = RunLogger(tempfile.mkdtemp(dir=tmp_path))
    loop.run(600, logger)
    logger.close()
    assert torch.equal(loop.phase, torch.stack([x[:, 0] for x in seen[-PHASE_STEPS:]]))
    # the spectrum's window is kept in SPECTRUM_DTYPE (float32): the sensors rounded once
    assert loop.recent.dtype == SPECTRUM_DTYPE
    assert torch.equal(loop.recent, torch.stack([x[:, :8] for x in seen[-SPECTRUM_STEPS:]]).to(SPECTRUM_DTYPE))
    freq = dominant_frequencies(loop._recent.buf, loop._recent.count)
    assert freq.shape == (1,) and 0 < float(freq) <= 0.5
