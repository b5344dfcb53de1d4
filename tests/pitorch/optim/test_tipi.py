"""pitorch.optim.TiPI against a literal re-implementation of the published rule (one robot, explicit loops,
written out below): one step, the buffers, the index conventions, batching."""

import math

import numpy as np
import pytest
import torch
from tipi_problem import A0, C0, F64, H0, S0, SIGMA0, make_buffers, make_opt, sensor_sequence

from pitorch.models.forward import LinearForwardModel
from pitorch.optim.tipi import TiPI, tipi_update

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
#   du_l = L_{t-l}^T du_{l-1}                     i.e. the lags as published (see docs/numerics.md's note for tau >= 3)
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
    s, a, z, xi = make_buffers(tau, xi_scale)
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
    s, a, z, xi = make_buffers(2)
    T = [torch.tensor(x, dtype=F64) for x in (C0, H0, A0, S0)]
    dC, dh, Sig, _ = tipi_update(*T, s, a, z, xi, torch.tensor(SIGMA0, dtype=F64), lr=0.0, damping=1.0)
    assert not dC.any() and not dh.any()
    assert not torch.equal(Sig, torch.tensor(SIGMA0, dtype=F64))


@pytest.mark.parametrize("tau", [2, 3])
def test_optimizer_follows_the_rule_along_a_sequence(tau):
    """Against the literal rule: no update for the first τ steps, then each step's ΔC, Δh with a_k buffered at
    emission (the C, h before step k's update), z_k = C s_k + h with the C, h of step k + 1 (pimax.cpp's
    gs_buffer: lag 1 taken with the current C, h) and ξ_k = s_k − (A a_{k−1} + S s_{k−1} + b)."""
    C, h, opt = make_opt(tau, cov_rate=0.2)
    A, S, b = (x.tolist() for x in opt.model)
    seq = sensor_sequence(tau + 4, 1)
    Cr, hr, Sigma = np.array(C0), np.array(H0), 0.01 * np.eye(2)
    hist = []                                                    # (s, a, z, ξ) per time, in time order
    for k, s in enumerate(seq):
        sk = s[0].numpy()
        zk = Cr @ sk + hr
        ak = np.tanh(zk)
        xik = sk - (np.array(A) @ hist[-1][1] + np.array(S) @ hist[-1][0] + np.array(b)) if hist else 0 * sk
        hist.append((sk, ak, zk, xik))
        if k >= 1:                                               # z_{k−1} again, with the C, h of now
            hist[-2] = (hist[-2][0], hist[-2][1], Cr @ hist[-2][0] + hr, hist[-2][3])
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
    s1, a1, z1, xi1 = make_buffers(tau, 5.0)                         # clips active: they act on the batch mean
    T = [torch.tensor(x, dtype=F64) for x in (C0, H0, A0, S0)]
    Sigma = torch.tensor(SIGMA0, dtype=F64)
    one = tipi_update(*T, s1, a1, z1, xi1, Sigma, lr=30.0)
    many = tipi_update(*T, *(x.expand(-1, 7, -1) for x in (s1, a1, z1, xi1)), Sigma, lr=30.0)
    for x, y in zip(one[:3], many[:3], strict=True):
        torch.testing.assert_close(y, x, rtol=1e-14, atol=1e-17)
    torch.testing.assert_close(many[3], one[3].expand(7, -1))
    # and through the optimizer, over a sequence
    seq = sensor_sequence(tau + 5, 1)
    (C, h, opt1), (C7, h7, opt7) = make_opt(tau), make_opt(tau)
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
    seq = sensor_sequence(6, 3)
    results = []
    for model in models:
        C, h, opt = make_opt(2, model=model)
        for s in seq:
            opt.step(s)
        results.append((C.detach(), h.detach()))
    for C, h in results[1:]:
        assert torch.equal(C, results[0][0]) and torch.equal(h, results[0][1])


def test_float32_works():
    C = torch.nn.Parameter(torch.tensor(C0))
    h = torch.nn.Parameter(torch.tensor(H0))
    opt = TiPI([C, h], model=(torch.tensor(A0), torch.tensor(S0), torch.zeros(2)), tau=3)
    for s in sensor_sequence(8, 4):
        opt.step(s.float())
    assert C.dtype == torch.float32 and opt.state[C]["Sigma"].dtype == torch.float32
    assert not torch.equal(C.detach(), torch.tensor(C0))


def test_reset_buffers_keeps_sigma_and_allows_a_new_batch_size():
    C, h, opt = make_opt(2)
    for s in sensor_sequence(5, 3):
        opt.step(s)
    Sigma = opt.state[C]["Sigma"]
    with pytest.raises(ValueError, match="reset_buffers"):
        opt.step(torch.zeros(4, 2, dtype=F64))
    opt.reset_buffers()
    before = C.detach().clone()
    for s in sensor_sequence(2, 4):                             # refilling: no update
        opt.step(s)
    assert torch.equal(C.detach(), before) and torch.equal(opt.state[C]["Sigma"], Sigma)
