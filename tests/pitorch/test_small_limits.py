"""pitorch.small: the documented size limits, one learner, and the implementations the modules choose."""

import copy
import pickle

import numpy as np
import pytest
import torch

import pitorch.small as small

# --- pitorch.small -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("rows, cols, expected", [(1024, 8, True), (1, 1, True), (1025, 8, False), (1024, 9, False),
                                                  (0, 0, True), (1025, 9, False)])
def test_fits_is_the_documented_size_limit(rows, cols, expected):
    """fits() against its docstring, written out: rows <= SMALL_ROWS (1024) and cols <= SMALL_DIM (8), at and
    one past each limit."""
    assert (small.SMALL_ROWS, small.SMALL_DIM) == (1024, 8)
    assert small.fits(torch.zeros(2, 2, dtype=torch.float64), rows, cols) is expected
    assert small.fits(torch.zeros(2, 2, dtype=torch.float32), rows, cols) is expected


@pytest.mark.parametrize("make", [lambda: torch.zeros(2, 2, dtype=torch.float16),
                                  lambda: torch.zeros(2, 2, dtype=torch.bfloat16),
                                  lambda: torch.zeros(2, 2, dtype=torch.int64),
                                  lambda: torch.zeros(2, 2, dtype=torch.complex128),
                                  lambda: torch.zeros(2, 2, dtype=torch.float64, device="meta")],
                         ids=["float16", "bfloat16", "int64", "complex128", "meta-device"])
def test_fits_and_one_learner_refuse_other_dtypes_and_devices(make):
    """Only CPU float64/float32 tensors take the NumPy path (the module docstring); a meta-device tensor stands
    in for a non-CPU device (it has no storage, so NumPy could not view it)."""
    x = make()
    assert small.fits(x, 1, 2) is False
    assert small.one_learner(x) is False


@pytest.mark.parametrize("shape, expected", [((8, 8), True), ((2, 3), True), ((1, 2, 3), True), ((2, 3, 3), False),
                                             ((3,), False), ((1, 1, 2, 2), False)])
def test_one_learner_is_a_matrix_or_a_stack_of_one(shape, expected):
    """one_learner() against its docstring: a 2-d matrix, or a stack (1, m, n) of one member; not a stack of
    several members, a vector, or a deeper stack."""
    for dtype in (torch.float64, torch.float32):
        assert small.one_learner(torch.zeros(shape, dtype=dtype)) is expected


@pytest.mark.parametrize("make, impl", [
    (lambda: __import__("models").TanhController(torch.eye(2, dtype=torch.float64)), "numpy"),
    (lambda: __import__("models").TanhController(torch.eye(9, dtype=torch.float64)), "torch"),
    (lambda: __import__("models").TanhController(torch.eye(2, dtype=torch.float64)).float(), "numpy"),
    (lambda: __import__("models").TanhController(torch.eye(2, dtype=torch.float64)).to("meta"), "torch"),
    (lambda: __import__("models").DEPController(torch.zeros(2, 3, dtype=torch.float64)), "numpy"),
    (lambda: __import__("models").LinearController(torch.eye(2, dtype=torch.float64)), "torch"),
    (lambda: __import__("models").LinearForwardModel(2, 2, estimator="sgd"), "numpy"),
    (lambda: __import__("models").LinearForwardModel(2, 2, estimator="rls"), "torch"),
    (lambda: __import__("models").LinearForwardModel(9, 2, estimator="sgd"), "torch"),
    (lambda: __import__("models").LinearForwardModel(2, 2, estimator="sgd").to("meta"), "torch"),
])
def test_modules_choose_their_implementation_once_at_construction_and_after_a_move(make, impl):
    """The controllers' forward and the SGD model's learn choose NumPy for one small learner on the CPU, at
    construction and again after .to() (meta stands in for another device); a tanh controller without a small C,
    a linear controller and RLS stay with torch."""
    assert make().impl == impl


def test_stacking_chooses_the_implementation_anew():
    """A member's NumPy choice is made again for its stack: one member stays NumPy, several members go to torch."""
    from pitorch.models import TanhController
    from pitorch.train.stacking import stack_modules

    one = [TanhController(torch.eye(2, dtype=torch.float64))]
    assert stack_modules(one).impl == "numpy"
    assert stack_modules(one * 3).impl == "torch"


def test_views_are_numpy_views_cached_per_tensor_and_storage():
    """Views.get against numpy_view and plain identity checks: the arrays share the tensors' memory, a second
    call with the same tensors returns the same arrays, and a different tensor on the same storage (a transpose),
    a replaced tensor or new storage gives fresh views."""
    x = torch.arange(6.0, dtype=torch.float64).reshape(2, 3)
    y = torch.zeros(3, dtype=torch.float64)
    v = small.Views()
    assert v.get() == ()
    ax, ay = v.get(x, y)
    x[0, 0] = 7.0
    assert ax[0, 0] == 7.0 and np.shares_memory(ax, small.numpy_view(x))
    bx, by = v.get(x, y)
    assert bx is ax and by is ay                           # cached
    (t,) = v.get(x.T)                                      # same storage, another tensor: its own view
    np.testing.assert_array_equal(t, x.T.numpy())
    z = torch.ones(2, 3, dtype=torch.float64)
    (az,) = v.get(z)
    np.testing.assert_array_equal(az, np.ones((2, 3)))
    x.data = torch.full((2, 3), 5.0, dtype=torch.float64)  # new storage for the same tensor object
    (cx,) = v.get(x)
    np.testing.assert_array_equal(cx, np.full((2, 3), 5.0))


def test_views_are_not_copied_or_pickled():
    """A copied or unpickled Views starts empty and then views its own tensors (checked against numpy's
    shares_memory). This found a bug at commit 763a334: Views.__getstate__ returned None, and the pickle protocol
    skips __setstate__ for a false state, so the copy had no _key and copy.deepcopy(OnlineGaussianPI) followed by
    update() raised AttributeError."""
    x = torch.ones(2, dtype=torch.float64)
    v = small.Views()
    v.get(x)
    for w in (copy.deepcopy(v), pickle.loads(pickle.dumps(v))):
        assert w._key == () and w._arrays == ()
        x2 = torch.zeros(2, dtype=torch.float64)
        (a,) = w.get(x2)
        assert np.shares_memory(a, x2.numpy())


@pytest.mark.parametrize("shape, rows, cols, want", [((2, 2), 1, 2, "numpy"), ((1, 2, 2), 1024, 8, "numpy"),
                                                     ((1, 2, 2), 1025, 8, "torch"), ((2, 2), 4, 9, "torch"),
                                                     ((3, 2, 2), 1, 2, "torch")])
def test_choose_is_one_learner_and_fits(shape, rows, cols, want):
    """choose() against its docstring: NumPy only for one learner (a matrix or a stack of one) whose problem fits
    (rows <= SMALL_ROWS, cols <= SMALL_DIM); a stack of several members, more rows or columns: torch."""
    x = torch.zeros(shape, dtype=torch.float64)
    assert small.choose(x, rows, cols) == want
    assert small.choose(x.float(), rows, cols) == want
    assert small.choose(x.to(torch.float16), rows, cols) == "torch"
