"""The closed loop's stationary covariance is the Lyapunov solution (Eq. 9, 10, 14): LinearWorld and its
presets, against the series and SciPy."""

import math

import pytest
import torch
from model_references import F64, V_SKEW, gen

import pitorch
from pitorch.models import (
    ChainWorld,
    LinearController,
    LinearWorld,
    RotationController,
    TanhController,
)
from pitorch.oscillator import anisotropic_noise, rotation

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
    g = gen(1)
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
    world = ChainWorld(n, batch=B, generator=gen(7), inertia=k, coupling=q, noise=sigma)
    x = torch.randn(B, n, dtype=F64, generator=gen(8))
    a = torch.randn(B, n, dtype=F64, generator=gen(9))
    out = world.step(a, x)
    z = torch.randn(B, n, dtype=F64, generator=gen(7))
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
    chain = ChainWorld(4, batch=8, generator=gen(0))
    s = chain.reset()
    with torch.no_grad():
        for _ in range(200):
            s = chain.step(ctrl(s))
    # bounded: |x| ≤ k |x| + (1 − k) + |q| |x| (+ noise), so |x| ≤ (1 − k) / (1 − k − |q|) = 2.5 (+ noise);
    # and the loop left the origin for the saturated uniform mode (eigenvalue k + q of T)
    assert bool(torch.isfinite(s).all()) and s.abs().max() < 3.0
    assert s.abs().min() > 1.5
