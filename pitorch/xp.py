"""The backend namespace the per-step formulas are written over: the few operations they need, for NumPy arrays
and for torch tensors.

A formula such as TiPI's step (:func:`pitorch.optim.tipi_update.tipi_core`) or DEP's matrix
(:func:`pitorch.optim.dep.dep_core`) is written once, as a function of ``xp`` and its arrays. Products, sums,
indexing and the arithmetic operators are those that NumPy arrays and torch tensors share (``@``, ``.mT``,
``.sum(-1)``, ``x[..., None, :]``); what the two spell differently, or where NumPy's general function costs ten
times the call it needs on a 2 × 2 matrix, is here:

* :data:`NUMPY`, for one small learner on the CPU, on NumPy views of the tensors' memory (:mod:`pitorch.small`
  says when a problem is small): ``solve`` is ``numpy.linalg.solve``, ``clip`` is ``minimum``/``maximum``;
* :data:`TORCH`, for everything else: populations, other devices, large problems.

Leading dimensions are members in both, so one learner is P = 1 of the same code (NumPy's backend runs it
without the leading 1). :func:`backend` gives the namespace of an implementation's name (an optimizer's or a
module's ``impl``, ``"numpy"`` or ``"torch"``).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .checks import all_finite, cached_eye

__all__ = ["NUMPY", "TORCH", "backend", "Backend", "affine", "matmul"]


def matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a @ b. Two 3-D tensors of one batch size, a population's (P, …) stacks (P = 1 for a single run), go to
    ``torch.bmm`` directly: ``torch.matmul`` reaches the same kernel for them after its own broadcasting and
    reshaping, which costs more than the product itself for small matrices (4.1 against 1.4 µs for (1, 2, 2)
    factors on a CPU). The same numbers, and the same gradients."""
    if a.ndim == 3 and b.ndim == 3 and a.shape[0] == b.shape[0]:
        return torch.bmm(a, b)
    return a @ b


def affine(x: torch.Tensor, M: torch.Tensor, add: torch.Tensor | None = None) -> torch.Tensor:
    """x Mᵀ (+ add) for a batch x of shape (…, B, k) and M of shape (…, j, k); returns (…, B, j), stored
    batch-last.

    Computed as (M xᵀ)ᵀ: when x is stored batch-last (xᵀ contiguous, as every batch this package's worlds and
    controllers return) this is one wide matrix product, 3-6× faster than ``x @ M.mT`` at B = 4096, n ≤ 8 on
    a CPU, where a GEMM with an inner dimension of 2-8 is slow. Leading dimensions are members: (P, B, k)
    against (P, j, k) is one batched wide product, and a single learner's (1, B, k) costs what its (B, k) does.
    ``add`` (…, B, j) is added in the same call. Differentiable.
    """
    if x.ndim == 2 and M.ndim == 2:
        return (M @ x.mT).mT if add is None else torch.addmm(add.mT, M, x.mT).mT
    if x.ndim == 3 and M.ndim in (2, 3):
        # one kernel whatever x's layout (a row-major x, e.g. a state restored from a checkpoint, is made batch-last
        # first): the same numbers to the last bit, so that a resumed run is the uninterrupted one
        xt = x.mT if x.mT.is_contiguous() else x.mT.contiguous()
        M3 = M if M.ndim == 3 else M.expand(x.shape[0], *M.shape)
        return (M3 @ xt).mT if add is None else torch.baddbmm(add.mT, M3, xt).mT
    out = x @ M.mT
    return out if add is None else out + add


class Backend:
    """The operations of one backend (:data:`NUMPY` or :data:`TORCH`); ``name`` is the implementation's name.

    * ``tanh``, ``zeros_like``, ``eye(m, n, like)``, ``concat(arrays, axis)``;
    * ``clip(x, r)``: each element to [−r, r], r = inf leaves x unchanged, NaN stays NaN;
    * ``solve(A, B)``: X with A X = B (an LU solve), ``torch.linalg.LinAlgError`` for a singular A;
    * ``row_norm(x)``: the Euclidean norm of each row, keeping the last axis;
    * ``affine(x, M, add=None)``: x Mᵀ (+ add) (torch's batch-last product, :func:`affine`);
    * ``matmul(a, b)``: a @ b (for torch, :func:`matmul`: a stack of members' products without torch's reshaping);
    * ``axpy(y, x, alpha)``: y ← y + α x in place; ``addmm(D, X, Y, beta, alpha)``: β D + α X Y;
    * ``lag_sum(mu, past)``: Σ over the lags and rows of mu pastᵀ (DEP's correlation);
    * ``push(window, new)``: a lag-first window moved one lag back in place, ``new`` written at lag 0;
    * ``like(x, ref)``: x in ref's dtype (and device);
    * ``all_finite(x)`` and ``within(x, limit)``: host-side checks, a bool.
    """

    name: str

    def __repr__(self) -> str:
        return f"pitorch.xp.{self.name.upper()}"

    def __reduce__(self):            # a copy or a pickle is the module's own namespace
        return (backend, (self.name,))


class _NumPy(Backend):
    name = "numpy"
    matmul = staticmethod(np.matmul)
    tanh = staticmethod(np.tanh)
    zeros_like = staticmethod(np.zeros_like)

    def __init__(self):
        self._eye: dict = {}

    @staticmethod
    def clip(x: np.ndarray, r: float) -> np.ndarray:
        """Each element to [−r, r] (r = inf: unchanged); NaN stays NaN, as with ``torch.clamp``."""
        return x if math.isinf(r) else np.minimum(np.maximum(x, -r), r)

    @staticmethod
    def solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
        """X with A X = B, A (…, n, n), B (…, n, k): ``numpy.linalg.solve``, LAPACK's LU solve ``gesv`` as
        torch.linalg.solve's. ``torch.linalg.LinAlgError`` for a singular A. (SciPy's ``gesv`` is 5 µs faster for
        one small system, but importing ``scipy.linalg`` costs 0.1-0.2 s, inside a run's first rule step.)"""
        try:
            return np.linalg.solve(A, B)
        except np.linalg.LinAlgError as e:
            raise torch.linalg.LinAlgError(str(e)) from None

    def eye(self, m: int, n: int, like: np.ndarray) -> np.ndarray:
        """eye(m, n) in ``like``'s dtype: one read-only array per shape and dtype, made once."""
        key = (m, n, like.dtype)
        x = self._eye.get(key)
        if x is None:
            x = self._eye[key] = np.eye(m, n, dtype=like.dtype)
            x.flags.writeable = False
        return x

    @staticmethod
    def concat(arrays, axis: int = 0) -> np.ndarray:
        return np.concatenate(arrays, axis)

    @staticmethod
    def row_norm(x: np.ndarray) -> np.ndarray:
        """The Euclidean norm of each row (…, m, n) → (…, m, 1)."""
        return np.sqrt(np.add.reduce(x * x, -1, keepdims=True))

    @staticmethod
    def affine(x: np.ndarray, M: np.ndarray, add=None) -> np.ndarray:
        """x Mᵀ (+ add)."""
        return x @ M.mT if add is None else x @ M.mT + add

    @staticmethod
    def axpy(y: np.ndarray, x, alpha: float) -> None:
        """y ← y + α x in place."""
        y += alpha * x

    @staticmethod
    def addmm(D: np.ndarray, X: np.ndarray, Y: np.ndarray, beta: float, alpha: float) -> np.ndarray:
        """β D + α X Y."""
        return beta * D + alpha * (X @ Y)

    @staticmethod
    def lag_sum(mu: np.ndarray, past: np.ndarray) -> np.ndarray:
        """Σ over the lags k and rows b of mu[k, …, b] past[k, …, b]ᵀ, (K, …, B, m) × (K, …, B, n) → (m, n): one
        product over the K·B rows (one learner: a leading member dimension must be 1)."""
        return mu.reshape(-1, mu.shape[-1]).T @ past.reshape(-1, past.shape[-1])

    @staticmethod
    def push(window: np.ndarray, new) -> None:
        """Move the window (lag-first: ``window[0]`` is now) one lag back in place and write ``new`` at lag 0."""
        window[1:] = window[:-1]        # an overlapping copy, which NumPy handles
        window[0] = new

    @staticmethod
    def like(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """x in ``ref``'s dtype."""
        return x.astype(ref.dtype, copy=False)

    # the reductions as ufunc reductions, which is what ndarray.all and ndarray.max call, without their Python
    # wrappers (numpy._core._methods): these run several times a step

    @staticmethod
    def all_finite(x: np.ndarray) -> bool:
        return bool(np.logical_and.reduce(np.isfinite(x), axis=None))

    @staticmethod
    def within(x: np.ndarray, limit: float) -> bool:
        """Whether every element is finite and within ±limit (NaN fails the comparison)."""
        return bool(np.maximum.reduce(np.abs(x), axis=None) <= limit)


class _Torch(Backend):
    name = "torch"
    tanh = staticmethod(torch.tanh)
    zeros_like = staticmethod(torch.zeros_like)

    @staticmethod
    def clip(x: torch.Tensor, r: float) -> torch.Tensor:
        return x if math.isinf(r) else x.clamp(-r, r)

    @staticmethod
    def solve(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
        return torch.linalg.solve(A, B)

    @staticmethod
    def eye(m: int, n: int, like: torch.Tensor) -> torch.Tensor:
        """eye(m, n) in ``like``'s dtype and on its device, from :func:`pitorch.checks.cached_eye` (the formulas only
        read it)."""
        return cached_eye(m, like.dtype, like.device, cols=n)

    @staticmethod
    def concat(arrays, axis: int = 0) -> torch.Tensor:
        return torch.cat(arrays, axis)

    @staticmethod
    def row_norm(x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(x, dim=-1, keepdim=True)

    affine = staticmethod(affine)
    matmul = staticmethod(matmul)

    @staticmethod
    def axpy(y: torch.Tensor, x, alpha: float) -> None:
        y.add_(x, alpha=alpha)

    @staticmethod
    def addmm(D: torch.Tensor, X: torch.Tensor, Y: torch.Tensor, beta: float, alpha: float) -> torch.Tensor:
        return (torch.addmm if X.ndim == 2 else torch.baddbmm)(D, X, Y, beta=beta, alpha=alpha)

    @staticmethod
    def lag_sum(mu: torch.Tensor, past: torch.Tensor) -> torch.Tensor:
        """Σ over the lags k and rows b of mu[k, …, b] past[k, …, b]ᵀ → (…, m, n), per member."""
        return torch.einsum("k...bi,k...bj->...ij", mu, past)

    @staticmethod
    def push(window: torch.Tensor, new) -> None:
        if window.shape[0] > 1:
            window[1:] = window[:-1].clone()   # torch refuses an overlapping copy
        window[0] = new

    @staticmethod
    def like(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        return x.to(dtype=ref.dtype, device=ref.device)

    all_finite = staticmethod(all_finite)

    @staticmethod
    def within(x: torch.Tensor, limit: float) -> bool:
        # one reduction in the batch's own layout (a batch-last (…, B, n) is read as its contiguous transpose)
        lo, hi = torch.aminmax(x.mT if x.ndim >= 2 and x.mT.is_contiguous() else x)
        return bool((lo >= -limit) & (hi <= limit))


NUMPY = _NumPy()
"""NumPy arrays (one small learner on the CPU, on views of the tensors' memory)."""
TORCH = _Torch()
"""torch tensors (any members, any device)."""


def backend(name: str) -> Backend:
    """The namespace of an implementation's name, ``"numpy"`` or ``"torch"``."""
    if name == "numpy":
        return NUMPY
    if name == "torch":
        return TORCH
    raise ValueError(f"Invalid impl: {name!r} (expected 'numpy' or 'torch')")
