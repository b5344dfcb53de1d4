"""How a rule reads the forward model ŝ_{t+1} = A a_t + S s_t + b it linearizes the loop with (TiPI and Sox):
:func:`model_matrices` and :func:`model_fitting` give its A, S, b as tensors checked to fit the controller, and
:class:`ModelArrays` gives them as the arrays of the rule's backend (:mod:`pitorch.xp`), NumPy views of a model
object's own tensors kept between steps."""

from __future__ import annotations

import torch

from ..checks import all_finite
from ..small import numpy_view
from ..xp import NUMPY

__all__ = ["model_matrices", "model_fitting", "ModelArrays"]


def model_matrices(model, dtype: torch.dtype, device: torch.device, check_finite: bool = True):
    """(A, S, b) of the forward model (read by TiPI and Sox): attributes A/V, S/T, b, or a zero-argument callable,
    or a tuple."""
    if isinstance(model, (tuple, list)):
        parts = tuple(model)
    elif (hasattr(model, "A") or hasattr(model, "V")) and (hasattr(model, "S") or hasattr(model, "T")):
        A = model.A if hasattr(model, "A") else model.V
        S = model.S if hasattr(model, "S") else model.T
        parts = (A, S, model.b) if hasattr(model, "b") else (A, S)
    elif callable(model):
        parts = model()
        parts = tuple(parts) if isinstance(parts, (tuple, list)) else (parts,)
    else:
        raise ValueError(f"Invalid model: {model!r} (expected an object with attributes A (or V), S (or T) and "
                         f"b, or a zero-argument callable returning (A, S, b))")
    if len(parts) not in (2, 3):
        raise ValueError(f"Invalid model: it gave {len(parts)} matrices, expected (A, S, b) or (A, S)")
    out = []
    for name, x in zip(("A", "S", "b"), parts, strict=False):
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            raise ValueError(f"model {name} must be a floating tensor, got "
                             f"{x.dtype if isinstance(x, torch.Tensor) else type(x).__name__}")
        if check_finite and not all_finite(x):
            raise ValueError(f"model {name} must be finite, found NaN or inf")
        out.append(x.detach().to(dtype=dtype, device=device))
    if len(out) == 2:
        out.append(torch.zeros(out[1].shape[-1], dtype=dtype, device=device))
    return tuple(out)


def model_fitting(model, C: torch.Tensor, check_finite: bool = True):
    """(A, S, b) of the forward model (:func:`model_matrices`) in C's dtype and device, checked to fit the
    controller C (m, n), or (P, m, n) for members: A (…, n, m), S (…, n, n), b (…, n); ValueError naming the
    matrix otherwise."""
    m, n = C.shape[-2:]
    lead = tuple(C.shape[:-2])
    A, S, b = model_matrices(model, C.dtype, C.device, check_finite)
    for name, x, shape in (("A", A, (*lead, n, m)), ("S", S, (*lead, n, n)), ("b", b, (*lead, n))):
        if tuple(x.shape) != shape:
            raise ValueError(f"model {name} must have shape {shape} for C of shape {tuple(C.shape)}, got "
                             f"{tuple(x.shape)}")
    return A, S, b


class ModelArrays:
    """The model's A, S, b as the arrays of the backend ``xp`` of the optimizer ``owner`` (which holds
    ``model`` and ``check_finite``): tensors for torch (:func:`model_fitting` at every step); for NumPy, a model
    object's own CPU tensors of C's dtype are viewed without a copy, and the views are kept while the object
    holds the same tensors (a forward model learns in place); anything else goes through :func:`model_fitting`
    at every step."""

    def __init__(self, owner, xp):
        self.owner, self.xp = owner, xp
        self._cache = None

    def get(self, C: torch.Tensor):
        owner = self.owner
        if self.xp is not NUMPY:
            return model_fitting(owner.model, C, owner.check_finite)
        model = owner.model
        cache = self._cache
        if cache is not None:
            A, S, b = model.A, model.S, model.b
            if A is cache[0] and S is cache[1] and b is cache[2] and cache[4] == (A.data_ptr(), S.data_ptr(),
                                                                                   b.data_ptr()):
                if owner.check_finite:
                    _check_finite(cache[3])
                return cache[3]
        parts = None
        m, n = C.shape[-2:]
        lead = tuple(C.shape[:-2])   # () or (1,): one learner
        if not isinstance(model, (tuple, list)) and hasattr(model, "A") and hasattr(model, "S") \
                and hasattr(model, "b"):
            parts = (model.A, model.S, model.b)
            ok = all(isinstance(x, torch.Tensor) and x.dtype == C.dtype and x.device.type == "cpu"
                     and not x.requires_grad for x in parts) and tuple(parts[0].shape) == (*lead, n, m) \
                and tuple(parts[1].shape) == (*lead, n, n) and tuple(parts[2].shape) == (*lead, n)
            if not ok:
                parts = None
        shapes = ((n, m), (n, n), (n,))
        if parts is None:
            self._cache = None
            return tuple(numpy_view(x).reshape(shape) for x, shape in
                         zip(model_fitting(model, C, owner.check_finite), shapes, strict=True))
        views = tuple(numpy_view(x).reshape(shape) for x, shape in zip(parts, shapes, strict=True))
        self._cache = (*parts, views, tuple(x.data_ptr() for x in parts))
        if owner.check_finite:
            _check_finite(views)
        return views


def _check_finite(views) -> None:
    for name, x in zip("ASb", views, strict=True):
        if not NUMPY.all_finite(x):
            raise ValueError(f"model {name} must be finite, found NaN or inf")
