"""Small problems on the CPU: where one learner's per-step work runs in NumPy on views of the same tensors.

One robot's loop is made of products of 2 × 2 to 8 × 8 matrices. A torch operation on such a tensor costs 1-3 µs
of dispatch, a NumPy operation 0.3-0.7 µs, and a step is some hundred of them; so the optimizer
:class:`pitorch.optim.TiPI`, the controllers, the forward model, :class:`pitorch.OnlineGaussianPI` and the
training loop compute a small step on NumPy's backend (:mod:`pitorch.xp`), on arrays that share the tensors'
memory (``Tensor.numpy()``: no copy). What they keep stays torch tensors, so ``state_dict``, ``.to()`` and every
caller see the same numbers. The two backends agree to rounding (NumPy's and torch's small matrix products
round differently in the last bits); ``tests/pitorch/test_numpy_pieces.py`` and
``tests/pitorch/optim/test_tipi_backends.py`` run each piece on both.

A problem is small when it has at most :data:`SMALL_ROWS` rows (robots) and at most :data:`SMALL_DIM` columns,
lives on the CPU in float64 or float32, and is one learner, not a population's stack (those batch their members
in torch). :func:`choose` is the one rule that decides it.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["SMALL_ROWS", "SMALL_DIM", "NUMPY_DTYPES", "IMPLS", "fits", "one_learner", "choose", "resolve", "numpy_view",
           "Views"]

SMALL_ROWS = 1024
"""At most this many rows (robots) B. Measured on tanh-chain (n = m = 6, TiPI, one learner, 2 CPU cores), every
piece in NumPy against every piece in torch: 1.5× at B = 16 and 32, 1.2× at 1024, 1.1× at 2048, 0.96× at 4096
(``docs/numerics.md``); the limit keeps a margin below the crossing."""
SMALL_DIM = 8
"""At most this many sensors and motors."""

NUMPY_DTYPES = (torch.float64, torch.float32)
"""The dtypes whose CPU tensors the small path views as NumPy arrays."""


def fits(x: torch.Tensor, rows: int, cols: int) -> bool:
    """Whether ``rows`` × ``cols`` is small and ``x`` a CPU tensor of float64 or float32 (read at every call, so
    that a test can move the limits)."""
    return rows <= SMALL_ROWS and cols <= SMALL_DIM and x.device.type == "cpu" and x.dtype in NUMPY_DTYPES


def one_learner(x: torch.Tensor) -> bool:
    """Whether the stack ``x`` (…, m, n) holds one learner — two-dimensional, or one member (1, m, n) — on the CPU
    in float64 or float32: where a NumPy implementation can run on views of its memory."""
    return (x.ndim == 2 or (x.ndim == 3 and x.shape[0] == 1)) and x.device.type == "cpu" and x.dtype in NUMPY_DTYPES


def choose(x: torch.Tensor, rows: int, cols: int) -> str:
    """The one rule by which a run, or a piece used alone, chooses its backend (:mod:`pitorch.xp`): ``"numpy"``
    where ``x`` (a learner's C, or any stack of its members) holds one learner (:func:`one_learner`) and the
    problem is small (:func:`fits`: ``rows`` robots, ``cols`` sensors or motors), ``"torch"`` otherwise. The
    training loop applies it once, at construction, to all its pieces together; an optimizer or a module used
    alone applies it to itself with one row."""
    return "numpy" if one_learner(x) and fits(x, rows, cols) else "torch"


IMPLS = ("auto", "torch", "numpy")
"""The backends a piece's ``set_impl`` (and an optimizer's ``impl`` argument) takes."""


def resolve(impl: str, x: torch.Tensor, name: str, shape: str, has_numpy: bool = True) -> str:
    """The backend that a piece's ``set_impl(impl)`` takes, by one rule for every piece (the rule's optimizers,
    the controllers, the forward model):

    * ``"auto"``: :func:`choose` for one row;
    * ``"numpy"``: refused (``ValueError``) where the piece's tensor ``x`` (called ``name``, of the one learner's
      ``shape``) is not one learner (:func:`one_learner`);
    * a piece with no NumPy form (``has_numpy`` False: RLS and lpz models, a controller without C and h) runs
      torch whatever is asked, so that the training loop can give its one choice to every piece."""
    if impl not in IMPLS:
        raise ValueError(f"Invalid impl: {impl!r} (expected one of {', '.join(map(repr, IMPLS))})")
    if not has_numpy:
        return "torch"
    if impl == "auto":
        return choose(x, 1, max(x.shape[-2:]))
    if impl == "numpy" and not one_learner(x):
        raise ValueError(f"Invalid impl: 'numpy' runs one learner ({name} of shape {shape}) on the CPU in "
                         f"float32 or float64; got {name} of shape {tuple(x.shape)}, {x.dtype} on {x.device}")
    return impl


def numpy_view(x: torch.Tensor) -> np.ndarray:
    """The NumPy array that shares ``x``'s memory (a CPU tensor; no copy, outside autograd)."""
    return x.detach().numpy()


class Views:
    """NumPy views of a few tensors, kept between calls and made again when one of the tensors is replaced or
    gets new storage (``param.data = ...``, ``Module.to``): one identity and one pointer test per tensor instead
    of a ``detach().numpy()`` (≈ 1 µs) each time."""

    __slots__ = ("_key", "_arrays")

    def __init__(self):
        self._key: tuple = ()
        self._arrays: tuple[np.ndarray, ...] = ()

    def __reduce__(self):             # a copied or unpickled module makes its own views
        return (Views, ())

    def get(self, *tensors: torch.Tensor) -> tuple[np.ndarray, ...]:
        key = (*map(id, tensors), *map(torch.Tensor.data_ptr, tensors))   # no generator: a step calls this often
        if key != self._key:
            self._arrays = tuple(numpy_view(x) for x in tensors)
            self._key = key
        return self._arrays
