"""pitorch.estimators and pitorch.metrics: the edges the accuracy tests leave open (issue 17, mutation pass).

References are written out independently: Kraskov et al. (2004) algorithm 1 over all pairs at small N, the
β^age-weighted moments as explicit NumPy sums, the Gaussian MI from NumPy log-determinants, the metric gradients
H⁻¹ ∇ G⁻¹ from NumPy solves. Error messages are matched in full (the library promises messages that name the
argument and the value)."""

import math
import re

import numpy as np
import pytest
import torch
from conftest import foreign_defaults
from scipy.special import digamma

from pitorch.estimators import gaussian_pi, ksg_pi
from pitorch.metrics import Euclidean, Pullback, RightInvariant, SingularMetricError, TwoSided
from pitorch.online import OnlineGaussianPI

F64, F32 = torch.float64, torch.float32


def _full(message: str) -> str:
    return "^" + re.escape(message) + "$"


def _series(T, n, seed, scale=1.0):
    """A (T, n) AR(1) series (a rotation-like R plus unit noise): correlated neighbours, no ties."""
    rng = np.random.default_rng(seed)
    R = 0.7 * np.array([[0.8, -0.6], [0.6, 0.8]])[:n, :n]
    s = np.zeros((T, n))
    for t in range(1, T):
        s[t] = R @ s[t - 1] + rng.standard_normal(n)
    return scale * s


def _ksg_reference(x: np.ndarray, y: np.ndarray, k: int) -> float:
    """Kraskov, Stögbauer, Grassberger (2004), algorithm 1 over all pairs (max-norm): ε_i the joint distance to the
    k-th nearest other point, n_x, n_y the other points strictly closer than ε_i in each marginal."""
    N = len(x)
    dx = np.abs(x[:, None, :] - x[None, :, :]).max(-1)
    dy = np.abs(y[:, None, :] - y[None, :, :]).max(-1)
    total = 0.0
    for i in range(N):
        others = [j for j in range(N) if j != i]
        eps = sorted(max(dx[i, j], dy[i, j]) for j in others)[k - 1]
        total += digamma(sum(dx[i, j] < eps for j in others) + 1) + digamma(sum(dy[i, j] < eps for j in others) + 1)
    return float(digamma(k) + digamma(N) - total / N)


def _gaussian_mi(C: np.ndarray, n: int) -> float:
    """½ ln|C_xx| + ½ ln|C_yy| − ½ ln|C| of a 2n × 2n covariance."""
    ld = lambda a: np.linalg.slogdet(a)[1]  # noqa: E731
    return 0.5 * (ld(C[:n, :n]) + ld(C[n:, n:]) - ld(C))


def _weighted_moments(s: np.ndarray, tau: int, decay: float):
    """Mean and (1/N) covariance of the pairs z = (s_u, s_{u+τ}) of s (T, B, n), update u's B pairs weighted by
    β^(U−1−u), normalized; explicit sums over u and b."""
    T, B, n = s.shape
    U = T - tau
    w = np.array([decay ** (U - 1 - u) for u in range(U)])
    w = w / w.sum()
    z = np.concatenate([s[:-tau], s[tau:]], axis=-1)
    mean = sum(w[u] * z[u, b] for u in range(U) for b in range(B)) / B
    cov = sum(w[u] * np.outer(z[u, b] - mean, z[u, b] - mean) for u in range(U) for b in range(B)) / B
    return mean, cov


# ================================================================================ pitorch.estimators: inputs

def test_samples_that_are_not_an_array_of_floats_are_named_by_type():
    """A value NumPy cannot make a numeric tensor of is refused with its type name."""
    with pytest.raises(ValueError, match=_full("samples must be a tensor or array of floats, got str")):
        gaussian_pi("abc")


@pytest.mark.parametrize("shape", [(10, 0), (10, 0, 2), (10, 3, 0)])
def test_samples_with_an_empty_sensor_or_batch_axis_are_refused(shape):
    """n = 0 or B = 0 is no sample: the shape message, for a 2-D as well as a 3-D input."""
    with pytest.raises(ValueError, match=_full(f"samples must have shape (T, n) or (T, B, n) with n, B >= 1, got "
                                               f"shape {shape}")):
        gaussian_pi(torch.zeros(shape, dtype=F64))


def test_too_few_pairs_message_names_what_each_estimator_needs():
    """need = τ + ⌈N_min / B⌉ time steps, the estimator's reason, and N = (T − τ)·B written out, including T <= τ
    (N = 0, not negative)."""
    s = _series(8, 2, 0)
    with pytest.raises(ValueError, match=_full(
            "samples must have at least 5 time steps for tau=3, got 3 (the KSG estimate needs N >= 2 pairs "
            "(s_t, s_t+tau); B = 1 trajectories of T time steps give N = (T - tau) * B = 0)")):
        ksg_pi(s[:3], tau=3)
    with pytest.raises(ValueError, match=_full(
            "samples must have at least 8 time steps for tau=3, got 4 (the Gaussian estimate for n = 2 sensors (a "
            "nonsingular 4 x 4 joint covariance) needs N >= 5 pairs (s_t, s_t+tau); B = 1 trajectories of T time "
            "steps give N = (T - tau) * B = 1)")):
        gaussian_pi(s[:4], tau=3)
    three = np.stack([s[:2], s[2:4], s[4:6]], axis=1)       # (T = 2, B = 3, n = 2): N = 3 < 5
    with pytest.raises(ValueError, match=_full(
            "samples must have at least 3 time steps for tau=1, got 2 (the Gaussian estimate for n = 2 sensors (a "
            "nonsingular 4 x 4 joint covariance) needs N >= 5 pairs (s_t, s_t+tau); B = 3 trajectories of T time "
            "steps give N = (T - tau) * B = 3)")):
        gaussian_pi(three)


def test_exactly_the_minimum_number_of_pairs_is_enough():
    """N = 2n + 1 pairs for the Gaussian estimate (the plug-in formula by NumPy log-determinants) and N = 2 for
    KSG (k = 1: the definition over both pairs)."""
    s = _series(6, 2, 1)                                     # N = 5 = 2n + 1
    x, y = s[:-1], s[1:]
    C = np.cov(np.hstack([x, y]), rowvar=False, bias=True)
    assert gaussian_pi(torch.tensor(s)).item() == pytest.approx(_gaussian_mi(C, 2), rel=1e-10)
    s3 = np.array([[0.0], [1.0], [3.0]])                     # N = 2
    assert ksg_pi(s3, k=1, standardize=False).item() == pytest.approx(
        _ksg_reference(s3[:-1], s3[1:], 1), abs=1e-14)


# ================================================================================ gaussian_pi

@pytest.mark.parametrize("where", ["x", "y"])
def test_gaussian_pi_refuses_a_singular_covariance_in_one_window_only(where):
    """A sensor constant in x = s_t only (its one other value is the last sample) or in y = s_{t+1} only (the first
    sample): that marginal covariance is singular, the other is not, and the estimate is refused, message in full."""
    s = _series(30, 2, 2)
    s[:, 1] = 0.0
    s[-1 if where == "x" else 0, 1] = 1.0
    with pytest.raises(ValueError, match=_full(
            "samples have a singular covariance (a constant sensor, or sensors that are linearly dependent): the "
            "Gaussian predictive information is undefined")):
        gaussian_pi(s)


# ================================================================================ ksg_pi

def test_ksg_default_k_is_4():
    """ksg_pi(samples) is the k = 4 estimate (the documented default), by the definition over all pairs."""
    s = _series(60, 2, 3)
    x, y = s[:-1], s[1:]
    want = _ksg_reference(x / x.std(0), y / y.std(0), 4)
    assert ksg_pi(s).item() == pytest.approx(want, abs=1e-12)
    assert abs(want - _ksg_reference(x / x.std(0), y / y.std(0), 5)) > 1e-3   # k matters for these data


def test_ksg_standardizes_float32_samples_in_float64():
    """float32 samples are converted to float64 before the standard deviations are taken: values of order 1e20
    (whose squares overflow float32) give the estimate of the same values in float64."""
    s32 = (_series(50, 2, 4) * 1e20).astype(np.float32)
    s = s32.astype(np.float64)
    x, y = s[:-1], s[1:]
    want = _ksg_reference(x / x.std(0), y / y.std(0), 3)
    assert ksg_pi(s32, k=3).item() == pytest.approx(want, abs=1e-12)
    assert ksg_pi(torch.tensor(s32), k=3).item() == pytest.approx(want, abs=1e-12)


def test_ksg_duplicates_message_counts_the_pairs_with_k_duplicates():
    """Three identical pairs with k = 2: each has 2 exact duplicates (ε_i = 0), and the message counts 3."""
    rng = np.random.default_rng(5)
    x = rng.standard_normal(20)
    y = rng.standard_normal(20)
    x[[3, 8, 15]] = 0.5
    y[[3, 8, 15]] = -1.0
    pairs = np.stack([x, y])[..., None]                      # (2, N, 1): N two-step trajectories = the pairs
    with pytest.raises(ValueError, match=_full(
            "samples contain 3 pairs (s_t, s_t+tau) with at least k=2 exact duplicates: the KSG estimator assumes "
            "continuous data (add small noise)")):
        ksg_pi(pairs, k=2, standardize=False)


# ================================================================================ OnlineGaussianPI

def test_online_constructor_messages():
    """decay must be a real number in [0, 1] (a bool is not one); members an integer >= 1."""
    for bad in (True, "0.5"):
        with pytest.raises(ValueError, match=_full(f"decay must be a number in [0, 1], got {bad!r}")):
            OnlineGaussianPI(2, decay=bad)
    with pytest.raises(ValueError, match=_full("members must be an integer >= 1, got 0")):
        OnlineGaussianPI(2, members=0)


@pytest.mark.parametrize("members", [None, 4])
def test_online_new_estimator_has_an_empty_history(members):
    """Before the first update the history holds no batch: shape (τ, 0, n), or (τ, P, 0, n) for a population,
    and the moments are zero."""
    est = OnlineGaussianPI(2, tau=3, members=members)
    lead = () if members is None else (members,)
    assert est.history.shape == (3, *lead, 0, 2)
    assert est.history_mean.shape == (3, *lead, 2) and est.history_cov.shape == (3, *lead, 2, 2)
    assert est.mean.shape == (*lead, 4) and est.cov.shape == (*lead, 4, 4)
    assert not est.mean.any() and not est.cov.any()


def test_online_update_messages():
    """A non-floating batch is named by its dtype (a tensor) or its type (anything else); an empty batch by its
    shape; a population's batch of another B by the old B and the new shape."""
    est = OnlineGaussianPI(2)
    with pytest.raises(ValueError, match=_full("s must be a floating tensor of shape (B, 2), got torch.int64")):
        est.update(torch.zeros(3, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match=_full("s must be a floating tensor of shape (B, 2), got list")):
        est.update([[0.0, 1.0]])
    with pytest.raises(ValueError, match=_full("s must have shape (B, 2) with B >= 1, got shape (0, 2)")):
        est.update(torch.zeros(0, 2, dtype=F64))
    pop = OnlineGaussianPI(2, members=3)
    pop.update(torch.zeros(3, 4, 2, dtype=F64))
    with pytest.raises(ValueError, match=_full("s must keep the batch size of the earlier updates, B = 4, got "
                                               "shape (3, 5, 2) (call reset() to start over)")):
        pop.update(torch.zeros(3, 5, 2, dtype=F64))


@pytest.mark.parametrize("B", [3, 6])   # B = 3: NumPy small path, B = 6: torch path (pitorch.small.SMALL_ROWS = 4)
@pytest.mark.parametrize("members", [None, 2])
def test_online_float32_batches_are_accumulated_in_the_module_dtype(B, members):
    """float32 batches fed to a float64 estimator: the moments are the β-weighted ones of the same values in
    float64 (to 1e-12; accumulating in float32 would be off by ~1e-8)."""
    T, n, tau, decay = 12, 2, 2, 0.8
    P = 1 if members is None else members
    rng = np.random.default_rng(6 + B)
    s32 = torch.tensor(rng.standard_normal((T, P, B, n)).cumsum(0) + 3.0, dtype=F32)
    est = OnlineGaussianPI(n, tau=tau, decay=decay, members=members)
    for t in range(T):
        est.update(s32[t, 0] if members is None else s32[t])
    for p in range(P):
        mean, cov = _weighted_moments(s32[:, p].double().numpy(), tau, decay)
        got_mean, got_cov = (est.mean, est.cov) if members is None else (est.mean[p], est.cov[p])
        np.testing.assert_allclose(got_mean.numpy(), mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got_cov.numpy(), cov, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("B", [3, 6])
@pytest.mark.parametrize("members", [None, 2])
def test_online_buffers_on_another_device_take_cpu_batches(B, members):
    """An estimator made on another device (here ``meta``, which every op must be placed on explicitly) is fed
    CPU batches, small (B = 3) and not: each batch is moved to the buffers' device, which the moments and the
    value keep."""
    est = OnlineGaussianPI(2, tau=2, device="meta", members=members)
    lead = () if members is None else (members,)
    g = torch.Generator().manual_seed(B)
    for _ in range(6):
        est.update(torch.randn(*lead, B, 2, dtype=F64, generator=g))
    assert est.steps == 6 and est.batch_size == B
    assert est.cov.device.type == est.history.device.type == "meta" and est.history.shape == (2, *lead, B, 2)
    value = est.value()
    assert value.device.type == "meta" and value.shape == lead and value.dtype == F64


@pytest.mark.parametrize("where", ["x", "y"])
def test_online_value_is_zero_where_one_marginal_is_singular(where):
    """A sensor constant in the s_{t−τ} block only (or the s_t block only) of the moments: value() is 0, as
    documented, though the other block is regular."""
    rng = np.random.default_rng(7)
    T, B = 12, 5
    s = rng.standard_normal((T, B, 2))
    s[:, :, 1] = 0.0
    s[-1 if where == "x" else 0, :, 1] = rng.standard_normal(B)    # seen in y = s_t only (resp. x only)
    est = OnlineGaussianPI(2, decay=1.0)
    for t in range(T):
        est.update(torch.tensor(s[t]))
    _, cov = _weighted_moments(s, 1, 1.0)
    blocks = (cov[:2, :2], cov[2:, 2:]) if where == "x" else (cov[2:, 2:], cov[:2, :2])
    assert np.linalg.matrix_rank(blocks[0]) == 1 and np.linalg.matrix_rank(blocks[1]) == 2
    assert est.ready and est.value().item() == 0.0


def test_online_members_a_poisoned_member_leaves_the_others_alone():
    """A NaN in one member's batch poisons that member's moments only: the other members' values are those of
    a separate estimator fed their rows."""
    g = torch.Generator().manual_seed(8)
    s = torch.randn(20, 3, 5, 2, dtype=F64, generator=g)
    s[..., 1] += 0.7 * torch.roll(s[..., 0], 1, 0)
    s[4, 0, 2, 1] = float("nan")
    pop = OnlineGaussianPI(2, decay=0.9, members=3)
    singles = [OnlineGaussianPI(2, decay=0.9) for _ in range(3)]
    for t in range(20):
        pop.update(s[t])
        for p in (1, 2):
            singles[p].update(s[t, p])
    values = pop.value()
    for p in (1, 2):
        assert values[p].item() == pytest.approx(singles[p].value().item(), rel=1e-12)
        assert values[p].item() > 0.05


def test_online_state_dict_without_history_reports_it_missing():
    """load_state_dict(strict=False) of a state without the history buffer lists it as missing (it does not fail
    looking it up) and loads the rest."""
    src = OnlineGaussianPI(2, decay=0.9)
    g = torch.Generator().manual_seed(9)
    for _ in range(6):
        src.update(torch.randn(5, 2, dtype=F64, generator=g))
    state = {k: v for k, v in src.state_dict().items() if k != "history"}
    dst = OnlineGaussianPI(2, decay=0.9)
    result = dst.load_state_dict(state, strict=False)
    assert result.missing_keys == ["history"] and result.unexpected_keys == []
    assert torch.equal(dst.cov, src.cov) and dst.steps == 6


def test_online_population_state_into_a_single_estimator_is_refused_on_the_moments_only():
    """A population's state (P = 3, B = 2 = n) loaded into a single estimator: torch's size check refuses the
    moments of another shape; the history, whose batch axis is data-dependent, is taken in the saved shape and
    is not reported."""
    pop = OnlineGaussianPI(2, tau=1, members=3)
    g = torch.Generator().manual_seed(10)
    for _ in range(4):
        pop.update(torch.randn(3, 2, 2, dtype=F64, generator=g))
    with pytest.raises(RuntimeError) as info:
        OnlineGaussianPI(2, tau=1).load_state_dict(pop.state_dict())
    message = str(info.value)
    assert "size mismatch for mean" in message and "size mismatch for cov" in message
    assert "size mismatch for history:" not in message


# ================================================================================ pitorch.metrics

V3 = torch.tensor([[1.0, 0.5, 0.0], [0.0, 1.2, 0.3], [0.2, 0.0, 0.8]], dtype=F64)


def _rand(*shape, seed=0, dtype=F64):
    return torch.randn(*shape, dtype=F64, generator=torch.Generator().manual_seed(seed)).to(dtype)


def _spd(n, seed):
    X = _rand(n, n, seed=seed)
    return X @ X.T + 0.5 * torch.eye(n, dtype=F64)


def test_metric_repr_is_the_class_name():
    assert repr(Euclidean()) == "Euclidean()" and repr(TwoSided()) == "TwoSided()"
    assert repr(RightInvariant()) == "RightInvariant()"


@pytest.mark.parametrize("bad, message", [
    ("V", "response V must be a tensor or a zero-argument callable returning one, got str"),
    (lambda: None, "response V must be a tensor or a zero-argument callable returning one, got NoneType"),
    (torch.eye(2, dtype=torch.int64), "response V must have a floating dtype, got torch.int64"),
    (torch.ones(2, dtype=F64), "response V must be a matrix, or a stack of matrices (P, ·, ·) one per member, got "
                               "shape (2,)"),
    (torch.tensor([[1.0, math.nan], [0.0, 1.0]], dtype=F64), "response V must be finite, found nan at index (0, 1)"),
])
def test_pullback_response_messages(bad, message):
    """The response V is checked (a tensor or callable, floating, 2-D, finite), the message naming it."""
    with pytest.raises(ValueError, match=_full(message)):
        Pullback(bad).gradient(torch.ones(2, 2, dtype=F64), torch.zeros(2, 2, dtype=F64))


def test_pullback_one_response_does_not_fit_a_stacked_parameter():
    """A 2-D V is one learner's: a stacked (P, m, n) parameter beside it is named, not broadcast."""
    with pytest.raises(ValueError, match=_full("response V of shape (2, 2) does not fit a parameter of shape "
                                               "(3, 2, 2): V must have 3 columns (one per motor)")):
        Pullback(torch.eye(2, dtype=F64)).gradient(torch.ones(3, 2, 2, dtype=F64), torch.zeros(3, 2, 2, dtype=F64))


@pytest.mark.parametrize("bad, message", [
    (1.0, "Invalid rcond: 1.0"), (1.5, "Invalid rcond: 1.5"), (-0.1, "Invalid rcond: -0.1"), ("x", "Invalid rcond: x"),
])
def test_pullback_rcond_must_be_in_0_1(bad, message):
    with pytest.raises(ValueError, match=_full(message)):
        Pullback(V3, rcond=bad)


def test_pullback_rcond_zero_accepts_any_nonsingular_v():
    """rcond = 0 is allowed: only a failed Cholesky factorization (or a zero pivot) counts as singular."""
    V = torch.diag(torch.tensor([1.0, 1e-7], dtype=F64))
    e = _rand(2, 2, seed=1)
    np.testing.assert_allclose(Pullback(V, rcond=0.0).gradient(e, e).numpy(),
                               np.linalg.solve((V.T @ V).numpy(), e.numpy()), rtol=1e-12)


def test_pullback_wide_v_message_and_regularized_solve():
    """V with fewer sensors than motors: refused with its own message at δ = 0; with δ = 1 the solve
    (VᵀV + 1)⁻¹ ∇."""
    V = torch.tensor([[1.0, 0.0, 2.0], [0.0, 1.0, 1.0]], dtype=F64)      # 2 sensors, 3 motors
    e = _rand(3, 2, seed=2)
    with pytest.raises(SingularMetricError, match=_full(
            "response V of shape (2, 3) has fewer sensors than motors: V^T V is singular; set regularization > 0")):
        Pullback(V).gradient(e, e)
    want = np.linalg.solve(V.numpy().T @ V.numpy() + np.eye(3), e.numpy())
    np.testing.assert_allclose(Pullback(V, regularization=1.0).gradient(e, e).numpy(), want, rtol=1e-12)


def test_pullback_singularity_test_is_pivot_ratio_at_most_rcond():
    """V counts as singular when its smallest Cholesky pivot of VᵀV is <= rcond times the largest (pivots 2 and
    1e-3 here: ratio 5e-4), even though the factorization succeeds; the message gives V's singular values.
    Equality counts (ratio 0.5 at rcond 0.5); just below the ratio the gradient is the solve."""
    V = torch.diag(torch.tensor([2.0, 1e-3], dtype=F64))
    e = _rand(2, 2, seed=3)
    with pytest.raises(SingularMetricError, match=_full(
            "response V is singular: smallest singular value 0.001, largest 2 (V^T V has no Cholesky factor with "
            "pivots above rcond = 0.001 times the largest); set regularization > 0 to use (V^T V + delta 1)^-1")):
        Pullback(V, rcond=1e-3).gradient(e, e)
    half = torch.diag(torch.tensor([1.0, 0.5], dtype=F64))
    with pytest.raises(SingularMetricError):
        Pullback(half, rcond=0.5).gradient(e, e)
    np.testing.assert_allclose(Pullback(half, rcond=0.49).gradient(e, e).numpy(),
                               np.diag([1.0, 4.0]) @ e.numpy(), rtol=1e-14)


def test_pullback_regularized_ignores_torchs_default_device_and_dtype():
    """(VᵀV + δ1)⁻¹ ∇ for a float32 V and a float64 gradient, single and per member: the same values, dtype and
    device when torch's default device is meta and its default dtype float64 (the identity follows V)."""
    V = V3.to(F32)
    e = _rand(3, 2, seed=4)
    Vs = torch.stack([V, 2 * V])
    es = torch.stack([e, -e])

    def call():
        return (Pullback(V, regularization=0.1).gradient(e, e),
                Pullback(Vs, regularization=0.1).gradient(es, es))

    want = call()
    with foreign_defaults(F64):
        got = call()
    for w, x in zip(want, got, strict=True):
        assert x.device == w.device and x.dtype == w.dtype == F64
        assert torch.equal(x, w)


@pytest.mark.parametrize("shape", [(2, 3, 2), (2, 3), (2, 1), (2, 3, 1)])
def test_pullback_members_is_each_members_solve(shape):
    """Members (a leading P): member k's gradient is (V_kᵀV_k)⁻¹ ∇_k (NumPy solve) with its own V_k (4 sensors,
    m = shape[1] motors), for matrix parameters (P, m, n) and vector parameters (P, m) (columns), shapes kept; also with
    δ > 0 ((V_kᵀV_k + δ1)⁻¹), and for a float32 V with a float64 gradient (the result in the gradient's dtype)."""
    P, m = shape[0], shape[1]
    Vs = _rand(P, 4, m, seed=5) + torch.eye(4, m, dtype=F64)
    e = _rand(*shape, seed=6)
    for delta in (0.0, 0.3):
        for V in (Vs, Vs.to(F32)):
            got = Pullback(V, regularization=delta).gradient(e, e)
            assert got.shape == e.shape and got.dtype == F64
            for k in range(P):
                Vk = V[k].double().numpy()
                H = Vk.T @ Vk + delta * np.eye(m)
                ek = e[k].numpy()
                want = np.linalg.solve(H, ek[:, None])[:, 0] if len(shape) == 2 else np.linalg.solve(H, ek)
                tol = 1e-12 if V.dtype == F64 else 1e-4       # float32 V: VᵀV is formed in float32
                np.testing.assert_allclose(got[k].numpy(), want, rtol=tol, atol=tol)


def test_pullback_members_shape_message():
    """V must be (P, n, m) for a stacked parameter (P, m, …): a wrong P alone, or a wrong m alone, is refused."""
    e = torch.ones(2, 3, 4, dtype=F64)
    for V in (torch.ones(3, 5, 3, dtype=F64), torch.ones(2, 5, 4, dtype=F64)):
        with pytest.raises(ValueError, match=_full(
                f"response V of shape {tuple(V.shape)} does not fit a stacked parameter of shape (2, 3, 4): V must "
                f"have shape (P = 2, n, m = 3)")):
            Pullback(V).gradient(e, e)


def test_pullback_members_singular_member_is_named():
    """Member 1 singular (an exact rank-1 V, or a pivot ratio <= rcond, or exactly rcond) and member 0 regular:
    the message names member 1; members that differ only by scale are judged each by its own pivots."""
    e = _rand(2, 2, 2, seed=7)
    good = torch.tensor([[1.0, 0.2], [0.0, 1.0]], dtype=F64)
    message = ("response V of member 1 is singular (V^T V has no Cholesky factor with pivots above rcond = {:g} "
               "times the largest); set regularization > 0")
    cases = [(torch.tensor([[1.0, 2.0], [2.0, 4.0]], dtype=F64), 1e-10),
             (torch.diag(torch.tensor([2.0, 1e-3], dtype=F64)), 1e-3),
             (torch.diag(torch.tensor([1.0, 0.5], dtype=F64)), 0.5)]
    for bad, rcond in cases:
        with pytest.raises(SingularMetricError, match=_full(message.format(rcond))):
            Pullback(torch.stack([good, bad]), rcond=rcond).gradient(e, e)
    scaled = torch.stack([torch.eye(2, dtype=F64), 100 * torch.eye(2, dtype=F64)])
    got = Pullback(scaled, rcond=0.05).gradient(e, e)
    np.testing.assert_allclose(got.numpy(), torch.stack([e[0], e[1] / 1e4]).numpy(), rtol=1e-14, atol=0)


def test_two_sided_factors_are_called_with_the_parameter():
    """Callable factors H(p), G(p) are evaluated at the parameter p: grad = H(p)⁻¹ ∇ G(p)⁻¹ (NumPy solves)."""
    p = _rand(2, 3, seed=8)
    e = _rand(2, 3, seed=9)
    metric = TwoSided(lambda q: q @ q.T + torch.eye(2, dtype=F64), lambda q: q.T @ q + torch.eye(3, dtype=F64))
    pn, en = p.numpy(), e.numpy()
    want = np.linalg.solve(pn @ pn.T + np.eye(2), en) @ np.linalg.inv(pn.T @ pn + np.eye(3))
    np.testing.assert_allclose(metric.gradient(e, p).numpy(), want, rtol=1e-12)


def test_two_sided_float32_factors_with_a_float64_gradient():
    """H, G in float32 are used in the gradient's dtype: H⁻¹ ∇ G⁻¹ in float64 of the float32 values."""
    H, G = _spd(2, 10).to(F32), _spd(3, 11).to(F32)
    e = _rand(2, 3, seed=12)
    want = np.linalg.solve(H.double().numpy(), e.numpy()) @ np.linalg.inv(G.double().numpy())
    got = TwoSided(H, G).gradient(e, e)
    assert got.dtype == F64
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12)


@pytest.mark.parametrize("metric, egrad, message", [
    (TwoSided(torch.eye(3, dtype=F64)), torch.ones(2, 3, dtype=F64),
     "H must have shape (2, 2) for a parameter of shape (2, 3), got (3, 3)"),
    (TwoSided(G=torch.eye(2, dtype=F64)), torch.ones(2, 3, dtype=F64),
     "G must have shape (3, 3) for a parameter of shape (2, 3), got (2, 2)"),
    (TwoSided(G=torch.eye(1, dtype=F64)), torch.ones(3, dtype=F64),
     "a right factor G needs a matrix parameter, got a vector"),
    (TwoSided(torch.eye(2, dtype=torch.int64)), torch.ones(2, 3, dtype=F64),
     "H must have a floating dtype, got torch.int64"),
    (TwoSided(G=lambda p: torch.full((3, 3), math.inf, dtype=F64)), torch.ones(2, 3, dtype=F64),
     "G must be finite, found inf at index (0, 0)"),
    (TwoSided(G=torch.ones(3, dtype=F64)), torch.ones(2, 3, dtype=F64),
     "G must be a matrix, or a stack of matrices (P, ·, ·) one per member, got shape (3,)"),
    (TwoSided(torch.eye(2, dtype=F64)), torch.ones(2, 2, 2, dtype=F64),
     "matrix metrics act on matrix or vector parameters, got shape (2, 2, 2)"),
])
def test_two_sided_messages(metric, egrad, message):
    with pytest.raises(ValueError, match=_full(message)):
        metric.gradient(egrad, egrad)


def test_two_sided_matrix_with_one_column_keeps_its_shape():
    """A (3, 1) matrix parameter stays (3, 1) (only a vector parameter is squeezed back)."""
    H = _spd(3, 13)
    e = _rand(3, 1, seed=14)
    got = TwoSided(H).gradient(e, e)
    assert got.shape == (3, 1)
    np.testing.assert_allclose(got.numpy(), np.linalg.solve(H.numpy(), e.numpy()), rtol=1e-12)


def test_two_sided_members():
    """Members (a leading P): without factors the gradient is ∇ itself; stacked factors H (P, m, m), G (P, n, n)
    give member k H_k⁻¹ ∇_k G_k⁻¹ (NumPy solves); a 2-D factor beside a stacked gradient is refused."""
    e = _rand(3, 2, 2, seed=15)
    assert TwoSided().gradient(e, e) is e
    A = _rand(3, 2, 2, seed=18)
    H = A @ A.mT + torch.eye(2, dtype=F64)
    G = A.mT @ A + 2 * torch.eye(2, dtype=F64)
    got = TwoSided(H, G).gradient(e, e)
    for k in range(3):
        want = np.linalg.solve(H[k].numpy(), e[k].numpy()) @ np.linalg.inv(G[k].numpy())
        np.testing.assert_allclose(got[k].numpy(), want, rtol=1e-12)
    vec = _rand(3, 2, seed=19)
    got = TwoSided(H).gradient(vec, vec)
    for k in range(3):
        np.testing.assert_allclose(got[k].numpy(), np.linalg.solve(H[k].numpy(), vec[k].numpy()), rtol=1e-12)
    with pytest.raises(ValueError, match=_full("matrix metrics act on matrix or vector parameters, got shape "
                                               "(3, 2, 2)")):
        TwoSided(torch.eye(2, dtype=F64)).gradient(e, e)
    with pytest.raises(ValueError, match=_full("H must have shape (3, 2, 2) for a parameter of shape (3, 2, 2), got "
                                               "(2, 2, 2)")):
        TwoSided(H[:2]).gradient(e, e)


def test_right_invariant_members_is_each_members_gradient():
    """A stack W (P, n, n) is P members: member k gets ∇_k W_kᵀW_k at its own W_k; a stack of non-square
    matrices, or a stack of gradients beside one W, is refused."""
    from pitorch.optim.metric_gradient import metric_gradient_step
    W = _rand(3, 2, 2, seed=16) + 2 * torch.eye(2, dtype=F64)
    e = _rand(3, 2, 2, seed=17)
    got = RightInvariant().gradient(e, W)
    for k in range(3):
        np.testing.assert_allclose(got[k].numpy(), e[k].numpy() @ W[k].numpy().T @ W[k].numpy(), rtol=1e-13)
    msg = "RightInvariant needs a square matrix parameter (n, n), or a stack (P, n, n) of P members, got shape "
    with pytest.raises(ValueError, match=_full(msg + "(3, 2, 3)")):
        RightInvariant().gradient(torch.ones(3, 2, 3, dtype=F64), torch.ones(3, 2, 3, dtype=F64))
    with pytest.raises(ValueError, match=_full(msg + "(2, 2, 2, 2)")):
        RightInvariant().gradient(torch.ones(2, 2, 2, 2, dtype=F64), torch.ones(2, 2, 2, 2, dtype=F64))
    with pytest.raises(ValueError, match=_full(msg + "(2, 2)")):   # a stack of gradients, one W
        RightInvariant().gradient(torch.ones(3, 2, 2, dtype=F64), torch.ones(2, 2, dtype=F64))
    p = W.clone()
    metric_gradient_step([p], [e], RightInvariant(), 0.1, maximize=False)   # MetricGradient's step
    np.testing.assert_allclose(p.numpy(), (W - 0.1 * got).numpy(), rtol=1e-14, atol=1e-14)
