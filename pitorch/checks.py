"""Input validation and numerical checks, shared by ``pitorch``, ``models`` and ``train``: clear ValueErrors
that name the argument and the value, and cheap finiteness tests for the hot path.

* shapes and dtypes: :func:`as_matrix`, :func:`common_dtype`;
* values: :func:`check_finite` (and the one-synchronisation test :func:`all_finite` behind it),
  :func:`check_spd` (symmetric positive definite), :func:`check_psd` (symmetric positive semi-definite);
* numbers and hyperparameters: :func:`check_int`, :func:`check_number`, :func:`check_lr` and
  :func:`check_hyperparameter` (torch.optim's wording, "Invalid learning rate: -1.0"), used by every
  constructor of ``pitorch``, ``models`` and ``train``, once, at the boundary;

(The stability of a loop, :func:`pitorch.stability.spectral_radius` and :class:`pitorch.UnstableDynamicsError`, and
the helpers for per-member values of stacked learners, :mod:`pitorch.members`, have modules of their own.)
* :func:`cached_eye`: identity matrices from a cache, for code that runs every loop step;
* :func:`broadcast_shapes`: ``torch.broadcast_shapes`` without its first call's import of SymPy.
"""

from __future__ import annotations

import math

import torch

__all__ = ["as_matrix", "all_finite", "broadcast_shapes", "cached_eye", "check_finite", "check_spd", "check_psd",
           "common_dtype", "check_int", "check_number", "check_lr", "check_hyperparameter"]


def check_int(value, name: str, minimum: int = 1) -> int:
    """``value`` as an int ≥ ``minimum`` (bools refused); ValueError "{name} must be an integer >= …" otherwise."""
    import numbers

    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_number(x, name: str, low: float = -math.inf, high: float = math.inf, *, low_open: bool = True) -> float:
    """``x`` as a finite float in (low, high] (or [low, high] with ``low_open=False``); bools refused."""
    ok = isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
    ok = ok and (x > low if low_open else x >= low) and x <= high
    if not ok:
        bounds = f"{low} {'<' if low_open else '<='} {name}" + (f" <= {high}" if high < math.inf else "")
        raise ValueError(f"{name} must be a finite number with {bounds}, got {x!r}")
    return float(x)


def check_lr(lr) -> float:
    """A learning rate ≥ 0 (a float or a one-element tensor), in torch.optim's wording."""
    if isinstance(lr, torch.Tensor):
        if lr.numel() != 1:
            raise ValueError(f"Invalid learning rate: {lr}")
        lr = lr.item()
    if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not 0.0 <= lr < float("inf"):
        raise ValueError(f"Invalid learning rate: {lr}")
    return lr


def check_hyperparameter(x, name: str, low: float = -math.inf, *, allow_inf: bool = False,
                         low_open: bool = False) -> float:
    """An optimizer's number ≥ ``low`` (> with ``low_open``), in torch.optim's wording: "Invalid {name}: …"."""
    ok = isinstance(x, (int, float)) and not isinstance(x, bool) and x == x
    ok = ok and (allow_inf or math.isfinite(x)) and (x > low if low_open else x >= low)
    if not ok:
        bound = "" if low == -math.inf else f" (expected a number {'>' if low_open else '>='} {low})"
        raise ValueError(f"Invalid {name}: {x!r}{bound}")
    return float(x)


def as_matrix(x, name: str, *, square: bool = True, min_dim: int = 2) -> torch.Tensor:
    """Return ``x`` as a floating tensor of shape (..., n, n) (or (..., n, m) when ``square=False``)."""
    if not isinstance(x, torch.Tensor):
        try:
            x = torch.as_tensor(x, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"{name} must be a tensor or array of floats, got {type(x).__name__}") from exc
    if x.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{name} must have a floating dtype (float32 or float64), got {x.dtype}")
    if x.ndim < min_dim:
        raise ValueError(f"{name} must have shape (..., n, n) with at least {min_dim} dimensions, got shape "
                         f"{tuple(x.shape)}")
    if square and x.shape[-1] != x.shape[-2]:
        raise ValueError(f"{name} must be square in its last two dimensions, got shape {tuple(x.shape)}")
    if x.shape[-1] == 0 or x.shape[-2] == 0:
        raise ValueError(f"{name} must have n >= 1, got shape {tuple(x.shape)}")
    return x


_EYES: dict = {}


def cached_eye(n: int, dtype: torch.dtype, device, cols: int | None = None) -> torch.Tensor:
    """An identity matrix, n × n (or n × ``cols``), from a cache (callers never write to it): one tensor operation
    fewer per call on the training loop's hot path."""
    cols = n if cols is None else cols
    key = (n, cols, dtype, torch.device(device))
    eye = _EYES.get(key)
    if eye is None:
        eye = _EYES[key] = torch.eye(n, cols, dtype=dtype, device=device)
    return eye


def broadcast_shapes(*shapes) -> torch.Size:
    """The broadcast of ``shapes``, as ``torch.broadcast_shapes`` gives it (NumPy's rules, which are torch's), or a
    ValueError where they do not broadcast. torch's own imports ``torch.fx``'s symbolic shapes, and SymPy with
    them, at its first call (about 0.6 s, in the middle of a training run); NumPy's is a few microseconds."""
    import numpy as np

    return torch.Size(np.broadcast_shapes(*(tuple(s) for s in shapes)))


def all_finite(x: torch.Tensor) -> bool:
    """Whether ``x`` holds no NaN or inf (one host synchronisation).

    The fast test is min and max of ``x`` (NaN propagates into both, ±inf shows in one; x − x == 0 iff x is
    finite): one pass without a temporary, several times cheaper than ``isfinite(x).all()`` on a (4096, n)
    batch, on the contiguous view of a batch stored batch-last. Only where it fails (or max − min overflows)
    does the exact elementwise test run."""
    if not x.is_floating_point() or x.numel() == 0:
        return True
    y = x.detach()
    if y.ndim >= 2 and not y.is_contiguous() and y.mT.is_contiguous():
        y = y.mT
    lo, hi = torch.aminmax(y)
    spread = hi - lo
    return bool(spread - spread == 0) or bool(torch.isfinite(y).all())


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise ValueError if ``x`` holds NaN or inf, naming the first offending index (looked up only on
    failure; the test itself is :func:`all_finite`)."""
    if all_finite(x):
        return
    bad = ~torch.isfinite(x)
    idx = tuple(int(i) for i in bad.nonzero()[0])
    raise ValueError(f"{name} must be finite, found {x[idx].item()} at index {idx}")


def common_dtype(*tensors: torch.Tensor) -> torch.dtype:
    dtype = tensors[0].dtype
    for t in tensors[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    return dtype


def _check_symmetric(D: torch.Tensor, name: str) -> float:
    tol = 1e-10 if D.dtype == torch.float64 else 1e-5
    scale = D.detach().abs().amax(dim=(-2, -1), keepdim=True).clamp_min(torch.finfo(D.dtype).tiny)
    asym = ((D.detach() - D.detach().mT).abs() / scale).amax()
    if bool(asym > tol):
        raise ValueError(f"{name} must be symmetric, but max |{name} - {name}^T| / max |{name}| = "
                         f"{asym.item():.3g} > {tol:g}")
    return tol


def check_psd(D: torch.Tensor, name: str = "D") -> None:
    """Raise ValueError unless every matrix in ``D`` is symmetric positive semi-definite: its smallest
    eigenvalue at least −tol · (its largest |eigenvalue|), tol = 1e-10 in float64, 1e-5 in float32. A singular
    D, such as D = V D2 Vᵀ with fewer motors than sensors (Eq. 10 with D1 = 0), passes. The eigenvalues are
    computed only where the Cholesky factorization fails."""
    tol = _check_symmetric(D, name)
    info = torch.linalg.cholesky_ex(D.detach()).info
    if not bool((info != 0).any()):
        return
    lam = torch.linalg.eigvalsh(0.5 * (D.detach() + D.detach().mT))
    bound = -tol * lam.abs().amax(-1).clamp_min(torch.finfo(D.dtype).tiny)
    bad = lam[..., 0] < bound
    if bool(bad.any()):
        idx = tuple(int(i) for i in bad.nonzero()[0]) if bad.ndim else ()
        where = f" at batch index {idx}" if idx else ""
        raise ValueError(f"{name} must be positive semi-definite, but its smallest eigenvalue is "
                         f"{lam[idx][0].item():.6g}{where}")


def check_spd(D: torch.Tensor, name: str = "D") -> None:
    """Raise ValueError unless every matrix in ``D`` is symmetric positive definite."""
    _check_symmetric(D, name)
    info = torch.linalg.cholesky_ex(D.detach()).info
    if bool((info != 0).any()):
        idx = tuple(int(i) for i in (info != 0).nonzero()[0])
        bad = D.detach()[idx] if idx else D.detach()
        lam = torch.linalg.eigvalsh(bad)
        where = f" at batch index {idx}" if idx else ""
        if bool(lam.min() > 0):
            raise ValueError(f"{name} must be positive definite, but it is numerically singular (its Cholesky "
                             f"factorization fails; eigenvalues from {lam.min().item():.3g} to "
                             f"{lam.max().item():.3g}){where}")
        raise ValueError(f"{name} must be positive definite, but its smallest eigenvalue is "
                         f"{lam.min().item():.6g}{where}")
