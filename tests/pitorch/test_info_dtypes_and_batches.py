"""pitorch.info: mixed dtypes, broadcasting and ill-conditioned inputs against the NumPy computation of Eq. 12
and Eq. 18."""

import numpy as np
import pytest
import torch

import pitorch

# --- pitorch.info ------------------------------------------------------------------------------------------


def _stable(P, n, seed, radius=0.7):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(P, n, n, dtype=torch.float64, generator=g)
    R = radius * X / torch.linalg.eigvals(X).abs().amax(-1)[:, None, None]
    Y = torch.randn(P, n, n, dtype=torch.float64, generator=g)
    D = torch.eye(n, dtype=torch.float64) + 0.2 * Y @ Y.mT
    return R, D


@pytest.mark.parametrize("method", ["auto", "doubling"])
def test_pi_objective_grad_with_one_damping_per_member_equals_autograd_member_by_member(method):
    """pitorch.pi_objective_grad with a tensor of dampings (one per member, R and D of shape (P, n, n)): member
    k's K_k and ∂K_k/∂R_k against K_k = PI(R_k, D_k) − λ_k tr Σ_k (Eq. 18, 37) evaluated by pitorch.pi_objective
    with a float damping and differentiated by autograd, one member at a time; value=False returns no K."""
    R, D = _stable(3, 3, seed=5)
    damping = torch.tensor([0.0, 0.3, 1.5], dtype=torch.float64)
    K, grad = pitorch.pi_objective_grad(R, D, damping, method=method)
    assert K.shape == (3,) and grad.shape == (3, 3, 3)
    for k in range(3):
        Rk = R[k].clone().requires_grad_()
        want_K = pitorch.pi_objective(Rk, D[k], damping=float(damping[k]))
        (want_g,) = torch.autograd.grad(want_K, Rk)
        assert float(K[k]) == pytest.approx(want_K.item(), rel=1e-12, abs=1e-12)
        torch.testing.assert_close(grad[k], want_g, rtol=1e-8, atol=1e-10)
    none, grad2 = pitorch.pi_objective_grad(R, D, damping, method=method, value=False)
    assert none is None
    torch.testing.assert_close(grad2, grad, rtol=0, atol=0)
    none, _ = pitorch.pi_objective_grad(R[0], D[0], 0.3, method=method, value=False)
    assert none is None
    with pytest.raises(ValueError) as info:
        pitorch.pi_objective_grad(R[0], D[0], damping)
    assert str(info.value) == "damping: one value per member needs R of shape (P = 3, n, n), got (3, 3)"
    with pytest.raises(ValueError) as info:
        pitorch.pi_objective_grad(R[:2], D[:2], damping)
    assert str(info.value) == "damping: one value per member needs R of shape (P = 3, n, n), got (2, 3, 3)"
    with pytest.raises(ValueError) as info:
        pitorch.pi_objective_grad(R[0].tolist(), D[0], damping)
    assert str(info.value) == "damping: one value per member needs R of shape (P = 3, n, n), got list"


def _time_local_pi_plain(R, D, tau):
    """½ ln|Σ_{τ|0}| − ½ ln|D| with Σ_{τ|0} = Σ_{k<τ} R^k D R^kᵀ (Eq. 12, 16), summed term by term in NumPy."""
    R, D = np.asarray(R, dtype=np.float64), np.asarray(D, dtype=np.float64)
    Sig = np.zeros_like(D)
    Rk = np.eye(len(R))
    for _ in range(tau):
        Sig += Rk @ D @ Rk.T
        Rk = R @ Rk
    return 0.5 * (np.linalg.slogdet(Sig)[1] - np.linalg.slogdet(D)[1])


def test_time_local_pi_mixes_dtypes_broadcasts_and_accepts_an_ill_conditioned_d():
    """time_local_pi against the plain sum of Eq. 12 in NumPy (float64): a float32 R with a float64 D is
    computed in float64; a batch of R against one D and one R against a batch of D broadcast, also for τ = 1
    (PI 0 for every element); a float32 D with condition number 1e6 (beyond 1/(16 n eps) = 2.6e5, but positive
    definite) is accepted, not declared singular."""
    R = torch.tensor([[0.5, 0.2], [-0.1, 0.7]], dtype=torch.float32)
    D = torch.tensor([[1.0, 0.3], [0.3, 0.5]], dtype=torch.float64)
    v = pitorch.time_local_pi(R, D, tau=3)
    assert v.dtype == torch.float64
    assert float(v) == pytest.approx(_time_local_pi_plain(R.double(), D, 3), rel=1e-12)
    v = pitorch.time_local_pi(D.to(torch.float32), R.double() @ R.double().mT + torch.eye(2, dtype=torch.float64), 2)
    assert v.dtype == torch.float64
    Rs = torch.stack([R.double(), 0.5 * R.double(), -R.double()])
    Ds = torch.stack([D, 2.0 * D, torch.eye(2, dtype=torch.float64)])
    for tau in (1, 2, 4):
        got_r, got_d = pitorch.time_local_pi(Rs, D, tau), pitorch.time_local_pi(R.double(), Ds, tau)
        assert got_r.shape == got_d.shape == (3,)
        for i in range(3):
            assert float(got_r[i]) == pytest.approx(_time_local_pi_plain(Rs[i], D, tau), rel=1e-12, abs=1e-14)
            assert float(got_d[i]) == pytest.approx(_time_local_pi_plain(R.double(), Ds[i], tau), rel=1e-12,
                                                    abs=1e-14)
    Dill = torch.diag(torch.tensor([1.0, 1e-6], dtype=torch.float32))
    v = pitorch.time_local_pi(R, Dill, tau=3)
    assert float(v) == pytest.approx(_time_local_pi_plain(R.double(), Dill.double(), 3), rel=1e-4)
