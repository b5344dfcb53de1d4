"""The controllers (Eq. 5, 8, 27): linear, rotation, tanh and DEP, their noise (Eq. 9) and reproducibility."""

import math

import pytest
import torch
from model_references import F64, gen

from pitorch.models import (
    ChainWorld,
    LinearController,
    LinearWorld,
    RotationController,
    TanhController,
)

# -- controllers ---------------------------------------------------------------------------------------


def test_rotation_controller_is_c_U_phi_and_differentiable():
    ctrl = RotationController(0.7, 0.4)
    c, phi = 0.7, 0.4
    U = torch.tensor([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]], dtype=F64)
    assert torch.allclose(ctrl.C, c * U, atol=1e-15)           # Eq. 27, 28
    assert ctrl.c.dtype == F64 and ctrl.c.shape == () and ctrl.n_sensors == ctrl.n_motors == 2
    s = torch.randn(5, 2, dtype=F64, generator=gen(0))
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
    s = torch.randn(4, 3, dtype=F64, generator=gen(0))
    assert torch.allclose(ctrl(s), s @ C.T)
    assert not LinearController(C, learnable=False).C.requires_grad
    assert LinearController([[1.0, 0.0]]).C.dtype == F64


def test_actuator_noise_has_covariance_D2():
    D2 = torch.tensor([[0.5, 0.2], [0.2, 0.3]], dtype=F64)
    ctrl = LinearController(torch.zeros(2, 2, dtype=F64), D2=D2, generator=gen(3))
    theta = ctrl(torch.zeros(100_000, 2, dtype=F64))
    emp = theta.mT @ theta / theta.shape[0]
    se = ((torch.diagonal(D2)[:, None] * torch.diagonal(D2)[None, :] + D2**2) / theta.shape[0]).sqrt()
    assert ((emp - D2) / se).abs().max() < 4.5


def test_tanh_controller():
    C = torch.tensor([[1.0, -0.5], [0.3, 2.0], [0.0, 1.0]], dtype=F64)
    h = torch.tensor([0.1, -0.2, 0.3], dtype=F64)
    ctrl = TanhController(C, h)
    assert (ctrl.n_sensors, ctrl.n_motors) == (2, 3)
    s = torch.randn(6, 2, dtype=F64, generator=gen(0), requires_grad=True)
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
    g = gen(seed)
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
        world = ChainWorld(3, batch=2, generator=gen(1))
        ctrl = TanhController(torch.eye(3, dtype=F64), D2=0.01 * torch.eye(3, dtype=F64), generator=gen(2))
        s, traj = world.reset(), []
        with torch.no_grad():
            for _ in range(10):
                s = world.step(ctrl(s))
                traj.append(s)
        runs.append(torch.stack(traj))
    assert torch.equal(runs[0], runs[1])


def test_world_state_and_state_dict():
    world = LinearWorld.oscillator(0.6, 0.5, batch=3, generator=gen(0))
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
