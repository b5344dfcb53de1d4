"""Stability of a linear loop: the spectral radius of R, and the error raised where it is ≥ 1 (no stationary
distribution, so no covariance and no PI: Eq. 13, 14)."""

from __future__ import annotations

import math

import torch

from .checks import as_matrix

__all__ = ["UnstableDynamicsError", "spectral_radius"]


class UnstableDynamicsError(ValueError):
    """The closed-loop operator R has spectral radius ≥ 1: no stationary distribution, so no PI.

    Attributes:
        spectral_radius: the largest spectral radius found (a float).
        index: the batch index (a tuple) of the first offending element, ``()`` when unbatched.
    """

    def __init__(self, spectral_radius: float, index: tuple = (), name: str = "R",
                 doubling_steps: int | None = None):
        self.spectral_radius = float(spectral_radius)
        self.index = tuple(index)
        where = f" at batch index {self.index}" if self.index else ""
        if self.spectral_radius >= 1 or doubling_steps is None:
            bound = ">= 1"
        else:
            bound = (f"(within rounding of 1: the series Eq. 13 did not converge in {doubling_steps} "
                     f"doubling steps, i.e. 2^{doubling_steps} terms)")
        super().__init__(
            f"{name} has spectral radius {self.spectral_radius:.10g} {bound}{where}: the linear loop "
            f"s_t+1 = R s_t + xi has no stationary distribution (Eq. 13, 14), so its covariance and "
            f"predictive information do not exist"
        )


def spectral_radius(R: torch.Tensor) -> torch.Tensor:
    """Spectral radius max |λ_i(R)| of each matrix in a batch (..., n, n) → (...). Not differentiable."""
    R = as_matrix(R, "R")
    R = R.detach()
    if R.shape[-1] == 1:
        return R[..., 0, 0].abs()
    if R.shape[-1] == 2 and math.prod(R.shape[:-2]) > 8:
        # closed form for 2x2: λ = tr/2 ± sqrt(tr²/4 − det), exact and far cheaper than LAPACK per matrix for a
        # batch; for a few matrices the one LAPACK call costs less than the dozen elementwise operations
        tr = R[..., 0, 0] + R[..., 1, 1]
        det = R[..., 0, 0] * R[..., 1, 1] - R[..., 0, 1] * R[..., 1, 0]
        disc = tr * tr / 4 - det
        real = disc >= 0
        sq = disc.abs().sqrt()
        rho_real = torch.maximum((tr / 2 + sq).abs(), (tr / 2 - sq).abs())
        rho_cplx = det.clamp_min(0).sqrt()  # complex pair: |λ|² = det
        return torch.where(real, rho_real, rho_cplx)
    return torch.linalg.eigvals(R).abs().amax(dim=-1)
