"""pitorch.checks, pitorch.members and pitorch.stability: every validation helper's accepted values and its
message in full (the library promises errors that name the argument and the value); spectral_radius against
NumPy's eigenvalues."""

import math
from collections import namedtuple

import numpy as np
import pytest
import torch
from check_references import F32, F64, TAIL, full, spd, stable
from conftest import foreign_defaults

from pitorch.checks import (
    all_finite,
    as_matrix,
    broadcast_shapes,
    cached_eye,
    check_finite,
    check_hyperparameter,
    check_int,
    check_lr,
    check_number,
    check_psd,
    check_spd,
    common_dtype,
)
from pitorch.members import check_member_values, per_member
from pitorch.stability import UnstableDynamicsError, spectral_radius

# ---- check_int -------------------------------------------------------------------------------------------------

def test_check_int_accepts_integers_at_the_minimum_and_returns_a_python_int():
    assert check_int(1, "n") == 1
    got = check_int(np.int64(3), "n")
    assert got == 3 and type(got) is int
    assert check_int(-1, "k", minimum=-1) == -1


@pytest.mark.parametrize(("value", "minimum", "message"), [
    (0, 1, "n must be an integer >= 1, got 0"),
    (True, 1, "n must be an integer >= 1, got True"),
    (2.0, 1, "n must be an integer >= 1, got 2.0"),
    ("3", 1, "n must be an integer >= 1, got '3'"),
    (-2, -1, "n must be an integer >= -1, got -2"),
])
def test_check_int_message(value, minimum, message):
    with pytest.raises(ValueError, match=full(message)):
        check_int(value, "n", minimum=minimum)


# ---- check_number ----------------------------------------------------------------------------------------------

def test_check_number_bounds():
    """(low, high] by default, [low, high] with low_open=False; the result is a float."""
    got = check_number(3, "x")
    assert got == 3.0 and type(got) is float
    assert check_number(1.0, "x", 0.0, 1.0) == 1.0
    assert check_number(0.0, "x", 0.0, low_open=False) == 0.0
    assert check_number(-1e300, "x") == -1e300


@pytest.mark.parametrize(("args", "kwargs", "message"), [
    ((math.inf, "x"), {}, "x must be a finite number with -inf < x, got inf"),
    ((math.nan, "x"), {}, "x must be a finite number with -inf < x, got nan"),
    ((True, "x"), {}, "x must be a finite number with -inf < x, got True"),
    (("a", "x"), {}, "x must be a finite number with -inf < x, got 'a'"),
    ((0.0, "x", 0.0), {}, "x must be a finite number with 0.0 < x, got 0.0"),
    ((1.5, "x", 0.0, 1.0), {}, "x must be a finite number with 0.0 < x <= 1.0, got 1.5"),
    ((-1.0, "x", 0.0, 1.0), {"low_open": False}, "x must be a finite number with 0.0 <= x <= 1.0, got -1.0"),
    ((-0.5, "gamma", 0.0), {"low_open": False}, "gamma must be a finite number with 0.0 <= gamma, got -0.5"),
])
def test_check_number_message(args, kwargs, message):
    with pytest.raises(ValueError, match=full(message)):
        check_number(*args, **kwargs)


# ---- check_lr --------------------------------------------------------------------------------------------------

def test_check_lr_accepts_numbers_and_one_element_tensors():
    assert check_lr(0) == 0
    assert check_lr(0.25) == 0.25
    got = check_lr(torch.tensor(0.1))                    # float32 0.1, as a Python float
    assert type(got) is float and got == float(np.float32(0.1))
    assert check_lr(torch.tensor([0.5], dtype=F64)) == 0.5


@pytest.mark.parametrize("lr", [-1.0, math.inf, math.nan, True, "0.1", None])
def test_check_lr_message(lr):
    with pytest.raises(ValueError, match=full(f"Invalid learning rate: {lr}")):
        check_lr(lr)


@pytest.mark.parametrize("lr", [torch.tensor([0.1, 0.2]), torch.zeros(0), torch.tensor(-1.0)])
def test_check_lr_message_for_tensors(lr):
    """A tensor of another size than one is refused as a whole, a one-element tensor by its value."""
    shown = lr if lr.numel() != 1 else lr.item()
    with pytest.raises(ValueError, match=full(f"Invalid learning rate: {shown}")):
        check_lr(lr)


# ---- check_member_values / per_member --------------------------------------------------------------------------

def test_check_member_values_returns_a_valid_vector_itself():
    for x in (torch.tensor([0.1, 0.0], dtype=F64), torch.tensor([0.5]), torch.tensor([2e-3], dtype=F64)):
        assert check_member_values(x, "lr", low=0.0 if x[0] != 2e-3 else 1e-3) is x


@pytest.mark.parametrize("x", [0.1, [0.1, 0.2], torch.zeros(0), torch.tensor([1, 2]), torch.ones(2, 1),
                               torch.tensor(0.5)])
def test_check_member_values_shape_message(x):
    message = f"Invalid lr: expected a number, or a 1-D floating tensor with one value per member, got {x!r}"
    with pytest.raises(ValueError, match=full(message)):
        check_member_values(x, "lr")


@pytest.mark.parametrize(("values", "low"), [([0.1, -0.2], 0.0), ([0.1, math.nan], 0.0), ([math.inf], 0.0),
                                             ([1e-4, 0.5], 1e-3)])
def test_check_member_values_value_message(values, low):
    x = torch.tensor(values, dtype=F64)
    message = f"Invalid lr: every member's value must be finite and >= {low}, got {values}"
    with pytest.raises(ValueError, match=full(message)):
        check_member_values(x, "lr", low=low)


def test_per_member_shapes_a_vector_to_broadcast_over_the_stack():
    x = torch.tensor([1.0, 2.0, 3.0])
    assert per_member(0.5, torch.zeros(3, 2)) == 0.5
    for like_shape, view in [((3,), (3,)), ((3, 5), (3, 1)), ((3, 2, 4), (3, 1, 1))]:
        like = torch.zeros(like_shape, dtype=F64)
        got = per_member(x, like)
        assert got.shape == view and got.dtype == F64
        assert torch.equal(got.reshape(-1), torch.tensor([1.0, 2.0, 3.0], dtype=F64))
        assert (got * like + 1).shape == like_shape


def test_per_member_follows_the_device_of_the_stack():
    got = per_member(torch.ones(3, dtype=F64), torch.empty(3, 2, dtype=F32, device="meta"))
    assert got.device.type == "meta" and got.dtype == F32 and got.shape == (3, 1)


# ---- check_hyperparameter --------------------------------------------------------------------------------------

def test_check_hyperparameter_accepts():
    assert check_hyperparameter(0.0, "momentum", 0.0) == 0.0
    got = check_hyperparameter(2, "beta")
    assert got == 2.0 and type(got) is float
    assert check_hyperparameter(math.inf, "max_norm", 0.0, allow_inf=True) == math.inf
    assert check_hyperparameter(1e-8, "eps", 0.0, low_open=True) == 1e-8


@pytest.mark.parametrize(("x", "kwargs", "message"), [
    (-0.5, {"low": 0.0}, "Invalid momentum: -0.5 (expected a number >= 0.0)"),
    (True, {"low": 0.0}, "Invalid momentum: True (expected a number >= 0.0)"),
    ("a", {"low": 0.0}, "Invalid momentum: 'a' (expected a number >= 0.0)"),
    (0.0, {"low": 0.0, "low_open": True}, "Invalid momentum: 0.0 (expected a number > 0.0)"),
    (math.nan, {}, "Invalid momentum: nan"),
    (math.inf, {}, "Invalid momentum: inf"),
    (-math.inf, {"allow_inf": True, "low": -1.0}, "Invalid momentum: -inf (expected a number >= -1.0)"),
    (False, {}, "Invalid momentum: False"),
])
def test_check_hyperparameter_message(x, kwargs, message):
    with pytest.raises(ValueError, match=full(message)):
        check_hyperparameter(x, "momentum", **kwargs)


@pytest.mark.parametrize(("args", "kwargs", "message"), [
    ((1.5,), {}, "R has spectral radius 1.5 >= 1"),
    ((1.5,), {"doubling_steps": 22}, "R has spectral radius 1.5 >= 1"),
    ((1.0, (2, 0)), {"name": "C", "doubling_steps": 51}, "C has spectral radius 1 >= 1 at batch index (2, 0)"),
    ((1 - 1e-9,), {"doubling_steps": 51},
     "R has spectral radius 0.999999999 (within rounding of 1: the series Eq. 13 did not converge in 51 doubling "
     "steps, i.e. 2^51 terms)"),
    ((0.25, [3]), {}, "R has spectral radius 0.25 >= 1 at batch index (3,)"),
])
def test_unstable_dynamics_error_message_and_attributes(args, kwargs, message):
    err = UnstableDynamicsError(*args, **kwargs)
    assert str(err) == message + TAIL
    assert isinstance(err, ValueError)
    assert err.spectral_radius == args[0] and type(err.spectral_radius) is float
    assert err.index == (tuple(args[1]) if len(args) > 1 else ())


# ---- cached_eye ------------------------------------------------------------------------------------------------

def test_cached_eye_is_an_identity_from_a_cache(monkeypatch):
    """An identity of the asked size, dtype and device, whatever torch's defaults, and the same tensor again on
    the next call. The cache starts empty (a process that ran other tests, or a fork of one, may hold these
    keys already), so that the first call makes each identity here."""
    import pitorch.checks

    monkeypatch.setattr(pitorch.checks, "_EYES", {})
    e = cached_eye(13, F64, "cpu")
    assert e.dtype == F64 and e.device.type == "cpu" and torch.equal(e, torch.eye(13, dtype=F64))
    assert cached_eye(13, F64, torch.device("cpu")) is e
    with foreign_defaults(F64):
        f = cached_eye(11, F32, "cpu")
    assert f.dtype == F32 and f.device.type == "cpu" and torch.equal(f, torch.eye(11))
    assert cached_eye(11, F32, "cpu") is f and cached_eye(13, F64, "cpu") is e
    r = cached_eye(2, F64, "cpu", cols=3)                   # a rectangular eye(m, n), e.g. TiPI's C_native
    assert torch.equal(r, torch.eye(2, 3, dtype=F64)) and cached_eye(2, F64, "cpu", cols=3) is r
    assert cached_eye(3, F64, "cpu", cols=3) is cached_eye(3, F64, "cpu")


# ---- check_spd / check_psd / symmetry --------------------------------------------------------------------------

def test_check_spd_accepts_positive_definite_batches():
    assert check_spd(torch.tensor(np.stack([spd(3, s) for s in range(4)]))) is None


@pytest.mark.parametrize(("D", "name", "message"), [
    (np.diag([1.0, -0.1]), None, "D must be positive definite, but its smallest eigenvalue is -0.1"),
    (np.diag([1.0, 0.0]), "Sigma", "Sigma must be positive definite, but its smallest eigenvalue is 0"),
    (np.stack([np.eye(2), np.diag([1.0, -0.1]), np.diag([-0.5, 1.0])]), None,
     "D must be positive definite, but its smallest eigenvalue is -0.1 at batch index (1,)"),
    (np.stack([[np.eye(2), np.eye(2)], [np.eye(2), np.diag([2.0, -3.0])]]), "S",
     "S must be positive definite, but its smallest eigenvalue is -3 at batch index (1, 1)"),
    (np.array([[2.0, 1.0], [0.0, 2.0]]), None, "D must be symmetric, but max |D - D^T| / max |D| = 0.5 > 1e-10"),
])
def test_check_spd_message(D, name, message):
    with pytest.raises(ValueError, match=full(message)):
        check_spd(torch.tensor(D), *([name] if name else []))


def test_check_spd_names_a_numerically_singular_matrix(monkeypatch):
    """Where LAPACK's Cholesky fails although every computed eigenvalue is positive (rounding at the edge of
    singularity; simulated here by a Cholesky that reports failure), the message says so and gives the
    eigenvalue range of the offending element."""
    Info = namedtuple("Info", "L info")

    def failing(D):
        info = torch.zeros(D.shape[:-2], dtype=torch.int32)
        info.view(-1)[-1] = 2
        return Info(D, info)

    monkeypatch.setattr(torch.linalg, "cholesky_ex", failing)
    with pytest.raises(ValueError, match=full(
            "D must be positive definite, but it is numerically singular (its Cholesky factorization fails; "
            "eigenvalues from 0.5 to 2)")):
        check_spd(torch.diag(torch.tensor([2.0, 0.5], dtype=F64)))
    batch = torch.stack([torch.eye(2, dtype=F64), torch.diag(torch.tensor([0.25, 3.0], dtype=F64))])
    with pytest.raises(ValueError, match=full(
            "C must be positive definite, but it is numerically singular (its Cholesky factorization fails; "
            "eigenvalues from 0.25 to 3) at batch index (1,)")):
        check_spd(batch, "C")


def test_check_psd_accepts_singular_and_refuses_indefinite():
    v = torch.tensor([[1.0], [0.5], [0.2]], dtype=F64)
    assert check_psd(v @ v.mT) is None                          # rank 1: D = V D2 Vᵀ with one motor
    assert check_psd(torch.zeros(2, 3, 3)) is None
    with pytest.raises(ValueError, match=full("D must be positive semi-definite, but its smallest eigenvalue is "
                                               "-0.001")):
        check_psd(torch.diag(torch.tensor([1.0, 2.0, -1e-3], dtype=F64)))
    with pytest.raises(ValueError, match=full("D must be positive semi-definite, but its smallest eigenvalue is "
                                               "-0.1")):          # the first pivot fails (Cholesky info = 1)
        check_psd(torch.diag(torch.tensor([-0.1, 1.0], dtype=F64)))
    batch = torch.stack([torch.eye(2), torch.diag(torch.tensor([1.0, -0.5])), torch.diag(torch.tensor([-2.0, 1.0]))])
    with pytest.raises(ValueError, match=full("Q must be positive semi-definite, but its smallest eigenvalue is "
                                               "-0.5 at batch index (1,)")):
        check_psd(batch, "Q")
    with pytest.raises(ValueError, match=full("Q must be symmetric, but max |Q - Q^T| / max |Q| = 0.0001 > "
                                               "1e-05")):
        check_psd(torch.tensor([[1.0, 1e-4], [0.0, 1.0]]), "Q")


def test_check_psd_tolerance_is_relative_to_the_largest_eigenvalue():
    """Smallest eigenvalue ≥ −tol · max |λ|: −1e-11 passes next to λ = 1 in float64 (tol 1e-10), −1e-9 does not;
    in float32 (tol 1e-5) −1e-6 passes."""
    assert check_psd(torch.diag(torch.tensor([1.0, -1e-11], dtype=F64))) is None
    assert check_psd(torch.diag(torch.tensor([1e6, -1e-5], dtype=F64))) is None
    with pytest.raises(ValueError, match="smallest eigenvalue is -1e-09$"):
        check_psd(torch.diag(torch.tensor([1.0, -1e-9], dtype=F64)))
    assert check_psd(torch.diag(torch.tensor([1.0, -1e-6]))) is None
    with pytest.raises(ValueError, match="smallest eigenvalue is -0.0001$"):
        check_psd(torch.diag(torch.tensor([1.0, -1e-4])))


def test_symmetry_and_psd_tolerances_are_per_matrix_of_a_batch():
    """Each matrix of a batch is judged on its own scale: a small matrix next to a large one in the batch gets no
    looser tolerance (asymmetry relative to its own max |D|, smallest eigenvalue relative to its own max |λ|)."""
    asym = torch.stack([1e6 * torch.eye(2, dtype=F64), torch.tensor([[1.0, 1e-6], [0.0, 1.0]], dtype=F64),
                        torch.eye(2, dtype=F64)])
    for check in (check_psd, check_spd):
        with pytest.raises(ValueError, match=full("D must be symmetric, but max |D - D^T| / max |D| = 1e-06 > "
                                                   "1e-10")):
            check(asym)
    indefinite = torch.stack([torch.diag(torch.tensor([1e6, 1.0], dtype=F64)),
                              torch.diag(torch.tensor([1.0, -1e-9], dtype=F64))])
    with pytest.raises(ValueError, match=full("D must be positive semi-definite, but its smallest eigenvalue is "
                                               "-1e-09 at batch index (1,)")):
        check_psd(indefinite)
    assert check_psd(torch.zeros(2, 2, dtype=F64)) is None and check_psd(torch.diag(torch.tensor([0.0, 1.0]))) is None


# ---- as_matrix, check_finite, all_finite, common_dtype, spectral_radius ----------------------------------------

@pytest.mark.parametrize(("x", "kwargs", "message"), [
    ("abc", {}, "A must be a tensor or array of floats, got str"),
    (torch.eye(2, dtype=torch.int64), {}, "A must have a floating dtype (float32 or float64), got torch.int64"),
    (torch.eye(2, dtype=torch.float16), {}, "A must have a floating dtype (float32 or float64), got torch.float16"),
    (torch.ones(3), {}, "A must have shape (..., n, n) with at least 2 dimensions, got shape (3,)"),
    (torch.ones(2, 2), {"min_dim": 3}, "A must have shape (..., n, n) with at least 3 dimensions, got shape (2, 2)"),
    (torch.ones(2, 3), {}, "A must be square in its last two dimensions, got shape (2, 3)"),
    (torch.ones(4, 0, 0), {}, "A must have n >= 1, got shape (4, 0, 0)"),
    (torch.ones(0, 3), {"square": False}, "A must have n >= 1, got shape (0, 3)"),
    (torch.ones(3, 0), {"square": False}, "A must have n >= 1, got shape (3, 0)"),
    (torch.ones(2, 3, 0), {"square": False}, "A must have n >= 1, got shape (2, 3, 0)"),
    (torch.ones(4, 2, 3), {}, "A must be square in its last two dimensions, got shape (4, 2, 3)"),
    (torch.ones(2, 3, 3, 2), {}, "A must be square in its last two dimensions, got shape (2, 3, 3, 2)"),
])
def test_as_matrix_message(x, kwargs, message):
    with pytest.raises(ValueError, match=full(message)):
        as_matrix(x, "A", **kwargs)


def test_as_matrix_returns_tensors_unchanged_and_converts_arrays_to_float64():
    x = torch.ones(2, 3, dtype=F32)
    assert as_matrix(x, "A", square=False) is x
    y = as_matrix([[1, 2], [3, 4]], "A")
    assert y.dtype == F64 and torch.equal(y, torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=F64))
    assert as_matrix(np.ones((5, 1, 1), dtype=np.float32), "A").dtype == F64


def test_check_finite_names_the_first_offending_index():
    check_finite(torch.ones(3, 3), "x")
    x = torch.zeros(2, 3, dtype=F64)
    x[1, 2], x[1, 0] = math.inf, -math.inf
    with pytest.raises(ValueError, match=full("x must be finite, found -inf at index (1, 0)")):
        check_finite(x, "x")
    with pytest.raises(ValueError, match=full("s must be finite, found nan at index (2,)")):
        check_finite(torch.tensor([1.0, 2.0, math.nan]), "s")


def test_all_finite_cases():
    """all_finite against torch.isfinite(x).all() on the cases its min/max shortcut must not get wrong."""
    big = torch.tensor([-1e308, 1e308], dtype=F64)                      # max − min overflows, yet finite
    base = torch.arange(12.0, dtype=F64).reshape(3, 4)
    cases = [big, torch.zeros(0), torch.tensor([1, 2]), base, base.mT, torch.tensor(math.nan),
             torch.tensor([0.0, math.inf]), torch.tensor([-math.inf, 0.0]), torch.tensor([math.inf, math.inf])]
    for k in range(3):
        y = base.clone()
        y[k, k] = [math.nan, math.inf, -math.inf][k]
        cases += [y, y.mT, y[:, 1:], y.reshape(-1)[::2]]      # ... and a strided vector
    for x in cases:
        want = not x.is_floating_point() or bool(torch.isfinite(x).all())
        assert all_finite(x) is want, x


def test_common_dtype_promotes_over_all_arguments():
    a, b = torch.zeros(1, dtype=F32), torch.zeros(1, dtype=F64)
    assert common_dtype(a) == F32
    assert common_dtype(a, b) == F64 and common_dtype(b, a) == F64
    assert common_dtype(a, a, b) == F64 and common_dtype(a, a) == F32


def test_spectral_radius_against_numpy():
    """Each path (n = 1; the closed-form 2 × 2 for a batch of more than 8; LAPACK otherwise) against NumPy's
    eigenvalues: real pairs of both signs, complex pairs, a defective and a singular matrix."""
    mats = [np.array([[0.0, -0.7], [0.7, 0.0]]), np.array([[0.9, 1.0], [0.0, 0.9]]), np.array([[-0.8, 0.1],
            [0.0, 0.3]]), np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.5, 0.4], [-0.9, 0.2]]),
            np.array([[1.0, 2.0], [2.0, -3.0]])] + [stable(2, 0.2 + 0.1 * k, k) for k in range(7)]
    R = np.stack(mats)
    want = np.abs(np.linalg.eigvals(R)).max(-1)
    for got in (spectral_radius(torch.tensor(R)), spectral_radius(torch.tensor(R[:4])),
                torch.stack([spectral_radius(torch.tensor(m)) for m in mats])):
        np.testing.assert_allclose(got.numpy(), want[:len(got)], rtol=1e-12, atol=1e-15)
    one = spectral_radius(torch.tensor([[[-0.3]], [[0.2]]], dtype=F64))
    assert torch.equal(one, torch.tensor([0.3, 0.2], dtype=F64))
    R3 = np.stack([stable(3, 0.4 + 0.1 * k, 10 + k) for k in range(3)])
    np.testing.assert_allclose(spectral_radius(torch.tensor(R3)).numpy(), [0.4, 0.5, 0.6], rtol=1e-12)
    R3 = np.stack([stable(3, 0.3 + 0.05 * k, 20 + k) for k in range(10)]).reshape(5, 2, 3, 3)   # 10 > 8, n = 3
    np.testing.assert_allclose(spectral_radius(torch.tensor(R3)).numpy(), (0.3 + 0.05 * np.arange(10)).reshape(5, 2),
                               rtol=1e-12)
    R2 = np.stack(mats[:12]).reshape(3, 4, 2, 2)                                             # 12 > 8 in two dims
    np.testing.assert_allclose(spectral_radius(torch.tensor(R2)).numpy(), want[:12].reshape(3, 4), rtol=1e-12,
                               atol=1e-15)


@pytest.mark.parametrize("shapes", [((2,), (3, 1)), ((), (4,)), ((1, 1, 1), (2,)), ((5, 2, 2), (2, 2)),
                                    ((0,), (1,)), ((3, 1, 2), (1, 4, 1), (2,)), ((4096,), ())])
def test_broadcast_shapes_is_torchs(shapes):
    assert broadcast_shapes(*shapes) == torch.broadcast_shapes(*shapes)
    assert isinstance(broadcast_shapes(*shapes), torch.Size)


def test_broadcast_shapes_names_a_mismatch():
    """(That a PI computed through it imports no SymPy: tests/pitorch/optim/test_base.py, in a fresh process.)"""
    with pytest.raises(ValueError, match="cannot be broadcast"):
        broadcast_shapes((2,), (3,))
