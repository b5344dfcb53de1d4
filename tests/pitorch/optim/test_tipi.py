"""pitorch.optim.tipi: the TiPI rule (Martius, Der, Ay 2013; LpzRobots' pimax.cpp; written out in docs/design.md,
"TiPI") — one step against a literal loop-by-loop re-implementation, batching, the linear limit against the gradient
of the linear time-local PI, the loop it moves, the state_dict round trip, and the error paths."""

import copy
import io
import math
import re

import numpy as np
import pytest
import torch

import pitorch
from models.forward import LinearForwardModel
from pitorch.optim.tipi import TiPI, g_prime, tipi_update

F64 = torch.float64
INF = float("inf")
NO_CLIPS = dict(clip_C=INF, clip_h=INF, clip_damp=INF, clip_delta=INF)

C0 = [[0.8, -0.4], [0.3, 1.1]]
H0 = [0.1, -0.2]
A0 = [[1.0, 0.2], [-0.1, 0.9]]
S0 = [[0.05, 0.01], [0.0, 0.05]]
SIGMA0 = [[0.02, 0.004], [0.004, 0.012]]
S_BUF = [[0.3, -0.2], [0.1, 0.4], [-0.5, 0.2]]          # s_t, s_{t−1}, s_{t−2}
XI_BUF = [[0.04, -0.03], [0.02, 0.05], [-0.01, 0.03]]   # ξ_t, ξ_{t−1}, ξ_{t−2}


# -- a literal re-implementation of the published rule (docs/design.md), one robot, explicit loops --------
#
# Every constant below is checked against the independent source, LpzRobots' PiMax 1.0 (selforg/controller/
# pimax.cpp and pimax.h, georgmartius/lpzrobots at commit 89cc518), not against pitorch's own constants:
#   g'(z) = 1.05 - tanh(z)^2                      pimax.h, g_s ("regularized")
#   eps_C / (100 (tau - 1))                       pimax.cpp, learn(): epsCN
#   (Sigma + 1e-4 1)^-1 ds_t                      pimax.cpp, learn(): lambda = 0.0001, pluslambdaI
#   Sigma_0 = 0.01 1, eps_Sigma = 0.01            pimax.cpp, init() and the constructor
#   clip 0.1 of ds_t; 0.015 of dC, 0.05 of dh     pimax.cpp, learn(): ds[0].mapP(0.1), C ... mapP(.015), h ... mapP(.05)
#   damping d = 1e-5 to C_native = 1.2 1, cube,   pimax.cpp: damping default 0.00001, C_native *= 1.2,
#   clip 0.05                                     (C_native - C).map(power3) * damping, mapP(.05)
#   eps_C = 0.1, alpha (sense) = 1, f_h = 1       pimax.cpp, the constructor's defaults (epsC, sense, factorH)
#   ds_{t-l} = L_{t-l-1} ds_{t-l-1} + xi_{t-l};   pimax.cpp, learn(): L_buffer[t-(l+1)] and L_buffer[t-l]^T,
#   du_l = L_{t-l}^T du_{l-1}                     i.e. the lags as published (see the README's note for tau >= 3)
# A constant changed in pitorch without the source changing therefore fails the tests below.

def _clip(x, r):
    return min(max(x, -r), r)


def reference_update(C, h, A, S, s, a, z, xi, Sigma, *, lr=0.1, sense=1.0, damping=1e-5, native=1.2, metric=True,
                     cov_rate=0.01, bias_factor=1.0, clip_C=0.015, clip_h=0.05, clip_damp=0.05, clip_delta=0.1):
    """Steps 1-6 of the rule (docs/design.md, "TiPI") for B = 1; buffers are lists indexed by the lag (s[l] = s_{t−l}).

    Returns (ΔC, Δh, Σ, δs_t, clipped) with ``clipped`` the set of clips that were active."""
    m, n, tau = len(C), len(C[0]), len(s)
    clipped = set()

    def clip(x, r, name):
        if abs(x) > r:
            clipped.add(name)
        return _clip(x, r)

    gp = [[1.05 - math.tanh(z[lag][i]) ** 2 for i in range(m)] for lag in range(tau)]
    # L_{t−l} = A diag(g′_{t−l}) C + S
    L = [[[sum(A[i][k] * gp[lag][k] * C[k][j] for k in range(m)) + S[i][j] for j in range(n)] for i in range(n)]
         for lag in range(tau)]
    # step 2: δs_{t−τ} = 0; δs_{t−l} = L_{t−l−1} δs_{t−l−1} + ξ_{t−l} for l = τ−1 … 0 (for l = τ−1 the L term is 0)
    ds = {tau: [0.0] * n}
    for lag in range(tau - 1, -1, -1):
        ds[lag] = [xi[lag][i] + (0.0 if lag == tau - 1 else sum(L[lag + 1][i][j] * ds[lag + 1][j] for j in range(n)))
                   for i in range(n)]
    ds[0] = [clip(x, clip_delta, "delta") for x in ds[0]]
    # step 3
    Sigma = [[Sigma[i][j] + cov_rate * (ds[0][i] * ds[0][j] - Sigma[i][j]) for j in range(n)] for i in range(n)]
    # step 4
    M = np.array(Sigma) + 1e-4 * np.eye(n)
    du = {1: list(np.linalg.solve(M, np.array(ds[0])))}
    for lag in range(2, tau):
        du[lag] = [sum(L[lag][k][i] * du[lag - 1][k] for k in range(n)) for i in range(n)]
    # step 5
    eps = lr / (100 * (tau - 1))
    dC = [[0.0] * n for _ in range(m)]
    dh = [0.0] * m
    for lag in range(1, tau):
        g = gp[lag]
        mu = [g[i] * sum(A[k][i] * du[lag][k] for k in range(n)) for i in range(m)]
        rho = [2 * sense * sum(C[i][j] * ds[lag][j] for j in range(n)) * mu[i] for i in range(m)]
        w = [1 / g[i] ** 2 if metric else 1.0 for i in range(m)]
        for i in range(m):
            for j in range(n):
                dC[i][j] += clip(eps * w[i] * (mu[i] * ds[lag][j] - rho[i] * a[lag][i] * s[lag][j]), clip_C, "C")
            dh[i] += clip(-eps * bias_factor * w[i] * rho[i] * a[lag][i], clip_h, "h")
    # step 6, on C after step 5
    for i in range(m):
        for j in range(n):
            Cij = C[i][j] + dC[i][j]
            dC[i][j] += clip(damping * ((native if i == j else 0.0) - Cij) ** 3, clip_damp, "damp")
    return np.array(dC), np.array(dh), np.array(Sigma), np.array(ds[0]), clipped


def _buffers(tau, xi_scale=1.0, C=C0, h=H0):
    """Lag-indexed buffers (τ, 1, ·) with z = C s + h and a = tanh(z)."""
    s = torch.tensor(S_BUF[:tau], dtype=F64).unsqueeze(1)
    z = s @ torch.tensor(C, dtype=F64).T + torch.tensor(h, dtype=F64)
    xi = xi_scale * torch.tensor(XI_BUF[:tau], dtype=F64).unsqueeze(1)
    return s, torch.tanh(z), z, xi


def _as_lists(*tensors):
    return [t.squeeze(1).tolist() if t.ndim == 3 else t.tolist() for t in tensors]


CASES = {
    "tau2-defaults": (2, 1.0, dict()),
    "tau3-defaults": (3, 1.0, dict()),
    "tau3-no-metric": (3, 1.0, dict(metric=False, sense=0.7, bias_factor=0.5)),
    "tau2-all-clips": (2, 5.0, dict(lr=30.0, damping=5.0)),
    "tau3-all-clips": (3, 5.0, dict(lr=30.0, damping=5.0, cov_rate=0.3)),
}


@pytest.mark.parametrize("case", CASES)
def test_one_step_equals_the_literal_rule(case):
    tau, xi_scale, hyper = CASES[case]
    T = [torch.tensor(x, dtype=F64) for x in (C0, H0, A0, S0)]
    s, a, z, xi = _buffers(tau, xi_scale)
    Sigma = torch.tensor(SIGMA0, dtype=F64)
    dC, dh, Sig, ds = tipi_update(*T, s, a, z, xi, Sigma, **hyper)
    rC, rh, rSig, rds, clipped = reference_update(C0, H0, A0, S0, *_as_lists(s, a, z, xi), SIGMA0, **hyper)
    if "all-clips" in case:
        assert clipped == {"delta", "C", "h", "damp"}
    else:
        assert not clipped
    np.testing.assert_allclose(dC.numpy(), rC, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(dh.numpy(), rh, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Sig.numpy(), rSig, rtol=1e-13, atol=1e-16)
    np.testing.assert_allclose(ds.squeeze(0).numpy(), rds, rtol=1e-13, atol=1e-16)


def test_non_square_controller_damps_towards_the_rectangular_eye():
    """m = 2 motors, n = 3 sensors: with no prediction error only the damping acts, towards 1.2 · eye(2, 3)."""
    C = torch.zeros(2, 3, dtype=F64)
    s = torch.zeros(2, 1, 3, dtype=F64)
    z = torch.zeros(2, 1, 2, dtype=F64)
    dC, dh, _, ds = tipi_update(C, torch.zeros(2, dtype=F64), torch.ones(3, 2, dtype=F64), torch.eye(3, dtype=F64),
                                s, torch.tanh(z), z, torch.zeros_like(s), torch.eye(3, dtype=F64), damping=0.01)
    torch.testing.assert_close(dC, 0.01 * (1.2 * torch.eye(2, 3, dtype=F64)) ** 3)
    assert not dh.any() and not ds.any()


def test_lr_zero_changes_nothing_but_sigma():
    s, a, z, xi = _buffers(2)
    T = [torch.tensor(x, dtype=F64) for x in (C0, H0, A0, S0)]
    dC, dh, Sig, _ = tipi_update(*T, s, a, z, xi, torch.tensor(SIGMA0, dtype=F64), lr=0.0, damping=1.0)
    assert not dC.any() and not dh.any()
    assert not torch.equal(Sig, torch.tensor(SIGMA0, dtype=F64))


# -- the optimizer: buffers, index conventions, batching --------------------------------------------------------------

def _sensor_sequence(steps, B, n=2, seed=0, scale=0.3):
    gen = torch.Generator().manual_seed(seed)
    return [scale * torch.randn(B, n, dtype=F64, generator=gen) for _ in range(steps)]


def _opt(tau=2, B_params=None, **kw):
    C = torch.nn.Parameter(torch.tensor(C0, dtype=F64))
    h = torch.nn.Parameter(torch.tensor(H0, dtype=F64))
    b = torch.tensor([0.01, -0.02], dtype=F64)
    model = kw.pop("model", (torch.tensor(A0, dtype=F64), torch.tensor(S0, dtype=F64), b))
    return C, h, TiPI([C, h], model=model, tau=tau, **kw)


@pytest.mark.parametrize("tau", [2, 3])
def test_optimizer_follows_the_rule_along_a_sequence(tau):
    """Against the literal rule: no update for the first τ steps, then each step's ΔC, Δh with z_k, a_k buffered at
    emission (the C, h before step k's update) and ξ_k = s_k − (A a_{k−1} + S s_{k−1} + b)."""
    C, h, opt = _opt(tau, cov_rate=0.2)
    A, S, b = (x.tolist() for x in opt.model)
    seq = _sensor_sequence(tau + 4, 1)
    Cr, hr, Sigma = np.array(C0), np.array(H0), 0.01 * np.eye(2)
    hist = []                                                    # (s, a, z, ξ) per time, in time order
    for k, s in enumerate(seq):
        sk = s[0].numpy()
        zk = Cr @ sk + hr
        ak = np.tanh(zk)
        xik = sk - (np.array(A) @ hist[-1][1] + np.array(S) @ hist[-1][0] + np.array(b)) if hist else 0 * sk
        hist.append((sk, ak, zk, xik))
        opt.step(s, torch.tanh(s @ C.detach().T + h.detach()))
        if k < tau:
            torch.testing.assert_close(C.detach(), torch.tensor(C0, dtype=F64), rtol=0, atol=0)
            continue
        window = [hist[-1 - lag] for lag in range(tau)]
        dC, dh, Sigma, _, _ = reference_update(Cr.tolist(), hr.tolist(), A, S, *[[w[i].tolist() for w in window]
                                                                                for i in range(4)], Sigma.tolist(),
                                               cov_rate=0.2)
        Cr, hr = Cr + dC, hr + dh
        np.testing.assert_allclose(C.detach().numpy(), Cr, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(h.detach().numpy(), hr, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(opt.state[C]["Sigma"].numpy(), Sigma, rtol=1e-12, atol=1e-16)
    assert int(opt.state[C]["step"]) == tau + 4


@pytest.mark.parametrize("tau", [2, 3])
def test_batch_of_copies_equals_one_robot(tau):
    s1, a1, z1, xi1 = _buffers(tau, 5.0)                         # clips active: they act on the batch mean
    T = [torch.tensor(x, dtype=F64) for x in (C0, H0, A0, S0)]
    Sigma = torch.tensor(SIGMA0, dtype=F64)
    one = tipi_update(*T, s1, a1, z1, xi1, Sigma, lr=30.0)
    many = tipi_update(*T, *(x.expand(-1, 7, -1) for x in (s1, a1, z1, xi1)), Sigma, lr=30.0)
    for x, y in zip(one[:3], many[:3], strict=True):
        torch.testing.assert_close(y, x, rtol=1e-14, atol=1e-17)
    torch.testing.assert_close(many[3], one[3].expand(7, -1))
    # and through the optimizer, over a sequence
    seq = _sensor_sequence(tau + 5, 1)
    (C, h, opt1), (C7, h7, opt7) = _opt(tau), _opt(tau)
    for s in seq:
        opt1.step(s)
        opt7.step(s.expand(7, -1))
    torch.testing.assert_close(C7, C, rtol=1e-14, atol=1e-16)
    torch.testing.assert_close(h7, h, rtol=1e-14, atol=1e-16)


def test_model_forms_are_equivalent():
    """A LinearForwardModel (.A/.S/.b), a V/T/b object, a callable and a tuple give the same steps."""
    fm = LinearForwardModel(2, 2, A0=torch.tensor(A0, dtype=F64), S0=torch.tensor(S0, dtype=F64),
                            b0=[0.01, -0.02])

    class VT:
        V, T, b = fm.A.clone(), fm.S.clone(), fm.b.clone()

    models = [fm, VT(), lambda: (fm.A, fm.S, fm.b), (fm.A, fm.S, fm.b)]
    seq = _sensor_sequence(6, 3)
    results = []
    for model in models:
        C, h, opt = _opt(2, model=model)
        for s in seq:
            opt.step(s)
        results.append((C.detach(), h.detach()))
    for C, h in results[1:]:
        assert torch.equal(C, results[0][0]) and torch.equal(h, results[0][1])


def test_float32_works():
    C = torch.nn.Parameter(torch.tensor(C0))
    h = torch.nn.Parameter(torch.tensor(H0))
    opt = TiPI([C, h], model=(torch.tensor(A0), torch.tensor(S0), torch.zeros(2)), tau=3)
    for s in _sensor_sequence(8, 4):
        opt.step(s.float())
    assert C.dtype == torch.float32 and opt.state[C]["Sigma"].dtype == torch.float32
    assert not torch.equal(C.detach(), torch.tensor(C0))


def test_reset_buffers_keeps_sigma_and_allows_a_new_batch_size():
    C, h, opt = _opt(2)
    for s in _sensor_sequence(5, 3):
        opt.step(s)
    Sigma = opt.state[C]["Sigma"]
    with pytest.raises(ValueError, match="reset_buffers"):
        opt.step(torch.zeros(4, 2, dtype=F64))
    opt.reset_buffers()
    before = C.detach().clone()
    for s in _sensor_sequence(2, 4):                             # refilling: no update
        opt.step(s)
    assert torch.equal(C.detach(), before) and torch.equal(opt.state[C]["Sigma"], Sigma)


# -- the linear limit -------------------------------------------------------------------------------------------------

A_LIN = torch.tensor([[1.0, 0.3], [-0.2, 0.9]], dtype=F64)
S_LIN = torch.tensor([[0.05, 0.02], [0.0, 0.05]], dtype=F64)
C_LIN = torch.tensor([[0.4, -0.3], [0.2, 0.5]], dtype=F64)
D_CHOL = torch.tensor([[1.0, 0.0], [0.4, 0.6]], dtype=F64)


def _linear_tipi(R, D, tau, reg=0.0):
    """½ ln|Σ_{τ|0} + reg·1|, Σ_{τ|0} = Σ_{k<τ} R^k D R^kᵀ (Eq. 12): the entropy term of the linear time-local PI."""
    P = pitorch.conditional_covariance(R, D, tau)
    return 0.5 * torch.logdet(P + reg * torch.eye(R.shape[-1], dtype=R.dtype))


def _cos(x, y):
    return float((x * y).sum() / (x.norm() * y.norm()))


@pytest.mark.parametrize("tau", [2, 3])
@pytest.mark.parametrize("sigma", [1e-3, 1e-2])
def test_linear_limit_is_the_gradient_of_the_linear_time_local_pi(tau, sigma):
    r"""The linear counterpart, derived. For |z| ≪ 1, tanh(z) ≈ z and g′ ≈ 1.05 (not 1: the regularization), so the
    loop is linear with R = 1.05 A C + S and L_{t−l} = R at every lag; the ρ term is of relative order |a||s| and
    vanishes. Then δs_t = Σ_{k<τ} R^k ξ_{t−k}, Σ_δs = Σ_{τ|0}(R, D) = ``pitorch.conditional_covariance(R, D, τ)``,
    and with Σ at its stationary value Σ_δs the expected step is

        E[ΔC] = ε / (100 (τ−1) · 1.05²) · ∇_C ½ ln|Σ_{τ|0}(1.05 A C + S) + 10⁻⁴ 1|

    (μ = 1.05 Aᵀ δu, m = 1/1.05², and E[δu_l δs_{t−l}ᵀ] summed over l is the derivative of that log-determinant
    in R). ½ ln|Σ_{τ|0}| − ½ ln|D| = I(S_t; S_{t−1} | S_{t−τ}) is the linear time-local PI; it tends to the PI of
    Eq. 18 (``pitorch.predictive_information(R, D)``) as τ → ∞. Measured with B = 200 000 robots (the sample mean
    of the step), asserted with margin: cosine 0.99998-0.99999 with the regularized gradient (> 0.9995) and the
    factor 0.997-1.000 (within 3 %). Without the 10⁻⁴ the cosine is 0.84 at σ = 10⁻³ (there Σ_δs ≪ 10⁻⁴ 1, and
    the rule ascends tr Σ_δs rather than ln|Σ_δs|) and 0.93-0.94 at σ = 10⁻²; with the gradient of the PI of
    Eq. 18 it is 0.78-0.93: positive, lower, as the time-local PI is not the stationary one.
    """
    B = 200_000
    gen = torch.Generator().manual_seed(0)
    D = sigma ** 2 * D_CHOL @ D_CHOL.T
    h = torch.zeros(2, dtype=F64)
    s = torch.zeros(B, 2, dtype=F64)
    hist = []
    for _ in range(tau + 2):                                     # the world is the model: ξ is the noise
        z = s @ C_LIN.T + h
        a = torch.tanh(z)
        xi = torch.randn(B, 2, dtype=F64, generator=gen) @ (sigma * D_CHOL).T
        hist.append((s, a, z))
        s = a @ A_LIN.T + s @ S_LIN.T + xi
        hist[-1] = hist[-1] + (xi,)
    # buffers at time t = the last buffered s: ξ_{t−l} is the noise that produced s_{t−l}
    last = len(hist) - 1
    sb, ab, zb = (torch.stack([hist[last - lag][i] for lag in range(tau)]) for i in range(3))
    xb = torch.stack([hist[last - 1 - lag][3] for lag in range(tau)])
    R = 1.05 * A_LIN @ C_LIN + S_LIN
    dC, _, _, ds = tipi_update(C_LIN, h, A_LIN, S_LIN, sb, ab, zb, xb, pitorch.conditional_covariance(R, D, tau),
                               cov_rate=0.0, damping=0.0)
    assert float(ds.abs().max()) < 0.1 and float(zb.abs().max()) < 0.05      # δs clip inactive; tanh linear
    assert float(dC.abs().max()) < 0.015                                        # ΔC clip inactive

    C = C_LIN.clone().requires_grad_()
    grad_reg = torch.autograd.grad(_linear_tipi(1.05 * A_LIN @ C + S_LIN, D, tau, reg=1e-4), C)[0]
    grad_pi = torch.autograd.grad(pitorch.predictive_information(1.05 * A_LIN @ C + S_LIN, D), C)[0]
    k = 0.1 / (100 * (tau - 1) * 1.05 ** 2)
    assert _cos(dC, grad_reg) > 0.9995
    assert float((dC * grad_reg).sum() / (grad_reg * grad_reg).sum()) / k == pytest.approx(1.0, abs=0.03)
    assert _cos(dC, grad_pi) > 0.5


def test_loop_moves_the_way_the_linear_pi_gradient_does():
    """256 robots in s' = A tanh(C s + h) + S s + noise (the model exact), from a small C: 300 steps of TiPI (lr 10×
    the default) raise the spectral radius of the linearized loop R = 1.05 A C + S from 0.15 to > 0.5, and its
    time-local PI and its PI (Eq. 18) grow — measured: ρ 0.15 → 0.73, TiPI 0.023 → 0.45 nats, PI 0.023 → 0.87."""
    B, sigma = 256, 0.05
    gen = torch.Generator().manual_seed(0)
    A, S, b = A_LIN, 0.05 * torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64)
    C = torch.nn.Parameter(torch.tensor([[0.1, 0.02], [-0.03, 0.1]], dtype=F64))
    h = torch.nn.Parameter(torch.zeros(2, dtype=F64))
    opt = TiPI([C, h], lr=1.0, model=(A, S, b))
    D = sigma ** 2 * torch.eye(2, dtype=F64)

    def measure():
        R = 1.05 * A @ C.detach() + S
        return (float(pitorch.spectral_radius(R)), float(_linear_tipi(R, D, 2) - 0.5 * torch.logdet(D)),
                float(pitorch.predictive_information(R, D)))

    s = torch.zeros(B, 2, dtype=F64)
    trace = [measure()]
    for k in range(300):
        a = torch.tanh(s @ C.detach().T + h.detach())
        opt.step(s, a)
        s = a @ A.T + s @ S.T + sigma * torch.randn(B, 2, dtype=F64, generator=gen)
        if (k + 1) % 100 == 0:
            trace.append(measure())
    rho, tipi, pi = zip(*trace, strict=True)
    assert rho[0] < 0.2 and rho[-1] > 0.5
    assert all(x < y for x, y in zip(rho, rho[1:], strict=False))
    assert all(x < y for x, y in zip(tipi, tipi[1:], strict=False))
    assert all(x < y for x, y in zip(pi, pi[1:], strict=False))
    assert pi[-1] > 10 * pi[0]


# -- state_dict -------------------------------------------------------------------------------------------------------

def test_state_dict_round_trip_is_bit_identical():
    seq = _sensor_sequence(14, 5)
    C, h, opt = _opt(3, cov_rate=0.05)
    for s in seq[:7]:
        opt.step(s)
    saved = copy.deepcopy(opt.state_dict())
    C_saved, h_saved = C.detach().clone(), h.detach().clone()
    buf = io.BytesIO()
    torch.save(opt.state_dict(), buf)
    assert set(saved["state"][0]) == {"step", "s", "a", "z", "xi", "Sigma", "delta_s"}
    for s in seq[7:]:
        opt.step(s)

    for source in ("deepcopy", "torch.save"):
        C2 = torch.nn.Parameter(C_saved.clone())
        h2 = torch.nn.Parameter(h_saved.clone())
        opt2 = TiPI([C2, h2], model=opt.model, tau=2)               # tau comes back from the state dict
        if source == "deepcopy":
            opt2.load_state_dict(copy.deepcopy(saved))
        else:
            buf.seek(0)
            opt2.load_state_dict(torch.load(buf, weights_only=True))
        assert opt2.param_groups[0]["tau"] == 3
        for s in seq[7:]:
            opt2.step(s)
        assert torch.equal(C2, C) and torch.equal(h2, h)
        for key, value in opt.state[C].items():
            assert torch.equal(opt2.state[C2][key], value), key


# -- errors -----------------------------------------------------------------------------------------------------------

def _params():
    return [torch.nn.Parameter(torch.tensor(C0, dtype=F64)), torch.nn.Parameter(torch.tensor(H0, dtype=F64))]


MODEL = (torch.tensor(A0, dtype=F64), torch.tensor(S0, dtype=F64), torch.zeros(2, dtype=F64))

CONSTRUCTOR_ERRORS = [
    (dict(lr=-1.0), "Invalid learning rate: -1.0"),
    (dict(tau=1), "Invalid tau: 1"),
    (dict(tau=2.0), "Invalid tau: 2.0"),
    (dict(tau=True), "Invalid tau: True"),
    (dict(sense=-1.0), "Invalid sense: -1.0"),
    (dict(damping=-1e-5), "Invalid damping: -1e-05"),
    (dict(native=INF), "Invalid native: inf"),
    (dict(metric=1), "Invalid metric flag: 1"),
    (dict(cov_rate=1.5), r"Invalid cov_rate: 1.5 \(expected a number in \[0, 1\]\)"),
    (dict(cov_rate=-0.1), "Invalid cov_rate: -0.1"),
    (dict(bias_factor=float("nan")), "Invalid bias_factor: nan"),
    (dict(clip_C=0.0), "Invalid clip_C: 0.0"),
    (dict(clip_delta=-0.1), "Invalid clip_delta: -0.1"),
    (dict(model=None), "Invalid model: TiPI needs model="),
    (dict(model=3), "Invalid model: 3"),
    (dict(model=lambda: (MODEL[0],)), "Invalid model: it gave 1 matrices"),
    (dict(model=(torch.eye(3, 2, dtype=F64), MODEL[1], MODEL[2])), r"model A must have shape \(2, 2\)"),
    (dict(model=(MODEL[0], torch.eye(3, dtype=F64), MODEL[2])), r"model S must have shape \(2, 2\)"),
    (dict(model=(MODEL[0], MODEL[1], torch.zeros(3, dtype=F64))), r"model b must have shape \(2,\)"),
    (dict(model=(MODEL[0] * float("nan"), MODEL[1], MODEL[2])), "model A must be finite"),
    (dict(model=(np.eye(2), MODEL[1], MODEL[2])), "model A must be a floating tensor"),
]


# plain ids (letters, digits, '-'): a node id with a backslash or a space cannot be passed back to pytest as it is
# (mutmut, `pytest 'file::test[id]'`)
@pytest.mark.parametrize(("kwargs", "match"), CONSTRUCTOR_ERRORS,
                         ids=[re.sub(r"\W+", "-", m).strip("-") for _, m in CONSTRUCTOR_ERRORS])
def test_constructor_errors(kwargs, match):
    kwargs = {"model": MODEL, **kwargs}
    with pytest.raises(ValueError, match=match):
        TiPI(_params(), **kwargs)


@pytest.mark.parametrize(("params", "match"), [
    (lambda C, h: [C], r"Invalid params: TiPI needs params=\[C, h\]"),
    (lambda C, h: [h, C], "the first parameter must be the controller matrix C"),
    (lambda C, h: [C, torch.nn.Parameter(torch.zeros(3, dtype=F64))], r"the second parameter must be the bias h"),
    (lambda C, h: [{"params": [C]}, {"params": [h]}], "one group"),
])
def test_params_errors(params, match):
    with pytest.raises(ValueError, match=match):
        TiPI(params(*_params()), model=MODEL)


@pytest.mark.parametrize(("s", "a", "match"), [
    (torch.zeros(4, 3, dtype=F64), None, r"Invalid s: expected a tensor of shape \(B, 2\), got \(4, 3\)"),
    (torch.zeros(2, dtype=F64), None, r"Invalid s: expected a tensor of shape \(B, 2\), got \(2,\)"),
    ([[0.0, 0.0]], None, "Invalid s: expected a tensor of shape .* got list"),
    (torch.tensor([[0.0, float("nan")]], dtype=F64), None, "Invalid s: it must be finite"),
    (torch.zeros(1, 2, dtype=F64), torch.zeros(2, 2, dtype=F64), r"Invalid a: expected a tensor of shape \(1, 2\)"),
    (torch.zeros(1, 2, dtype=F64), torch.ones(1, 2, dtype=F64), r"Invalid a: it differs from tanh\(C s \+ h\)"),
])
def test_step_errors(s, a, match):
    opt = TiPI(_params(), model=MODEL)
    with pytest.raises(ValueError, match=match):
        opt.step(s, a)


def test_step_checks_the_model_every_step():
    A = MODEL[0].clone()
    opt = TiPI(_params(), model=lambda: (A, MODEL[1], MODEL[2]))
    A[0, 0] = float("inf")
    with pytest.raises(ValueError, match="model A must be finite"):
        opt.step(torch.zeros(1, 2, dtype=F64))


def test_tipi_update_errors():
    T = [torch.tensor(x, dtype=F64) for x in (C0, H0, A0, S0)]
    s, a, z, xi = _buffers(2)
    Sigma = torch.tensor(SIGMA0, dtype=F64)
    with pytest.raises(ValueError, match="tau >= 2"):
        tipi_update(*T, s[:1], a[:1], z[:1], xi[:1], Sigma)
    with pytest.raises(ValueError, match=r"A must be a tensor of shape \(2, 2\)"):
        tipi_update(T[0], T[1], torch.eye(3, dtype=F64), T[3], s, a, z, xi, Sigma)
    with pytest.raises(ValueError, match=r"xi must be a tensor of shape \(2, 1, 2\)"):
        tipi_update(*T, s, a, z, xi[:, :, :1], Sigma)


def test_g_prime_is_kept_away_from_zero():
    z = torch.tensor([0.0, 1.0, 50.0], dtype=F64)
    torch.testing.assert_close(g_prime(z), 1.05 - torch.tanh(z) ** 2)
    assert float(g_prime(z).min()) == pytest.approx(0.05)
