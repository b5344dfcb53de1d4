"""pitorch.checks, pitorch.lyapunov and pitorch.small: the contracts that the mutation pass (issue 17) found
untested. Error messages are matched in full (the library promises errors that name the argument and the value);
numbers are checked against SciPy, NumPy, the series Eq. 13 written out, or exact rational arithmetic."""

import importlib
import math
import re
from collections import namedtuple
from fractions import Fraction

import numpy as np
import pytest
import scipy.linalg as sl
import torch
from conftest import foreign_defaults

from pitorch import small
from pitorch.checks import (
    all_finite,
    as_matrix,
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

lyap = importlib.import_module("pitorch.lyapunov")   # the module (pitorch.lyapunov is the function)

F64, F32 = torch.float64, torch.float32


def _full(message: str) -> str:
    """A pattern that matches ``message`` exactly and in full."""
    return "^" + re.escape(message) + "$"


def _stable(n, rho, seed):
    """A random non-normal n × n matrix scaled to spectral radius ``rho`` (NumPy)."""
    A = np.random.default_rng(seed).standard_normal((n, n))
    return rho * A / np.abs(np.linalg.eigvals(A)).max()


def _spd(n, seed):
    V = np.random.default_rng(seed).standard_normal((n, n))
    return V @ V.T + 0.5 * np.eye(n)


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
    with pytest.raises(ValueError, match=_full(message)):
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
    with pytest.raises(ValueError, match=_full(message)):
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
    with pytest.raises(ValueError, match=_full(f"Invalid learning rate: {lr}")):
        check_lr(lr)


@pytest.mark.parametrize("lr", [torch.tensor([0.1, 0.2]), torch.zeros(0), torch.tensor(-1.0)])
def test_check_lr_message_for_tensors(lr):
    """A tensor of another size than one is refused as a whole, a one-element tensor by its value."""
    shown = lr if lr.numel() != 1 else lr.item()
    with pytest.raises(ValueError, match=_full(f"Invalid learning rate: {shown}")):
        check_lr(lr)


# ---- check_member_values / per_member --------------------------------------------------------------------------

def test_check_member_values_returns_a_valid_vector_itself():
    for x in (torch.tensor([0.1, 0.0], dtype=F64), torch.tensor([0.5]), torch.tensor([2e-3], dtype=F64)):
        assert check_member_values(x, "lr", low=0.0 if x[0] != 2e-3 else 1e-3) is x


@pytest.mark.parametrize("x", [0.1, [0.1, 0.2], torch.zeros(0), torch.tensor([1, 2]), torch.ones(2, 1),
                               torch.tensor(0.5)])
def test_check_member_values_shape_message(x):
    message = f"Invalid lr: expected a number, or a 1-D floating tensor with one value per member, got {x!r}"
    with pytest.raises(ValueError, match=_full(message)):
        check_member_values(x, "lr")


@pytest.mark.parametrize(("values", "low"), [([0.1, -0.2], 0.0), ([0.1, math.nan], 0.0), ([math.inf], 0.0),
                                             ([1e-4, 0.5], 1e-3)])
def test_check_member_values_value_message(values, low):
    x = torch.tensor(values, dtype=F64)
    message = f"Invalid lr: every member's value must be finite and >= {low}, got {values}"
    with pytest.raises(ValueError, match=_full(message)):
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
    with pytest.raises(ValueError, match=_full(message)):
        check_hyperparameter(x, "momentum", **kwargs)


# ---- UnstableDynamicsError -------------------------------------------------------------------------------------

_TAIL = (": the linear loop s_t+1 = R s_t + xi has no stationary distribution (Eq. 13, 14), so its covariance and "
         "predictive information do not exist")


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
    assert str(err) == message + _TAIL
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


# ---- check_spd / check_psd / symmetry --------------------------------------------------------------------------

def test_check_spd_accepts_positive_definite_batches():
    assert check_spd(torch.tensor(np.stack([_spd(3, s) for s in range(4)]))) is None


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
    with pytest.raises(ValueError, match=_full(message)):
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
    with pytest.raises(ValueError, match=_full(
            "D must be positive definite, but it is numerically singular (its Cholesky factorization fails; "
            "eigenvalues from 0.5 to 2)")):
        check_spd(torch.diag(torch.tensor([2.0, 0.5], dtype=F64)))
    batch = torch.stack([torch.eye(2, dtype=F64), torch.diag(torch.tensor([0.25, 3.0], dtype=F64))])
    with pytest.raises(ValueError, match=_full(
            "C must be positive definite, but it is numerically singular (its Cholesky factorization fails; "
            "eigenvalues from 0.25 to 3) at batch index (1,)")):
        check_spd(batch, "C")


def test_check_psd_accepts_singular_and_refuses_indefinite():
    v = torch.tensor([[1.0], [0.5], [0.2]], dtype=F64)
    assert check_psd(v @ v.mT) is None                          # rank 1: D = V D2 Vᵀ with one motor
    assert check_psd(torch.zeros(2, 3, 3)) is None
    with pytest.raises(ValueError, match=_full("D must be positive semi-definite, but its smallest eigenvalue is "
                                               "-0.001")):
        check_psd(torch.diag(torch.tensor([1.0, 2.0, -1e-3], dtype=F64)))
    with pytest.raises(ValueError, match=_full("D must be positive semi-definite, but its smallest eigenvalue is "
                                               "-0.1")):          # the first pivot fails (Cholesky info = 1)
        check_psd(torch.diag(torch.tensor([-0.1, 1.0], dtype=F64)))
    batch = torch.stack([torch.eye(2), torch.diag(torch.tensor([1.0, -0.5])), torch.diag(torch.tensor([-2.0, 1.0]))])
    with pytest.raises(ValueError, match=_full("Q must be positive semi-definite, but its smallest eigenvalue is "
                                               "-0.5 at batch index (1,)")):
        check_psd(batch, "Q")
    with pytest.raises(ValueError, match=_full("Q must be symmetric, but max |Q - Q^T| / max |Q| = 0.0001 > "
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
        with pytest.raises(ValueError, match=_full("D must be symmetric, but max |D - D^T| / max |D| = 1e-06 > "
                                                   "1e-10")):
            check(asym)
    indefinite = torch.stack([torch.diag(torch.tensor([1e6, 1.0], dtype=F64)),
                              torch.diag(torch.tensor([1.0, -1e-9], dtype=F64))])
    with pytest.raises(ValueError, match=_full("D must be positive semi-definite, but its smallest eigenvalue is "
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
    with pytest.raises(ValueError, match=_full(message)):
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
    with pytest.raises(ValueError, match=_full("x must be finite, found -inf at index (1, 0)")):
        check_finite(x, "x")
    with pytest.raises(ValueError, match=_full("s must be finite, found nan at index (2,)")):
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
            np.array([[1.0, 2.0], [2.0, -3.0]])] + [_stable(2, 0.2 + 0.1 * k, k) for k in range(7)]
    R = np.stack(mats)
    want = np.abs(np.linalg.eigvals(R)).max(-1)
    for got in (spectral_radius(torch.tensor(R)), spectral_radius(torch.tensor(R[:4])),
                torch.stack([spectral_radius(torch.tensor(m)) for m in mats])):
        np.testing.assert_allclose(got.numpy(), want[:len(got)], rtol=1e-12, atol=1e-15)
    one = spectral_radius(torch.tensor([[[-0.3]], [[0.2]]], dtype=F64))
    assert torch.equal(one, torch.tensor([0.3, 0.2], dtype=F64))
    R3 = np.stack([_stable(3, 0.4 + 0.1 * k, 10 + k) for k in range(3)])
    np.testing.assert_allclose(spectral_radius(torch.tensor(R3)).numpy(), [0.4, 0.5, 0.6], rtol=1e-12)
    R3 = np.stack([_stable(3, 0.3 + 0.05 * k, 20 + k) for k in range(10)]).reshape(5, 2, 3, 3)   # 10 > 8, n = 3
    np.testing.assert_allclose(spectral_radius(torch.tensor(R3)).numpy(), (0.3 + 0.05 * np.arange(10)).reshape(5, 2),
                               rtol=1e-12)
    R2 = np.stack(mats[:12]).reshape(3, 4, 2, 2)                                             # 12 > 8 in two dims
    np.testing.assert_allclose(spectral_radius(torch.tensor(R2)).numpy(), want[:12].reshape(3, 4), rtol=1e-12,
                               atol=1e-15)


# ---- lyapunov: the doubling ------------------------------------------------------------------------------------

def test_max_doubling_steps_is_the_documented_count():
    """⌈log2(0.4/eps)⌉: 51 in float64, 22 in float32, as the docstring says."""
    for dtype, np_dtype, documented in [(F64, np.float64, 51), (F32, np.float32, 22)]:
        assert lyap.max_doubling_steps(dtype) == math.ceil(math.log2(0.4 / np.finfo(np_dtype).eps)) == documented


def test_doubling_stops_only_when_the_remainder_is_strictly_below_eps():
    """R = 2^-13 (n = 1): after one step ‖A‖_F⁴ = 2^-52 = eps exactly, which is not below eps; the second step
    adds the term 2^-52 and Σ is the correctly rounded 1 / (1 − 2^-26)."""
    R = torch.tensor([[2.0 ** -13]], dtype=F64)
    S = lyap.lyapunov(R, torch.ones(1, 1, dtype=F64), method="doubling")
    assert S.item() == float(1 / (1 - Fraction(1, 2 ** 26)))
    S, taken, converged = lyap._doubling(R, torch.ones(1, 1, dtype=F64))
    assert taken == 2 and bool(converged)


@pytest.mark.parametrize("batch_first", [False, True])
def test_doubling_with_a_given_step_count_sums_exactly_that_many_terms(batch_first):
    """With ``steps`` given (the adjoint solve), exactly that many S-updates, unchecked: 2^steps terms of the
    series Eq. 13, however far from converged."""
    R = np.stack([_stable(3, 0.95, 1), _stable(3, 0.9, 2)])
    D = np.stack([_spd(3, 3), _spd(3, 4)])
    for steps in (1, 3):
        want = np.zeros_like(D)
        for i in range(2):
            P = D[i].copy()
            for _ in range(2 ** steps):
                want[i] += P
                P = R[i] @ P @ R[i].T
        Rt, Dt = torch.tensor(R), torch.tensor(D)
        if batch_first:                               # one element at a time: the batched-matmul path
            got = torch.stack([lyap._doubling(Rt[i], Dt[i], steps)[0] for i in range(2)])
        else:                                         # a batch of small n: the batch-last path
            got, taken, _ = lyap._doubling(Rt, Dt, steps)
            assert taken == steps
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-12)


def test_doubling_of_a_batch_of_larger_matrices():
    """n = 8 > BATCH_LAST_MAX_N with a batch: the batched-matmul doubling against SciPy, and an unstable
    element named by its index."""
    R = np.stack([_stable(8, rho, s) for s, rho in enumerate([0.5, 0.95, 0.8])])
    D = np.stack([_spd(8, 10 + s) for s in range(3)])
    S = lyap.lyapunov(torch.tensor(R), torch.tensor(D), method="doubling")
    for i in range(3):
        ref = sl.solve_discrete_lyapunov(R[i], D[i])
        np.testing.assert_allclose(S[i].numpy(), ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    R[1] = _stable(8, 1.2, 7)
    with pytest.raises(UnstableDynamicsError, match=r"batch index \(1,\)") as info:
        lyap.lyapunov(torch.tensor(R), torch.tensor(D), method="doubling")
    assert info.value.spectral_radius == pytest.approx(1.2, rel=1e-10) and info.value.index == (1,)


def test_doubling_of_a_stable_loop_with_huge_but_finite_powers():
    """R far from normal, ρ = 0.5: ‖R^k‖_F ≈ k 2^(1−k) 1e60 and Σ₁₁ ≈ 3e120, far from float64's overflow. The
    doubling returns Σ, equal to the series Eq. 13 summed in NumPy (it raised "not representable" before the fix:
    a fixed threshold ‖A_j‖_F² > 1e100 was taken for divergence); float32, where Σ would overflow, still says so."""
    R = np.array([[0.5, 1e60, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.3]])
    D = np.eye(3)
    series, P = np.zeros((3, 3)), D.copy()
    for _ in range(300):
        series += P
        P = R @ P @ R.T
    for Rt, Dt in [(R, D), (R[:2, :2], D[:2, :2])]:
        S = lyap.lyapunov(torch.tensor(Rt), torch.tensor(Dt), method="doubling")
        np.testing.assert_allclose(S.numpy(), series[:len(Rt), :len(Rt)], rtol=1e-12)
    R32 = torch.tensor([[0.5, 1e30, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.3]], dtype=F32)
    with pytest.raises(ValueError, match="not representable in torch.float32") as info:
        lyap.lyapunov(R32, torch.eye(3))
    assert not isinstance(info.value, UnstableDynamicsError)


def test_kronecker_with_two_batch_dimensions():
    """vec Σ = (I − R ⊗ R)⁻¹ vec D batched over (2, 3) (n = 4), against SciPy element by element."""
    R = np.stack([_stable(4, 0.3 + 0.1 * k, k) for k in range(6)]).reshape(2, 3, 4, 4)
    D = np.stack([_spd(4, 20 + k) for k in range(6)]).reshape(2, 3, 4, 4)
    S = lyap.lyapunov(torch.tensor(R), torch.tensor(D), method="kronecker")
    assert S.shape == (2, 3, 4, 4)
    for i in range(2):
        for j in range(3):
            np.testing.assert_allclose(S[i, j].numpy(), sl.solve_discrete_lyapunov(R[i, j], D[i, j]), rtol=1e-11)


@pytest.mark.parametrize("method", ["closed", "kronecker", "doubling"])
@pytest.mark.parametrize("shape", [(2, 1, 2), (2, 3, 1), (1, 2, 2)])
def test_solvers_over_two_batch_dimensions(method, shape):
    """Batch shapes whose second entry equals 1, 2 or 3 (so that no solver can take a batch size for n), each
    element against SciPy."""
    b1, b2, n = shape
    R = np.stack([_stable(n, 0.4 + 0.1 * k, 30 + k) for k in range(b1 * b2)]).reshape(b1, b2, n, n)
    D = np.stack([_spd(n, 40 + k) for k in range(b1 * b2)]).reshape(b1, b2, n, n)
    S = lyap.lyapunov(torch.tensor(R), torch.tensor(D), method=method)
    assert S.shape == (b1, b2, n, n)
    for i in range(b1):
        for j in range(b2):
            np.testing.assert_allclose(S[i, j].numpy(), sl.solve_discrete_lyapunov(R[i, j], D[i, j]), rtol=1e-11)


@pytest.mark.parametrize("method", ["doubling", "kronecker"])
def test_solver_function_gradient_for_a_general_D(method):
    """_Lyapunov solves Σ = R Σ Rᵀ + D for any D (a non-symmetric D gives a non-symmetric Σ); its adjoint
    gradient then is ∂L/∂D = Λ and ∂L/∂R = Λ R Σᵀ + Λᵀ R Σ, checked by finite differences."""
    g = torch.Generator().manual_seed(3)
    R = (0.3 * torch.randn(2, 3, 3, dtype=F64, generator=g)).requires_grad_()
    D = torch.randn(2, 3, 3, dtype=F64, generator=g).requires_grad_()
    S = lyap._Lyapunov.apply(R, D, method, None)[0]
    Rn, Dn = R.detach().numpy(), D.detach().numpy()
    for i in range(2):   # the forward against NumPy's Kronecker solve of the general equation
        vec = np.linalg.solve(np.eye(9) - np.kron(Rn[i], Rn[i]), Dn[i].reshape(-1))
        np.testing.assert_allclose(S[i].detach().numpy(), vec.reshape(3, 3), rtol=1e-12)
    assert torch.autograd.gradcheck(lambda R, D: lyap._Lyapunov.apply(R, D, method, None)[0], (R, D))


def test_closed_solver_reads_D_as_symmetric_and_its_gradient_is_symmetric():
    """The closed form solves for ½(D + Dᵀ): its gradient in D is symmetric, checked by finite differences."""
    g = torch.Generator().manual_seed(4)
    R = (0.4 * torch.randn(3, 2, 2, dtype=F64, generator=g)).requires_grad_()
    D = torch.randn(3, 2, 2, dtype=F64, generator=g).requires_grad_()
    f = lambda R, D: lyap._Lyapunov.apply(R, D, "closed", None)[0]  # noqa: E731
    Dsym = 0.5 * (D.detach() + D.detach().mT)
    for i in range(3):
        np.testing.assert_allclose(f(R, D)[i].detach().numpy(),
                                   sl.solve_discrete_lyapunov(R[i].detach().numpy(), Dsym[i].numpy()), rtol=1e-12)
    assert torch.autograd.gradcheck(f, (R, D))
    assert torch.autograd.gradgradcheck(f, (R, D))


# ---- lyapunov(): arguments, instability and overflow messages ------------------------------------------------

_I2 = torch.eye(2, dtype=F64)


@pytest.mark.parametrize(("R", "D", "kwargs", "message"), [
    (0.5 * _I2, _I2, {"method": "bartels"},
     "method must be 'auto', 'doubling', 'kronecker' or 'closed', got 'bartels'"),
    (0.5 * _I2, torch.eye(3, dtype=F64), {}, "D must have shape (..., 2, 2) to match R of shape (2, 2), got (3, 3)"),
    (0.5 * _I2, _I2.to("meta"), {}, "R and D must be on the same device, got cpu and meta"),
    (0.5 * torch.eye(2).expand(3, 2, 2), torch.eye(2).expand(2, 2, 2), {},
     "the batch shapes of R (3,) and D (2,) do not broadcast"),
    (0.5 * torch.eye(3), torch.eye(3), {"method": "closed"},
     "method='closed' is for n <= 2, got n = 3; use method='doubling'"),
    (0.5 * torch.eye(9), torch.eye(9), {"method": "kronecker"},
     "method='kronecker' solves an n^2 x n^2 system and is limited to n <= 8, got n = 9; use method='doubling'"),
    (torch.ones(3), torch.eye(3), {}, "R must have shape (..., n, n) with at least 2 dimensions, got shape (3,)"),
    (0.5 * _I2, torch.ones(2, 3), {}, "D must be square in its last two dimensions, got shape (2, 3)"),
    (torch.tensor([[0.5, math.nan], [0.0, 0.5]]), torch.eye(2), {}, "R must be finite, found nan at index (0, 1)"),
    (0.5 * _I2, torch.tensor([[1.0, 0.0], [0.0, math.inf]]), {}, "D must be finite, found inf at index (1, 1)"),
    (0.5 * _I2, torch.diag(torch.tensor([1.0, -0.1], dtype=F64)), {},
     "D must be positive semi-definite, but its smallest eigenvalue is -0.1"),
    (0.5 * _I2, torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=F64), {},
     "D must be symmetric, but max |D - D^T| / max |D| = 0.5 > 1e-10"),
])
def test_lyapunov_argument_messages(R, D, kwargs, message):
    with pytest.raises(ValueError, match=_full(message)):
        lyap.lyapunov(R, D, **kwargs)


@pytest.mark.parametrize("method", ["doubling", "kronecker", "closed"])
def test_lyapunov_without_checks_solves_for_the_symmetric_part_and_still_refuses_nan(method):
    """check=False skips the D checks: a non-symmetric D is read as ½(D + Dᵀ) (SciPy's solve of that); a NaN in R
    still ends in a ValueError naming the batch element."""
    R = np.array([[0.5, 0.3], [-0.2, 0.4]])
    D = np.array([[1.0, 0.6], [0.0, 2.0]])
    S = lyap.lyapunov(torch.tensor(R), torch.tensor(D), method=method, check=False)
    np.testing.assert_allclose(S.numpy(), sl.solve_discrete_lyapunov(R, 0.5 * (D + D.T)), rtol=1e-12)
    Rn = torch.stack([0.5 * _I2, torch.tensor([[math.nan, 0.0], [0.0, 0.5]], dtype=F64)])
    with pytest.raises(ValueError, match=_full("R must be finite, but its batch element (1,) holds NaN or inf")):
        lyap.lyapunov(Rn, _I2, method=method, check=False)
    with pytest.raises(ValueError, match=_full("R must be finite, but it holds NaN or inf")):   # no batch
        lyap.lyapunov(Rn[1], _I2, method=method, check=False)


@pytest.mark.parametrize(("dtype", "gap", "steps", "shown"), [(F64, 2e-15, 51, "1"), (F32, 6e-8, 22, "0.9999999404")])
def test_spectral_radius_within_rounding_of_one(dtype, gap, steps, shown):
    """ρ = 1 − gap with 2^steps·gap small: the series does not converge in max_doubling_steps, and the error says
    the radius is within rounding of 1 (not ≥ 1)."""
    R = (1 - gap) * torch.eye(3, dtype=dtype)
    with pytest.raises(UnstableDynamicsError) as info:
        lyap.lyapunov(R, torch.eye(3, dtype=dtype))
    assert str(info.value) == (f"R has spectral radius {shown} (within rounding of 1: the series Eq. 13 did not "
                               f"converge in {steps} doubling steps, i.e. 2^{steps} terms)" + _TAIL)
    assert info.value.spectral_radius == pytest.approx(1 - gap, abs=1e-7 if dtype == F32 else 1e-16)


@pytest.mark.parametrize("method", ["kronecker", "closed"])
def test_spectral_radius_one_and_above_is_unstable_for_the_direct_solvers(method):
    """ρ = 1 exactly (an eigenvalue 1 on the diagonal; a quarter turn) and ρ = 1.5 (where the linear equation
    still has a finite, but meaningless, solution): no stationary Σ, whichever the solver."""
    for R, shown, where in [(torch.diag(torch.tensor([1.0, 0.5], dtype=F64)), "1", ""),
                            (torch.stack([0.5 * _I2, torch.tensor([[0.0, -1.0], [1.0, 0.0]], dtype=F64)]), "1",
                             " at batch index (1,)"),
                            (torch.stack([0.5 * _I2, 0.9 * _I2, torch.diag(torch.tensor([0.2, -1.5], dtype=F64))]),
                             "1.5", " at batch index (2,)")]:
        with pytest.raises(UnstableDynamicsError) as info:
            lyap.lyapunov(R, _I2, method=method)
        assert str(info.value) == f"R has spectral radius {shown} >= 1" + where + _TAIL


@pytest.mark.parametrize("method", ["doubling", "kronecker", "closed"])
@pytest.mark.parametrize(("dtype", "M"), [(F32, 1e22), (F64, 1e200)])
def test_stable_but_unrepresentable_sigma_message(method, dtype, M):
    """ρ = 0.5 with an off-diagonal M: Σ₁₁ ≈ 3 M² overflows the dtype; each solver says the radius
    is < 1 and Σ not representable, naming the element (no UnstableDynamicsError)."""
    R = torch.stack([0.5 * torch.eye(2, dtype=dtype), torch.tensor([[0.5, M], [0.0, 0.5]], dtype=dtype)])
    with pytest.raises(ValueError) as info:
        lyap.lyapunov(R, torch.eye(2, dtype=dtype), method=method)
    assert str(info.value) == (f"R has spectral radius 0.5 < 1, but its stationary covariance Sigma is not "
                               f"representable in {dtype} (the powers R^k grow by many orders of magnitude before "
                               f"they decay: R is far from normal) at batch index (1,)")
    assert not isinstance(info.value, UnstableDynamicsError)
    R2 = torch.stack([R, R.flip(0)])            # two batch dimensions, bad at (0, 1) and (1, 0): the first named
    with pytest.raises(ValueError, match=r"not representable in .* at batch index \(0, 1\)$"):
        lyap.lyapunov(R2, torch.eye(2, dtype=dtype), method=method)
    with pytest.raises(ValueError, match="not representable") as info:   # one matrix, no batch: no index named
        lyap.lyapunov(R[1], torch.eye(2, dtype=dtype), method=method)
    assert str(info.value).endswith("(the powers R^k grow by many orders of magnitude before they decay: R is far "
                                    "from normal)")
    assert not isinstance(info.value, UnstableDynamicsError)


@pytest.mark.parametrize("method", ["closed", "kronecker", "doubling"])
def test_mixed_dtypes_are_solved_in_the_wider_one(method):
    """A float32 R with a float64 D (and the other way round) is solved in float64, from the float32 values
    taken exactly: SciPy's solve of the same numbers."""
    R = np.array([[0.5, 0.3], [-0.2, 0.4]])
    D = np.array([[1.0, 0.1], [0.1, 2.0]])
    for R_dtype, D_dtype in [(F32, F64), (F64, F32)]:
        Rt, Dt = torch.tensor(R, dtype=R_dtype), torch.tensor(D, dtype=D_dtype)
        S = lyap.lyapunov(Rt, Dt, method=method)
        assert S.dtype == F64
        np.testing.assert_allclose(S.numpy(), sl.solve_discrete_lyapunov(Rt.double().numpy(), Dt.double().numpy()),
                                   rtol=1e-13)


def test_auto_is_the_closed_form_up_to_n_2_and_the_doubling_above():
    """method='auto' picks the closed form for n <= 2 and the doubling otherwise (bit for bit the same numbers)."""
    for n, same in [(1, "closed"), (2, "closed"), (3, "doubling")]:
        R = torch.tensor(np.stack([_stable(n, 0.9, s) for s in range(3)]))
        D = torch.tensor(np.stack([_spd(n, 5 + s) for s in range(3)]))
        assert torch.equal(lyap.lyapunov(R, D), lyap.lyapunov(R, D, method=same))


# ---- small.Views -----------------------------------------------------------------------------------------------

def test_views_of_another_tensor_on_the_same_storage():
    """A transposed view shares the data pointer of its base: Views must still give it its own array."""
    x = torch.arange(6.0, dtype=F64).reshape(2, 3)
    v = small.Views()
    (a,) = v.get(x)
    assert a.shape == (2, 3)
    xt = x.mT
    assert xt.data_ptr() == x.data_ptr()
    (b,) = v.get(xt)
    assert b.shape == (3, 2) and np.array_equal(b, np.arange(6.0).reshape(2, 3).T)
    assert v.get() == ()


def test_a_direct_solver_asked_for_solves_a_loop_too_slow_for_doubling():
    """method="kronecker" is the Kronecker solve, not the doubling: at ρ = 1 − 1e-15 the series Eq. 13 does not
    converge in float64's 51 doubling steps (the doubling raises), while the linear system still has the
    stationary Σ = D / (1 − r²) (to the ≈ 5 % that rounding of 1 − r² allows)."""
    r = 1 - 1e-15
    R, D = r * torch.eye(3, dtype=F64), torch.eye(3, dtype=F64)
    with pytest.raises(UnstableDynamicsError):
        lyap.lyapunov(R, D, method="doubling")
    S = lyap.lyapunov(R, D, method="kronecker")
    np.testing.assert_allclose(S.numpy(), np.eye(3) / (1 - r * r), rtol=0.1)


def test_spectral_radius_names_r_and_reads_the_size_of_the_matrix_not_of_a_batch():
    """spectral_radius refuses a non-square R naming R; a (2, 1, 3, 3) batch (a batch dimension of size 1 where a
    2-d R has its column count) is a batch of 3 x 3 matrices, compared with NumPy's eigenvalues."""
    with pytest.raises(ValueError, match=r"^R must "):
        spectral_radius(torch.zeros(2, 3, dtype=F64))
    rng = np.random.default_rng(5)
    R = rng.standard_normal((2, 1, 3, 3)) * 0.4
    got = spectral_radius(torch.tensor(R))
    assert tuple(got.shape) == (2, 1)
    np.testing.assert_allclose(got.numpy(), np.abs(np.linalg.eigvals(R)).max(-1), rtol=1e-12)
