r"""The paper's stochastic oscillator (section "Example stochastic oscillator"): U(φ) and its closed forms.

Random world (T = 0, V = 1, C = c U(φ), Eq. 27, 28) with anisotropic noise D = σ² diag(1 − m, 1 + m):

.. math::
    |\Sigma| = \Bigl(1 - \frac{m^2}{1 + 4 c_\phi^2}\Bigr)\frac{\sigma^4}{(1-c^2)^2},\quad
    c_\phi^2 = \frac{c^2\sin^2\phi}{(1-c^2)^2},\quad
    I = \tfrac12\ln\frac{1}{(1-c^2)^2} + \tfrac12\ln\frac{1-m^{*2}}{1-m^2},\quad m^* = \frac{m}{\sqrt{1+4c_\phi^2}}

(Eq. 29). Oscillator world T = w U(ω) with isotropic noise: R = c U(φ) + w U(ω) (Eq. 32) is normal with
R Rᵀ = μ 1, μ = c² + w² + 2 c w cos(φ − ω) (Eq. 33), so I = −ln(1 − μ) (Eq. 34).
"""

from __future__ import annotations

import math

import torch

from .stability import UnstableDynamicsError

__all__ = ["rotation", "scaled_rotation", "anisotropic_noise", "random_world_pi", "random_world_sigma_det",
           "landscape_maxima", "random_world_covariance", "resonance_pi"]


def _t(x, name: str, like: torch.Tensor | None = None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        if not x.is_floating_point():
            raise ValueError(f"{name} must be a floating tensor, got dtype {x.dtype}")
        t = x
    else:
        try:
            t = torch.as_tensor(x, dtype=torch.float64 if like is None else like.dtype,
                                device=None if like is None else like.device)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"{name} must be a number or a floating tensor, got {x!r}") from exc
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite, got {t}")
    return t


def rotation(phi) -> torch.Tensor:
    r"""U(φ) = [[cos φ, −sin φ], [sin φ, cos φ]] (Eq. 27); φ of shape (...) gives (..., 2, 2). Differentiable."""
    return scaled_rotation(phi)


def scaled_rotation(phi, c=None, *, check: bool = True) -> torch.Tensor:
    r"""c U(φ) (Eq. 27, 28): φ of shape (...) and a gain c of the same shape (None: 1) give (..., 2, 2), one stack
    of the four entries, each scaled by c. Differentiable.

    ``check``: φ and c must be numbers or floating tensors, finite, c of φ's shape (a ValueError naming the
    argument otherwise). The rotation controller, whose φ and c were checked where they were made, passes False:
    it forms its C several times a loop step, and the test is a host synchronisation each time."""
    if check:
        phi = _t(phi, "phi")
        if c is not None:
            c = _t(c, "c", phi)
            if c.shape != phi.shape:
                raise ValueError(f"c must have phi's shape {tuple(phi.shape)}, got {tuple(c.shape)}")
    cos, sin = torch.cos(phi), torch.sin(phi)
    entries = torch.stack([cos, -sin, sin, cos], -1)
    if c is not None:
        entries = c[..., None] * entries
    return entries.unflatten(-1, (2, 2))


def anisotropic_noise(m, sigma2=1.0) -> torch.Tensor:
    r"""D = σ² diag(1 − m, 1 + m), the paper's anisotropic noise; |m| < 1, σ² > 0."""
    m = _t(m, "m")
    sigma2 = _t(sigma2, "sigma2", m)
    if bool((m.abs() >= 1).any()):
        raise ValueError(f"m must satisfy |m| < 1 so that D is positive definite, got {m}")
    if bool((sigma2 <= 0).any()):
        raise ValueError(f"sigma2 must be > 0, got {sigma2}")
    return torch.diag_embed(torch.stack([sigma2 * (1 - m), sigma2 * (1 + m)], -1))


def _check_c(c: torch.Tensor, name: str = "c") -> None:
    if bool((c.abs() >= 1).any()):
        raise UnstableDynamicsError(c.abs().max().item(), name=f"R = {name} U(phi) (|{name}| is its spectral radius)")


def random_world_sigma_det(c, m, phi, sigma2=1.0) -> torch.Tensor:
    r"""|Σ| of the random world R = c U(φ), D = σ² diag(1 − m, 1 + m) (the determinant before Eq. 29)."""
    c = _t(c, "c")
    m, phi, sigma2 = _t(m, "m", c), _t(phi, "phi", c), _t(sigma2, "sigma2", c)
    _check_c(c)
    c_phi2 = c**2 * torch.sin(phi) ** 2 / (c**2 - 1) ** 2
    return (1 - m**2 / (1 + 4 * c_phi2)) * sigma2**2 / (c**2 - 1) ** 2


def random_world_pi(c, m, phi) -> torch.Tensor:
    r"""Eq. 29: I(S_{t+1}; S_t) = ½ ln 1/(c² − 1)² + ½ ln (1 − m*²)/(1 − m²), m* = m / √(1 + 4 c_φ²)."""
    c = _t(c, "c")
    m, phi = _t(m, "m", c), _t(phi, "phi", c)
    _check_c(c)
    if bool((m.abs() >= 1).any()):
        raise ValueError(f"m must satisfy |m| < 1, got {m}")
    c_phi2 = c**2 * torch.sin(phi) ** 2 / (c**2 - 1) ** 2
    m_star2 = m**2 / (1 + 4 * c_phi2)
    return -torch.log((c**2 - 1).abs()) + 0.5 * torch.log((1 - m_star2) / (1 - m**2))


def random_world_covariance(c, m, phi) -> torch.Tensor:
    r"""Σ of the random world with σ² = 1, as the paper prints it (the matrix before Eq. 29; "Maple").

    Kept as printed so that it can be tested against the Lyapunov solution: see docs/numerics.md ("Notes on the
    paper") for what that test found: it is right as printed.
    """
    c = _t(c, "c")
    m, phi = _t(m, "m", c), _t(phi, "phi", c)
    _check_c(c)
    c2, cos2 = c**2, torch.cos(phi) ** 2
    s11 = (2 * c2 * ((c2 - 1) * m + 2) * cos2 + (1 - c2**2) * m - (1 + c2) ** 2) / (
        (c2**2 - 1) * (1 + c2) + 4 * c2 * (1 - c2) * cos2)
    s12 = -2 * torch.cos(phi) * torch.sin(phi) * m * c2 / ((c2 + 1) ** 2 - 4 * c2 * cos2)
    s22 = -((c2 + 1) ** 2 - m * (c2**2 - 1) + 2 * c2 * ((c2 - 1) * m - 2) * cos2) / (
        c2**2 + c2**3 - c2 - 1 + 4 * c2 * (1 - c2) * cos2)
    return torch.stack([torch.stack([s11, s12], -1), torch.stack([s12, s22], -1)], -2)


def resonance_pi(c, w, phi, omega) -> torch.Tensor:
    r"""Eq. 34: I = −ln(1 − μ), μ = c² + w² + 2 c w cos(φ − ω), for R = c U(φ) + w U(ω), isotropic noise.

    μ is |c e^{iφ} + w e^{iω}|², the squared spectral radius of R; μ ≥ 1 raises UnstableDynamicsError.
    """
    c = _t(c, "c")
    w, phi, omega = _t(w, "w", c), _t(phi, "phi", c), _t(omega, "omega", c)
    mu = c**2 + w**2 + 2 * c * w * torch.cos(phi - omega)
    if bool((mu >= 1).any()):
        raise UnstableDynamicsError(math.sqrt(mu.max().item()), name="R = c U(phi) + w U(omega)")
    return -torch.log(1 - mu)


def landscape_maxima(c: float, m: float, taus: list[int], points: int):
    r"""The PI over τ steps of the random world R = c U(φ), D = diag(1 − m, 1 + m) on a grid of φ ∈ [0, π] and its
    local maxima (Fig. 2): returns (φ grid, {τ: PI(φ)}, {τ: [(φ, PI, "global" | "local"), ...]}).

    A grid point is a maximum if it exceeds its left neighbour and is not below its right one; the maxima within
    1e-9 of the largest are "global". Where no interior grid point is a maximum (a grid too coarse for the peaks,
    e.g. 3 points at τ = 2) the list for that τ is empty."""
    from .info import predictive_information

    phis = torch.linspace(0, math.pi, points, dtype=torch.float64)
    R = c * rotation(phis)
    D = anisotropic_noise(m)
    curves, maxima = {}, {}
    for tau in taus:
        pi = predictive_information(R, D, tau=tau)
        x = pi.tolist()
        peaks = [i for i in range(1, len(x) - 1) if x[i] > x[i - 1] and x[i] >= x[i + 1]]
        top = max((x[i] for i in peaks), default=None)   # unused when there is no peak
        maxima[tau] = [(phis[i].item(), x[i], "global" if x[i] > top - 1e-9 else "local") for i in peaks]
        curves[tau] = pi
    return phis, curves, maxima
