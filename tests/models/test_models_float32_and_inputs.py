"""The models in float32, and bad input named in full."""

import pytest
import torch
from model_references import F64, V_SKEW, gen

from pitorch.models import (
    ChainWorld,
    LinearController,
    LinearForwardModel,
    LinearWorld,
    RotationController,
    TanhController,
)

# -- float32 -------------------------------------------------------------------------------------------


def test_float32():
    F32 = torch.float32
    g = gen(0)
    eye32 = torch.eye(2, dtype=F32)
    world = LinearWorld(0.5 * eye32, V_SKEW.to(F32), 0.1 * eye32, batch=16, generator=g)
    assert world.T.dtype == F32 and world.reset().dtype == F32
    ctrl = RotationController(torch.tensor(0.3, dtype=F32), 1.0, D2=0.1 * eye32, generator=g)
    assert ctrl.c.dtype == ctrl.phi.dtype == ctrl.C.dtype == F32
    model = LinearForwardModel(2, 2, dtype=F32)
    s = world.state
    with torch.no_grad():
        for _ in range(30):
            a = ctrl(s) + torch.randn(16, 2, dtype=F32, generator=g)
            s_next = world.step(a)
            xi = model.learn(s, a, s_next)
            s = s_next
    assert s.dtype == xi.dtype == model.V.dtype == F32
    assert (model.V - world.V).abs().max() < 0.1

    # .to(float32) on modules built in float64
    world = LinearWorld.oscillator(0.5, 0.3, m=0.6, batch=4, generator=gen(1)).to(F32)
    ctrl = TanhController(_eye(), D2=0.1 * _eye(), generator=gen(2)).to(F32)
    lin = LinearController(_eye()).to(F32)
    rot = RotationController(0.5, 0.2).to(F32)
    model = LinearForwardModel(2, 2).to(F32)
    for x in [world.T, world.V, world.D1, world.D1_cholesky, world.state, ctrl.C, ctrl.h, ctrl.D2, lin.C,
              rot.C, model.A, model.Rxx, model.D]:
        assert x.dtype == F32
    assert model.n_updates.dtype == torch.int64
    s = world.reset()
    with torch.no_grad():
        for _ in range(5):
            a = ctrl(s)
            s_next = world.step(a)
            model.learn(s, a, s_next)
            s = world.step(lin(rot(s)))
    assert s.dtype == F32 and bool(torch.isfinite(s).all())


# -- bad input -----------------------------------------------------------------------------------------


def _eye(n=2):
    return torch.eye(n, dtype=F64)


def _z(*shape):
    return torch.zeros(*shape, dtype=F64)


def _world4():
    return LinearWorld(0.5 * _eye(), _eye(), _eye(), batch=4)


def _fm():
    return LinearForwardModel(2, 2)


NAN_A = _z(4, 2)


NAN_A[0, 1] = float("nan")


INF_S = _z(4, 2)


INF_S[1, 0] = float("inf")


NAN_2x2 = torch.full((2, 2), float("nan"), dtype=F64)


NOT_PD = torch.diag(torch.tensor([1.0, -0.5], dtype=F64))


NOT_SYM = torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=F64)


BAD = {
    # name: (callable, message regex)
    "T_not_square": (lambda: LinearWorld(torch.ones(2, 3, dtype=F64), _eye(), _eye()), "T must be square"),
    "T_3d": (lambda: LinearWorld(torch.ones(2, 2, 2, dtype=F64), _eye(), _eye()), r"T must be a matrix"),
    "T_nan": (lambda: LinearWorld(NAN_2x2, _eye(), _eye()), r"T must be finite, found nan at index \(0, 0\)"),
    "V_rows": (lambda: LinearWorld(_eye(), torch.ones(3, 2, dtype=F64), _eye()),
               r"V must have n = 2 rows to match T of shape \(2, 2\), got shape \(3, 2\)"),
    "D1_shape": (lambda: LinearWorld(_eye(), _eye(), _eye(3)),
                 r"D1 must have shape \(2, 2\) to match T, got \(3, 3\)"),
    "D1_not_pd": (lambda: LinearWorld(_eye(), _eye(), NOT_PD),
                  "D1 must be positive definite, but its smallest eigenvalue is -0.5"),
    "D1_not_symmetric": (lambda: LinearWorld(_eye(), _eye(), NOT_SYM), "D1 must be symmetric"),
    "batch_0": (lambda: LinearWorld(_eye(), _eye(), _eye(), batch=0), "batch must be an integer >= 1, got 0"),
    "batch_float": (lambda: LinearWorld(_eye(), _eye(), _eye(), batch=2.0),
                    "batch must be an integer >= 1, got 2.0"),
    "generator": (lambda: LinearWorld(_eye(), _eye(), _eye(), generator=0),
                  "generator must be a torch.Generator"),
    "step_a_shape": (lambda: _world4().step(_z(4, 3)), r"a must have shape \(4, 2\), got \(4, 3\)"),
    "step_a_batch": (lambda: _world4().step(_z(2, 2)), r"a must have shape \(4, 2\), got \(2, 2\)"),
    "step_a_nan": (lambda: _world4().step(NAN_A), r"a must be finite, found nan at index \(0, 1\)"),
    "step_a_dtype": (lambda: _world4().step(torch.zeros(4, 2)),
                     "a must have the world's dtype torch.float64"),
    "step_a_list": (lambda: _world4().step([[0.0, 0.0]] * 4),
                    r"a must be a tensor of shape \(4, 2\), got list"),
    "step_s_inf": (lambda: _world4().step(_z(4, 2), INF_S), r"s must be finite, found inf at index \(1, 0\)"),
    "step_s_shape": (lambda: _world4().step(_z(4, 2), _z(4, 3)), r"s must have shape \(4, 2\), got \(4, 3\)"),
    "reset_s_shape": (lambda: _world4().reset(_z(3, 2)), r"s must have shape \(4, 2\), got \(3, 2\)"),
    "closed_loop_C": (lambda: _world4().closed_loop(_z(2, 3)),
                      r"C must have shape \(\.\.\., 2, 2\), got \(2, 3\)"),
    "noise_covariance_D2": (lambda: _world4().noise_covariance(_eye(3)),
                            r"D2 must have shape \(2, 2\), got \(3, 3\)"),
    "random_m_n3": (lambda: LinearWorld.random(n=3, m=0.5),
                    "m .* is defined for n = 2 only, got m = 0.5 with n = 3"),
    "random_n0": (lambda: LinearWorld.random(n=0), "n must be an integer >= 1, got 0"),
    "random_sigma2": (lambda: LinearWorld.random(n=3, sigma2=-1.0), "sigma2 must be > 0, got -1.0"),
    "oscillator_m": (lambda: LinearWorld.oscillator(0.5, 0.3, m=1.0), r"m must satisfy \|m\| < 1"),
    "oscillator_V_rows": (lambda: LinearWorld.oscillator(0.5, 0.3, V=torch.ones(3, 1, dtype=F64)),
                          "V must have n = 2 rows"),
    "chain_n1": (lambda: ChainWorld(1), r"n must be an integer >= 2 \(a ring\), got 1"),
    "chain_inertia": (lambda: ChainWorld(3, inertia=1.0), "inertia must satisfy 0 <= inertia < 1, got 1.0"),
    "chain_noise": (lambda: ChainWorld(3, noise=0.0), "noise must be > 0, got 0.0"),
    "chain_coupling_nan": (lambda: ChainWorld(3, coupling=float("nan")), "coupling must be finite"),
    # controllers
    "C_1d": (lambda: LinearController(torch.ones(2, dtype=F64)), "C must have shape"),
    "C_3d": (lambda: LinearController(torch.ones(1, 2, 2, dtype=F64)),
             r"C must be a matrix \(2 dimensions\)"),
    "C_int": (lambda: LinearController(torch.ones(2, 2, dtype=torch.int64)), "C must have a floating dtype"),
    "C_inf": (lambda: TanhController(torch.tensor([[1.0, float("inf")]], dtype=F64)),
              r"C must be finite, found inf at index \(0, 1\)"),
    "D2_shape": (lambda: LinearController(torch.ones(3, 2, dtype=F64), D2=_eye()),
                 r"D2 must have shape \(3, 3\), got \(2, 2\)"),
    "D2_not_pd": (lambda: RotationController(0.5, 0.1, D2=-_eye()), "D2 must be positive definite"),
    "h_shape": (lambda: TanhController(_eye(), h=_z(3)), r"h must have shape \(2,\), got \(3,\)"),
    "c_not_scalar": (lambda: RotationController(torch.ones(2, dtype=F64), 0.1),
                     r"c must be a scalar, got shape \(2,\)"),
    "phi_nan": (lambda: RotationController(0.5, float("nan")), "phi must be finite"),
    "controller_s_shape": (lambda: LinearController(_eye())(_z(4, 3)),
                           r"s must have shape \(B, 2\), got \(4, 3\)"),
    "controller_generator": (lambda: LinearController(_eye(), D2=_eye(), generator="seed"),
                             "generator must be a torch.Generator or None, got str"),
    # forward model
    "fm_estimator": (lambda: LinearForwardModel(2, 2, estimator="kalman"),
                     "estimator must be 'rls', 'sgd' or 'lpz', got 'kalman'"),
    "fm_n_sensors": (lambda: LinearForwardModel(0, 2), "n_sensors must be an integer >= 1, got 0"),
    "fm_forgetting": (lambda: LinearForwardModel(2, 2, forgetting=1.5),
                      "forgetting must be a finite number with 0.0 < forgetting <= 1.0, got 1.5"),
    "fm_lr": (lambda: LinearForwardModel(2, 2, lr=-0.1),
              "lr must be a finite number with 0.0 < lr, got -0.1"),
    "fm_noise_rate": (lambda: LinearForwardModel(2, 2, noise_rate=0.0), "noise_rate must be a finite number"),
    "fm_A0": (lambda: LinearForwardModel(2, 3, A0=_eye()), r"A0 must have shape \(2, 3\), got \(2, 2\)"),
    "fm_b0": (lambda: LinearForwardModel(2, 3, b0=[1.0, 2.0, 3.0]), r"b0 must have shape \(2,\), got \(3,\)"),
    "fm_learn_a_shape": (lambda: _fm().learn(_z(4, 2), _z(4, 3), _z(4, 2)),
                         r"a must have shape \(B, 2\), got \(4, 3\)"),
    "fm_learn_batch": (lambda: _fm().learn(_z(4, 2), _z(4, 2), _z(3, 2)),
                       r"s_next must have shape \(4, 2\) to match s, got \(3, 2\)"),
    "fm_learn_nan": (lambda: _fm().learn(_z(4, 2), NAN_A, _z(4, 2)),
                     r"a must be finite, found nan at index \(0, 1\)"),
    "fm_predict_dtype": (lambda: _fm().predict(torch.zeros(4, 2), torch.zeros(4, 2)),
                         "s must have the model's dtype torch.float64, got torch.float32"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_input(name):
    fn, match = BAD[name]
    with pytest.raises(ValueError, match=match):
        fn()


def test_bad_step_leaves_state_unchanged():
    world = _world4()
    s = world.reset(torch.ones(4, 2, dtype=F64))
    with pytest.raises(ValueError):
        world.step(NAN_A)
    assert torch.equal(world.state, s)


@pytest.mark.parametrize("forgetting", [0.8, 0.95, 1.0])
def test_rls_forgetting_is_a_weighted_ridge_regression(forgetting):
    """RLS with forgetting λ after T steps equals the ridge regression that weights step t's transitions by
    λ^(T−t) and pulls towards the initial weights W0 with weight δ: W = (Σ λ^age x xᵀ + δ1)⁻¹ (Σ λ^age x yᵀ + δ W0),
    x = [a; s; 1], y = s_next — written out here from the stacked data, not recursively."""
    from pitorch.models import LinearForwardModel

    g = torch.Generator().manual_seed(3)
    T, B, n, m = 30, 3, 2, 2
    model = LinearForwardModel(n, m, forgetting=forgetting, ridge=0.5)
    W0 = torch.cat([model.A.mT, model.S.mT, model.b.unsqueeze(0)])
    xs, ys = [], []
    for _ in range(T):
        s = torch.randn(B, n, dtype=torch.float64, generator=g)
        a = torch.randn(B, m, dtype=torch.float64, generator=g)
        s_next = s @ torch.tensor([[0.5, 0.1], [0.0, 0.4]], dtype=torch.float64).T + a + \
            0.1 * torch.randn(B, n, dtype=torch.float64, generator=g)
        model.learn(s, a, s_next)
        xs.append(torch.cat([a, s, torch.ones(B, 1, dtype=torch.float64)], 1))
        ys.append(s_next)
    lhs = 0.5 * torch.eye(m + n + 1, dtype=torch.float64)
    rhs = 0.5 * W0
    for t, (x, y) in enumerate(zip(xs, ys, strict=True)):
        w = forgetting ** (T - 1 - t)
        lhs = lhs + w * x.T @ x
        rhs = rhs + w * x.T @ y
    W = torch.linalg.solve(lhs, rhs)
    torch.testing.assert_close(model.A, W[:m].T, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(model.S, W[m:m + n].T, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(model.b, W[-1], rtol=1e-10, atol=1e-12)


def test_rls_forgetting_tracks_a_world_whose_response_switches():
    """V switches from V1 to V2 at step 300: with forgetting 0.95 (a memory of ~20 steps) V-hat is within 0.02 of
    V2 by step 400; without forgetting it is the least-squares blend of all 400 steps, three quarters V1."""
    from pitorch.models import LinearForwardModel

    V1 = torch.tensor([[1.0, 0.3], [0.0, 0.8]], dtype=torch.float64)
    V2 = torch.tensor([[0.4, -0.5], [0.6, 1.2]], dtype=torch.float64)
    errors = {}
    for forgetting in (0.95, 1.0):
        g = torch.Generator().manual_seed(0)
        model = LinearForwardModel(2, 2, forgetting=forgetting, learn_world=False)
        for t in range(400):
            V = V1 if t < 300 else V2
            s = torch.randn(8, 2, dtype=torch.float64, generator=g)
            a = torch.randn(8, 2, dtype=torch.float64, generator=g)
            model.learn(s, a, a @ V.T + 0.05 * torch.randn(8, 2, dtype=torch.float64, generator=g))
        errors[forgetting] = (torch.linalg.matrix_norm(model.V - V2).item(),
                              torch.linalg.matrix_norm(model.V - V1).item())
    assert errors[0.95][0] < 0.02
    assert errors[1.0][0] > 0.5 and errors[1.0][1] > 0.2    # ‖V2 − V1‖_F = 1.20: a blend 0.75 V1 + 0.25 V2
