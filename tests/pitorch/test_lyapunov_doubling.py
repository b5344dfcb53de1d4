"""pitorch.lyapunov: the doubling iteration against the series Eq. 13 written out and SciPy's solver; the
solvers' arguments, instability and overflow messages in full."""

import math
from fractions import Fraction

import numpy as np
import pytest
import scipy.linalg as sl
import torch
from check_references import F32, F64, TAIL, full, lyap, spd, stable

from pitorch.stability import UnstableDynamicsError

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
    R = np.stack([stable(3, 0.95, 1), stable(3, 0.9, 2)])
    D = np.stack([spd(3, 3), spd(3, 4)])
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
    R = np.stack([stable(8, rho, s) for s, rho in enumerate([0.5, 0.95, 0.8])])
    D = np.stack([spd(8, 10 + s) for s in range(3)])
    S = lyap.lyapunov(torch.tensor(R), torch.tensor(D), method="doubling")
    for i in range(3):
        ref = sl.solve_discrete_lyapunov(R[i], D[i])
        np.testing.assert_allclose(S[i].numpy(), ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    R[1] = stable(8, 1.2, 7)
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
    R = np.stack([stable(4, 0.3 + 0.1 * k, k) for k in range(6)]).reshape(2, 3, 4, 4)
    D = np.stack([spd(4, 20 + k) for k in range(6)]).reshape(2, 3, 4, 4)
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
    R = np.stack([stable(n, 0.4 + 0.1 * k, 30 + k) for k in range(b1 * b2)]).reshape(b1, b2, n, n)
    D = np.stack([spd(n, 40 + k) for k in range(b1 * b2)]).reshape(b1, b2, n, n)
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

I2 = torch.eye(2, dtype=F64)


@pytest.mark.parametrize(("R", "D", "kwargs", "message"), [
    (0.5 * I2, I2, {"method": "bartels"},
     "method must be 'auto', 'doubling', 'kronecker' or 'closed', got 'bartels'"),
    (0.5 * I2, torch.eye(3, dtype=F64), {}, "D must have shape (..., 2, 2) to match R of shape (2, 2), got (3, 3)"),
    (0.5 * I2, I2.to("meta"), {}, "R and D must be on the same device, got cpu and meta"),
    (0.5 * torch.eye(2).expand(3, 2, 2), torch.eye(2).expand(2, 2, 2), {},
     "the batch shapes of R (3,) and D (2,) do not broadcast"),
    (0.5 * torch.eye(3), torch.eye(3), {"method": "closed"},
     "method='closed' is for n <= 2, got n = 3; use method='doubling'"),
    (0.5 * torch.eye(9), torch.eye(9), {"method": "kronecker"},
     "method='kronecker' solves an n^2 x n^2 system and is limited to n <= 8, got n = 9; use method='doubling'"),
    (torch.ones(3), torch.eye(3), {}, "R must have shape (..., n, n) with at least 2 dimensions, got shape (3,)"),
    (0.5 * I2, torch.ones(2, 3), {}, "D must be square in its last two dimensions, got shape (2, 3)"),
    (torch.tensor([[0.5, math.nan], [0.0, 0.5]]), torch.eye(2), {}, "R must be finite, found nan at index (0, 1)"),
    (0.5 * I2, torch.tensor([[1.0, 0.0], [0.0, math.inf]]), {}, "D must be finite, found inf at index (1, 1)"),
    (0.5 * I2, torch.diag(torch.tensor([1.0, -0.1], dtype=F64)), {},
     "D must be positive semi-definite, but its smallest eigenvalue is -0.1"),
    (0.5 * I2, torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=F64), {},
     "D must be symmetric, but max |D - D^T| / max |D| = 0.5 > 1e-10"),
])
def test_lyapunov_argument_messages(R, D, kwargs, message):
    with pytest.raises(ValueError, match=full(message)):
        lyap.lyapunov(R, D, **kwargs)


@pytest.mark.parametrize("method", ["doubling", "kronecker", "closed"])
def test_lyapunov_without_checks_solves_for_the_symmetric_part_and_still_refuses_nan(method):
    """check=False skips the D checks: a non-symmetric D is read as ½(D + Dᵀ) (SciPy's solve of that); a NaN in R
    still ends in a ValueError naming the batch element."""
    R = np.array([[0.5, 0.3], [-0.2, 0.4]])
    D = np.array([[1.0, 0.6], [0.0, 2.0]])
    S = lyap.lyapunov(torch.tensor(R), torch.tensor(D), method=method, check=False)
    np.testing.assert_allclose(S.numpy(), sl.solve_discrete_lyapunov(R, 0.5 * (D + D.T)), rtol=1e-12)
    Rn = torch.stack([0.5 * I2, torch.tensor([[math.nan, 0.0], [0.0, 0.5]], dtype=F64)])
    with pytest.raises(ValueError, match=full("R must be finite, but its batch element (1,) holds NaN or inf")):
        lyap.lyapunov(Rn, I2, method=method, check=False)
    with pytest.raises(ValueError, match=full("R must be finite, but it holds NaN or inf")):   # no batch
        lyap.lyapunov(Rn[1], I2, method=method, check=False)


@pytest.mark.parametrize(("dtype", "gap", "steps", "shown"), [(F64, 2e-15, 51, "1"), (F32, 6e-8, 22, "0.9999999404")])
def test_spectral_radius_within_rounding_of_one(dtype, gap, steps, shown):
    """ρ = 1 − gap with 2^steps·gap small: the series does not converge in max_doubling_steps, and the error says
    the radius is within rounding of 1 (not ≥ 1)."""
    R = (1 - gap) * torch.eye(3, dtype=dtype)
    with pytest.raises(UnstableDynamicsError) as info:
        lyap.lyapunov(R, torch.eye(3, dtype=dtype))
    assert str(info.value) == (f"R has spectral radius {shown} (within rounding of 1: the series Eq. 13 did not "
                               f"converge in {steps} doubling steps, i.e. 2^{steps} terms)" + TAIL)
    assert info.value.spectral_radius == pytest.approx(1 - gap, abs=1e-7 if dtype == F32 else 1e-16)


@pytest.mark.parametrize("method", ["kronecker", "closed"])
def test_spectral_radius_one_and_above_is_unstable_for_the_direct_solvers(method):
    """ρ = 1 exactly (an eigenvalue 1 on the diagonal; a quarter turn) and ρ = 1.5 (where the linear equation
    still has a finite, but meaningless, solution): no stationary Σ, whichever the solver."""
    for R, shown, where in [(torch.diag(torch.tensor([1.0, 0.5], dtype=F64)), "1", ""),
                            (torch.stack([0.5 * I2, torch.tensor([[0.0, -1.0], [1.0, 0.0]], dtype=F64)]), "1",
                             " at batch index (1,)"),
                            (torch.stack([0.5 * I2, 0.9 * I2, torch.diag(torch.tensor([0.2, -1.5], dtype=F64))]),
                             "1.5", " at batch index (2,)")]:
        with pytest.raises(UnstableDynamicsError) as info:
            lyap.lyapunov(R, I2, method=method)
        assert str(info.value) == f"R has spectral radius {shown} >= 1" + where + TAIL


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
        R = torch.tensor(np.stack([stable(n, 0.9, s) for s in range(3)]))
        D = torch.tensor(np.stack([spd(n, 5 + s) for s in range(3)]))
        assert torch.equal(lyap.lyapunov(R, D), lyap.lyapunov(R, D, method=same))
