"""pitorch.optim.TiPI in the linear limit: the rule as gradient ascent on the time-local PI (Eq. 12) of the
linearized loop, against autograd and the closed forms."""

import pytest
import torch
from tipi_problem import F64

import pitorch
from pitorch.optim.tipi import TiPI, tipi_update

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
