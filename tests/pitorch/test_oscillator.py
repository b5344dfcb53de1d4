"""The paper's stochastic oscillator: Eq. 27, 29, 32-34 and the Fig. 2 landscape, against the Lyapunov solve."""

import math

import pytest
import torch

import pitorch
from pitorch import oscillator as osc

F64 = torch.float64


def test_rotation_is_eq27():
    U = osc.rotation(torch.tensor(0.3, dtype=F64))
    expect = torch.tensor([[math.cos(0.3), -math.sin(0.3)], [math.sin(0.3), math.cos(0.3)]], dtype=F64)
    torch.testing.assert_close(U, expect)
    torch.testing.assert_close(U @ U.mT, torch.eye(2, dtype=F64))
    assert osc.rotation(torch.zeros(5, 3, dtype=F64)).shape == (5, 3, 2, 2)


def test_scaled_rotation_is_c_times_eq27_with_its_gradients():
    """c U(φ) of scaled_rotation (one stack of the four entries) against c times the explicit matrix of
    math.cos and math.sin, per member; its gradients in c and φ against the closed forms ∂(cU)/∂c = U and
    ∂(cU)/∂φ = c U(φ + π/2), contracted with a fixed G."""
    phis, cs = [0.3, -1.2, 2.5], [0.9, 0.4, -0.7]
    phi = torch.tensor(phis, dtype=F64, requires_grad=True)
    c = torch.tensor(cs, dtype=F64, requires_grad=True)
    R = osc.scaled_rotation(phi, c)
    assert torch.equal(osc.scaled_rotation(phi, c, check=False), R)
    expect = torch.tensor([[[ck * math.cos(p), -ck * math.sin(p)], [ck * math.sin(p), ck * math.cos(p)]]
                           for p, ck in zip(phis, cs, strict=True)], dtype=F64)
    torch.testing.assert_close(R, expect, rtol=0, atol=1e-15)
    assert torch.equal(osc.scaled_rotation(phi.detach()), osc.rotation(phi.detach()))
    G = torch.tensor([[0.3, -1.1], [0.7, 0.2]], dtype=F64)
    (R * G).sum().backward()
    for k, (p, ck) in enumerate(zip(phis, cs, strict=True)):
        U = torch.tensor([[math.cos(p), -math.sin(p)], [math.sin(p), math.cos(p)]], dtype=F64)
        dU = torch.tensor([[-math.sin(p), -math.cos(p)], [math.cos(p), -math.sin(p)]], dtype=F64)
        torch.testing.assert_close(c.grad[k], (U * G).sum(), rtol=0, atol=1e-15)
        torch.testing.assert_close(phi.grad[k], ck * (dU * G).sum(), rtol=0, atol=1e-15)


@pytest.mark.parametrize("phi,c,match", [
    (torch.tensor([0.1, float("nan")], dtype=F64), None, "phi must be finite"),
    (torch.tensor([1, 2]), None, "phi must be a floating tensor"),
    (torch.tensor([0.1, 0.2], dtype=F64), torch.tensor([0.5, float("inf")], dtype=F64), "c must be finite"),
    (torch.tensor([0.1, 0.2], dtype=F64), torch.tensor([0.5], dtype=F64),
     r"c must have phi's shape \(2,\), got \(1,\)"),
])
def test_scaled_rotation_checks_its_inputs(phi, c, match):
    with pytest.raises(ValueError, match=match):
        osc.scaled_rotation(phi, c)


EQ29 = [  # (c, m, phi)
    (0.9, 0.8, math.pi / 2),
    (0.9, 0.8, 0.0),
    (0.9, 0.8, 1.0),
    (0.5, 0.3, 0.7),
    (0.95, -0.5, 2.0),
    (0.2, 0.99, 3.0),
    (0.99, 0.1, 0.05),
    (0.6, 0.0, 1.2),
]


@pytest.mark.parametrize("c,m,phi", EQ29)
def test_eq29_random_world(c, m, phi):
    R = c * osc.rotation(torch.tensor(phi, dtype=F64))
    D = osc.anisotropic_noise(m)
    exact = pitorch.predictive_information(R, D).item()
    assert osc.random_world_pi(c, m, phi).item() == pytest.approx(exact, rel=1e-10)
    Sigma = pitorch.lyapunov(R, D)
    assert osc.random_world_sigma_det(c, m, phi).item() == pytest.approx(torch.det(Sigma).item(), rel=1e-10)
    # the printed Maple matrix (before Eq. 29) is right as printed
    torch.testing.assert_close(osc.random_world_covariance(c, m, phi), Sigma, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("sigma2", [0.1, 1.0, 4.0])
def test_eq29_scale_free(sigma2):
    """The paper puts σ² = 1 'without loss of generality': the PI is indeed independent of σ²."""
    R = 0.8 * osc.rotation(torch.tensor(0.4, dtype=F64))
    pi = pitorch.predictive_information(R, osc.anisotropic_noise(0.6, sigma2)).item()
    assert pi == pytest.approx(osc.random_world_pi(0.8, 0.6, 0.4).item(), rel=1e-10)


def test_eq29_maximum_at_period_4():
    """|Σ| and the PI are maximal at φ = π/2 for every c and m (period 4), minimal at 0 and π."""
    phi = torch.linspace(0, math.pi, 1801, dtype=F64)
    for c, m in [(0.9, 0.8), (0.5, 0.1), (0.99, 0.5)]:
        pi = osc.random_world_pi(c, m, phi)
        assert phi[pi.argmax()].item() == pytest.approx(math.pi / 2, abs=1e-3)
        assert pi.argmin().item() in (0, len(phi) - 1)


EQ34 = [  # (c, w, phi, omega)
    (0.4, 0.5, 1.0, 1.2),
    (0.3, 0.3, 0.0, 2.0),
    (0.45, 0.45, 1.5, 1.5),
    (0.1, 0.8, 3.0, 0.5),
    (0.7, 0.2, -1.0, 1.0),
]


@pytest.mark.parametrize("c,w,phi,omega", EQ34)
def test_eq34_resonance(c, w, phi, omega):
    R = c * osc.rotation(torch.tensor(phi, dtype=F64)) + w * osc.rotation(torch.tensor(omega, dtype=F64))
    exact = pitorch.predictive_information(R, 0.3 * torch.eye(2, dtype=F64)).item()
    assert osc.resonance_pi(c, w, phi, omega).item() == pytest.approx(exact, rel=1e-10)
    # R R^T = μ 1 (Eq. 33)
    mu = c**2 + w**2 + 2 * c * w * math.cos(phi - omega)
    torch.testing.assert_close(R @ R.mT, mu * torch.eye(2, dtype=F64))


def test_eq34_maximum_at_resonance():
    phi = torch.linspace(-math.pi, math.pi, 3601, dtype=F64)
    pi = osc.resonance_pi(0.4, 0.5, phi, 1.1)
    assert phi[pi.argmax()].item() == pytest.approx(1.1, abs=2e-3)


def _local_maxima(x):
    return [i for i in range(1, len(x) - 1) if x[i] > x[i - 1] and x[i] >= x[i + 1]]


@pytest.mark.parametrize("tau,n_global,n_local", [(1, 1, 0), (2, 2, 0), (3, 2, 1), (4, 2, 2)])
def test_fig2_landscape(tau, n_global, n_local):
    """Fig. 2, c = 0.9, m = 0.8, φ ∈ [0, π]: one maximum at π/2 for τ = 1; two maxima for τ = 2; two global
    and one local for τ = 3; two global and two local for τ = 4."""
    phi = torch.linspace(0, math.pi, 3601, dtype=F64)
    pi = pitorch.predictive_information(0.9 * osc.rotation(phi), osc.anisotropic_noise(0.8), tau=tau)
    peaks = _local_maxima(pi.tolist())
    top = pi[peaks].max().item()
    n_top = sum(1 for i in peaks if pi[i].item() > top - 1e-9)
    assert n_top == n_global
    assert len(peaks) - n_top == n_local
    if tau == 1:
        assert phi[peaks[0]].item() == pytest.approx(math.pi / 2, abs=1e-3)
    else:
        # the global maxima move to lower frequency as τ grows, symmetric about π/2
        lo = min(phi[i].item() for i in peaks if pi[i].item() > top - 1e-9)
        assert lo < 0.3


def test_errors():
    with pytest.raises(ValueError, match="m must satisfy"):
        osc.anisotropic_noise(1.0)
    with pytest.raises(ValueError, match="sigma2"):
        osc.anisotropic_noise(0.1, -1.0)
    with pytest.raises(pitorch.UnstableDynamicsError, match="spectral radius"):
        osc.random_world_pi(1.0, 0.1, 0.3)
    with pytest.raises(pitorch.UnstableDynamicsError, match="spectral radius"):
        osc.resonance_pi(0.6, 0.5, 0.0, 0.0)
    with pytest.raises(ValueError, match="phi must be finite"):
        osc.rotation(float("nan"))
    with pytest.raises(ValueError, match="floating"):
        osc.rotation(torch.tensor(1))


def test_landscape_maxima_fig2():
    """Fig. 2 (c = 0.9, m = 0.8): 1, 2, 2 + 1, 2 + 2 maxima for tau = 1..4; tau = 1 peaks at pi/2 with the
    value of Eq. 29 there (2.168018, docs/numerics.md's table)."""
    from pitorch.oscillator import landscape_maxima

    phis, curves, maxima = landscape_maxima(0.9, 0.8, [1, 2, 3, 4], 3601)
    counts = {tau: (sum(k == "global" for *_, k in m), sum(k == "local" for *_, k in m)) for tau, m in maxima.items()}
    assert counts == {1: (1, 0), 2: (2, 0), 3: (2, 1), 4: (2, 2)}
    ((phi, pi, _),) = maxima[1]
    assert phi == pytest.approx(math.pi / 2, abs=1e-3) and pi == pytest.approx(2.168018, abs=1e-6)
    assert curves[1].shape == phis.shape == (3601,)
