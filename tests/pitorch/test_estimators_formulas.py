"""pitorch.estimators (gaussian_pi, ksg_pi) against their definitions: the plug-in Gaussian PI from the sample
covariances, Kraskov's algorithm 1 over all pairs; their inputs and messages in full."""

import numpy as np
import pytest
import torch
from estimator_references import F64, full, gaussian_mi, ksg_reference, series

from pitorch.estimators import gaussian_pi, ksg_pi

# ================================================================================ pitorch.estimators: inputs

def test_samples_that_are_not_an_array_of_floats_are_named_by_type():
    """A value NumPy cannot make a numeric tensor of is refused with its type name."""
    with pytest.raises(ValueError, match=full("samples must be a tensor or array of floats, got str")):
        gaussian_pi("abc")


@pytest.mark.parametrize("shape", [(10, 0), (10, 0, 2), (10, 3, 0)])
def test_samples_with_an_empty_sensor_or_batch_axis_are_refused(shape):
    """n = 0 or B = 0 is no sample: the shape message, for a 2-D as well as a 3-D input."""
    with pytest.raises(ValueError, match=full(f"samples must have shape (T, n) or (T, B, n) with n, B >= 1, got "
                                               f"shape {shape}")):
        gaussian_pi(torch.zeros(shape, dtype=F64))


def test_too_few_pairs_message_names_what_each_estimator_needs():
    """need = τ + ⌈N_min / B⌉ time steps, the estimator's reason, and N = (T − τ)·B written out, including T <= τ
    (N = 0, not negative)."""
    s = series(8, 2, 0)
    with pytest.raises(ValueError, match=full(
            "samples must have at least 5 time steps for tau=3, got 3 (the KSG estimate needs N >= 2 pairs "
            "(s_t, s_t+tau); B = 1 trajectories of T time steps give N = (T - tau) * B = 0)")):
        ksg_pi(s[:3], tau=3)
    with pytest.raises(ValueError, match=full(
            "samples must have at least 8 time steps for tau=3, got 4 (the Gaussian estimate for n = 2 sensors (a "
            "nonsingular 4 x 4 joint covariance) needs N >= 5 pairs (s_t, s_t+tau); B = 1 trajectories of T time "
            "steps give N = (T - tau) * B = 1)")):
        gaussian_pi(s[:4], tau=3)
    three = np.stack([s[:2], s[2:4], s[4:6]], axis=1)       # (T = 2, B = 3, n = 2): N = 3 < 5
    with pytest.raises(ValueError, match=full(
            "samples must have at least 3 time steps for tau=1, got 2 (the Gaussian estimate for n = 2 sensors (a "
            "nonsingular 4 x 4 joint covariance) needs N >= 5 pairs (s_t, s_t+tau); B = 3 trajectories of T time "
            "steps give N = (T - tau) * B = 3)")):
        gaussian_pi(three)


def test_exactly_the_minimum_number_of_pairs_is_enough():
    """N = 2n + 1 pairs for the Gaussian estimate (the plug-in formula by NumPy log-determinants) and N = 2 for
    KSG (k = 1: the definition over both pairs)."""
    s = series(6, 2, 1)                                     # N = 5 = 2n + 1
    x, y = s[:-1], s[1:]
    C = np.cov(np.hstack([x, y]), rowvar=False, bias=True)
    assert gaussian_pi(torch.tensor(s)).item() == pytest.approx(gaussian_mi(C, 2), rel=1e-10)
    s3 = np.array([[0.0], [1.0], [3.0]])                     # N = 2
    assert ksg_pi(s3, k=1, standardize=False).item() == pytest.approx(
        ksg_reference(s3[:-1], s3[1:], 1), abs=1e-14)


# ================================================================================ gaussian_pi

@pytest.mark.parametrize("where", ["x", "y"])
def test_gaussian_pi_refuses_a_singular_covariance_in_one_window_only(where):
    """A sensor constant in x = s_t only (its one other value is the last sample) or in y = s_{t+1} only (the first
    sample): that marginal covariance is singular, the other is not, and the estimate is refused, message in full."""
    s = series(30, 2, 2)
    s[:, 1] = 0.0
    s[-1 if where == "x" else 0, 1] = 1.0
    with pytest.raises(ValueError, match=full(
            "samples have a singular covariance (a constant sensor, or sensors that are linearly dependent): the "
            "Gaussian predictive information is undefined")):
        gaussian_pi(s)


# ================================================================================ ksg_pi

def test_ksg_default_k_is_4():
    """ksg_pi(samples) is the k = 4 estimate (the documented default), by the definition over all pairs."""
    s = series(60, 2, 3)
    x, y = s[:-1], s[1:]
    want = ksg_reference(x / x.std(0), y / y.std(0), 4)
    assert ksg_pi(s).item() == pytest.approx(want, abs=1e-12)
    assert abs(want - ksg_reference(x / x.std(0), y / y.std(0), 5)) > 1e-3   # k matters for these data


def test_ksg_standardizes_float32_samples_in_float64():
    """float32 samples are converted to float64 before the standard deviations are taken: values of order 1e20
    (whose squares overflow float32) give the estimate of the same values in float64."""
    s32 = (series(50, 2, 4) * 1e20).astype(np.float32)
    s = s32.astype(np.float64)
    x, y = s[:-1], s[1:]
    want = ksg_reference(x / x.std(0), y / y.std(0), 3)
    assert ksg_pi(s32, k=3).item() == pytest.approx(want, abs=1e-12)
    assert ksg_pi(torch.tensor(s32), k=3).item() == pytest.approx(want, abs=1e-12)


def test_ksg_duplicates_message_counts_the_pairs_with_k_duplicates():
    """Three identical pairs with k = 2: each has 2 exact duplicates (ε_i = 0), and the message counts 3."""
    rng = np.random.default_rng(5)
    x = rng.standard_normal(20)
    y = rng.standard_normal(20)
    x[[3, 8, 15]] = 0.5
    y[[3, 8, 15]] = -1.0
    pairs = np.stack([x, y])[..., None]                      # (2, N, 1): N two-step trajectories = the pairs
    with pytest.raises(ValueError, match=full(
            "samples contain 3 pairs (s_t, s_t+tau) with at least k=2 exact duplicates: the KSG estimator assumes "
            "continuous data (add small noise)")):
        ksg_pi(pairs, k=2, standardize=False)
