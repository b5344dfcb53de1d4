"""models: controllers, worlds and the forward model, checked against the mathematics (Eq. 9, 10, 14, 27)."""

import math

import pytest
import torch

import pitorch
from models import (
    ChainWorld,
    LinearController,
    LinearForwardModel,
    LinearWorld,
    RotationController,
    TanhController,
)
from pitorch.oscillator import anisotropic_noise, rotation

F64 = torch.float64
V_SKEW = torch.tensor([[1.0, 0.3], [-0.2, 0.8]], dtype=F64)  # a non-trivial V: R = T + V C is not normal


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# -- the closed loop's stationary covariance is the Lyapunov solution (Eq. 9, 10, 14) --------------------


def _lag_covariances(R: torch.Tensor, Sigma: torch.Tensor, K: int) -> list[torch.Tensor]:
    """Γ(τ) = E[s_{t+τ} s_tᵀ] = R^τ Σ for τ = 0 … K − 1."""
    out, G = [], Sigma
    for _ in range(K):
        out.append(G)
        G = R @ G
    return out


def _standard_error(R: torch.Tensor, Sigma: torch.Tensor, B: int, K: int) -> torch.Tensor:
    """Exact standard error of Σ̂ = 1/(B K) Σ_b Σ_t s sᵀ over B independent stationary copies and K steps.

    For a Gaussian process cov(s_i(t) s_j(t), s_i(u) s_j(u)) = Γ_ii(τ) Γ_jj(τ) + Γ_ij(τ) Γ_ji(τ), τ = t − u,
    so var Σ̂_ij = 1/(B K²) Σ_{t,u} [Γ_ii(τ) Γ_jj(τ) + Γ_ij(τ) Γ_ji(τ)] (Γ(−τ) = Γ(τ)ᵀ).
    """
    gammas = _lag_covariances(R, Sigma, K)
    total = torch.zeros_like(Sigma)
    for tau, G in enumerate(gammas):
        d = torch.diagonal(G)
        term = d[:, None] * d[None, :] + G * G.mT
        total += (K if tau == 0 else 2 * (K - tau)) * term
    return (total / (B * K**2)).sqrt()


def _chain_controller(n: int) -> torch.Tensor:
    P = torch.roll(torch.eye(n, dtype=F64), 1, 1)
    return 0.3 * P.mT - 0.4 * P + 0.1 * torch.eye(n, dtype=F64)


LOOPS = {
    # name: (world factory, controller factory) with B = 2000 copies
    "oscillator_rotation_anisotropic": (
        lambda g: LinearWorld.oscillator(0.5, 0.3, m=0.6, V=V_SKEW, batch=2000, generator=g),
        lambda g: RotationController(0.4, math.pi / 2)),
    "oscillator_rotation_anisotropic_actuator_noise": (
        lambda g: LinearWorld.oscillator(0.5, 0.3, m=0.6, V=V_SKEW, batch=2000, generator=g),
        lambda g: RotationController(0.4, math.pi / 2, D2=torch.tensor([[0.5, 0.2], [0.2, 0.3]], dtype=F64),
                                     generator=g)),
    "chain4_linear_actuator_noise": (
        lambda g: ChainWorld(4, batch=2000, generator=g),
        lambda g: LinearController(_chain_controller(4), D2=0.01 * torch.diag(torch.tensor(
            [1.0, 2.0, 3.0, 4.0], dtype=F64)) + 0.002, generator=g)),
}


def _empirical_covariance(world, ctrl, burn_in: int, K: int) -> torch.Tensor:
    with torch.no_grad():
        s = world.reset()
        for _ in range(burn_in):
            s = world.step(ctrl(s))
        acc = torch.zeros(world.n_sensors, world.n_sensors, dtype=F64)
        for _ in range(K):
            s = world.step(ctrl(s))
            acc += s.mT @ s
    return acc / (world.batch * K)


@pytest.mark.parametrize("name", list(LOOPS))
def test_stationary_covariance_matches_lyapunov(name):
    make_world, make_ctrl = LOOPS[name]
    g = _gen(1)
    world, ctrl = make_world(g), make_ctrl(g)
    with torch.no_grad():
        R = world.closed_loop(ctrl.C)                 # Eq. 10
        D = world.noise_covariance(ctrl.D2)           # Eq. 9
        Sigma = pitorch.lyapunov(R, D)                # Eq. 14
    rho = pitorch.spectral_radius(R).item()
    burn_in = math.ceil(math.log(1e-8) / math.log(rho))   # the start's bias ρ^(2 t) ≪ 1e-8 · Σ
    K = 40
    emp = _empirical_covariance(world, ctrl, burn_in, K)
    se = _standard_error(R, Sigma, world.batch, K)
    z = ((emp - Sigma) / se).abs().max().item()
    assert z < 4.5, f"max deviation {z:.2f} standard errors"
    if ctrl.D2 is not None:  # the test has the power to see the actuator noise: without it Σ is far off
        Sigma_no_theta = pitorch.lyapunov(R, world.D1)
        assert ((emp - Sigma_no_theta) / se).abs().max().item() > 20


def test_closed_loop_and_noise_covariance_formulas():
    world = LinearWorld.oscillator(0.5, 0.3, m=0.6, sigma2=2.0, V=V_SKEW)
    C = torch.tensor([[0.1, 0.2], [0.3, 0.4]], dtype=F64)
    D2 = torch.tensor([[0.5, 0.2], [0.2, 0.3]], dtype=F64)
    T = 0.5 * rotation(torch.tensor(0.3, dtype=F64))
    assert torch.allclose(world.T, T)
    assert torch.allclose(world.D1, anisotropic_noise(0.6, 2.0))
    assert torch.allclose(world.closed_loop(C), T + V_SKEW @ C)
    assert torch.allclose(world.closed_loop(LinearController(C)), T + V_SKEW @ C)
    assert torch.allclose(world.noise_covariance(D2), world.D1 + V_SKEW @ D2 @ V_SKEW.T)
    assert torch.equal(world.noise_covariance(), world.D1)
    assert torch.allclose(world.closed_loop(torch.stack([C, 2 * C])), torch.stack([T + V_SKEW @ C,
                                                                                  T + 2 * V_SKEW @ C]))


def test_random_world_preset():
    world = LinearWorld.random(m=0.8, sigma2=0.5)
    assert torch.equal(world.T, torch.zeros(2, 2, dtype=F64))
    assert torch.equal(world.V, torch.eye(2, dtype=F64))
    assert torch.allclose(world.D1, torch.diag(torch.tensor([0.1, 0.9], dtype=F64)))
    assert torch.allclose(LinearWorld.random(n=3, sigma2=2.0).D1, 2 * torch.eye(3, dtype=F64))
    # R = C (Eq. 28)
    ctrl = RotationController(0.9, 0.7)
    assert torch.allclose(world.closed_loop(ctrl.C), ctrl.C)


def test_chain_world_is_the_ring_rule():
    n, B, k, q, sigma = 5, 3, 0.4, -0.25, 0.1
    world = ChainWorld(n, batch=B, generator=_gen(7), inertia=k, coupling=q, noise=sigma)
    x = torch.randn(B, n, dtype=F64, generator=_gen(8))
    a = torch.randn(B, n, dtype=F64, generator=_gen(9))
    out = world.step(a, x)
    z = torch.randn(B, n, dtype=F64, generator=_gen(7))
    expect = torch.empty(B, n, dtype=F64)
    for i in range(n):
        expect[:, i] = k * x[:, i] + (1 - k) * a[:, i] + q * x[:, (i + 1) % n] + sigma * z[:, i]
    assert torch.allclose(out, expect, atol=1e-14)
    assert torch.equal(world.V, (1 - k) * torch.eye(n, dtype=F64))
    # defaults: stable alone (k + |q| = 0.8), unstable at s = 0 under tanh with gain 1.2 (0.8 + 0.5 · 1.2)
    chain = ChainWorld(4)
    assert pitorch.spectral_radius(chain.T).item() == pytest.approx(0.8)
    ctrl = TanhController(1.2 * torch.eye(4, dtype=F64))
    assert pitorch.spectral_radius(chain.closed_loop(ctrl.C)).item() == pytest.approx(1.4)
    chain = ChainWorld(4, batch=8, generator=_gen(0))
    s = chain.reset()
    with torch.no_grad():
        for _ in range(200):
            s = chain.step(ctrl(s))
    # bounded: |x| ≤ k |x| + (1 − k) + |q| |x| (+ noise), so |x| ≤ (1 − k) / (1 − k − |q|) = 2.5 (+ noise);
    # and the loop left the origin for the saturated uniform mode (eigenvalue k + q of T)
    assert bool(torch.isfinite(s).all()) and s.abs().max() < 3.0
    assert s.abs().min() > 1.5


# -- controllers ---------------------------------------------------------------------------------------


def test_rotation_controller_is_c_U_phi_and_differentiable():
    ctrl = RotationController(0.7, 0.4)
    c, phi = 0.7, 0.4
    U = torch.tensor([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]], dtype=F64)
    assert torch.allclose(ctrl.C, c * U, atol=1e-15)           # Eq. 27, 28
    assert ctrl.c.dtype == F64 and ctrl.c.shape == () and ctrl.n_sensors == ctrl.n_motors == 2
    s = torch.randn(5, 2, dtype=F64, generator=_gen(0))
    assert torch.allclose(ctrl(s), s @ (c * U).T)
    ctrl(s).pow(2).sum().backward()
    # d/dc and d/dφ of Σ |c U(φ) s|² = c² Σ |s|²: 2 c Σ|s|² and 0
    assert ctrl.c.grad.item() == pytest.approx(2 * c * s.pow(2).sum().item())
    assert ctrl.phi.grad is not None and abs(ctrl.phi.grad.item()) < 1e-12
    # a gradient in φ that is not zero: the loss (C s)_0
    ctrl.zero_grad()
    ctrl(s)[:, 0].sum().backward()
    dU = torch.tensor([[-math.sin(phi), -math.cos(phi)], [math.cos(phi), -math.sin(phi)]], dtype=F64)
    assert ctrl.phi.grad.item() == pytest.approx((s @ (c * dU).T)[:, 0].sum().item())

    frozen = RotationController(0.7, 0.4, learn_phi=False)
    assert frozen.c.requires_grad and not frozen.phi.requires_grad
    frozen(s).sum().backward()
    assert frozen.c.grad is not None and frozen.phi.grad is None
    frozen = RotationController(0.7, 0.4, learn_c=False)
    frozen(s).sum().backward()
    assert frozen.c.grad is None and frozen.phi.grad is not None
    assert [n for n, p in frozen.named_parameters() if p.requires_grad] == ["phi"]


def test_linear_controller():
    C = torch.tensor([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], dtype=F64)
    ctrl = LinearController(C)
    assert (ctrl.n_sensors, ctrl.n_motors) == (3, 2) and ctrl.D2 is None
    assert isinstance(ctrl.C, torch.nn.Parameter) and ctrl.C.requires_grad
    s = torch.randn(4, 3, dtype=F64, generator=_gen(0))
    assert torch.allclose(ctrl(s), s @ C.T)
    assert not LinearController(C, learnable=False).C.requires_grad
    assert LinearController([[1.0, 0.0]]).C.dtype == F64


def test_actuator_noise_has_covariance_D2():
    D2 = torch.tensor([[0.5, 0.2], [0.2, 0.3]], dtype=F64)
    ctrl = LinearController(torch.zeros(2, 2, dtype=F64), D2=D2, generator=_gen(3))
    theta = ctrl(torch.zeros(100_000, 2, dtype=F64))
    emp = theta.mT @ theta / theta.shape[0]
    se = ((torch.diagonal(D2)[:, None] * torch.diagonal(D2)[None, :] + D2**2) / theta.shape[0]).sqrt()
    assert ((emp - D2) / se).abs().max() < 4.5


def test_tanh_controller():
    C = torch.tensor([[1.0, -0.5], [0.3, 2.0], [0.0, 1.0]], dtype=F64)
    h = torch.tensor([0.1, -0.2, 0.3], dtype=F64)
    ctrl = TanhController(C, h)
    assert (ctrl.n_sensors, ctrl.n_motors) == (2, 3)
    s = torch.randn(6, 2, dtype=F64, generator=_gen(0), requires_grad=True)
    z = s @ C.T + h
    assert torch.allclose(ctrl.pre_activation(s), z)
    assert torch.allclose(ctrl(s), torch.tanh(z))
    # g′(z) against autograd of tanh
    grad = torch.autograd.grad(torch.tanh(ctrl.pre_activation(s)).sum(), s)[0]
    assert torch.allclose(ctrl.derivative(s), 1 - torch.tanh(z) ** 2)
    assert torch.allclose(grad, ctrl.derivative(s) @ C)
    assert torch.equal(TanhController(C).h.detach(), torch.zeros(3, dtype=F64))
    ctrl(s).sum().backward()
    assert ctrl.C.grad is not None and ctrl.h.grad is not None


# -- reproducibility -----------------------------------------------------------------------------------


def _trajectory(seed: int, steps: int = 30) -> torch.Tensor:
    g = _gen(seed)
    world = LinearWorld.oscillator(0.6, 0.5, m=0.3, batch=4, generator=g)
    ctrl = RotationController(0.5, 1.0, D2=0.1 * torch.eye(2, dtype=F64), generator=g)
    out = [world.reset()]
    with torch.no_grad():
        for _ in range(steps):
            out.append(world.step(ctrl(out[-1])))
    return torch.stack(out)


def test_same_seed_same_trajectory():
    assert torch.equal(_trajectory(5), _trajectory(5))
    assert not torch.equal(_trajectory(5), _trajectory(6))
    # separate generators for world and controller reproduce too
    runs = []
    for _ in range(2):
        world = ChainWorld(3, batch=2, generator=_gen(1))
        ctrl = TanhController(torch.eye(3, dtype=F64), D2=0.01 * torch.eye(3, dtype=F64), generator=_gen(2))
        s, traj = world.reset(), []
        with torch.no_grad():
            for _ in range(10):
                s = world.step(ctrl(s))
                traj.append(s)
        runs.append(torch.stack(traj))
    assert torch.equal(runs[0], runs[1])


def test_world_state_and_state_dict():
    world = LinearWorld.oscillator(0.6, 0.5, batch=3, generator=_gen(0))
    assert torch.equal(world.state, torch.zeros(3, 2, dtype=F64))   # zero until reset
    s0 = world.reset()
    assert s0.shape == (3, 2) and torch.equal(world.state, s0)
    s1 = world.step(torch.ones(3, 2, dtype=F64))
    assert torch.equal(world.state, s1)
    other = LinearWorld.oscillator(0.1, 0.2, batch=3)
    other.load_state_dict(world.state_dict())
    assert torch.equal(other.T, world.T) and torch.equal(other.state, world.state)
    x = torch.ones(3, 2, dtype=F64)
    assert torch.equal(world.reset(x), x)
    # the step is differentiable in a; the stored state is detached
    a = torch.zeros(3, 2, dtype=F64, requires_grad=True)
    out = world.step(a)
    assert out.requires_grad and not world.state.requires_grad
    out.sum().backward()
    assert torch.allclose(a.grad, world.V.sum(0).expand(3, 2))


# -- the forward model ---------------------------------------------------------------------------------


def _learning_errors(estimator: str, batch: int, steps: int, seed: int = 0, **kw) -> list[float]:
    """Max-abs errors of (T̂, V̂) after each step on the oscillator world driven by a ~ N(0, 1)."""
    world = LinearWorld.oscillator(0.6, 0.7, m=0.5, sigma2=0.1, V=V_SKEW, batch=batch, generator=_gen(seed))
    model = LinearForwardModel(2, 2, estimator=estimator, **kw)
    ga = _gen(seed + 1000)
    s, errors = world.reset(), []
    for _ in range(steps):
        a = torch.randn(batch, 2, dtype=F64, generator=ga)
        s_next = world.step(a)
        model.learn(s, a, s_next)
        s = s_next
        errors.append(max((model.T - world.T).abs().max().item(), (model.V - world.V).abs().max().item()))
    return errors


def _first_within(errors: list[float], tol: float = 0.05) -> int | None:
    return next((t + 1 for t, e in enumerate(errors) if e < tol), None)


def test_rls_recovers_T_and_V():
    """RLS recovers T, V to 0.05 within 500 steps at batch 1 and stays there.

    Measured (10 seeds, oscillator world w = 0.6, ω = 0.7, V skewed, D1 = 0.1 diag(0.5, 1.5), a ~ N(0, 1)):
    below 0.05 for good from step 175 (median; worst 479) at batch 1, from step 4 (worst 8) at batch 64.
    """
    errors = _learning_errors("rls", batch=1, steps=600)
    assert max(errors[499:]) < 0.05
    errors = _learning_errors("rls", batch=64, steps=20)
    assert max(errors[9:]) < 0.05


def test_rls_needs_fewer_steps_than_sgd():
    """At batch 64 RLS reaches 0.05 within 10 steps, SGD (lr = 0.05) only after 30 (measured: 34-39).

    At batch 1 SGD with lr = 0.05 does not stay below 0.05 at all (its steady-state fluctuation is about
    √(lr σ²), 0.1-0.2 max-abs), while RLS does from step 500 on.
    """
    rls = _first_within(_learning_errors("rls", batch=64, steps=80))
    sgd = _first_within(_learning_errors("sgd", batch=64, steps=80, lr=0.05))
    assert rls is not None and sgd is not None
    assert rls <= 10 < 30 < sgd
    rls1 = _learning_errors("rls", batch=1, steps=600)
    sgd1 = _learning_errors("sgd", batch=1, steps=600, lr=0.05)
    assert max(rls1[499:]) < 0.05 < max(sgd1[499:])


@pytest.mark.parametrize("estimator", ["rls", "sgd"])
def test_forward_model_noise_estimate(estimator):
    world = LinearWorld.oscillator(0.6, 0.7, m=0.5, sigma2=0.1, V=V_SKEW, batch=64, generator=_gen(0))
    model = LinearForwardModel(2, 2, estimator=estimator)
    assert torch.equal(model.D, 0.01 * torch.eye(2, dtype=F64))
    ga = _gen(1)
    s = world.reset()
    for _ in range(400):
        a = torch.randn(64, 2, dtype=F64, generator=ga)
        s_next = world.step(a)
        predicted = model.predict(s, a)
        xi = model.learn(s, a, s_next)
        assert torch.equal(xi, s_next - predicted)   # the error before the update
        s = s_next
    assert torch.equal(model.D, model.D.mT)
    assert ((model.D - world.D1).abs() / world.D1.diagonal().max()).max() < 0.1
    assert model.n_updates.item() == 400


def test_forward_model_noise_stays_positive_definite_at_batch_1():
    model = LinearForwardModel(3, 1, noise_rate=0.5)
    g = _gen(0)
    for _ in range(50):
        s, a = torch.randn(1, 3, dtype=F64, generator=g), torch.randn(1, 1, dtype=F64, generator=g)
        model.learn(s, a, s)  # each ⟨ξ ξᵀ⟩ is rank 1
        assert torch.equal(model.D, model.D.mT)
        assert torch.linalg.eigvalsh(model.D).min() > 0


@pytest.mark.parametrize("estimator", ["rls", "sgd"])
def test_forward_model_learn_world_false_keeps_S(estimator):
    S0 = 0.05 * torch.eye(2, dtype=F64)
    world = LinearWorld.oscillator(0.6, 0.7, m=0.5, sigma2=0.1, V=V_SKEW, batch=64, generator=_gen(0))
    model = LinearForwardModel(2, 2, estimator=estimator, learn_world=False, S0=S0)
    ga = _gen(1)
    s = world.reset()
    for _ in range(100):
        a = torch.randn(64, 2, dtype=F64, generator=ga)
        s_next = world.step(a)
        model.learn(s, a, s_next)
        s = s_next
    assert torch.equal(model.T, S0)
    assert (model.V - world.V).abs().max() < 0.05   # a is independent of s, so A stays unbiased


@pytest.mark.parametrize("estimator", ["rls", "sgd"])
def test_forward_model_state_dict_round_trip(estimator):
    def batch(g):
        s, a = torch.randn(8, 2, dtype=F64, generator=g), torch.randn(8, 3, dtype=F64, generator=g)
        return s, a, s @ torch.full((2, 2), 0.2, dtype=F64) + a[:, :2] + 0.1

    model = LinearForwardModel(2, 3, estimator=estimator)
    g = _gen(0)
    for _ in range(5):
        model.learn(*batch(g))
    copy = LinearForwardModel(2, 3, estimator=estimator)
    copy.load_state_dict(model.state_dict())
    data = batch(g)
    assert torch.equal(model.learn(*data), copy.learn(*data))
    for name in ["A", "S", "b", "D"]:
        assert torch.equal(getattr(model, name), getattr(copy, name))
    assert model.V.shape == (2, 3) and model.T.shape == (2, 2) and model.b.shape == (2,)


def test_forward_model_predict_and_closed_loop():
    A0 = torch.tensor([[1.0], [2.0]], dtype=F64)
    S0 = torch.tensor([[0.1, 0.2], [0.3, 0.4]], dtype=F64)
    model = LinearForwardModel(2, 1, A0=A0, S0=S0, b0=[0.5, -0.5])
    s, a = torch.ones(3, 2, dtype=F64), torch.full((3, 1), 2.0, dtype=F64)
    assert torch.allclose(model.predict(s, a), a @ A0.T + s @ S0.T + torch.tensor([0.5, -0.5], dtype=F64))
    C = torch.tensor([[0.3, -0.1]], dtype=F64)
    assert torch.allclose(model.closed_loop(C), S0 + A0 @ C)


# -- float32 -------------------------------------------------------------------------------------------


def test_float32():
    F32 = torch.float32
    g = _gen(0)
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
    world = LinearWorld.oscillator(0.5, 0.3, m=0.6, batch=4, generator=_gen(1)).to(F32)
    ctrl = TanhController(_eye(), D2=0.1 * _eye(), generator=_gen(2)).to(F32)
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
                     "estimator must be 'rls' or 'sgd', got 'kalman'"),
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
    from models import LinearForwardModel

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
    from models import LinearForwardModel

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
