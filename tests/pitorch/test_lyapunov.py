"""pitorch.lyapunov against scipy.linalg.solve_discrete_lyapunov, by residual, in a table of named cases."""

import math

import numpy as np
import pytest
import scipy.linalg as sl
import torch
from conftest import random_spd, random_stable

import pitorch
from pitorch.info import KRONECKER_MAX_N  # (pitorch.lyapunov is the function, not its module)
from pitorch.oscillator import anisotropic_noise, rotation


def _rot(c, phi):
    return (c * rotation(torch.tensor(phi, dtype=torch.float64))).numpy()


CASES = {
    # name: (R, D)
    "scalar": (np.array([[0.5]]), np.array([[2.0]])),
    "paper_random_world_c0.9_m0.8_phi_pi/2": (_rot(0.9, math.pi / 2), anisotropic_noise(0.8).numpy()),
    "paper_random_world_c0.5_m0.3_phi0.7": (_rot(0.5, 0.7), anisotropic_noise(0.3).numpy()),
    "paper_resonance_c0.4_w0.5": (_rot(0.4, 1.0) + _rot(0.5, 1.2), np.eye(2)),
    "non_normal_upper": (np.array([[0.5, 3.0], [0.0, 0.4]]), np.eye(2)),
    "jordan_block": (np.array([[0.9, 1.0], [0.0, 0.9]]), np.diag([1.0, 0.1])),
    "nilpotent": (np.array([[0.0, 1.0], [0.0, 0.0]]), np.eye(2)),
    "near_boundary_rotation_rho0.999": (_rot(0.999, 0.3), anisotropic_noise(0.5).numpy()),
    "near_boundary_n4_rho0.999": (random_stable(4, 0.999, 1), random_spd(4, 2)),
    "near_boundary_real_rho0.999": (np.diag([0.999, -0.5]), np.eye(2)),
    "random_n3": (random_stable(3, 0.8, 3), random_spd(3, 4)),
    "random_n8": (random_stable(8, 0.95, 5), random_spd(8, 6)),
    "random_n16": (random_stable(16, 0.9, 7), random_spd(16, 8)),
    "random_n32": (random_stable(32, 0.9, 9), random_spd(32, 10)),
    "random_n64": (random_stable(64, 0.95, 11), random_spd(64, 12)),
    "random_n64_rho0.999": (random_stable(64, 0.999, 13), random_spd(64, 14)),
    # positive semi-definite D: D = D1 + V D2 Vᵀ (Eq. 10) with D1 = 0 and fewer motors than sensors
    "scipy_psd_Q_diag(0,9)": (np.array([[0.0, 1.0], [-0.5, -1.0]]), np.diag([0.0, 9.0])),   # SciPy's own case
    "psd_rank1_n3_one_motor": (0.5 * np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.3, -0.2, 0.4]]),
                               np.outer([1.0, 0.5, 0.2], [1.0, 0.5, 0.2])),
    "psd_zero_noise": (np.diag([0.5, -0.3]), np.zeros((2, 2))),
}


def _rel(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


def _methods(n: int) -> list[str]:
    """The solvers that take an n × n problem (Kronecker: n <= 8, closed form: n <= 2)."""
    return ["doubling"] + (["kronecker"] if n <= KRONECKER_MAX_N else []) + (["closed"] if n <= 2 else [])


@pytest.mark.parametrize("name,method", [(name, m) for name, (R, _) in CASES.items() for m in _methods(len(R))])
def test_matches_scipy_and_residual(name, method):
    R, D = CASES[name]
    S = pitorch.lyapunov(torch.tensor(R), torch.tensor(D), method=method).numpy()
    ref = sl.solve_discrete_lyapunov(R, D)
    residual = S - R @ S @ R.T - D
    scale = max(np.max(np.abs(S)), np.finfo(float).tiny)
    assert np.max(np.abs(residual)) / scale < 1e-12
    if np.any(ref):
        assert _rel(S, ref) < 1e-10
    else:
        assert not np.any(S)
    assert np.allclose(S, S.T, rtol=0, atol=1e-12 * np.abs(S).max())


@pytest.mark.parametrize("name", ["paper_random_world_c0.9_m0.8_phi_pi/2", "random_n8", "random_n32",
                                  "non_normal_upper"])
def test_float32(name):
    R, D = CASES[name]
    S = pitorch.lyapunov(torch.tensor(R, dtype=torch.float32), torch.tensor(D, dtype=torch.float32))
    assert S.dtype == torch.float32
    assert _rel(S.numpy().astype(np.float64), sl.solve_discrete_lyapunov(R, D)) < 1e-4


def test_series_definition():
    """Σ equals the truncated series Σ_k R^k D R^kᵀ (Eq. 13)."""
    R, D = CASES["random_n3"]
    series, P = np.zeros_like(D), D.copy()
    for _ in range(400):
        series += P
        P = R @ P @ R.T
    S = pitorch.lyapunov(torch.tensor(R), torch.tensor(D)).numpy()
    assert _rel(S, series) < 1e-12


def test_batched_equals_looped():
    Rs = np.stack([random_stable(5, r, s) for s, r in enumerate([0.1, 0.5, 0.9, 0.99, 0.999, 0.3])])
    Ds = np.stack([random_spd(5, 100 + s) for s in range(6)])
    Rb = torch.tensor(Rs).reshape(2, 3, 5, 5)
    Db = torch.tensor(Ds).reshape(2, 3, 5, 5)
    Sb = pitorch.lyapunov(Rb, Db)
    assert Sb.shape == (2, 3, 5, 5)
    for i in range(6):
        Si = pitorch.lyapunov(torch.tensor(Rs[i]), torch.tensor(Ds[i]))
        torch.testing.assert_close(Sb.reshape(6, 5, 5)[i], Si, rtol=1e-12, atol=0)


def test_broadcast_D():
    Rs = torch.tensor(np.stack([random_stable(3, 0.7, s) for s in range(4)]))
    D = torch.tensor(random_spd(3, 0))
    S = pitorch.lyapunov(Rs, D)
    assert S.shape == (4, 3, 3)
    torch.testing.assert_close(S[2], pitorch.lyapunov(Rs[2], D))
    # and the other way round: one R, a batch of D
    Ds = torch.stack([D, 2 * D])
    S2 = pitorch.lyapunov(Rs[0], Ds)
    torch.testing.assert_close(S2[1], 2 * S2[0])


def _sym(X):
    return X @ X.mT + 0.5 * torch.eye(X.shape[-1], dtype=X.dtype)


@pytest.mark.parametrize("method", ["doubling", "kronecker"])
def test_gradcheck(method):
    g = torch.Generator().manual_seed(1)
    R = (0.3 * torch.randn(2, 3, 3, dtype=torch.float64, generator=g)).requires_grad_()
    X = torch.randn(2, 3, 3, dtype=torch.float64, generator=g).requires_grad_()
    f = lambda R, X: pitorch.lyapunov(R, _sym(X), method=method)  # noqa: E731
    assert torch.autograd.gradcheck(f, (R, X))
    assert torch.autograd.gradgradcheck(f, (R, X))


def test_gradcheck_near_boundary():
    R = torch.tensor(random_stable(3, 0.99, 21)).requires_grad_()
    D = torch.tensor(random_spd(3, 22))
    assert torch.autograd.gradcheck(lambda R: pitorch.lyapunov(R, D), (R,), rtol=1e-5)


def test_backward_is_adjoint_not_unrolled():
    """The graph holds one node for the solve: no unrolled doubling steps."""
    R = torch.tensor(random_stable(3, 0.9, 0)).requires_grad_()
    S = pitorch.lyapunov(R, torch.eye(3, dtype=torch.float64))
    assert type(S.grad_fn).__name__ == "_LyapunovBackward"


@pytest.mark.parametrize("rho", [1.0, 1.0001, 1.5, 10.0])
def test_unstable_raises_with_value(rho):
    R = torch.tensor(random_stable(3, rho, 4))
    with pytest.raises(pitorch.UnstableDynamicsError, match="spectral radius") as info:
        pitorch.lyapunov(R, torch.eye(3, dtype=torch.float64))
    assert info.value.spectral_radius == pytest.approx(rho, rel=1e-6)
    assert f"{info.value.spectral_radius:.10g}" in str(info.value)
    assert isinstance(info.value, ValueError)


def test_unstable_names_batch_element():
    Rs = torch.stack([0.5 * torch.eye(2), 0.9 * torch.eye(2), 1.2 * torch.eye(2)]).double()
    with pytest.raises(pitorch.UnstableDynamicsError, match=r"batch index \(2,\)") as info:
        pitorch.lyapunov(Rs, torch.eye(2, dtype=torch.float64))
    assert info.value.spectral_radius == pytest.approx(1.2)
    for method in ("kronecker", "doubling"):
        with pytest.raises(pitorch.UnstableDynamicsError, match=r"batch index \(2,\)"):
            pitorch.lyapunov(Rs, torch.eye(2, dtype=torch.float64), method=method)


BAD = {
    "D not symmetric": (0.5 * np.eye(2), np.array([[1.0, 0.5], [0.0, 1.0]]), "symmetric"),
    "D indefinite": (0.5 * np.eye(2), np.diag([1.0, -0.1]), "positive semi-definite, but its smallest "
                                                            "eigenvalue is -0.1"),
    "D indefinite n3": (0.5 * np.eye(3), np.diag([1.0, 2.0, -1e-3]), "positive semi-definite"),
    "D shape": (0.5 * np.eye(2), np.eye(3), r"D must have shape \(\.\.\., 2, 2\)"),
    "R not square": (np.ones((2, 3)), np.eye(2), "square"),
    "R vector": (np.ones(3), np.eye(3), "at least 2 dimensions"),
    "R nan": (np.array([[0.5, np.nan], [0.0, 0.5]]), np.eye(2), "finite"),
    "D inf": (0.5 * np.eye(2), np.array([[np.inf, 0.0], [0.0, 1.0]]), "finite"),
    "batch mismatch": (np.stack([0.5 * np.eye(2)] * 3), np.stack([np.eye(2)] * 2), "broadcast"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_input(name):
    R, D, match = BAD[name]
    with pytest.raises(ValueError, match=match):
        pitorch.lyapunov(torch.tensor(R), torch.tensor(D))


def test_pi_of_a_singular_conditional_covariance_is_a_clear_error():
    """PSD D: Σ exists, but for τ = 1 Σ_{1|0} = D is singular and the PI is infinite; over τ = 2 steps the loop
    spreads the noise over both sensors of SciPy's case, and the PI is finite and equals ½ ln|Σ| − ½ ln|Σ_τ|
    from NumPy's determinants."""
    R, D = CASES["scipy_psd_Q_diag(0,9)"]
    for method in _methods(2):
        with pytest.raises(ValueError, match="singular for tau = 1.*infinite"):
            pitorch.predictive_information(torch.tensor(R), torch.tensor(D), method=method)
        for tau in (2, 3):
            S = sl.solve_discrete_lyapunov(R, D)
            cond = S - np.linalg.matrix_power(R, tau) @ S @ np.linalg.matrix_power(R, tau).T
            ref = 0.5 * (np.linalg.slogdet(S)[1] - np.linalg.slogdet(cond)[1])
            got = pitorch.predictive_information(torch.tensor(R), torch.tensor(D), tau=tau, method=method)
            assert got.item() == pytest.approx(ref, rel=1e-10)
    R, D = CASES["psd_rank1_n3_one_motor"]   # one motor, three sensors: rank Σ_τ = min(τ, 3)
    for tau in (1, 2):
        with pytest.raises(ValueError, match=f"singular for tau = {tau}"):
            pitorch.predictive_information(torch.tensor(R), torch.tensor(D), tau=tau)
    S = sl.solve_discrete_lyapunov(R, D)
    cond = S - np.linalg.matrix_power(R, 3) @ S @ np.linalg.matrix_power(R, 3).T
    ref = 0.5 * (np.linalg.slogdet(S)[1] - np.linalg.slogdet(cond)[1])
    assert pitorch.predictive_information(torch.tensor(R), torch.tensor(D), tau=3).item() == \
        pytest.approx(ref, rel=1e-8)
    with pytest.raises(ValueError, match="Sigma is singular|singular for tau = 1"):   # no noise at all
        pitorch.predictive_information(*(torch.tensor(x) for x in CASES["psd_zero_noise"]))
    with pytest.raises(ValueError, match="positive definite"):   # ½ ln|D| of the time-local PI needs D ≻ 0
        pitorch.time_local_pi(torch.tensor(R), torch.tensor(D), tau=3)


def test_bad_dtype_and_method():
    with pytest.raises(ValueError, match="floating dtype"):
        pitorch.lyapunov(torch.eye(2, dtype=torch.int64), torch.eye(2))
    with pytest.raises(ValueError, match="method"):
        pitorch.lyapunov(0.5 * torch.eye(2), torch.eye(2), method="bartels")
    with pytest.raises(ValueError, match="n <= 8"):
        pitorch.lyapunov(0.5 * torch.eye(9), torch.eye(9), method="kronecker")
    with pytest.raises(ValueError, match="n <= 2"):
        pitorch.lyapunov(0.5 * torch.eye(3), torch.eye(3), method="closed")


@pytest.mark.parametrize("n", [1, 2])
def test_closed_form_gradcheck_and_auto_choice(n):
    g = torch.Generator().manual_seed(5)
    R = (0.4 * torch.randn(3, n, n, dtype=torch.float64, generator=g)).requires_grad_()
    X = torch.randn(3, n, n, dtype=torch.float64, generator=g).requires_grad_()
    f = lambda R, X: pitorch.lyapunov(R, _sym(X), method="closed")  # noqa: E731
    assert torch.autograd.gradcheck(f, (R, X))
    assert torch.autograd.gradgradcheck(f, (R, X))
    a = pitorch.lyapunov(R, _sym(X))                       # auto = closed for n <= 2
    b = pitorch.lyapunov(R, _sym(X), method="doubling")
    torch.testing.assert_close(a, b, rtol=1e-12, atol=0)


def test_accepts_numpy_and_promotes():
    S = pitorch.lyapunov(0.5 * np.eye(2), torch.eye(2, dtype=torch.float32))
    assert S.dtype == torch.float64
    torch.testing.assert_close(S, torch.eye(2, dtype=torch.float64) / 0.75)


@pytest.mark.parametrize("method", ["closed", "kronecker", "doubling"])
def test_without_a_graph_to_record_the_solve_gives_the_same_sigma_and_no_grad_fn(method):
    """Outside autograd (no_grad, or inputs that need no gradient) the solve skips autograd.Function's dispatch:
    the same Σ to the bit, and a differentiable call still records its adjoint."""
    g = torch.Generator().manual_seed(3)
    R = 0.6 * torch.randn(4, 2, 2, generator=g, dtype=torch.float64)
    D = torch.eye(2, dtype=torch.float64) + 0.1
    with torch.no_grad():
        plain = pitorch.lyapunov(R, D, method=method)
    Rg = R.clone().requires_grad_(True)
    graph = pitorch.lyapunov(Rg, D, method=method)
    assert plain.grad_fn is None and graph.grad_fn is not None
    assert torch.equal(plain, graph.detach())
    assert torch.equal(pitorch.lyapunov(R, D, method=method), plain)
