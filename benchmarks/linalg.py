r"""Section 1: the batched closed-form PI against a loop over SciPy, plus the solver's side questions.

* ``pi_vs_scipy``: ``pitorch.predictive_information(R, D)`` (forward, and forward + backward in R) on a batch
  of B random stable problems, against what a user would write without pitorch: a Python loop over
  ``scipy.linalg.solve_discrete_lyapunov`` with ``numpy.linalg.slogdet``, and for the gradient the closed-form
  adjoint (one more SciPy solve per problem): with Ḡ = ½ Σ⁻¹, Λ = Rᵀ Λ R + Ḡ, ∂I/∂R = 2 Λ R Σ (τ = 1, where
  Σ_{t+1|t} = D does not depend on R). The baseline does no stability check (SciPy returns a number for an
  unstable R too); pitorch always checks. The results of both sides are compared (``max_abs_error``).
* ``stability_check``: what the exact spectral-radius check by batched eigenvalues (``pitorch.spectral_radius``)
  would cost beside the solve, which detects instability for free (the doubling iteration does not
  converge), and what the input validation (``check=True``) costs.
* ``doubling_vs_kronecker``: ``method="doubling"`` against ``method="kronecker"`` at small n, batched and for
  a single matrix (the training loop solves one n × n problem per step), forward and forward + backward.

The problems: R = ρ M / ρ(M) with M standard normal (non-normal) and ρ uniform in [0.3, 0.95]; D = 1 + W Wᵀ / n
with W standard normal; float64; τ = 1.
"""

from __future__ import annotations

import importlib

import numpy as np
import scipy.linalg
import torch

import pitorch

from .timing import interleaved, num_threads, ratio

__all__ = ["random_problems", "scipy_pi", "scipy_pi_and_grad", "pi_vs_scipy", "stability_check",
           "doubling_vs_kronecker"]

RHO_RANGE = (0.3, 0.95)


def random_problems(n: int, B: int, seed: int = 0, dtype: torch.dtype = torch.float64):
    """B random stable non-normal R (spectral radius uniform in RHO_RANGE) and SPD D, each (B, n, n)."""
    g = torch.Generator().manual_seed(seed)
    M = torch.randn(B, n, n, generator=g, dtype=torch.float64)
    rho = torch.linalg.eigvals(M).abs().amax(-1)
    target = RHO_RANGE[0] + (RHO_RANGE[1] - RHO_RANGE[0]) * torch.rand(B, generator=g, dtype=torch.float64)
    R = M * (target / rho)[:, None, None]
    W = torch.randn(B, n, n, generator=g, dtype=torch.float64)
    D = torch.eye(n, dtype=torch.float64) + W @ W.mT / n
    D = 0.5 * (D + D.mT)
    return R.to(dtype), D.to(dtype)


def scipy_pi(R: np.ndarray, D: np.ndarray) -> np.ndarray:
    """The natural loop: Σ_i from SciPy, I_i = ½ ln|Σ_i| − ½ ln|D_i| (Eq. 18, τ = 1)."""
    out = np.empty(R.shape[0])
    for i in range(R.shape[0]):
        S = scipy.linalg.solve_discrete_lyapunov(R[i], D[i])
        out[i] = 0.5 * (np.linalg.slogdet(S)[1] - np.linalg.slogdet(D[i])[1])
    return out


def scipy_pi_and_grad(R: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The loop with the closed-form adjoint gradient ∂I/∂R = 2 Λ R Σ, Λ = Rᵀ Λ R + ½ Σ⁻¹ (two SciPy solves)."""
    out = np.empty(R.shape[0])
    grad = np.empty_like(R)
    for i in range(R.shape[0]):
        S = scipy.linalg.solve_discrete_lyapunov(R[i], D[i])
        out[i] = 0.5 * (np.linalg.slogdet(S)[1] - np.linalg.slogdet(D[i])[1])
        Lam = scipy.linalg.solve_discrete_lyapunov(R[i].T, 0.5 * np.linalg.inv(S))
        grad[i] = 2.0 * Lam @ R[i] @ S
    return out, grad


def _torch_fns(R: torch.Tensor, D: torch.Tensor, method: str = "auto"):
    Rg = R.clone().requires_grad_(True)

    def fwd():
        return pitorch.predictive_information(R, D, method=method)

    def fwd_bwd():
        Rg.grad = None
        pitorch.predictive_information(Rg, D, method=method).sum().backward()
        return Rg.grad

    return fwd, fwd_bwd


def _doubling_steps(R: torch.Tensor, D: torch.Tensor) -> float:
    """Doubling steps the library's solver takes on this batch (NaN if its internals have changed)."""
    try:
        return float(importlib.import_module("pitorch.lyapunov")._doubling(R, D)[1])
    except Exception:  # noqa: BLE001 (a private helper: only a diagnostic)
        return float("nan")


def pi_vs_scipy(sizes: dict[int, int], *, baseline_max: int = 1024, threads: list[int] | None = None,
                other_threads_ns: list[int] | None = None, repeats: int = 5, min_time: float = 0.02,
                seed: int = 0) -> dict:
    """Times per batch (seconds) of pitorch and the SciPy loop, for each n with its batch size B.

    Args:
        sizes: {n: B}.
        baseline_max: the SciPy loop is timed on the first min(B, baseline_max) problems and scaled to B (its
            cost is linear in the number of problems: one Python iteration each).
        threads: torch thread counts to time pitorch at (the first one is the headline); default the current.
        other_threads_ns: the n at which the thread counts after the first are timed (None: every n).
        repeats, min_time: see :func:`benchmarks.timing.interleaved`.

    Returns:
        {"rows": [...]} with one row per n: B, the baseline subset k, median seconds per batch of
        ``torch_fwd``/``torch_fwd_bwd`` (per thread count), ``scipy_fwd``/``scipy_fwd_bwd`` (scaled to B), the
        speed-ups, backward/forward ratios and the agreement of the two sides.
    """
    threads = threads or [torch.get_num_threads()]
    rows = []
    for n, B in sizes.items():
        R, D = random_problems(n, B, seed + n)
        k = min(B, baseline_max)
        Rn, Dn = R[:k].numpy().copy(), D[:k].numpy().copy()
        fwd, fwd_bwd = _torch_fns(R, D)
        # agreement of the two sides (forward values and the adjoint gradient)
        ref, ref_grad = scipy_pi_and_grad(Rn[: min(k, 64)], Dn[: min(k, 64)])
        got = fwd()[: ref.shape[0]].numpy()
        got_grad = fwd_bwd()[: ref.shape[0]].numpy()
        row = {"n": n, "B": B, "baseline_k": k,
               "max_abs_error_pi": float(np.abs(got - ref).max()),
               "max_rel_error_grad": float(np.abs(got_grad - ref_grad).max() / np.abs(ref_grad).max()),
               "torch": {}}
        scale = B / k
        for i, th in enumerate(threads):
            if i > 0 and other_threads_ns is not None and n not in other_threads_ns:
                continue
            fns = {"fwd": fwd, "fwd_bwd": fwd_bwd}
            if i == 0:   # the baseline is timed interleaved with the headline thread count
                fns |= {"scipy_fwd": lambda a=Rn, b=Dn: scipy_pi(a, b),
                        "scipy_fwd_bwd": lambda a=Rn, b=Dn: scipy_pi_and_grad(a, b)}
            with num_threads(th):   # the other thread counts: fewer repeats (they can be very slow under load)
                res = interleaved(fns, repeats=repeats if i == 0 else max(2, (repeats + 1) // 2), min_time=min_time)
            if i == 0:
                row["scipy_fwd"] = res["scipy_fwd"].median * scale
                row["scipy_fwd_bwd"] = res["scipy_fwd_bwd"].median * scale
            row["torch"][str(th)] = {"fwd": res["fwd"].median, "fwd_bwd": res["fwd_bwd"].median,
                                     "raw": {k_: dict(v) for k_, v in res.items()}}
        # the floor of the doubling solve: 3 batched matmuls per step (S + A S Aᵀ, A²), at the headline threads
        steps = _doubling_steps(R, D)
        with num_threads(threads[0]):
            bmm = interleaved({"bmm": lambda R=R, D=D: R @ D}, repeats=repeats, min_time=min_time)["bmm"].median
        row["doubling_steps"], row["bmm"] = steps, bmm
        row["matmul_floor_fwd"] = 3 * steps * bmm
        row["speedup_ceiling_fwd"] = ratio(row["scipy_fwd"], row["matmul_floor_fwd"])
        head = row["torch"][str(threads[0])]
        row["torch_fwd"], row["torch_fwd_bwd"] = head["fwd"], head["fwd_bwd"]
        row["speedup_fwd"] = ratio(row["scipy_fwd"], row["torch_fwd"])
        row["speedup_fwd_bwd"] = ratio(row["scipy_fwd_bwd"], row["torch_fwd_bwd"])
        row["fwd_bwd_over_fwd"] = ratio(row["torch_fwd_bwd"], row["torch_fwd"])
        row["bwd_over_fwd"] = ratio(row["torch_fwd_bwd"] - row["torch_fwd"], row["torch_fwd"])
        best = min(row["torch"].values(), key=lambda r: r["fwd"])
        row["speedup_fwd_best_threads"] = ratio(row["scipy_fwd"], best["fwd"])
        rows.append(row)
    return {"threads": threads, "rho_range": list(RHO_RANGE), "rows": rows}


def stability_check(sizes: list[tuple[int, int]], *, repeats: int = 5, min_time: float = 0.02,
                    seed: int = 0) -> dict:
    """Cost of ``pitorch.spectral_radius`` (batched eigvals) and of ``check=True`` relative to the solve.

    Args:
        sizes: (n, B) pairs; B = 1 means a single unbatched (n, n) problem (the training loop's case).
    """
    rows = []
    for n, B in sizes:
        R, D = random_problems(n, B, seed + n)
        if B == 1:
            R, D = R[0], D[0]
        res = interleaved({
            "lyapunov": lambda R=R, D=D: pitorch.lyapunov(R, D),
            "lyapunov_nocheck": lambda R=R, D=D: pitorch.lyapunov(R, D, check=False),
            "spectral_radius": lambda R=R: pitorch.spectral_radius(R),
        }, repeats=repeats, min_time=min_time)
        rows.append({"n": n, "B": B, **{k: v.median for k, v in res.items()},
                     "eig_over_solve": ratio(res["spectral_radius"].median, res["lyapunov"].median),
                     "validation_share": ratio(res["lyapunov"].median - res["lyapunov_nocheck"].median,
                                               res["lyapunov"].median)})
    return {"rows": rows}


def doubling_vs_kronecker(ns: list[int], batches: list[int], *, repeats: int = 5, min_time: float = 0.02,
                          seed: int = 0) -> dict:
    """``predictive_information`` with method="doubling" and method="kronecker": forward and forward + backward."""
    rows = []
    for n in ns:
        for B in batches:
            R, D = random_problems(n, B, seed + 100 + n)
            if B == 1:
                R, D = R[0], D[0]
            fd, fbd = _torch_fns(R, D, "doubling")
            fk, fbk = _torch_fns(R, D, "kronecker")
            res = interleaved({"doubling_fwd": fd, "kronecker_fwd": fk, "doubling_fwd_bwd": fbd,
                               "kronecker_fwd_bwd": fbk}, repeats=repeats, min_time=min_time)
            row = {"n": n, "B": B, **{k: v.median for k, v in res.items()}}
            row["kronecker_speedup_fwd"] = ratio(row["doubling_fwd"], row["kronecker_fwd"])
            row["kronecker_speedup_fwd_bwd"] = ratio(row["doubling_fwd_bwd"], row["kronecker_fwd_bwd"])
            rows.append(row)
    return {"rows": rows}
