r"""Metrics on matrix space, each with one job: turn the Euclidean gradient into the gradient under the metric.

The class of the paper's appendix (Eq. 72, 73): for strictly positive H(p) and G(p),

.. math::
    g_p(X, Y) = \operatorname{Tr}(G X^\top H Y), \qquad \operatorname{grad}_g f = H^{-1} (\nabla f) G^{-1}.

Members:

* :class:`Euclidean` — H = G = 1: the naive rule (Eq. 36, 38).
* :class:`Pullback` — the pull-back of the Euclidean metric on R-space under C ↦ R = V C + T (Eq. 65-71):
  H = VᵀV, G = 1, so grad = (VᵀV)⁻¹ ∇ = V⁻¹ ∂K/∂R for square V: the consistent rule (Eq. 43, 44).
* :class:`RightInvariant` — Amari's right-invariant metric on GL(n): H = 1, G = W⁻¹W⁻ᵀ, grad = ∇ WᵀW.
* :class:`TwoSided` — any fixed or point-dependent H, G.

Vector parameters (shape (m,)) are treated as columns, so a Pullback metric also preconditions a bias h.
All inverses are linear solves.

Leading dimensions are members: a factor stacked (P, …, …) — a Pullback's response V of shape (P, n, m) —
gives each member k of a stacked parameter (P, m, n) or (P, m) its own gradient H_k⁻¹ ∇_k G_k⁻¹.
"""

from __future__ import annotations

import torch

from .checks import check_finite

__all__ = ["Metric", "Euclidean", "TwoSided", "Pullback", "RightInvariant", "SingularMetricError", "resolve"]


class SingularMetricError(ValueError):
    """The metric is degenerate at this point (e.g. the response V of a Pullback metric is singular)."""


def resolve(x, name: str) -> torch.Tensor:
    """A matrix (n, m), or a stack (P, n, m) of one per member, given as a tensor or as a zero-argument callable
    (e.g. ``lambda: model.V``, read at every step), checked (floating, finite) and detached; ValueError naming
    ``name`` otherwise."""
    value = x() if callable(x) else x
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name} must be a tensor or a zero-argument callable returning one, got "
                         f"{type(value).__name__}")
    if not value.is_floating_point():
        raise ValueError(f"{name} must have a floating dtype, got {value.dtype}")
    if value.ndim not in (2, 3):
        raise ValueError(f"{name} must be a matrix, or a stack of matrices (P, ·, ·) one per member, got shape "
                         f"{tuple(value.shape)}")
    check_finite(value, name)
    return value.detach()


def _as_columns(grad: torch.Tensor, lead: int = 0) -> tuple[torch.Tensor, bool]:
    """The gradient as (…, rows, columns), a vector (…, m) as one column; ``lead`` leading member dimensions."""
    if grad.ndim == 1 + lead:
        return grad.unsqueeze(-1), True
    if grad.ndim != 2 + lead:
        raise ValueError(f"matrix metrics act on matrix or vector parameters, got shape {tuple(grad.shape)}")
    return grad, False


class Metric:
    """A metric on parameter space; :meth:`gradient` maps ∇f (Euclidean) to grad_g f."""

    def gradient(self, egrad: torch.Tensor, param: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Euclidean(Metric):
    """⟨X, Y⟩ = Tr XᵀY: the gradient is the Euclidean one (the paper's naive rule, Eq. 36, 38)."""

    def gradient(self, egrad, param):
        return egrad


class TwoSided(Metric):
    r"""g(X, Y) = Tr(G Xᵀ H Y) with H, G symmetric positive definite (Eq. 72); grad = H⁻¹ ∇ G⁻¹ (Eq. 73).

    Args:
        H: left factor (rows of the parameter), a tensor or a callable ``H(param)``; None means 1.
        G: right factor (columns of the parameter), a tensor or a callable ``G(param)``; None means 1.
    """

    def __init__(self, H=None, G=None):
        self.H, self.G = H, G

    def _factor(self, F, param, name):
        if F is None:
            return None
        value = F(param) if callable(F) else F
        return resolve(value, name)

    def left(self, param):
        return self._factor(self.H, param, "H")

    def right(self, param):
        return self._factor(self.G, param, "G")

    def gradient(self, egrad, param):
        H, G = self.left(param), self.right(param)
        if H is None and G is None:   # the Euclidean metric, for one learner or a stack of members
            return egrad
        lead = max((F.ndim - 2 for F in (H, G) if F is not None), default=0)   # a stacked factor: members
        X, vector = _as_columns(egrad, lead)
        rows, cols = X.shape[-2:]
        if H is not None:
            if H.shape[-2:] != (rows, rows) or (lead and H.shape[:-2] != X.shape[:-2]):
                want = (*X.shape[:-2], rows, rows)
                raise ValueError(f"H must have shape {want} for a parameter of shape {tuple(param.shape)}, got "
                                 f"{tuple(H.shape)}")
            X = torch.linalg.solve(H.to(X.dtype), X)
        if G is not None:
            if vector:
                raise ValueError("a right factor G needs a matrix parameter, got a vector")
            if G.shape[-2:] != (cols, cols) or (lead and G.shape[:-2] != X.shape[:-2]):
                want = (*X.shape[:-2], cols, cols)
                raise ValueError(f"G must have shape {want} for a parameter of shape {tuple(param.shape)}, got "
                                 f"{tuple(G.shape)}")
            X = torch.linalg.solve(G.to(X.dtype), X.mT).mT  # X G⁻¹ with G symmetric
        return X.squeeze(-1) if vector else X


class Pullback(TwoSided):
    r"""Pull-back of the Euclidean metric of R-space under C ↦ R = V C + T (Eq. 65-71): g(X, Y) = Tr(Xᵀ VᵀV Y).

    grad_g = (VᵀV)⁻¹ ∇ (least-squares form for V with more sensors than motors); for square V this is
    V⁻¹ ∂K/∂R, so that ΔR = V ΔC equals the R-space gradient (Eq. 42-44, 69).

    Args:
        response: V, shape (n_sensors, n_motors), or a zero-argument callable returning the current V
            (e.g. ``lambda: model.V`` for a learned forward model).
        regularization: δ ≥ 0; use (VᵀV + δ 1)⁻¹. With δ = 0 a singular V raises SingularMetricError.
        rcond: V counts as singular when the Cholesky factorization of VᵀV fails or its smallest pivot is
            ≤ rcond times its largest (the pivots are |diag R| of V = QR, which bound σ_min(V) from above and
            σ_max(V) from below); only checked when δ = 0.
    """

    def __init__(self, response, regularization: float = 0.0, rcond: float = 1e-10):
        if not (isinstance(regularization, (int, float)) and regularization >= 0):
            raise ValueError(f"Invalid regularization: {regularization}")
        if not (isinstance(rcond, (int, float)) and 0 <= rcond < 1):
            raise ValueError(f"Invalid rcond: {rcond}")
        super().__init__(H=None, G=None)
        self.response, self.regularization, self.rcond = response, float(regularization), float(rcond)

    def left(self, param):
        """H = VᵀV (+ δ 1), of each member for a stacked V (P, n, m) and parameter (P, m, …)."""
        V = resolve(self.response, "response V")
        m = V.shape[-1]
        if V.ndim == 3:
            P = V.shape[0]
            if param.ndim not in (2, 3) or param.shape[0] != P or param.shape[1] != m:
                raise ValueError(f"response V of shape {tuple(V.shape)} does not fit a stacked parameter of shape "
                                 f"{tuple(param.shape)}: V must have shape (P = {param.shape[0]}, n, m = "
                                 f"{param.shape[1] if param.ndim > 1 else '?'})")
        elif param.shape[0] != m:
            raise ValueError(f"response V of shape {tuple(V.shape)} does not fit a parameter of shape "
                             f"{tuple(param.shape)}: V must have {param.shape[0]} columns (one per motor)")
        if V.shape[-2] < m and self.regularization == 0:
            raise SingularMetricError(f"response V of shape {tuple(V.shape)} has fewer sensors than motors: "
                                      f"V^T V is singular; set regularization > 0")
        H = V.mT @ V
        if self.regularization:
            return H + self.regularization * torch.eye(m, dtype=H.dtype, device=H.device)
        # singular V <=> V^T V not positive definite: the Cholesky factorization says so at the cost of one small
        # factorization and one host synchronisation (the singular values are computed only for the message)
        L, info = torch.linalg.cholesky_ex(H)
        pivots = torch.diagonal(L, dim1=-2, dim2=-1)
        bad = (info != 0) | (pivots.amin(-1) <= self.rcond * pivots.amax(-1))
        if bool(bad.any()):
            if V.ndim == 3:
                k = int(bad.nonzero()[0, 0])
                raise SingularMetricError(f"response V of member {k} is singular (V^T V has no Cholesky factor "
                                          f"with pivots above rcond = {self.rcond:g} times the largest); set "
                                          f"regularization > 0")
            sv = torch.linalg.svdvals(V)
            raise SingularMetricError(f"response V is singular: smallest singular value {sv[-1].item():.3g}, "
                                      f"largest {sv[0].item():.3g} (V^T V has no Cholesky factor with pivots above "
                                      f"rcond = {self.rcond:g} times the largest); set regularization > 0 to use "
                                      f"(V^T V + delta 1)^-1")
        return H

    def __repr__(self):
        return f"Pullback(regularization={self.regularization:g})"


class RightInvariant(TwoSided):
    r"""Amari's right-invariant metric on GL(n): h(X, Y)_W = Tr(W⁻ᵀ Xᵀ Y W⁻¹); grad = ∇ WᵀW (Eq. 72, 73).

    H = 1, G(W) = W⁻¹W⁻ᵀ evaluated at the parameter W itself, so G⁻¹ = WᵀW and no solve is needed. A stack W
    of shape (P, n, n) is P members: each member k gets ∇_k W_kᵀW_k at its own W_k.
    """

    def gradient(self, egrad, param):
        if param.ndim not in (2, 3) or egrad.shape != param.shape or param.shape[-1] != param.shape[-2]:
            raise ValueError(f"RightInvariant needs a square matrix parameter (n, n), or a stack (P, n, n) of P "
                             f"members, got shape {tuple(param.shape)}")
        W = param.detach()
        return egrad @ W.mT @ W
