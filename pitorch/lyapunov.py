r"""The discrete Lyapunov equation Σ = R Σ Rᵀ + D (Eq. 14), batched and differentiable.

Σ is the stationary covariance of the linear loop s_{t+1} = R s_t + ξ, ξ ~ N(0, D) (Eq. 9, 13):

.. math::
    \Sigma = \sum_{k=0}^\infty R^k D R^{k\top}.

Two solvers, both batched over leading dimensions and on any device:

* ``"doubling"`` (Smith's iteration): A₀ = R, S₀ = D; S_{j+1} = S_j + A_j S_j A_jᵀ, A_{j+1} = A_j². After j steps
  S holds the first 2ʲ terms of Eq. 13. It stops when every ‖A_j‖_F⁴ is below machine epsilon, which bounds
  the remainder A_{j+1} Σ A_{j+1}ᵀ by eps relative (one step fewer than waiting for A_j itself to vanish); an
  element whose A_j does not vanish within :func:`max_doubling_steps` has spectral radius ≥ 1 and raises
  :class:`UnstableDynamicsError`. O(n³) per step: 9 steps at ρ = 0.95, 15 at ρ = 0.999.
* ``"kronecker"``: vec Σ = (1 − R ⊗ R)⁻¹ vec D, a direct solve of an n² × n² system, O(n⁶): only for small n.
* ``"closed"`` (the default for n ≤ 2): Cramer's rule on the three unknowns of the symmetric 2 × 2 Σ, with
  the closed-form 2 × 2 spectral radius as the stability check — 15× the doubling at n = 2, B = 4096.

The backward pass is the adjoint equation, not an unrolled graph: with Ḡ = ∂L/∂Σ solve Λ = Rᵀ Λ R + Ḡ with
the same solver; then ∂L/∂D = Λ and ∂L/∂R = Λ R Σᵀ + Λᵀ R Σ (= (Λ + Λᵀ) R Σ for symmetric Σ). The backward is
itself built from differentiable operations, so second derivatives work too. ``torch.func.grad`` works;
``vmap``, ``jvp`` and ``jacfwd`` do not (the iteration stops on a data-dependent test and the function has
no forward-mode rule): batch with leading dimensions instead, which is what the solver is built for.
"""

from __future__ import annotations

import math

import torch

from .checks import as_matrix, broadcast_shapes, check_finite, check_psd, common_dtype
from .stability import UnstableDynamicsError, spectral_radius

__all__ = ["lyapunov", "max_doubling_steps", "KRONECKER_MAX_N"]

def max_doubling_steps(dtype: torch.dtype) -> int:
    """Doubling steps before an element is declared unstable: ⌈log2(0.4/eps)⌉ (51 in float64, 22 in float32).

    2^N series terms reach machine precision for any ρ < 1 − 40/2^N, i.e. ρ up to 1 − 2e-14 in float64 and
    1 − 1e-5 in float32; closer to 1 the covariance is not representable in that precision anyway.
    """
    return math.ceil(math.log2(0.4 / torch.finfo(dtype).eps))

KRONECKER_MAX_N = 8
"""Largest n accepted by the O(n⁶) Kronecker solver."""


BATCH_LAST_MAX_N = 6
"""Up to this n a batched doubling keeps the batch as the last dimension (broadcast multiply and sum instead
of batched matmul): 1.3-2× faster for 3 ≤ n ≤ 6 at B = 4096 (``python -m benchmarks``); at n = 8 bmm wins."""


def _mm_last(X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """X @ Y for (n, k, B) and (k, p, B) tensors with the batch last."""
    return (X.unsqueeze(2) * Y.unsqueeze(0)).sum(1)


def _doubling(R: torch.Tensor, D: torch.Tensor, steps: int | None = None) -> tuple[torch.Tensor, int, torch.Tensor]:
    """Smith doubling. Returns (Σ, steps taken, converged mask over the batch).

    Step j adds A_j S_j A_jᵀ to S (S then holds 2^{j+1} terms of Eq. 13); the remainder is A_{j+1} Σ A_{j+1}ᵀ with
    ‖A_{j+1}‖₂ ≤ ‖A_j‖_F², so ‖Σ − S‖₂ ≤ ‖A_j‖_F⁴ ‖Σ‖₂ and the iteration stops as soon as ‖A_j‖_F⁴ < eps for every
    element, before the last squaring. With ``steps`` given, exactly that many S-updates are made, unchecked
    (the adjoint solve reuses the forward's count)."""
    n = R.shape[-1]
    batch = R.shape[:-2]
    batch_last = len(batch) > 0 and n <= BATCH_LAST_MAX_N
    if batch_last:
        A = R.reshape(-1, n, n).permute(1, 2, 0).contiguous()
        S = D.reshape(-1, n, n).permute(1, 2, 0).contiguous()
    else:
        A, S = R, D
    eps = torch.finfo(R.dtype).eps
    converged = torch.ones(batch, dtype=torch.bool, device=R.device)
    limit = max_doubling_steps(R.dtype) if steps is None else steps
    taken = 0
    for j in range(limit):
        if batch_last:
            S = S + _mm_last(_mm_last(A, S), A.transpose(0, 1))
        else:
            S = S + A @ S @ A.mT
        taken += 1
        if steps is None:
            size = (A * A).sum(dim=(0, 1)).reshape(batch) if batch_last else (A * A).sum(dim=(-2, -1))
            converged = size * size < eps
            # diverged: A_j overflowed. An unstable element gets there within a few squarings of any large size;
            # a stable one far from normal may have huge, yet finite, powers and still converge (Sigma ~ 1e120)
            diverged = ~torch.isfinite(size)
            if bool((converged | diverged).all()):
                break
        if j + 1 < limit:
            A = _mm_last(A, A) if batch_last else A @ A
    if batch_last:
        S = S.permute(2, 0, 1).reshape(*batch, n, n)
    return S, taken, converged


def _kronecker(R: torch.Tensor, D: torch.Tensor) -> torch.Tensor:
    n = R.shape[-1]
    K = torch.einsum("...ik,...jl->...ijkl", R, R).reshape(*R.shape[:-2], n * n, n * n)
    eye = torch.eye(n * n, dtype=R.dtype, device=R.device)
    vec = torch.linalg.solve(eye - K, D.reshape(*D.shape[:-2], n * n, 1))
    return vec.reshape(D.shape)


def _det3(m):
    (a, b, c), (d, e, f), (g, h, i) = m
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def _closed(R: torch.Tensor, D: torch.Tensor) -> torch.Tensor:
    """Closed-form solve for n ≤ 2 with D read as symmetric: n = 1, σ = d / (1 − r²); n = 2, the three unknowns
    (σ11, σ12, σ22) of Σ − R Σ Rᵀ = D by Cramer's rule — elementwise over the batch, no LAPACK call."""
    if R.shape[-1] == 1:
        return D / (1 - R * R)
    a, b, c, d = R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1]
    y = (D[..., 0, 0], 0.5 * (D[..., 0, 1] + D[..., 1, 0]), D[..., 1, 1])
    M = [[1 - a * a, -2 * a * b, -b * b],
         [-a * c, 1 - a * d - b * c, -b * d],
         [-c * c, -2 * c * d, 1 - d * d]]
    det = _det3(M)
    x = []
    for k in range(3):
        Mk = [[y[r] if j == k else M[r][j] for j in range(3)] for r in range(3)]
        x.append(_det3(Mk) / det)
    s11, s12, s22 = x
    return torch.stack([torch.stack([s11, s12], -1), torch.stack([s12, s22], -1)], -2)


class _Lyapunov(torch.autograd.Function):
    """Σ = R Σ Rᵀ + D with the adjoint backward. Inputs are already validated and broadcast.

    Returns (Σ, converged): ``converged`` marks the batch elements whose doubling iteration reached machine
    precision (all True for the Kronecker solve; the caller checks the spectral radius there).
    """

    @staticmethod
    def forward(R, D, method, steps):
        if method in ("kronecker", "closed"):
            S = _kronecker(R, D) if method == "kronecker" else _closed(R, D)
            converged = torch.ones(R.shape[:-2], dtype=torch.bool, device=R.device)
            taken = 0
        else:
            S, taken, converged = _doubling(R, D, steps)
        return S, converged, taken

    @staticmethod
    def setup_context(ctx, inputs, output):
        R, _, method, _ = inputs
        S, converged, taken = output
        ctx.method, ctx.steps = method, taken
        ctx.save_for_backward(R, S)
        ctx.mark_non_differentiable(converged)

    @staticmethod
    def backward(ctx, grad_sigma, _grad_converged, _grad_taken):
        R, S = ctx.saved_tensors
        if ctx.method == "closed":   # it reads D as symmetric: its gradient is that of Σ(R, sym D), sym Λ
            grad_sigma = 0.5 * (grad_sigma + grad_sigma.mT)
        # adjoint equation Λ = Rᵀ Λ R + Ḡ, solved by the same (differentiable) function, same step count
        Lam, _, _ = _Lyapunov.apply(R.mT, grad_sigma, ctx.method, ctx.steps)
        grad_R = grad_D = None
        if ctx.needs_input_grad[0]:
            grad_R = Lam @ R @ S.mT + Lam.mT @ R @ S
        if ctx.needs_input_grad[1]:
            grad_D = Lam
        return grad_R, grad_D, None, None


def lyapunov(R, D, *, method: str = "auto", check: bool = True) -> torch.Tensor:
    r"""Stationary covariance Σ solving Σ = R Σ Rᵀ + D (Eq. 14; the series Eq. 13).

    Args:
        R: closed-loop operator, shape (..., n, n), spectral radius < 1 (Eq. 10: R = T + V C).
        D: noise covariance, symmetric positive semi-definite, shape (..., n, n) broadcastable against R
            (Eq. 9: D = D1 + V D2 Vᵀ, singular when D1 = 0 and there are fewer motors than sensors). Σ exists
            for every such D when ρ(R) < 1; it is singular where the noise does not reach every direction.
        method: ``"doubling"``, ``"kronecker"`` (n ≤ 8 only), ``"closed"`` (n ≤ 2: Cramer's rule on the three
            unknowns of a symmetric 2 × 2 Σ, elementwise over the batch) or ``"auto"`` (closed for n ≤ 2, doubling
            otherwise; see ``python -m benchmarks`` for the measurement behind the choice).
        check: validate D (symmetric positive semi-definite) and R (finite). The spectral radius is always
            checked: the doubling iteration detects it for free, the Kronecker path computes it.

    Returns:
        Σ with the broadcast batch shape of R and D, differentiable in both (adjoint backward).

    Raises:
        UnstableDynamicsError: some batch element of R has spectral radius ≥ 1.
        ValueError: wrong shapes, non-floating or non-finite input, D not symmetric positive semi-definite
            (an indefinite or non-symmetric D).

    Examples:
        >>> import torch, pitorch
        >>> R = 0.9 * pitorch.rotation(torch.tensor(1.0, dtype=torch.float64))
        >>> S = pitorch.lyapunov(R, torch.eye(2, dtype=torch.float64))
        >>> torch.allclose(S, torch.eye(2, dtype=torch.float64) / (1 - 0.81))
        True
    """
    R = as_matrix(R, "R")
    D = as_matrix(D, "D")
    if method not in ("auto", "doubling", "kronecker", "closed"):
        raise ValueError(f"method must be 'auto', 'doubling', 'kronecker' or 'closed', got {method!r}")
    n = R.shape[-1]
    if D.shape[-1] != n:
        raise ValueError(f"D must have shape (..., {n}, {n}) to match R of shape {tuple(R.shape)}, "
                         f"got {tuple(D.shape)}")
    if R.device != D.device:
        raise ValueError(f"R and D must be on the same device, got {R.device} and {D.device}")
    try:
        batch = broadcast_shapes(R.shape[:-2], D.shape[:-2])
    except ValueError as exc:
        raise ValueError(f"the batch shapes of R {tuple(R.shape[:-2])} and D {tuple(D.shape[:-2])} "
                         f"do not broadcast") from exc
    if check:   # in the inputs' own dtypes, so that a float32 D is judged by float32 rounding
        check_finite(R, "R")
        check_finite(D, "D")
        check_psd(D, "D")
    dtype = common_dtype(R, D)
    R = R.to(dtype).expand(*batch, n, n)
    D = D.to(dtype)
    D = (0.5 * (D + D.mT)).expand(*batch, n, n)
    if method == "auto":
        method = "closed" if n <= 2 else "doubling"
    if method == "closed" and n > 2:
        raise ValueError(f"method='closed' is for n <= 2, got n = {n}; use method='doubling'")
    if method == "kronecker" and n > KRONECKER_MAX_N:
        raise ValueError(f"method='kronecker' solves an n^2 x n^2 system and is limited to n <= "
                         f"{KRONECKER_MAX_N}, got n = {n}; use method='doubling'")
    if method in ("kronecker", "closed"):
        rho = spectral_radius(R)   # closed form for n <= 2, batched eigenvalues otherwise
        _raise_if_unstable(rho, rho < 1)
    if torch.is_grad_enabled() and (R.requires_grad or D.requires_grad):
        S, converged, _ = _Lyapunov.apply(R, D, method, None)
    else:   # no graph to record: the same forward without autograd.Function's dispatch (~0.1 ms a call)
        S, converged, _ = _Lyapunov.forward(R, D, method, None)
    if not bool(converged.all()):
        _raise_if_unstable(spectral_radius(R), converged, max_doubling_steps(R.dtype), S)
    if not bool(torch.isfinite(S).all()):
        _raise_if_unstable(spectral_radius(R), torch.isfinite(S).all(-1).all(-1), None, S)
    return S


def _raise_if_unstable(rho: torch.Tensor, ok: torch.Tensor, steps: int | None = None, S=None) -> None:
    if bool(ok.all()):
        return
    bad = (~ok).nonzero()
    idx = tuple(int(i) for i in bad[0]) if bad.numel() else ()
    value = rho[idx].item() if rho.ndim else rho.item()
    if value != value:
        raise ValueError("R must be finite, but " + (f"its batch element {idx} holds" if idx else "it holds")
                         + " NaN or inf")
    close = steps is not None and value > 1 - 64 / 2.0 ** steps
    if value < 1 and not close:
        # stable, yet the series did not converge: ‖R^k‖ grows by many orders before it decays (R far from
        # normal) and Σ, or the iteration, overflows this precision
        raise ValueError(f"R has spectral radius {value:.6g} < 1, but its stationary covariance Sigma is not "
                         f"representable in {rho.dtype if S is None else S.dtype} (the powers R^k grow by many "
                         f"orders of magnitude before they decay: R is far from normal)"
                         + (f" at batch index {idx}" if idx else ""))
    raise UnstableDynamicsError(value, idx, doubling_steps=steps)
