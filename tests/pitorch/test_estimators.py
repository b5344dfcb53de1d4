"""pitorch.estimators against the closed form (Eq. 18, 55) on simulated linear Gaussian loops.

Tolerances are sampling error, measured over 12 seeds (the fixed seeds below are not tuned):

* Gaussian plug-in, pooled T = 2000 steps x B = 64 trajectories (128k pairs): bias <= 0.003 nats, standard
  deviation 0.004-0.008 -> tolerance 0.03 (> 3.5 sd). (One trajectory of 20000 steps has sd 0.027 for the
  oscillator, 0.017 for n3: neighbouring pairs are strongly correlated, so pooling B trajectories pays.)
* KSG, k = 4, N = 20000 pairs (1250 steps x B = 16): against the Gaussian estimate on the same data (which
  shares its sampling fluctuation) the difference, i.e. the KSG bias, is +0.000, +0.012, -0.017, -0.002
  nats (sd <= 0.0055) for oscillator tau=1, tau=2, n3 tau=1, tau=2 -> tolerance 0.05; against the closed
  form (bias plus sd <= 0.025) -> tolerance 0.1.
* Independent samples, N = 20000: Gaussian 1e-4 +- 1e-4 (the plug-in bias n^2 / 2N), KSG 0.003 +- 0.003.
* Online, decay 0.999, B = 64, 3000 steps: bias <= +0.005, sd <= 0.009 -> tolerance 0.05.
"""

import io
import math
import re

import numpy as np
import pytest
import torch

import pitorch
from pitorch.estimators import gaussian_pi, ksg_pi
from pitorch.online import OnlineGaussianPI


def _rot(phi):
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s], [s, c]])


CASES = {
    # name: (R, D)
    # the paper's random world C = c U(phi), c = 0.9, phi = pi/2, anisotropic noise m = 0.8 (Eq. 27-29)
    "paper_oscillator_c0.9_m0.8": (0.9 * _rot(math.pi / 2), np.diag([0.2, 1.8])),
    # non-normal 3-d loop (spectral radius 0.8) with correlated noise
    "non_normal_n3": (np.array([[0.6, 0.3, 0.0], [-0.2, 0.5, 0.4], [0.1, 0.0, 0.7]]),
                      np.array([[1.0, 0.3, 0.0], [0.3, 0.5, 0.1], [0.0, 0.1, 0.8]])),
}


def simulate(R, D, T, B, seed):
    """B trajectories (T, B, n) of s_t+1 = R s_t + xi, xi ~ N(0, D), started in the stationary law N(0, Sigma)."""
    rng = np.random.default_rng(seed)
    n = R.shape[0]
    Sigma = pitorch.lyapunov(torch.tensor(R), torch.tensor(D)).numpy()
    out = np.empty((T, B, n))
    out[0] = rng.standard_normal((B, n)) @ np.linalg.cholesky(Sigma).T
    xi = rng.standard_normal((T, B, n)) @ np.linalg.cholesky(D).T
    for t in range(1, T):
        out[t] = out[t - 1] @ R.T + xi[t]
    return out


def exact_pi(name, tau):
    R, D = CASES[name]
    return pitorch.predictive_information(torch.tensor(R), torch.tensor(D), tau).item()


# ---------------------------------------------------------------------------------------------- accuracy

@pytest.mark.parametrize("tau", [1, 2])
@pytest.mark.parametrize("name", list(CASES))
def test_gaussian_matches_closed_form(name, tau):
    R, D = CASES[name]
    samples = torch.tensor(simulate(R, D, 2000 + tau, 64, seed=1))
    est = gaussian_pi(samples, tau)
    assert est.shape == () and est.dtype == torch.float64
    assert abs(est.item() - exact_pi(name, tau)) < 0.03


@pytest.mark.parametrize("tau", [1, 2])
@pytest.mark.parametrize("name", list(CASES))
def test_ksg_matches_closed_form(name, tau):
    R, D = CASES[name]
    samples = simulate(R, D, 1250 + tau, 16, seed=2)  # N = 20000 pairs
    est = ksg_pi(samples, k=4, tau=tau)
    assert est.shape == () and est.dtype == torch.float64
    assert abs(est.item() - exact_pi(name, tau)) < 0.1
    assert abs(est.item() - gaussian_pi(torch.tensor(samples), tau).item()) < 0.05


def test_float32_and_numpy_inputs():
    R, D = CASES["paper_oscillator_c0.9_m0.8"]
    s64 = torch.tensor(simulate(R, D, 501, 8, seed=3))
    s32 = s64.float()
    g32 = gaussian_pi(s32)
    assert g32.dtype == torch.float64 and g32.shape == ()
    assert torch.equal(g32, gaussian_pi(s32.double()))  # computed in float64 from the float32 values
    assert abs(g32.item() - gaussian_pi(s64).item()) < 1e-5
    assert gaussian_pi(s64.numpy()).item() == pytest.approx(gaussian_pi(s64).item(), abs=1e-14)
    k32 = ksg_pi(s32)
    assert k32.dtype == torch.float64 and k32.shape == ()
    assert abs(k32.item() - ksg_pi(s64.numpy()).item()) < 0.02


def test_independent_samples_give_zero():
    # R = 0: white noise, I = 0 exactly; plug-in bias is n^2 / (2N) = 1e-4, KSG sd about 0.003
    rng = np.random.default_rng(4)
    samples = rng.standard_normal((20001, 2)) @ np.diag([1.0, 3.0])
    R0 = torch.zeros(2, 2, dtype=torch.float64)
    assert pitorch.predictive_information(R0, torch.eye(2, dtype=torch.float64)).item() == pytest.approx(0)
    assert abs(gaussian_pi(torch.tensor(samples)).item()) < 1e-3
    assert abs(ksg_pi(samples).item()) < 0.02


def test_deterministic_relation_gives_large_value():
    # (2, N, 1) samples: N two-step trajectories, i.e. exactly the pairs (x_i, y_i)
    x = np.random.default_rng(5).standard_normal(5000)
    linear = np.stack([x, 2 * x + 1])[..., None]
    assert gaussian_pi(torch.tensor(linear)).item() > 10  # singular joint covariance: +inf or close
    assert ksg_pi(linear).item() > 4  # 7.1 for N = 5000 (it grows like ln N)
    square = np.stack([x, x**2])[..., None]  # uncorrelated but deterministic: only KSG sees it
    assert abs(gaussian_pi(torch.tensor(square)).item()) < 0.01
    assert ksg_pi(square).item() > 3  # 5.7


# ----------------------------------------------------------------------------------------------- pooling

def test_pooling_is_the_estimate_of_the_within_trajectory_pairs():
    R, D = CASES["non_normal_n3"]
    tau = 2
    samples = simulate(R, D, 300, 7, seed=6)  # (T, B, n)
    # the same N = (T - tau) * B pairs (s_t, s_t+tau), as N trajectories of tau + 1 steps
    x = samples[:-tau].reshape(-1, 3)
    y = samples[tau:].reshape(-1, 3)
    as_pairs = np.stack([x] + [np.zeros_like(x)] * (tau - 1) + [y])
    assert gaussian_pi(torch.tensor(samples), tau).item() == pytest.approx(
        gaussian_pi(torch.tensor(as_pairs), tau).item(), abs=1e-12)
    assert ksg_pi(samples, tau=tau).item() == pytest.approx(ksg_pi(as_pairs, tau=tau).item(), abs=1e-12)
    # and the plug-in formula by hand: 1/2 ln|Sx| + 1/2 ln|Sy| - 1/2 ln|S_joint|, pooled means
    ld = lambda a: np.linalg.slogdet(np.cov(a, rowvar=False))[1]  # noqa: E731
    by_hand = 0.5 * (ld(x) + ld(y) - ld(np.hstack([x, y])))
    assert gaussian_pi(torch.tensor(samples), tau).item() == pytest.approx(by_hand, abs=1e-10)


def test_pooling_of_one_trajectory_and_of_chunks():
    R, D = CASES["paper_oscillator_c0.9_m0.8"]
    long = simulate(R, D, 8000, 1, seed=7)
    assert torch.equal(gaussian_pi(torch.tensor(long)), gaussian_pi(torch.tensor(long[:, 0])))
    assert ksg_pi(long).item() == ksg_pi(long[:, 0]).item()
    # 8 chunks of 1000 steps: the same pairs but the 7 * tau that straddle a chunk boundary
    chunks = long[:, 0].reshape(8, 1000, 2).transpose(1, 0, 2)
    for tau in (1, 2):
        assert abs(gaussian_pi(torch.tensor(chunks), tau).item()
                   - gaussian_pi(torch.tensor(long), tau).item()) < 2e-3
    perm = torch.tensor(chunks[:, ::-1].copy())
    assert gaussian_pi(perm).item() == pytest.approx(gaussian_pi(torch.tensor(chunks)).item(), abs=1e-12)


# ------------------------------------------------------------------------------------------------ online

def _feed(est, samples, dtype=torch.float64):
    for s in torch.tensor(samples, dtype=dtype):
        est.update(s)
    return est


@pytest.mark.parametrize("tau", [1, 2])
@pytest.mark.parametrize("name", list(CASES))
def test_online_converges_to_closed_form(name, tau):
    R, D = CASES[name]
    n = R.shape[0]
    est = _feed(OnlineGaussianPI(n, tau=tau, decay=0.999), simulate(R, D, 3000, 64, seed=8))
    value = est.value()
    assert value.shape == () and value.dtype == torch.float64
    assert abs(value.item() - exact_pi(name, tau)) < 0.05


def test_online_decay_one_equals_batch_estimate():
    R, D = CASES["non_normal_n3"]
    samples = simulate(R, D, 400, 5, seed=9)
    for tau in (1, 2, 3):
        est = _feed(OnlineGaussianPI(3, tau=tau, decay=1.0), samples)
        assert est.value().item() == pytest.approx(gaussian_pi(torch.tensor(samples), tau).item(), abs=1e-10)


def test_online_forgets_old_dynamics():
    (R, D), n = CASES["paper_oscillator_c0.9_m0.8"], 2
    est = _feed(OnlineGaussianPI(n, decay=0.99), simulate(R, D, 1000, 64, seed=10))
    assert abs(est.value().item() - exact_pi("paper_oscillator_c0.9_m0.8", 1)) < 0.1
    white = np.random.default_rng(11).standard_normal((1000, 64, n))  # the loop switched off: I = 0
    assert abs(_feed(est, white).value().item()) < 0.02


def test_online_before_enough_data_and_float32():
    est = OnlineGaussianPI(2, tau=2, decay=0.9)
    assert not est.ready and est.value().item() == 0.0
    s = torch.randn(4, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    for _ in range(3):  # steps 1, 2: history only; step 3: 4 pairs < 2n + 1 = 5
        est.update(s)
        assert not est.ready and est.value().item() == 0.0
    R, D = CASES["paper_oscillator_c0.9_m0.8"]
    samples = simulate(R, D, 1500, 32, seed=12)
    v64 = _feed(OnlineGaussianPI(2, decay=0.999), samples).value()
    v32 = _feed(OnlineGaussianPI(2, decay=0.999, dtype=torch.float32), samples, torch.float32).value()
    assert v32.dtype == torch.float32 and abs(v32.item() - v64.item()) < 1e-3


def test_online_constant_and_deterministic_sensors_are_nan_free():
    est = OnlineGaussianPI(2, decay=0.99)
    for _ in range(20):
        est.update(torch.ones(8, 2, dtype=torch.float64))
    assert est.ready and est.value().item() == 0.0  # singular marginal covariance: 0, not NaN
    g = torch.Generator().manual_seed(1)
    det = OnlineGaussianPI(1, decay=0.99)
    x = torch.randn(8, 1, dtype=torch.float64, generator=g)
    for _ in range(20):
        det.update(x)
        x = -x  # s_t+1 = -s_t exactly
    assert det.value().item() > 10  # +inf or close


def test_online_state_dict_round_trip():
    R, D = CASES["paper_oscillator_c0.9_m0.8"]
    samples = torch.tensor(simulate(R, D, 60, 16, seed=13))
    a = OnlineGaussianPI(2, tau=2, decay=0.95)
    for s in samples[:30]:
        a.update(s)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = OnlineGaussianPI(2, tau=2, decay=0.95)
    b.load_state_dict(torch.load(buf, weights_only=True))
    assert b.steps == 30 and b.batch_size == 16 and b.history.shape == (2, 16, 2)
    for s in samples[30:]:
        a.update(s)
        b.update(s)
    assert torch.equal(a.value(), b.value()) and torch.equal(a.cov, b.cov)
    a.reset()
    assert a.steps == 0 and a.value().item() == 0.0
    a.update(torch.zeros(3, 2, dtype=torch.float64))  # a new batch size after reset
    with pytest.raises(ValueError, match="state_dict is for n=2, tau=2"):
        OnlineGaussianPI(2, tau=1).load_state_dict(b.state_dict())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="host synchronisation is only observable on CUDA")
def test_online_update_does_not_synchronise():
    est = OnlineGaussianPI(3, tau=2, device="cuda")
    s = torch.randn(64, 3, device="cuda", dtype=torch.float64)
    est.update(s)  # first call allocates the history
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(5):
            est.update(s)
        est.value()
    finally:
        torch.cuda.set_sync_debug_mode("default")


# ------------------------------------------------------------------------------------------------ errors

_ok = np.random.default_rng(14).standard_normal((50, 2))
_nan = _ok.copy()
_nan[3, 1] = np.nan
_const = np.stack([_ok[:, 0], np.ones(50)], 1)
_dup = np.ones((50, 1))

ERRORS = [
    # (function, args, kwargs, match)
    (gaussian_pi, (np.arange(100).reshape(50, 2),), {}, "samples must have a floating dtype"),
    (gaussian_pi, ("abc",), {}, "samples must"),
    (gaussian_pi, (_nan,), {}, r"samples must be finite, found nan at index \(3, 0, 1\)"),
    (gaussian_pi, (_ok[:, 0],), {}, r"samples must have shape \(T, n\) or \(T, B, n\)"),
    (gaussian_pi, (_ok[None, None],), {}, r"samples must have shape \(T, n\) or \(T, B, n\)"),
    (gaussian_pi, (_ok[:4],), {"tau": 3}, "samples must have at least 8 time steps for tau=3, got 4"),
    (gaussian_pi, (_ok[:5, None].repeat(2, 1),), {"tau": 3}, "at least 6 time steps for tau=3, got 5"),
    (gaussian_pi, (_ok,), {"tau": 0}, "tau must be an integer >= 1, got 0"),
    (gaussian_pi, (_ok,), {"tau": 1.0}, "tau must be an integer >= 1, got 1.0"),
    (gaussian_pi, (_ok,), {"tau": True}, "tau must be an integer >= 1, got True"),
    (gaussian_pi, (_const,), {}, "singular covariance"),
    (ksg_pi, (np.arange(100).reshape(50, 2),), {}, "samples must have a floating dtype"),
    (ksg_pi, (torch.tensor(_nan),), {}, "samples must be finite"),
    (ksg_pi, (_ok[:3],), {"tau": 3}, "samples must have at least 5 time steps for tau=3, got 3"),
    (ksg_pi, (_ok,), {"tau": -1}, "tau must be an integer >= 1, got -1"),
    (ksg_pi, (_ok,), {"k": 0}, "k must be an integer >= 1, got 0"),
    (ksg_pi, (_ok,), {"k": 2.5}, "k must be an integer >= 1, got 2.5"),
    (ksg_pi, (_ok,), {"k": 49, "tau": 1}, "k must be smaller than the number of pairs .*N = 49, got k=49"),
    (ksg_pi, (_const,), {}, "constant sensor"),
    (ksg_pi, (_dup,), {"standardize": False}, "duplicates"),
    (OnlineGaussianPI, (0,), {}, "n must be an integer >= 1, got 0"),
    (OnlineGaussianPI, (2,), {"tau": 0}, "tau must be an integer >= 1, got 0"),
    (OnlineGaussianPI, (2,), {"decay": 1.5}, r"decay must be a number in \[0, 1\], got 1.5"),
    (OnlineGaussianPI, (2,), {"decay": -0.1}, r"decay must be a number in \[0, 1\], got -0.1"),
    (OnlineGaussianPI, (2,), {"dtype": torch.int64}, "dtype must be a floating dtype"),
]


@pytest.mark.parametrize("fn, args, kwargs, match", ERRORS,
                         ids=[re.sub(r"\W+", "-", f"{e[0].__name__}-{i}-{e[3][:30]}").strip("-")
                              for i, e in enumerate(ERRORS)])
def test_errors(fn, args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        fn(*args, **kwargs)


def test_online_update_errors():
    est = OnlineGaussianPI(2)
    with pytest.raises(ValueError, match=r"s must have shape \(B, 2\) with B >= 1, got shape \(3,\)"):
        est.update(torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"s must have shape \(B, 2\)"):
        est.update(torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="s must be a floating tensor"):
        est.update(torch.zeros(4, 2, dtype=torch.int64))
    est.update(torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="s must keep the batch size of the earlier updates, B = 4"):
        est.update(torch.zeros(5, 2, dtype=torch.float64))


def _ksg_by_definition(x: np.ndarray, y: np.ndarray, k: int) -> float:
    """Kraskov, Stögbauer, Grassberger (2004), algorithm 1, written over all pairs: for each i, ε_i is the
    max-norm distance to the k-th nearest other point in the joint space; n_x(i), n_y(i) count the other points
    whose marginal max-norm distance is strictly smaller than ε_i; I = ψ(k) + ψ(N) − ⟨ψ(n_x + 1) + ψ(n_y + 1)⟩."""
    from scipy.special import digamma

    N = len(x)
    dx = np.abs(x[:, None, :] - x[None, :, :]).max(-1)
    dy = np.abs(y[:, None, :] - y[None, :, :]).max(-1)
    total = 0.0
    for i in range(N):
        joint = [max(dx[i, j], dy[i, j]) for j in range(N) if j != i]
        eps = sorted(joint)[k - 1]
        nx = sum(1 for j in range(N) if j != i and dx[i, j] < eps)
        ny = sum(1 for j in range(N) if j != i and dy[i, j] < eps)
        total += digamma(nx + 1) + digamma(ny + 1)
    return float(digamma(k) + digamma(N) - total / N)


@pytest.mark.parametrize("k,tau,seed", [(1, 1, 0), (4, 1, 1), (4, 2, 2), (7, 3, 3)])
def test_ksg_equals_its_definition_over_all_pairs(k, tau, seed):
    """The tree-based estimate equals the O(N²) definition to rounding: an off-by-one in the neighbour counts, or
    counting points at distance ε_i instead of strictly closer, moves it by 0.01-0.03 nats and fails here."""
    rng = np.random.default_rng(seed)
    T = 160
    s = np.zeros((T, 2))
    R = np.array([[0.6, -0.5], [0.4, 0.5]])
    for t in range(1, T):
        s[t] = R @ s[t - 1] + rng.standard_normal(2)
    x, y = s[:-tau], s[tau:]
    want = _ksg_by_definition(x / x.std(0), y / y.std(0), k)
    got = ksg_pi(torch.tensor(s), k=k, tau=tau).item()
    assert got == pytest.approx(want, abs=1e-12)
    assert ksg_pi(torch.tensor(s), k=k, tau=tau, standardize=False).item() == pytest.approx(
        _ksg_by_definition(x, y, k), abs=1e-12)


def _beta_weighted_moments(s: torch.Tensor, tau: int, decay: float):
    """The mean and (biased) covariance of the pairs z = (s_{t−τ}, s_t) of s (T, B, n), the B pairs of update u
    weighted by β^(U−1−u) (normalized), written out over all pairs at once."""
    z = torch.cat([s[:-tau], s[tau:]], dim=-1)                  # (U, B, 2n), oldest first
    U = z.shape[0]
    w = torch.tensor([decay ** (U - 1 - u) for u in range(U)], dtype=torch.float64)
    w = w / w.sum()
    mean = (w[:, None, None] * z).sum(0).mean(0)
    d = z - mean
    cov = (w[:, None, None, None] * (d.unsqueeze(-1) * d.unsqueeze(-2))).sum(0).mean(0)
    return mean, cov


@pytest.mark.parametrize("decay,tau", [(0.9, 1), (0.7, 2), (0.0, 1)])
def test_online_estimate_with_decay_is_the_beta_weighted_covariance(decay, tau):
    """decay = β < 1: the running moments are the mean and covariance of all pairs z = (s_{t−τ}, s_t) seen, each
    update's B pairs weighted by β^age (normalized weights), and value() is the Gaussian MI of that covariance,
    ½ ln|C_xx| + ½ ln|C_yy| − ½ ln|C|. Written out directly here, not recursively."""
    g = torch.Generator().manual_seed(int(10 * decay) + tau)
    T, B, n = 40, 5, 2
    s = torch.randn(T, B, n, dtype=torch.float64, generator=g).cumsum(0) * 0.3
    est = OnlineGaussianPI(n, tau=tau, decay=decay)
    for t in range(T):
        est.update(s[t])
    mean, cov = _beta_weighted_moments(s, tau, decay)
    torch.testing.assert_close(est.mean, mean, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(est.cov, cov, rtol=1e-10, atol=1e-12)
    mi = 0.5 * (torch.logdet(cov[:n, :n]) + torch.logdet(cov[n:, n:]) - torch.logdet(cov))
    assert est.value().item() == pytest.approx(mi.item(), rel=1e-9)


@pytest.mark.parametrize("decay,tau", [(0.9, 1), (0.7, 2), (1.0, 1)])
def test_online_members_are_each_the_beta_weighted_covariance_of_their_own_rows(decay, tau):
    """members=P: member k's moments are the β^age-weighted mean and covariance of its own (T, B, n) stream
    (written out directly, as for one estimator), and its value the Gaussian MI of that covariance; the members
    do not mix (each stream has another scale and drift)."""
    g = torch.Generator().manual_seed(3 + tau)
    P, T, B, n = 3, 30, 4, 2
    s = torch.randn(T, P, B, n, dtype=torch.float64, generator=g).cumsum(0) \
        * torch.tensor([0.3, 1.0, 2.5], dtype=torch.float64)[:, None, None]
    est = OnlineGaussianPI(n, tau=tau, decay=decay, members=P)
    for t in range(T):
        est.update(s[t])
    values = est.value()
    assert values.shape == (P,)
    for k in range(P):
        mean, cov = _beta_weighted_moments(s[:, k], tau, decay)
        torch.testing.assert_close(est.mean[k], mean, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(est.cov[k], cov, rtol=1e-10, atol=1e-12)
        mi = 0.5 * (torch.logdet(cov[:n, :n]) + torch.logdet(cov[n:, n:]) - torch.logdet(cov))
        assert values[k].item() == pytest.approx(mi.item(), rel=1e-9)
