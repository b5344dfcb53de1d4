"""pitorch.oscillator against its closed forms written out (Eq. 27-34) and the discrete Lyapunov equation
solved in NumPy; landscape_maxima against its documented peak rule on designed curves; messages in full."""

import math

import numpy as np
import pytest
import torch
from oscillator_references import F32, F64, lyapunov_np, rot_np, unstable_message

import pitorch
import pitorch.info
from pitorch import oscillator as osc

# ======================================= pitorch.oscillator =======================================

# every argument of every closed form, made NaN in turn: the message names that argument
NAMED = [
    (osc.anisotropic_noise, (0.3, 2.0), ["m", "sigma2"]),
    (osc.random_world_sigma_det, (0.5, 0.3, 0.7, 2.0), ["c", "m", "phi", "sigma2"]),
    (osc.random_world_pi, (0.5, 0.3, 0.7), ["c", "m", "phi"]),
    (osc.random_world_covariance, (0.5, 0.3, 0.7), ["c", "m", "phi"]),
    (osc.resonance_pi, (0.3, 0.4, 0.7, 1.1), ["c", "w", "phi", "omega"]),
]


@pytest.mark.parametrize("fn,args,names", NAMED, ids=[f[0].__name__ for f in NAMED])
def test_non_finite_argument_is_named_in_the_message(fn, args, names):
    """A NaN in argument k gives exactly "<name of k> must be finite, got nan"."""
    for k, name in enumerate(names):
        bad = list(args)
        bad[k] = float("nan")
        with pytest.raises(ValueError) as info:
            fn(*bad)
        assert str(info.value) == f"{name} must be finite, got nan"


def test_non_number_argument_message():
    with pytest.raises(ValueError) as info:
        osc.rotation("abc")
    assert str(info.value) == "phi must be a number or a floating tensor, got 'abc'"


def test_python_numbers_take_the_dtype_of_the_first_tensor():
    """With c (or m) a float32 tensor and every other argument a Python number, each closed form is computed and
    returned in float32 (the numbers are made like the first tensor), with the closed-form values."""
    c, m, phi, s2 = 0.8, 0.6, 0.4, 2.0
    c32, m32 = torch.tensor(c, dtype=F32), torch.tensor(m, dtype=F32)
    cphi2 = c**2 * math.sin(phi) ** 2 / (1 - c**2) ** 2
    D = osc.anisotropic_noise(m32, s2)
    assert D.dtype == F32
    np.testing.assert_allclose(D.numpy(), np.diag([s2 * (1 - m), s2 * (1 + m)]), rtol=1e-6)
    det = osc.random_world_sigma_det(c32, m, phi, s2)
    assert det.dtype == F32
    assert det.item() == pytest.approx((1 - m**2 / (1 + 4 * cphi2)) * s2**2 / (1 - c**2) ** 2, rel=1e-5)
    pi = osc.random_world_pi(c32, m, phi)
    assert pi.dtype == F32
    mstar2 = m**2 / (1 + 4 * cphi2)
    assert pi.item() == pytest.approx(-math.log(1 - c**2) + 0.5 * math.log((1 - mstar2) / (1 - m**2)), rel=1e-5)
    R = c * rot_np(phi)
    cov = osc.random_world_covariance(c32, m, phi)
    assert cov.dtype == F32
    np.testing.assert_allclose(cov.numpy(), lyapunov_np(R, np.diag([1 - m, 1 + m])), rtol=1e-4)
    w, omega = 0.1, 1.0
    res = osc.resonance_pi(c32, w, phi, omega)
    assert res.dtype == F32
    assert res.item() == pytest.approx(-math.log(1 - (c**2 + w**2 + 2 * c * w * math.cos(phi - omega))), rel=1e-5)


def test_anisotropic_noise_batched_and_sigma2_boundary():
    """m of shape (3,) gives (3, 2, 2) = σ² diag(1 − m_k, 1 + m_k); σ² = 0 is refused (σ² > 0)."""
    m = torch.tensor([-0.5, 0.0, 0.9], dtype=F64)
    D = osc.anisotropic_noise(m, 3.0)
    assert D.shape == (3, 2, 2)
    for k, mk in enumerate(m.tolist()):
        np.testing.assert_array_equal(D[k].numpy(), np.diag([3.0 * (1 - mk), 3.0 * (1 + mk)]))
    with pytest.raises(ValueError) as info:
        osc.anisotropic_noise(0.1, 0.0)
    assert str(info.value) == "sigma2 must be > 0, got 0.0"


@pytest.mark.parametrize("c", [1.0, -1.2])
def test_unstable_random_world_message_in_full(c):
    """|c| ≥ 1: UnstableDynamicsError naming R = c U(φ) and |c| as its spectral radius, from all three forms."""
    msg = unstable_message("R = c U(phi) (|c| is its spectral radius)", abs(c))
    for fn in (lambda: osc.random_world_pi(c, 0.1, 0.3), lambda: osc.random_world_sigma_det(c, 0.1, 0.3),
               lambda: osc.random_world_covariance(c, 0.1, 0.3)):
        with pytest.raises(pitorch.UnstableDynamicsError) as info:
            fn()
        assert str(info.value) == msg


@pytest.mark.parametrize("m", [1.0, -1.0, 1.5])
def test_random_world_pi_refuses_m_outside_the_open_interval(m):
    with pytest.raises(ValueError) as info:
        osc.random_world_pi(0.5, m, 0.3)
    assert str(info.value) == f"m must satisfy |m| < 1, got {m}"


@pytest.mark.parametrize("sigma2", [0.5, 2.0, 3.0])
def test_sigma_det_scales_as_sigma2_squared(sigma2):
    """|Σ| for D = σ² diag(1 − m, 1 + m) against det of the NumPy Lyapunov solution (σ² ≠ 1: |Σ| ∝ σ⁴)."""
    c, m, phi = 0.7, 0.4, 1.1
    Sigma = lyapunov_np(c * rot_np(phi), sigma2 * np.diag([1 - m, 1 + m]))
    assert osc.random_world_sigma_det(c, m, phi, sigma2).item() == pytest.approx(np.linalg.det(Sigma), rel=1e-12)


def test_random_world_covariance_batched_over_phi():
    """φ of shape (3,) gives (3, 2, 2), entry k the Lyapunov solution at φ_k (the printed Maple matrix)."""
    c, m = 0.8, 0.5
    phis = [0.2, 1.0, 2.5]
    cov = osc.random_world_covariance(c, m, torch.tensor(phis, dtype=F64))
    assert cov.shape == (3, 2, 2)
    for k, phi in enumerate(phis):
        np.testing.assert_allclose(cov[k].numpy(), lyapunov_np(c * rot_np(phi), np.diag([1 - m, 1 + m])),
                                   rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("c,w,mu", [(0.5, 0.5, 1.0), (0.7, 0.6, 1.69)])
def test_resonance_unstable_at_mu_one_and_above(c, w, mu):
    """μ = (c + w)² at φ = ω: μ = 1 exactly (0.5 + 0.5) is already unstable; the message names R = c U(φ) + w U(ω)
    and its spectral radius √μ."""
    with pytest.raises(pitorch.UnstableDynamicsError) as info:
        osc.resonance_pi(c, w, 0.3, 0.3)
    assert str(info.value) == unstable_message("R = c U(phi) + w U(omega)", math.sqrt(mu))


# --- landscape_maxima: the documented peak rule on designed curves ------------------------------------------

CURVES = {   # tau: PI over a 10-point grid, designed for the rule "x_i > x_(i-1) and x_i >= x_(i+1), 0 < i < 9"
    1: [0.0, 3.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 4.0, 0.0],            # peaks next to both ends
    2: [5.0, 4.0, 6.0, 6.0, 2.0, 10.0 - 1e-9, 1.0, 10.0, 1.0, 3.0],   # a plateau; a peak exactly 1e-9 below the top
    3: [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0],            # increasing: no interior maximum
}


EXPECTED = {   # (grid index, kind), by the rule written out by hand
    1: [(1, "local"), (8, "global")],
    2: [(2, "local"), (5, "local"), (7, "global")],   # not 0 (an end), not 3 (does not exceed its left neighbour)
    3: [],
}


def test_landscape_maxima_applies_the_documented_peak_rule(monkeypatch):
    """With the PI replaced by designed curves: the interior grid points that exceed their left neighbour and are
    not below their right one (a plateau counts once, at its left end; the ends never count), "global" only if
    more than 1e-9 above top − 1e-9, and an empty list where there is no interior maximum."""
    points, c, m = 10, 0.9, 0.8

    def fake_pi(R, D, tau):
        phis = torch.linspace(0, math.pi, points, dtype=F64)
        torch.testing.assert_close(R, c * osc.rotation(phis), rtol=0, atol=0)
        torch.testing.assert_close(D, torch.diag(torch.tensor([1 - m, 1 + m], dtype=F64)), rtol=0, atol=0)
        return torch.tensor(CURVES[tau], dtype=F64)

    monkeypatch.setattr(pitorch.info, "predictive_information", fake_pi)
    phis, curves, maxima = osc.landscape_maxima(c, m, [1, 2, 3], points)
    for tau, want in EXPECTED.items():
        assert curves[tau].tolist() == CURVES[tau]
        got = maxima[tau]
        assert [(round(phi / (math.pi / (points - 1))), kind) for phi, _, kind in got] == want
        for (phi, value, _), (i, _) in zip(got, want, strict=True):
            assert phi == pytest.approx(math.pi * i / (points - 1), rel=1e-15)
            assert value == CURVES[tau][i]


def test_landscape_maxima_coarse_grid_has_no_peak():
    """Fixed bug: 3 grid points at τ = 2 (c = 0.9, m = 0.8) have no interior maximum (PI(π/2) does not exceed
    PI(0): the τ = 2 maxima lie off π/2); this used to raise "max() arg is an empty sequence"."""
    _, curves, maxima = osc.landscape_maxima(0.9, 0.8, [1, 2], 3)
    x = curves[2].tolist()
    assert not x[1] > x[0]
    assert maxima[2] == []
    ((phi, value, kind),) = maxima[1]
    assert phi == pytest.approx(math.pi / 2) and kind == "global"
    assert value == pytest.approx(osc.random_world_pi(0.9, 0.8, math.pi / 2).item(), rel=1e-10)
