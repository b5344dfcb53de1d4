r"""Predictive information of linear Gaussian loops, in closed form (nats).

For the loop s_{t+1} = R s_t + ξ, ξ ~ N(0, D), with stationary covariance Σ (Eq. 14) and the τ-step
conditional covariance Σ_{τ|0} = Σ_{k<τ} R^k D R^kᵀ = Σ − R^τ Σ R^τᵀ (Eq. 12, appendix):

.. math::
    I(S_{t+\tau}; S_t) = \tfrac12 \ln|\Sigma| - \tfrac12 \ln|\Sigma_{\tau|0}|
                      = -\tfrac12 \ln|\mathbb 1 - W_\tau W_\tau^\top|, \qquad
    W_\tau = \Sigma^{-1/2} R^\tau \Sigma^{1/2}

(Eq. 18 for τ = 1, Eq. 55-57 in general, Eq. 26 for the whitened form). For normal R and isotropic noise
this reduces to −½ ln|1 − R Rᵀ| (Eq. 25, :func:`isotropic_pi`).

Numerics: Σ_{τ|0} is accumulated as the finite sum (P ← R P Rᵀ + D, τ − 1 times) rather than as the
difference Σ − R^τ Σ R^τᵀ, which cancels catastrophically near the stability boundary (for τ = 1 it is D
itself). The ratio of determinants is evaluated as ½ Σ_i log1p(λ_i(G Gᵀ)) with G = L_c⁻¹ R^τ L (Cholesky
factors Σ_{τ|0} = L_c L_cᵀ, Σ = L Lᵀ), which follows from Σ = Σ_{τ|0} + R^τ Σ R^τᵀ: the result is ≥ 0 in
floating point too, and small PIs keep their relative precision (no 1 + tiny that rounds away).
"""

from __future__ import annotations

import torch

from .checks import as_matrix, broadcast_shapes, cached_eye, check_finite, check_int, check_spd
from .lyapunov import KRONECKER_MAX_N, lyapunov
from .members import check_member_values, per_member
from .stability import spectral_radius
from .xp import matmul


def _check_tau(tau) -> int:
    return check_int(tau, "tau")

__all__ = ["predictive_information", "whitened_operator", "pi_objective", "pi_objective_grad", "isotropic_pi",
           "conditional_covariance", "time_local_pi"]


def _half_log1p(M: torch.Tensor) -> torch.Tensor:
    """½ ln|1 + M| for symmetric positive semi-definite M, from its eigenvalues with log1p: precise also when
    every eigenvalue is far below machine epsilon (where 1 + M rounds to 1). The eigenvalue-only backward
    V diag(ḡ) Vᵀ has no division by eigenvalue gaps, so it is stable at repeated eigenvalues. For n ≤ 2 the
    same without LAPACK: |1 + M| = 1 + tr M + det M (n = 2), both terms ≥ 0 for M ⪰ 0."""
    n = M.shape[-1]
    if n == 1:
        return 0.5 * torch.log1p(M[..., 0, 0].clamp_min(0))
    if n == 2:
        tr = M[..., 0, 0] + M[..., 1, 1]
        det = M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]
        return 0.5 * torch.log1p((tr + det.clamp_min(0)).clamp_min(0))
    return 0.5 * torch.log1p(torch.linalg.eigvalsh(0.5 * (M + M.mT)).clamp_min(0)).sum(-1)


def conditional_covariance(R, D, tau: int = 1) -> torch.Tensor:
    r"""Σ_{t+τ|t} = Σ_{k=0}^{τ−1} R^k D R^kᵀ, the covariance of s_{t+τ} given s_t (Eq. 12)."""
    tau = _check_tau(tau)
    R = as_matrix(R, "R")
    D = as_matrix(D, "D")
    if D.shape[-1] != R.shape[-1]:
        raise ValueError(f"D must have shape (..., {R.shape[-1]}, {R.shape[-1]}) to match R, got {tuple(D.shape)}")
    P = D
    for _ in range(tau - 1):
        P = R @ P @ R.mT + D
    return P


def time_local_pi(R, D, tau: int = 2) -> torch.Tensor:
    r"""The time-local PI I(S_t; S_{t−1} | S_{t−τ}) = ½ ln|Σ_{τ|0}| − ½ ln|D| of s_{t+1} = R s_t + ξ (nats).

    Σ_{τ|0} = Σ_{k<τ} R^k D R^kᵀ is the covariance of s_t given s_{t−τ} (Eq. 12); the loop is Markov, so given
    s_{t−1} the rest of the past adds nothing and the conditional entropy is ½ ln|D| (Eq. 16). Unlike the
    stationary PI (Eq. 18) it exists for every R, also for an unstable linearization of a bounded nonlinear
    loop, and it increases to Eq. 18 as τ → ∞ when ρ(R) < 1. It is the quantity the TiPI rule ascends
    (Martius, Der, Ay 2013). For τ = 1 it is 0.

    Args:
        R: (..., n, n), any spectral radius. D: (..., n, n) symmetric positive definite. tau: τ ≥ 1.
    """
    tau = _check_tau(tau)
    R = as_matrix(R, "R")
    D = as_matrix(D, "D")
    check_finite(R, "R")
    check_finite(D, "D")
    check_spd(D, "D")
    dtype = torch.promote_types(R.dtype, D.dtype)
    R, D = R.to(dtype), D.to(dtype)
    # ½ ln|D⁻¹ Σ_τ| = ½ ln|1 + Σ_{1≤k<τ} (L⁻¹R^k L)(L⁻¹R^k L)ᵀ| with D = L Lᵀ: all eigenvalues ≥ 1
    L = _cholesky_or(D, ValueError("D is not positive definite (numerically singular); the PI is not finite"),
                     rounding=False)
    n = R.shape[-1]
    eye = torch.eye(n, dtype=dtype, device=R.device)
    M = torch.zeros(broadcast_shapes(R.shape, D.shape), dtype=dtype, device=R.device)
    Rk = eye
    for _ in range(tau - 1):
        Rk = R @ Rk
        G = torch.linalg.solve_triangular(L, Rk @ L, upper=False)
        M = M + G @ G.mT
    if not bool(torch.isfinite(M).all()):
        raise ValueError(f"the time-local PI over tau = {tau} steps overflows for this R (spectral radius "
                         f"{spectral_radius(R).max().item():.4g}): use a smaller tau")
    return _half_log1p(M)


def _singular_conditional(tau: int) -> ValueError:
    return ValueError(
        f"Sigma_t+tau|t = sum_(k<tau) R^k D R^k^T is singular for tau = {tau}: the noise D is singular and "
        f"{tau} step(s) of R do not spread it over every sensor direction, so s_t+tau is determined by s_t "
        f"along some direction and the predictive information is infinite (it does not exist)")


def _singular_sigma() -> ValueError:
    return ValueError("Sigma is singular: the noise D never reaches some direction of the state space ((R, D) is "
                      "not controllable), so the stationary distribution is degenerate and the predictive "
                      "information does not exist")


def _cholesky_or(X: torch.Tensor, error: ValueError, *, rounding: bool = True) -> torch.Tensor:
    """The Cholesky factor of X, or ``error`` where X is not positive definite: a factorization that fails, and
    (``rounding``) a pivot whose square falls below 16 n eps times the largest, which is singular to rounding
    (a rank-deficient X often factors with a pivot at rounding level instead of failing). Without ``rounding``
    only a failed factorization counts: for a D that was checked to be positive definite, where a condition
    number beyond 1 / (16 n eps) (10⁵ in float32) is ill-conditioned but not singular."""
    L, info = torch.linalg.cholesky_ex(X)
    if bool((info != 0).any()):
        raise error
    if rounding:
        d = torch.diagonal(L, dim1=-2, dim2=-1).abs()
        tiny = 16 * X.shape[-1] * torch.finfo(X.dtype).eps
        if not bool((d.amin(-1) ** 2 > tiny * d.amax(-1) ** 2).all()):
            raise error
    return L


def _pi_and_sigma(R, D, tau: int, method: str, check: bool = True):
    tau = _check_tau(tau)
    Sigma = lyapunov(R, D, method=method, check=check)
    R = as_matrix(R, "R").to(Sigma.dtype).expand_as(Sigma)
    D = as_matrix(D, "D").to(Sigma.dtype)
    cond = conditional_covariance(R, D, tau).expand_as(Sigma)
    # |Σ| / |Σ_c| = |1 + G Gᵀ| with Σ_c = L_c L_cᵀ, Σ = L Lᵀ, G = L_c⁻¹ R^τ L (since Σ = Σ_c + R^τ Σ R^τᵀ):
    # ½ Σ_i log1p(λ_i(G Gᵀ)) is >= 0 in rounding too and keeps its relative precision when it is small.
    Rt = torch.linalg.matrix_power(R, tau)
    if Sigma.shape[-1] <= 2:
        # the same identity in closed form, elementwise: |1 + X| = 1 + tr X + det X for X = Σ_c⁻¹ R^τ Σ R^τᵀ
        # (similar to G Gᵀ, so tr X, det X >= 0); no LAPACK call for the paper's two-dimensional loops
        P = Rt @ Sigma @ Rt.mT
        if Sigma.shape[-1] == 1:
            if not bool((cond > 0).all()):
                raise _singular_conditional(tau)
            return 0.5 * torch.log1p((P / cond)[..., 0, 0].clamp_min(0)), Sigma
        c00, c01, c10, c11 = cond[..., 0, 0], cond[..., 0, 1], cond[..., 1, 0], cond[..., 1, 1]
        det_c = c00 * c11 - c01 * c10
        # relative to the scale of cond: a D = V D2 Vᵀ of rank 1 leaves det_c at rounding level, not at 0
        scale = (c00.abs() + c11.abs()) ** 2
        if not bool((det_c > 16 * torch.finfo(cond.dtype).eps * scale).all()):
            raise _singular_conditional(tau)
        tr = (c11 * P[..., 0, 0] - c01 * P[..., 1, 0] - c10 * P[..., 0, 1] + c00 * P[..., 1, 1]) / det_c
        det = (P[..., 0, 0] * P[..., 1, 1] - P[..., 0, 1] * P[..., 1, 0]) / det_c
        return 0.5 * torch.log1p((tr + det.clamp_min(0)).clamp_min(0)), Sigma
    L_c = _cholesky_or(cond, _singular_conditional(tau))
    L = _cholesky_or(Sigma, _singular_sigma())
    G = torch.linalg.solve_triangular(L_c, Rt @ L, upper=False)
    return _half_log1p(G @ G.mT), Sigma


def predictive_information(R, D, tau: int = 1, *, method: str = "auto", check: bool = True) -> torch.Tensor:
    r"""I(S_{t+τ}; S_t) of the stationary loop s_{t+1} = R s_t + ξ, ξ ~ N(0, D), in nats (Eq. 18, 55).

    .. math:: I = \tfrac12 \ln|\Sigma| - \tfrac12 \ln|\Sigma - R^\tau \Sigma R^{\tau\top}|

    Args:
        R: closed-loop operator (..., n, n), spectral radius < 1.
        D: noise covariance (..., n, n), symmetric positive definite, broadcastable against R.
        tau: time lag τ ≥ 1 (default 1, the PI of the Markov sensor process, Eq. 7).
        method: Lyapunov solver, see :func:`pitorch.lyapunov`.
        check: validate R and D (finite; D symmetric positive definite). The stability check always runs.

    Returns:
        Tensor of the broadcast batch shape; differentiable in R and D.

    Raises:
        UnstableDynamicsError: spectral radius of R ≥ 1.
        ValueError: bad shapes or values of R, D or tau.

    Examples:
        >>> import torch, pitorch
        >>> R = 0.9 * pitorch.rotation(torch.tensor(torch.pi / 2, dtype=torch.float64))
        >>> D = torch.diag(torch.tensor([0.2, 1.8], dtype=torch.float64))
        >>> round(pitorch.predictive_information(R, D).item(), 6)  # Eq. 29 at c = 0.9, m = 0.8, φ = π/2
        2.168018
    """
    return _pi_and_sigma(R, D, tau, method, check)[0]


def pi_objective(R, D, damping: float = 0.0, tau: int = 1, *, method: str = "auto",
                 check: bool = True) -> torch.Tensor:
    r"""The damped objective K = I(S_{t+τ}; S_t) − damping · tr Σ (Eq. 37).

    With isotropic noise D = σ² 1 and normal R, ascent on K has its fixed point at R Rᵀ = γ 1 with
    γ = 1 − 2 · damping · σ² (Eq. 39, 45; the paper writes γ = 1 − λ/ε with the factor 2 σ² absorbed in λ).

    Args:
        R, D, tau, method, check: as in :func:`predictive_information`.
        damping: λ ≥ 0, the weight of the variance penalty.
    """
    if isinstance(damping, bool) or not isinstance(damping, (int, float)) or not damping >= 0 \
            or damping != damping or damping == float("inf"):
        raise ValueError(f"damping must be a finite number >= 0, got {damping!r}")
    pi, Sigma = _pi_and_sigma(R, D, tau, method, check)
    if damping == 0:
        return pi
    return pi - damping * torch.diagonal(Sigma, dim1=-2, dim2=-1).sum(-1)


def pi_objective_grad(R, D, damping: float = 0.0, *, method: str = "auto", check: bool = True,
                      value: bool = True):
    r"""K = I(S_{t+1}; S_t) − damping · tr Σ (Eq. 18, 37) and its exact gradient ∂K/∂R, without autograd.

    With ∂K/∂Σ = ½ Σ⁻¹ − damping · 1 and Λ solving the adjoint equation Λ = Rᵀ Λ R + ∂K/∂Σ,
    ∂K/∂R = 2 Λ R Σ (Σ and Λ symmetric). Two Lyapunov solves and a few products: the same numbers as
    ``torch.autograd.grad(pi_objective(R, D, damping), R)`` at a fraction of the per-call cost, for loops
    that take one controller step per time step. For normal R and D = σ² 1 this is Eq. 42/64.
    τ = 1 only (for τ > 1 use autograd through :func:`pi_objective`).

    Args:
        R, D, damping, method, check: as in :func:`pi_objective` (τ = 1); for a population's stacked loops
            R, D of shape (P, n, n), ``damping`` may be a tensor (P,) of one value per member.
        value: also compute K. With ``value=False`` K is returned as None, which saves the eigenvalue
            decomposition of the PI for a caller that only steps (the training loop's controller update).

    Returns:
        (K, dK_dR): shapes (...) and (..., n, n); neither carries an autograd graph.
    """
    members = isinstance(damping, torch.Tensor)
    if members:   # one damping per member of a population, R and D of shape (P, n, n)
        check_member_values(damping, "damping")
        if not (isinstance(R, torch.Tensor) and R.ndim == 3 and R.shape[0] == damping.shape[0]):
            raise ValueError(f"damping: one value per member needs R of shape (P = {damping.shape[0]}, n, n), got "
                             f"{tuple(R.shape) if isinstance(R, torch.Tensor) else type(R).__name__}")
    elif isinstance(damping, bool) or not isinstance(damping, (int, float)) or not 0 <= damping < float("inf"):
        raise ValueError(f"damping must be a finite number >= 0, got {damping!r}")
    if not isinstance(value, bool):
        raise ValueError(f"value must be True or False, got {value!r}")
    if not members and method == "auto" and isinstance(R, torch.Tensor) and isinstance(D, torch.Tensor) \
            and R.ndim == 2 and D.ndim == 2 and R.shape[-1] <= KRONECKER_MAX_N and R.shape == D.shape \
            and R.dtype == D.dtype \
            and R.dtype in (torch.float32, torch.float64) and R.device == D.device and R.shape[-1] >= 1:
        if check:
            as_matrix(R, "R")
            check_finite(R, "R")
            check_finite(D, "D")
            check_spd(D, "D")
        try:
            with torch.no_grad():
                K, grad, ok = pi_objective_grad_small(R.detach(), D.detach(), float(damping), value)
            if bool(ok):
                return K, grad
        except torch.linalg.LinAlgError:   # an eigensolver that does not converge on a failed Σ
            pass
        # not stable, or a factorization failed: the general path below raises the precise error
    with torch.no_grad():
        pi, Sigma = _pi_and_sigma(R, D, 1, method, check)
        R = as_matrix(R, "R").to(Sigma.dtype).expand_as(Sigma)
        n = Sigma.shape[-1]
        eye = torch.eye(n, dtype=Sigma.dtype, device=Sigma.device)
        lam = per_member(damping, Sigma) if members else damping
        G = 0.5 * torch.linalg.solve(Sigma, eye.expand_as(Sigma)) - lam * eye
        G = 0.5 * (G + G.mT)
        # ½Σ⁻¹ − λ1 need not be positive definite: the solver itself does not need it (check=False)
        Lam = lyapunov(R.mT, G, method=method, check=False)
        grad = 2.0 * Lam @ R @ Sigma
        K = pi - damping.to(pi) * torch.diagonal(Sigma, dim1=-2, dim2=-1).sum(-1) if members else \
            (pi - damping * torch.diagonal(Sigma, dim1=-2, dim2=-1).sum(-1) if damping else pi)
    return (K if value else None), grad


def pi_objective_grad_small(R: torch.Tensor, D: torch.Tensor, damping, value: bool = False):
    """(K, ∂K/∂R, ok) of :func:`pi_objective_grad` (τ = 1) for n ≤ 8, with leading dimensions as members: R, D of
    shape (..., n, n), one problem (n, n) or a population's stacked loops (P, n, n), and ``damping`` a number or a
    tensor (P,) of one value per member. About twenty tensor operations for all members together (a controller
    update of the training loop is one such problem per member and step, and its cost there is per-operation
    overhead, not arithmetic).

    Both Lyapunov equations come from one LU factorization of M = 1 − R ⊗ R: vec Σ = M⁻¹ vec D (row-major vec,
    so (R ⊗ R) vec Σ = vec R Σ Rᵀ), and the adjoint equation Λ = Rᵀ Λ R + G has the matrix Mᵀ (a transposed
    solve). Stability is Lyapunov's theorem: for D ≻ 0 the solution Σ is positive definite iff ρ(R) < 1, so the
    Cholesky factor of Σ, needed anyway for Σ⁻¹ and the PI, is the check.

    Returns:
        (K, grad, ok): K of shape (...) or None where ``value`` is False, grad (..., n, n), and ok (...) False
        where a member's factorization failed (its loop is not stable, or not solvable in this precision; with
        ``value``, also where its D is not positive definite, whose Cholesky factor K needs). That member's
        numbers are then not to be used: :func:`pi_objective_grad`'s general path raises the precise error.
    """
    n, lead = R.shape[-1], R.shape[:-2]
    eye = cached_eye(n, R.dtype, R.device)
    # R ⊗ R, member by member (torch.kron's own kernel where there is one member: it is faster by ~17 µs a call)
    RR = torch.kron(R, R) if R.ndim == 2 else \
        (R[..., :, None, :, None] * R[..., None, :, None, :]).reshape(*lead, n * n, n * n)
    LU, piv, _ = torch.linalg.lu_factor_ex(cached_eye(n * n, R.dtype, R.device) - RR)
    # Σ and Λ are symmetric up to rounding (the solves do not impose it; Cholesky reads one triangle)
    Sigma = torch.linalg.lu_solve(LU, piv, D.reshape(*lead, n * n, 1)).view(*lead, n, n)
    L, info = torch.linalg.cholesky_ex(Sigma)   # a singular M leaves inf/NaN or an indefinite Σ: caught here
    if isinstance(damping, torch.Tensor):   # 2 ∂K/∂Σ = Σ⁻¹ − 2 λ 1
        G = torch.cholesky_inverse(L) + -2.0 * per_member(damping, L) * eye
    else:
        G = torch.add(torch.cholesky_inverse(L), eye, alpha=-2.0 * damping)
    Lam2 = torch.linalg.lu_solve(LU, piv, G.reshape(*lead, n * n, 1), adjoint=True).view(*lead, n, n)   # 2 Λ
    grad = matmul(Lam2, matmul(R, Sigma))
    total = grad.sum((-2, -1))
    K = None
    if value:
        # ½ ln|Σ|/|D| = ½ ln|1 + W Wᵀ| (Σ = D + R Σ Rᵀ), W = L_D⁻¹ R L, from eigenvalues with log1p as in
        # predictive_information
        LD, info_D = torch.linalg.cholesky_ex(D)
        info = info | info_D
        W = torch.linalg.solve_triangular(LD, R @ L, upper=False)
        K = 0.5 * torch.log1p(torch.linalg.eigvalsh(W @ W.mT).clamp_min(0)).sum(-1)
        if isinstance(damping, torch.Tensor) or damping:
            K = K - (damping.to(K) if isinstance(damping, torch.Tensor) else damping) \
                * torch.diagonal(Sigma, dim1=-2, dim2=-1).sum(-1)
    return K, grad, (info == 0) & (total - total == 0)   # x − x == 0 iff x is finite (NaN and ±inf give NaN)


class _SymSqrt(torch.autograd.Function):
    """X = S^½ of a symmetric positive definite S, with the backward of the Sylvester equation X dX + dX X = dS:
    in the eigenbasis of S, dX_ij = dS_ij / (√λ_i + √λ_j), which is finite at repeated eigenvalues (where the
    backward of ``eigh`` divides by zero)."""

    @staticmethod
    def forward(S):
        lam, Q = torch.linalg.eigh(S)
        if not bool((lam > 0).all()):
            raise ValueError(f"Sigma is numerically singular (smallest eigenvalue {lam.min().item():.3g}): its "
                             f"square root and the whitened operator do not exist in this precision")
        r = lam.sqrt()
        return (Q * r.unsqueeze(-2)) @ Q.mT, r, Q

    @staticmethod
    def setup_context(ctx, inputs, output):
        _, r, Q = output
        ctx.save_for_backward(r, Q)
        ctx.mark_non_differentiable(r, Q)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_X, _grad_r, _grad_Q):
        r, Q = ctx.saved_tensors
        G = Q.mT @ grad_X @ Q
        return Q @ (G / (r.unsqueeze(-1) + r.unsqueeze(-2))) @ Q.mT


def whitened_operator(R, D, tau: int = 1, *, method: str = "auto") -> torch.Tensor:
    r"""The pre-whitened operator W_τ = Σ^{−½} R^τ Σ^{½} (Eq. 26, 57), with symmetric square roots.

    I(S_{t+τ}; S_t) = −½ ln|1 − W_τ W_τᵀ| (Eq. 56). Σ^{½} comes from a symmetric eigendecomposition with its
    own backward (the Sylvester equation of the square root), so the derivative is finite also at repeated
    eigenvalues (isotropic Σ); Σ^{−½} is applied as a solve.
    """
    tau = _check_tau(tau)
    Sigma = lyapunov(R, D, method=method)
    R = as_matrix(R, "R").to(Sigma.dtype).expand_as(Sigma)
    half, _, _ = _SymSqrt.apply(Sigma)
    return torch.linalg.solve(half, torch.linalg.matrix_power(R, tau) @ half)


def isotropic_pi(R) -> torch.Tensor:
    r"""−½ ln|1 − R Rᵀ| (Eq. 25): the PI for normal R and isotropic noise (for which it is exact).

    For non-normal R or anisotropic noise use :func:`predictive_information`; Eq. 25 is then only the
    naive formula. Requires every singular value of R below 1 (for normal R: spectral radius < 1).

    Raises:
        UnstableDynamicsError: spectral radius ≥ 1.
        ValueError: 1 − R Rᵀ not positive definite although ρ(R) < 1 (R non-normal with ‖R‖₂ ≥ 1).
    """
    from .checks import check_finite
    from .stability import UnstableDynamicsError, spectral_radius

    R = as_matrix(R, "R")
    check_finite(R, "R")
    n = R.shape[-1]
    M = torch.eye(n, dtype=R.dtype, device=R.device) - R @ R.mT
    L, info = torch.linalg.cholesky_ex(M)
    if bool((info != 0).any()):
        rho = spectral_radius(R)
        if bool((rho >= 1).any()):
            idx = tuple(int(i) for i in (rho >= 1).nonzero()[0]) if rho.ndim else ()
            raise UnstableDynamicsError(rho[idx].item() if idx else rho.max().item(), idx)
        smax = torch.linalg.matrix_norm(R.detach(), ord=2).max().item()
        raise ValueError(f"1 - R R^T must be positive definite for Eq. 25, but the largest singular value "
                         f"of R is {smax:.6g} >= 1 (R is not normal; use predictive_information)")
    return -torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
