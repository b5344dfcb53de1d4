"""The paper's closed-form rules (pitorch.rules) against autograd through the exact PI, and the paper's claims."""

import math

import pytest
import torch
from conftest import V_NON_NORMAL, normal_matrix

import pitorch
from pitorch import oscillator as osc
from pitorch import rules

F64 = torch.float64


def _commutator(R):
    return torch.linalg.matrix_norm(R @ R.mT - R.mT @ R).item()


@pytest.mark.parametrize("n", [1, 2, 3, 4])
@pytest.mark.parametrize("damping,sigma2", [(0.0, 1.0), (0.1, 1.0), (0.05, 2.5)])
def test_exact_gradients_equal_closed_forms(n, damping, sigma2):
    """Normal R, D = σ² 1: autograd ∂K/∂R = Eq. 42/64 and ∂K/∂C = Eq. 36/38 (with T ≠ 0, Eq. 61)."""
    R0 = normal_matrix(n, seed=n)
    assert _commutator(R0) < 1e-12
    V = V_NON_NORMAL[:n, :n] if n == 3 else torch.eye(n, dtype=F64) + 0.3 * torch.triu(torch.ones(n, n, dtype=F64), 1)
    C = torch.randn(n, n, dtype=F64, generator=torch.Generator().manual_seed(9)).requires_grad_()
    T = R0 - V @ C.detach()                        # so that R = T + V C = R0
    D = sigma2 * torch.eye(n, dtype=F64)
    K = pitorch.pi_objective(T + V @ C, D, damping=damping)
    (dC,) = torch.autograd.grad(K, C)
    gamma = rules.gamma_from_damping(damping, sigma2) if damping else None
    torch.testing.assert_close(dC, rules.naive_rule(R0, V, gamma), rtol=1e-10, atol=1e-12)
    R = R0.clone().requires_grad_()
    (dR,) = torch.autograd.grad(pitorch.pi_objective(R, D, damping=damping), R)
    torch.testing.assert_close(dR, rules.r_space_gradient(R0, gamma), rtol=1e-10, atol=1e-12)
    # the consistent rule maps back: V ΔC = ΔR (Eq. 43, 44)
    torch.testing.assert_close(V @ rules.consistent_rule(R0, V, gamma), dR, rtol=1e-10, atol=1e-12)


def test_closed_forms_are_not_the_exact_gradient_for_non_normal_R():
    R = torch.tensor([[0.5, 0.6], [0.0, 0.4]], dtype=F64, requires_grad=True)
    (dR,) = torch.autograd.grad(pitorch.predictive_information(R, torch.eye(2, dtype=F64)), R)
    assert (dR - rules.r_space_gradient(R.detach())).abs().max() > 1e-2


@pytest.mark.parametrize("n", [1, 2, 3])
def test_stationary_point_pi(n):
    """Eq. 39, 40: the damped rule is stationary at R Rᵀ = γ 1; the PI there is (n/2) ln(ε/λ), which is the
    paper's ½ ln(ε/λ) only for n = 1 (with 1 − γ = λ/ε)."""
    gamma = 0.8
    O = normal_matrix(n, seed=3 + n)
    O = O @ torch.linalg.inv(torch.linalg.cholesky(O.mT @ O)).mT  # O L^-T with OᵀO = L Lᵀ is orthogonal
    R = math.sqrt(gamma) * O
    torch.testing.assert_close(R @ R.mT, gamma * torch.eye(n, dtype=F64))
    assert rules.r_space_gradient(R, gamma).abs().max() < 1e-12
    pi = pitorch.isotropic_pi(R).item()
    eps_over_lambda = 1 / (1 - gamma)
    assert pi == pytest.approx(n / 2 * math.log(eps_over_lambda), rel=1e-12)
    if n > 1:
        assert pi != pytest.approx(0.5 * math.log(eps_over_lambda), rel=1e-3)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_damped_pullback_converges_to_stationary_point(n):
    """Running the damped consistent rule (exact gradient, PullbackGradient) reaches R Rᵀ = γ 1, and the PI
    there is (n/2) ln(1/(1 − γ)), γ = 1 − 2·damping·σ²."""
    damping, sigma2 = 0.1, 1.0
    gamma = rules.gamma_from_damping(damping, sigma2)
    V = V_NON_NORMAL[:n, :n]
    C = torch.nn.Parameter(torch.linalg.solve(V, 0.3 * normal_matrix(n, seed=11)))
    opt = pitorch.optim.PullbackGradient([C], lr=0.02, response=V)
    D = sigma2 * torch.eye(n, dtype=F64)
    for _ in range(600):
        opt.zero_grad()
        (-pitorch.pi_objective(V @ C, D, damping=damping)).backward()
        opt.step()
    R = (V @ C).detach()
    torch.testing.assert_close(R @ R.mT, gamma * torch.eye(n, dtype=F64), rtol=0, atol=1e-6)
    assert pitorch.predictive_information(R, D).item() == pytest.approx(n / 2 * math.log(1 / (1 - gamma)), rel=1e-5)


def test_covariance_and_stochastic_rules():
    """Eq. 51 = σ² × Eq. 36 when [VVᵀ, R] = 0; Eq. 52 averaged over samples with exact second moment = Eq. 51."""
    R = normal_matrix(2, seed=1)
    V = 1.5 * osc.rotation(torch.tensor(0.4, dtype=F64))   # VVᵀ = 2.25·1 commutes with R
    sigma2 = 0.7
    Sigma = pitorch.lyapunov(R, sigma2 * torch.eye(2, dtype=F64))
    torch.testing.assert_close(rules.covariance_rule(Sigma, R, V), sigma2 * rules.naive_rule(R, V), rtol=1e-10,
                               atol=1e-12)
    torch.testing.assert_close(rules.covariance_rule(Sigma, R, V, backprojection=True),
                               sigma2 * rules.consistent_rule(R, V), rtol=1e-10, atol=1e-12)
    n = 2
    L = torch.linalg.cholesky(Sigma)
    s = math.sqrt(n) * L.mT            # rows: mean of s sᵀ over the rows is exactly Σ
    for bp in (True, False):
        torch.testing.assert_close(rules.stochastic_rule(s, R, V, backprojection=bp),
                                   rules.covariance_rule(Sigma, R, V, backprojection=bp), rtol=1e-12, atol=1e-14)


def test_backproject_least_squares():
    V = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]], dtype=F64)
    X = torch.randn(3, 4, dtype=F64, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(rules.backproject(V, X), torch.linalg.pinv(V) @ X)


def _derivation_before_eq49(R, D):
    """Σ^-½ (1 − WWᵀ)⁻¹ W Σ^½: the approximate ∂I/∂R the paper derives before defining R̂."""
    Sigma = pitorch.lyapunov(R, D)
    lam, Q = torch.linalg.eigh(Sigma)
    half, inv_half = (Q * lam.sqrt()) @ Q.T, (Q / lam.sqrt()) @ Q.T
    W = inv_half @ R @ half
    return inv_half @ torch.linalg.solve(torch.eye(R.shape[-1], dtype=F64) - W @ W.T, W) @ half


ANISO = [(0.9, 0.8, 0.05), (0.9, 0.8, 0.3), (0.9, 0.5, 1.0), (0.5, 0.5, 0.3), (0.7, 0.3, 2.0)]


@pytest.mark.parametrize("c,m,phi", ANISO)
def test_eq49_slip(c, m, phi):
    """The step from the derivation to Eq. 49 is wrong: the derivation gives (1 − R̂Rᵀ)⁻¹R̂ = D⁻¹RΣ, not the
    printed (1 − R̂R̂ᵀ)⁻¹R̂. Both agree with Eq. 43 for isotropic noise."""
    R = c * osc.rotation(torch.tensor(phi, dtype=F64))
    D = osc.anisotropic_noise(m)
    V = torch.eye(2, dtype=F64)
    torch.testing.assert_close(rules.anisotropic_rule_corrected(R, D, V), _derivation_before_eq49(R, D))
    assert (rules.anisotropic_rule(R, D, V) - _derivation_before_eq49(R, D)).abs().max() > 1e-3
    iso = 0.6 * torch.eye(2, dtype=F64)
    for f in (rules.anisotropic_rule, rules.anisotropic_rule_corrected):
        torch.testing.assert_close(f(R, iso, V), rules.consistent_rule(R, V), rtol=1e-10, atol=1e-12)


def eq49_vs_exact(c, m, phi):
    """Cosines of Eq. 49 (printed and corrected) with the exact gradient, and their φ-components (d/dφ of PI)."""
    R = (c * osc.rotation(torch.tensor(phi, dtype=F64))).requires_grad_()
    D = osc.anisotropic_noise(m)
    (g,) = torch.autograd.grad(pitorch.predictive_information(R, D), R)
    R = R.detach()
    dR_dphi = c * torch.tensor([[-math.sin(phi), -math.cos(phi)], [math.cos(phi), -math.sin(phi)]], dtype=F64)
    out = {"dI/dphi": (g * dR_dphi).sum().item()}
    for name, f in [("printed", rules.anisotropic_rule), ("corrected", rules.anisotropic_rule_corrected)]:
        a = f(R, D, torch.eye(2, dtype=F64))
        out[name] = ((a * g).sum() / a.norm() / g.norm()).item(), (a * dR_dphi).sum().item()
    return out


def test_eq49_against_exact_gradient_in_the_anisotropic_oscillator():
    """Measured (docs/numerics.md's table): at c = 0.9, m = 0.8 the printed Eq. 49 points against the exact gradient
    (negative cosine) and gets the sign of dI/dφ wrong, so it would sweep φ backwards; the corrected form
    keeps the sign and a cosine > 0.8."""
    for c, m, phi in [(0.9, 0.8, 0.05), (0.9, 0.8, 0.3)]:
        r = eq49_vs_exact(c, m, phi)
        assert r["printed"][0] < 0 and r["printed"][1] * r["dI/dphi"] < 0
        assert r["corrected"][0] > 0.8 and r["corrected"][1] * r["dI/dphi"] > 0
    r = eq49_vs_exact(0.5, 0.5, 0.3)       # weak anisotropy, short memory: both are fair approximations
    assert r["printed"][0] > 0.95 and r["corrected"][0] > 0.99
