r"""Section 5: prototypes of library fixes, measured beside the library code they would replace.

Each prototype put a number on a recommended change, and all three were adopted; they stay as the measurement
behind those choices ("lib" in the table is the library as it is now):

* ``batch_last_doubling``: :func:`pitorch.lyapunov._doubling` with the batch as the *last* dimension for small
  n. torch's batched matmul on (B, n, n) with n ≤ 6 runs far below the machine's speed; the same products as
  broadcast multiply-and-sum over (n, n, B) tensors are several times faster. Measured by swapping the
  prototype in for ``_doubling`` (forward and adjoint backward both call it) inside ``predictive_information``.
* ``closed_form_2x2``: for n = 2 the Lyapunov equation is 3 linear equations in the 3 entries of the symmetric
  Σ; Cramer's rule on (B,) vectors, plus the closed-form 2 × 2 spectral radius for the stability check
  (:func:`pitorch.spectral_radius` already has it), gives the PI in a few dozen elementwise operations.
* ``tipi_matrix_free``: step 2 and 4 of TiPI apply L = A diag(g′) C + S to vectors; forming L for every robot
  and lag (a (τ, B, n, n) tensor) costs O(τ B n² m), applying it without forming it costs O(τ B n m).
"""

from __future__ import annotations

import contextlib
import importlib

import torch

import pitorch

from .linalg import random_problems
from .timing import interleaved, num_threads, ratio

__all__ = ["doubling_batch_last", "pi_2x2", "batch_last_doubling", "closed_form_2x2", "tipi_matrix_free",
           "BATCH_LAST_MAX_N"]

BATCH_LAST_MAX_N = 6
"""Largest n for which the prototype uses the batch-last layout (at n = 8 torch's bmm is faster here)."""


def _mm_last(X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """Batched X @ Y for (n, k, B) and (k, p, B) tensors (batch last): broadcast multiply, sum over k."""
    return (X.unsqueeze(2) * Y.unsqueeze(0)).sum(1)


def doubling_batch_last(R: torch.Tensor, D: torch.Tensor, steps: int | None = None):
    """Drop-in prototype of ``pitorch.lyapunov._doubling`` (same arguments and returns) for n ≤ 6."""
    lyap = importlib.import_module("pitorch.lyapunov")
    n = R.shape[-1]
    if n > BATCH_LAST_MAX_N or R.ndim < 3:
        return _ORIGINAL["_doubling"](R, D, steps)
    batch = R.shape[:-2]
    A = R.reshape(-1, n, n).permute(1, 2, 0).contiguous()
    S = D.reshape(-1, n, n).permute(1, 2, 0).contiguous()
    eps = torch.finfo(R.dtype).eps
    converged = torch.ones(A.shape[-1], dtype=torch.bool, device=R.device)
    taken = 0
    limit = lyap.max_doubling_steps(R.dtype) if steps is None else steps
    for _ in range(limit):
        S = S + _mm_last(_mm_last(A, S), A.transpose(0, 1))
        A = _mm_last(A, A)
        taken += 1
        if steps is None:
            size = A.abs().amax(dim=(0, 1))
            converged = size < eps
            diverged = ~torch.isfinite(size) | (size > 1e100)
            if bool((converged | diverged).all()):
                break
    S = S.permute(2, 0, 1).reshape(*batch, n, n)
    return S, taken, converged.reshape(batch)


_ORIGINAL: dict = {}


@contextlib.contextmanager
def _patched_doubling():
    lyap = importlib.import_module("pitorch.lyapunov")
    _ORIGINAL["_doubling"] = lyap._doubling
    lyap._doubling = doubling_batch_last
    try:
        yield
    finally:
        lyap._doubling = _ORIGINAL["_doubling"]


def pi_2x2(R: torch.Tensor, D: torch.Tensor) -> torch.Tensor:
    """I(S_{t+1}; S_t) for 2 × 2 R, D (..., 2, 2) in closed form (Cramer's rule on the symmetric Σ), τ = 1."""
    rho = pitorch.spectral_radius(R)
    if not bool((rho < 1).all()):
        raise pitorch.UnstableDynamicsError(rho.max().item())
    a, b, c, d = R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1]
    p, q, r = D[..., 0, 0], D[..., 0, 1], D[..., 1, 1]
    # (1 - R ⊗ R) restricted to symmetric Σ = [[x, y], [y, z]]: M (x, y, z) = (p, q, r)
    m11, m12, m13 = 1 - a * a, -2 * a * b, -b * b
    m21, m22, m23 = -a * c, 1 - (a * d + b * c), -b * d
    m31, m32, m33 = -c * c, -2 * c * d, 1 - d * d
    det = m11 * (m22 * m33 - m23 * m32) + m12 * (m23 * m31 - m21 * m33) + m13 * (m21 * m32 - m22 * m31)
    x = (p * (m22 * m33 - m23 * m32) + m12 * (m23 * r - q * m33) + m13 * (q * m32 - m22 * r)) / det
    y = (m11 * (q * m33 - m23 * r) + p * (m23 * m31 - m21 * m33) + m13 * (m21 * r - q * m31)) / det
    z = (m11 * (m22 * r - q * m32) + m12 * (q * m31 - m21 * r) + p * (m21 * m32 - m22 * m31)) / det
    return 0.5 * (torch.log(x * z - y * y) - torch.log(p * r - q * q))


def _fwd_bwd(fn, R, D):
    Rg = R.clone().requires_grad_(True)

    def run():
        Rg.grad = None
        fn(Rg, D).sum().backward()
        return Rg.grad

    return run


def batch_last_doubling(ns: list[int], B: int = 4096, *, repeats: int = 5, min_time: float = 0.02,
                        threads: int | None = None, seed: int = 0) -> dict:
    """predictive_information forward and forward + backward, library vs the batch-last doubling prototype."""
    rows = []
    with num_threads(threads):
        for n in ns:
            R, D = random_problems(n, B, seed + n)
            lib_f = pitorch.predictive_information(R, D)
            lib_fb = _fwd_bwd(pitorch.predictive_information, R, D)
            g_lib = lib_fb().clone()
            res_lib = interleaved({"fwd": lambda R=R, D=D: pitorch.predictive_information(R, D), "fwd_bwd": lib_fb},
                                  repeats=repeats, min_time=min_time)
            with _patched_doubling():
                new_f = pitorch.predictive_information(R, D)
                g_new = lib_fb().clone()
                res_new = interleaved({"fwd": lambda R=R, D=D: pitorch.predictive_information(R, D),
                                       "fwd_bwd": lib_fb}, repeats=repeats, min_time=min_time)
            rows.append({"n": n, "B": B,
                         "library_fwd": res_lib["fwd"].median, "prototype_fwd": res_new["fwd"].median,
                         "library_fwd_bwd": res_lib["fwd_bwd"].median, "prototype_fwd_bwd": res_new["fwd_bwd"].median,
                         "gain_fwd": ratio(res_lib["fwd"].median, res_new["fwd"].median),
                         "gain_fwd_bwd": ratio(res_lib["fwd_bwd"].median, res_new["fwd_bwd"].median),
                         "max_abs_diff_pi": float((lib_f - new_f).abs().max()),
                         "max_rel_diff_grad": float((g_lib - g_new).abs().max() / g_lib.abs().max())})
    return {"rows": rows}


def closed_form_2x2(batches: tuple[int, ...] = (1, 4096), *, repeats: int = 5, min_time: float = 0.02,
                    threads: int | None = None, seed: int = 0) -> dict:
    """The n = 2 closed form (with its stability check) against the library, forward and forward + backward.

    B = 1 is one unbatched (2, 2) problem, the training loop's case.
    """
    with num_threads(threads):
        return {"rows": [_closed_form_row(B, repeats, min_time, seed) for B in batches]}


def _closed_form_row(B: int, repeats: int, min_time: float, seed: int) -> dict:
    R, D = random_problems(2, B, seed + 2)
    if B == 1:
        R, D = R[0], D[0]
    ref = pitorch.predictive_information(R, D)
    got = pi_2x2(R, D)
    lib_fb = _fwd_bwd(pitorch.predictive_information, R, D)
    cf_fb = _fwd_bwd(pi_2x2, R, D)
    g_ref, g_got = lib_fb().clone(), cf_fb().clone()
    res = interleaved({"library_fwd": lambda: pitorch.predictive_information(R, D),
                       "prototype_fwd": lambda: pi_2x2(R, D), "library_fwd_bwd": lib_fb,
                       "prototype_fwd_bwd": cf_fb}, repeats=repeats, min_time=min_time)
    out = {"n": 2, "B": B, **{k: v.median for k, v in res.items()}}
    out["gain_fwd"] = ratio(out["library_fwd"], out["prototype_fwd"])
    out["gain_fwd_bwd"] = ratio(out["library_fwd_bwd"], out["prototype_fwd_bwd"])
    out["max_abs_diff_pi"] = float((ref - got).abs().max())
    out["max_rel_diff_grad"] = float((g_ref - g_got).abs().max() / g_ref.abs().max())
    return out


def tipi_matrix_free(n: int = 8, batches: tuple[int, ...] = (64, 4096), tau: int = 2, *, repeats: int = 5,
                     min_time: float = 0.02, threads: int | None = None, seed: int = 0) -> dict:
    """TiPI's steps 2 and 4 as written (form L per robot and lag, then matvec) vs matrix-free products."""
    g = torch.Generator().manual_seed(seed)
    with num_threads(threads):
        return {"rows": [_tipi_row(n, B, tau, g, repeats, min_time) for B in batches]}


def _tipi_row(n: int, B: int, tau: int, g: torch.Generator, repeats: int, min_time: float) -> dict:
    dt = torch.float64
    A = torch.eye(n, dtype=dt) + 0.1 * torch.randn(n, n, generator=g, dtype=dt)
    S = 0.05 * torch.eye(n, dtype=dt)
    C = torch.eye(n, dtype=dt) + 0.1 * torch.randn(n, n, generator=g, dtype=dt)
    gp = 1.05 - torch.tanh(torch.randn(tau, B, n, generator=g, dtype=dt)) ** 2
    xi = 0.1 * torch.randn(tau, B, n, generator=g, dtype=dt)
    du1 = torch.randn(B, n, generator=g, dtype=dt)

    def formed():   # steps 2 and 4 as LpzRobots writes them (the form tipi_update had before it went matrix-free)
        L = A @ (gp.unsqueeze(-1) * C) + S
        prev = xi[tau - 1]
        for lag in range(tau - 2, -1, -1):
            prev = (L[lag + 1] @ prev.unsqueeze(-1)).squeeze(-1) + xi[lag]
        du = [du1]
        for lag in range(2, tau):
            du.append((L[lag].mT @ du[-1].unsqueeze(-1)).squeeze(-1))
        return prev, du[-1]

    def matrix_free():   # L v = A (g' ⊙ (C v)) + S v;  Lᵀ u = Cᵀ (g' ⊙ (Aᵀ u)) + Sᵀ u
        prev = xi[tau - 1]
        for lag in range(tau - 2, -1, -1):
            prev = ((prev @ C.mT) * gp[lag + 1]) @ A.mT + prev @ S.mT + xi[lag]
        du = [du1]
        for lag in range(2, tau):
            u = du[-1]
            du.append(((u @ A) * gp[lag]) @ C + u @ S)
        return prev, du[-1]

    x, y = formed(), matrix_free()
    err = max(float((x[0] - y[0]).abs().max()), float((x[1] - y[1]).abs().max()))
    res = interleaved({"formed": formed, "matrix_free": matrix_free}, repeats=repeats, min_time=min_time)
    return {"n": n, "B": B, "tau": tau, "formed": res["formed"].median, "matrix_free": res["matrix_free"].median,
            "gain": ratio(res["formed"].median, res["matrix_free"].median), "max_abs_diff": err}
