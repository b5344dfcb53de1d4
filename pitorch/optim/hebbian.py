r"""The paper's local Hebbian rule (Eq. 52, 53) as a torch optimizer: learning from sensor values only."""

from __future__ import annotations

import torch

from ..checks import all_finite
from ..checks import check_lr as _check_lr
from ..members import check_member_values, per_member
from ..metrics import resolve
from ..rules import backproject
from .base import Optimizer

__all__ = ["HebbianPI"]


class HebbianPI(Optimizer):
    r"""The stochastic local rule of PI maximization (Eq. 52, 53): ΔC = ε ⟨ã s̃ᵀ⟩ from observed sensors.

    .. math::
        \Delta C = \frac{\varepsilon}{N} \sum_{b=1}^{N} \tilde a_b \tilde s_b^\top, \qquad
        \tilde s = R^\top s, \quad
        \tilde a = V^{-1} s \;(\text{backprojection}) \;\text{ or }\; V^\top s \;(\text{backpropagation}),

    with R = T + V C the closed loop under the model (V, T). No inverse of (1 − R Rᵀ) appears anywhere; the
    only solve is with V itself (the backprojection; least squares for non-square V).

    **What it converges to.** The mean step over stationary samples is ε V⁻¹ Σ R (Eq. 51 with Σ its sample
    estimate). For isotropic noise D = σ² 1 and normal R, Σ = σ² (1 − RRᵀ)⁻¹ (Eq. 22, 24), so the mean step
    is ε σ² times the consistent rule (Eq. 43), and with ``backprojection=False`` ε σ² times the naive rule
    (Eq. 36, when [VVᵀ, R] = 0). A batch of N samples (the B parallel worlds, or N time steps) is the paper's
    window N: the step's mean does not depend on N and its standard deviation falls as ε/√N, so lr and batch
    size trade as in any stochastic gradient: N steps of lr/N on single samples ≈ one step of lr on N (Eq. 52).

    Without damping the rule only grows R (Σ ⪰ D), as the undamped PI gradient does: its fate is the
    stability boundary. ``damping`` λ > 0 adds the sample form of the variance penalty of Eq. 44:

    .. math::
        \Delta C = \varepsilon\, V^{-1}\Big(\hat\Sigma - \tfrac{\lambda}{2}(\hat\Sigma_1 \hat\Sigma_2
                    + \hat\Sigma_2 \hat\Sigma_1)\Big) R,

    where Σ̂ = ⟨s sᵀ⟩ over the batch and Σ̂₁, Σ̂₂ are the same average over its two halves, so that the
    product of two independent averages estimates Σ² without bias. The mean is ε V⁻¹ Σ (1 − λΣ) R, stationary
    at Σ = 1/λ, i.e. RRᵀ = 1 − λD (for isotropic noise γ = 1 − λσ², the fixed point of Eq. 39 and 45, with σ²
    absorbed in the rates as the paper does for Eq. 51). This damping λ corresponds to
    ``pitorch.pi_objective(damping=λ/2)``, whose fixed point is γ = 1 − 2·damping·σ².

    The rows of a batch should be independent samples of the stationary loop, such as the B parallel worlds
    of one time step. With time-correlated rows (one trajectory's steps) the undamped mean is still Σ̂ R, but
    the damping term is biased at the seam between the halves, by about (correlation time)/N.

    Args:
        params: the controller matrix C, shape (m, n).
        lr: learning rate ε (default 1e-3).
        response: V (n × m), a tensor or a zero-argument callable (e.g. ``lambda: model.V``).
        world: T (n × n), a tensor or zero-argument callable; default zero (the random world).
        backprojection: ã = V⁻¹ s (default; consistent) or ã = Vᵀ s (the backpropagation form).
        damping: λ ≥ 0 (default 0); needs batches of at least 2 samples.
        maximize: kept for torch.optim symmetry; the rule is an ascent rule, so the default True ascends
            and False descends (negates the step).
        check_finite: test the sensor batch for NaN/inf at every step (default True: a named ValueError, never a
            silent NaN); one host synchronisation per test on a GPU, so a caller that checks at its own
            boundary, as ``python -m train``'s loop does, passes False.

    ``step(s)`` takes the sensor batch s of shape (..., n); the update uses the mean over all leading
    dimensions. There is no closure: the rule needs no loss.

    Examples:
        >>> import torch
        >>> C = torch.nn.Parameter(0.2 * torch.eye(2, dtype=torch.float64))
        >>> opt = HebbianPI([C], lr=1e-2, response=torch.eye(2, dtype=torch.float64), damping=0.5)
        >>> s = torch.randn(256, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        >>> opt.step(s)
    """

    def __init__(self, params, lr: float = 1e-3, response=None, world=None, *, backprojection: bool = True,
                 damping: float = 0.0, maximize: bool = True, check_finite: bool = True):
        tensor = isinstance(lr, torch.Tensor) and lr.ndim == 1
        lr = check_member_values(lr, "learning rate") if tensor else _check_lr(lr)
        if not isinstance(check_finite, bool):
            raise ValueError(f"Invalid check_finite flag: {check_finite!r}")
        self.check_finite = check_finite
        if response is None:
            raise ValueError("Invalid response: HebbianPI needs response=V (a tensor or a callable)")
        if isinstance(damping, torch.Tensor) and damping.ndim == 1:
            damping = check_member_values(damping, "damping")
        elif isinstance(damping, bool) or not isinstance(damping, (int, float)) or not 0 <= damping < float("inf"):
            raise ValueError(f"Invalid damping: {damping}")
        else:
            damping = float(damping)
        if not isinstance(backprojection, bool):
            raise ValueError(f"Invalid backprojection flag: {backprojection!r}")
        if not isinstance(maximize, bool):
            raise ValueError(f"Invalid maximize flag: {maximize!r}")
        super().__init__(params, dict(lr=lr, damping=damping, backprojection=backprojection, maximize=maximize))
        self.response, self.world = response, world

    def direction(self, C: torch.Tensor, s: torch.Tensor, backprojection: bool, damping) -> torch.Tensor:
        """The mean of ã s̃ᵀ (minus the damping term) for the sensor batch s, per unit learning rate. Leading
        dimensions are members: for C (P, m, n) the batch is (P, B, n), the response V (P, n, m) and the world T
        (P, n, n) are stacked per member and ``damping`` is a number or one value per member (P,); for one C
        (m, n) the batch is (..., n)."""
        V = resolve(self.response, "response V").to(C.dtype)
        lead = tuple(C.shape[:-2])
        m, n = C.shape[-2:]
        if V.shape != (*lead, n, m):
            raise ValueError(f"response V must have shape {(*lead, n, m)} for C of shape {tuple(C.shape)}, got "
                             f"{tuple(V.shape)}")
        R = V @ C
        if self.world is not None:
            T = resolve(self.world, "world T").to(C.dtype)
            if T.shape != (*lead, n, n):
                raise ValueError(f"world T must have shape {(*lead, n, n)}, got {tuple(T.shape)}")
            R = R + T
        fits = isinstance(s, torch.Tensor) and s.shape[-1:] == (n,) and (
            s.ndim >= 1 if not lead else s.ndim == 3 and tuple(s.shape[:1]) == lead)
        if not fits:
            got = tuple(s.shape) if isinstance(s, torch.Tensor) else type(s).__name__
            want = f"({lead[0]}, B, {n})" if lead else f"(..., {n})"
            raise ValueError(f"s must be a tensor of shape {want}, got {got}")
        if self.check_finite and not all_finite(s):
            raise ValueError("s must be finite, found NaN or inf in the sensor batch")
        s = s.detach().reshape(*lead, -1, n).to(C.dtype)
        N = s.shape[-2]
        M = s.mT @ s / N                                       # ⟨s sᵀ⟩, the sample Σ
        if isinstance(damping, torch.Tensor) or damping:
            if N < 2:
                raise ValueError(f"damping > 0 needs at least 2 samples per step, got {N}")
            a, b = s[..., : N // 2, :], s[..., N // 2:, :]
            M1, M2 = a.mT @ a / a.shape[-2], b.mT @ b / b.shape[-2]   # two independent estimates of Σ
            M = M - (0.5 * per_member(damping, M)) * (M1 @ M2 + M2 @ M1)   # their product estimates Σ² unbiased
        X = M @ R                                              # ⟨s s̃ᵀ⟩ with s̃ = Rᵀ s
        return backproject(V, X) if backprojection else V.mT @ X

    @torch.no_grad()
    def step(self, s, closure=None):
        """One Hebbian step from the sensor batch ``s`` (..., n)."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            lr = group["lr"]   # checked in __init__, as torch.optim does
            for C in group["params"]:
                if C.ndim not in (2, 3):
                    raise ValueError(f"HebbianPI updates a controller matrix C of shape (m, n), or a stack "
                                     f"(P, m, n) of P members, got {tuple(C.shape)}")
                d = self.direction(C, s, group["backprojection"], group["damping"])
                if isinstance(lr, torch.Tensor):
                    C.add_(d * per_member(lr if group["maximize"] else -lr, C))
                else:
                    C.add_(d, alpha=lr if group["maximize"] else -lr)
        return loss
