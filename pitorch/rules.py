r"""The paper's closed-form update directions as plain functions: test oracles and a reference for readers.

Each returns the direction of ΔC per unit learning rate ε (multiply by ε for the step). Conventions:
R = T + V C (Eq. 10), V has shape (n, m) (sensors × motors), C has shape (m, n). The fixed-point level
γ = 1 − λ/ε of the paper (Eq. 38) relates to the ``damping`` d of :func:`pitorch.pi_objective` with
isotropic noise D = σ² 1 by γ = 1 − 2 d σ² (:func:`gamma_from_damping`): the gradient of K = I − d tr Σ is
(1 − RRᵀ)⁻²(γ − RRᵀ)R (Eq. 60, 63, 64).

=========================  ===========================================  ================================
function                   direction                                    paper
=========================  ===========================================  ================================
``naive_rule``             Vᵀ (1 − RRᵀ)⁻¹ R, damped Vᵀ (1 − RRᵀ)⁻² (γ − RRᵀ) R   Eq. 36, 38 (62, 64)
``consistent_rule``        V⁻¹ (1 − RRᵀ)⁻¹ R, damped V⁻¹ (1 − RRᵀ)⁻² (γ − RRᵀ) R  Eq. 43, 44
``r_space_gradient``       (1 − RRᵀ)⁻¹ R, damped (1 − RRᵀ)⁻² (γ − RRᵀ) R          Eq. 42, 60, 67
``anisotropic_rule``       V⁻¹ (1 − R̂R̂ᵀ)⁻¹ R̂, R̂ = Σ⁻¹ R Σ (as printed)                Eq. 49
``covariance_rule``        Vᵀ Σ R  (V⁻¹ Σ R with ``backprojection``)            Eq. 51
``stochastic_rule``        mean ã s̃ᵀ, ã = Vᵀ s or V⁻¹ s, s̃ = Rᵀ s              Eq. 52, 53
=========================  ===========================================  ================================

These closed forms hold for normal R and isotropic noise (Eq. 20-25); the exact gradient for any R and D is
autograd through :func:`pitorch.pi_objective`, which ``pitorch.optim`` uses.
"""

from __future__ import annotations

import torch

from .checks import as_matrix, check_finite
from .lyapunov import lyapunov

__all__ = ["gamma_from_damping", "r_space_gradient", "naive_rule", "consistent_rule", "anisotropic_rule",
           "anisotropic_rule_corrected", "covariance_rule", "stochastic_rule", "backproject"]


def gamma_from_damping(damping: float, sigma2: float = 1.0) -> float:
    """γ = 1 − 2 · damping · σ²: the fixed-point level R Rᵀ = γ 1 (Eq. 39) of ascent on K = I − damping tr Σ.

    (:class:`pitorch.optim.HebbianPI` counts its damping λ differently: its fixed point is γ = 1 − λσ², so
    HebbianPI(damping=λ) corresponds to ``pi_objective(damping=λ/2)``.)

    Raises ValueError unless damping ≥ 0, σ² > 0 and γ > 0 (for 2·damping·σ² ≥ 1 there is no fixed point:
    the damped gradient points to R = 0).
    """
    if not damping >= 0 or not sigma2 > 0:
        raise ValueError(f"damping must be >= 0 and sigma2 > 0, got damping={damping!r}, sigma2={sigma2!r}")
    gamma = 1.0 - 2.0 * damping * sigma2
    if not gamma > 0:
        raise ValueError(f"2 * damping * sigma2 = {2 * damping * sigma2:g} >= 1: the damped rule has no fixed point "
                         f"R R^T = gamma 1 with gamma > 0")
    return gamma


def _eye_like(R):
    return torch.eye(R.shape[-1], dtype=R.dtype, device=R.device)


def r_space_gradient(R, gamma: float | None = None) -> torch.Tensor:
    r"""∂K/∂R for normal R, isotropic noise: (1 − RRᵀ)⁻¹ R (Eq. 42, 60), or (1 − RRᵀ)⁻² (γ − RRᵀ) R (Eq. 64)."""
    R = as_matrix(R, "R")
    Q = _eye_like(R) - R @ R.mT
    X = torch.linalg.solve(Q, R)
    if gamma is None:
        return X
    return torch.linalg.solve(Q, torch.linalg.solve(Q, (gamma * _eye_like(R) - R @ R.mT) @ R))


def _check_V(V, R) -> torch.Tensor:
    V = as_matrix(V, "V", square=False)
    if V.shape[-2] != R.shape[-1]:
        raise ValueError(f"V must have {R.shape[-1]} rows (one per sensor) to match R of shape {tuple(R.shape)}, "
                         f"got shape {tuple(V.shape)}")
    return V


def backproject(V, X) -> torch.Tensor:
    r"""V⁻¹ X for square V, the least-squares (VᵀV)⁻¹ Vᵀ X for V with more rows than columns."""
    V = as_matrix(V, "V", square=False)
    try:
        if V.shape[-1] == V.shape[-2]:
            return torch.linalg.solve(V, X)
        return torch.linalg.solve(V.mT @ V, V.mT @ X)
    except torch.linalg.LinAlgError as exc:
        raise ValueError(f"V is singular: the backprojection V^-1 s does not exist ({exc})") from None


def naive_rule(R, V, gamma: float | None = None) -> torch.Tensor:
    r"""The naive gradient Vᵀ ∂K/∂R (Eq. 36; with damping Eq. 38): the Euclidean gradient in C-space (Eq. 61)."""
    R = as_matrix(R, "R")
    return _check_V(V, R).mT @ r_space_gradient(R, gamma)


def consistent_rule(R, V, gamma: float | None = None) -> torch.Tensor:
    r"""The consistent rule V⁻¹ ∂K/∂R (Eq. 43; with damping Eq. 44): ΔR = V ΔC is the R-space gradient."""
    R = as_matrix(R, "R")
    return backproject(_check_V(V, R), r_space_gradient(R, gamma))


def anisotropic_rule(R, D, V) -> torch.Tensor:
    r"""Eq. 49 as printed: V⁻¹ (1 − R̂R̂ᵀ)⁻¹ R̂ with R̂ = Σ⁻¹ R Σ, the paper's approximation for any R and D.

    The derivation before Eq. 49 gives Σ^{−½} (1 − WWᵀ)⁻¹ W Σ^{½}, which equals (1 − R̂Rᵀ)⁻¹ R̂ = D⁻¹ R Σ, not
    (1 − R̂R̂ᵀ)⁻¹ R̂: see :func:`anisotropic_rule_corrected` and docs/numerics.md ("Notes on the paper"). Both drop
    the dependence of Σ on R; the exact gradient is autograd through :func:`pitorch.pi_objective`.
    """
    R = as_matrix(R, "R")
    Sigma = lyapunov(R, D)
    Rh = torch.linalg.solve(Sigma, R @ Sigma)
    return backproject(_check_V(V, R), torch.linalg.solve(_eye_like(R) - Rh @ Rh.mT, Rh))


def anisotropic_rule_corrected(R, D, V) -> torch.Tensor:
    r"""The approximation derived before Eq. 49, carried out without the slip: V⁻¹ D⁻¹ R Σ.

    Σ^{−½} (1 − WWᵀ)⁻¹ W Σ^{½} = (1 − R̂Rᵀ)⁻¹ R̂ = D⁻¹ R Σ (W = Σ^{−½} R Σ^{½}, R̂ = Σ⁻¹ R Σ, Σ − RΣRᵀ = D).
    """
    R = as_matrix(R, "R")
    D = as_matrix(D, "D")
    Sigma = lyapunov(R, D)
    return backproject(_check_V(V, R), torch.linalg.solve(D.to(R.dtype), R @ Sigma))


def covariance_rule(Sigma, R, V, backprojection: bool = False) -> torch.Tensor:
    r"""Eq. 51: Vᵀ Σ R (V⁻¹ Σ R with ``backprojection``). Equals Eq. 36 (43) times σ² when D = σ² 1, R normal
    and [VVᵀ, R] = 0, since then (1 − RRᵀ)⁻¹ = Σ / σ² (Eq. 22, 24)."""
    R = as_matrix(R, "R")
    V = _check_V(V, R)
    X = as_matrix(Sigma, "Sigma") @ R
    return backproject(V, X) if backprojection else V.mT @ X


def stochastic_rule(s, R, V, backprojection: bool = True) -> torch.Tensor:
    r"""Eq. 52, 53 averaged over a sample batch s of shape (..., n): mean ã s̃ᵀ, s̃ = Rᵀ s,
    ã = V⁻¹ s (backprojection, the consistent variant) or ã = Vᵀ s (backpropagation).

    The mean over N samples of s sᵀ estimates Σ, so this is Eq. 51 with Σ replaced by its sample estimate:
    a batch of N plays the paper's window N (Eq. 52: N steps of ε/N make one step of Eq. 51).
    """
    R = as_matrix(R, "R")
    V = _check_V(V, R)
    if not isinstance(s, torch.Tensor) or s.ndim < 1 or s.shape[-1] != R.shape[-1]:
        raise ValueError(f"s must be a tensor of shape (..., {R.shape[-1]}), got "
                         f"{tuple(s.shape) if isinstance(s, torch.Tensor) else type(s).__name__}")
    check_finite(s, "s")
    s = s.reshape(-1, s.shape[-1]).to(R.dtype)
    s_tilde = s @ R                                    # rows are (Rᵀ s)ᵀ
    a_tilde = backproject(V, s.mT).mT if backprojection else s @ V
    return a_tilde.mT @ s_tilde / s.shape[0]
