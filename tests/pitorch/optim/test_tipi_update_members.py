"""pitorch.optim.tipi_update on stacked members against separate single-learner calls."""

import pytest
import torch

# --- pitorch.optim.tipi_update: stacked members ------------------------------------------------------------


def _tipi_buffers(P, tau, B, m, n, seed):
    g = torch.Generator().manual_seed(seed)
    F64 = torch.float64
    C = 0.9 * torch.eye(m, n, dtype=F64) + 0.3 * torch.randn(P, m, n, dtype=F64, generator=g)
    h = 0.1 * torch.randn(P, m, dtype=F64, generator=g)
    A = torch.eye(n, m, dtype=F64) + 0.2 * torch.randn(P, n, m, dtype=F64, generator=g)
    S = 0.1 * torch.randn(P, n, n, dtype=F64, generator=g)
    s = 0.4 * torch.randn(tau, P, B, n, dtype=F64, generator=g)
    z = s @ C.mT.unsqueeze(0) + h.unsqueeze(-2)
    xi = 0.05 * torch.randn(tau, P, B, n, dtype=F64, generator=g)
    Sigma = 0.01 * torch.eye(n, dtype=F64).expand(P, n, n).clone() + 0.002
    return C, h, A, S, s, torch.tanh(z), z, xi, Sigma


@pytest.mark.parametrize("tau", [2, 3])
def test_tipi_update_of_stacked_members_equals_each_member_alone(tau):
    """tipi_update on P stacked members (C of shape (P, m, n)), with one ε_C per member (one of them 0), against
    P separate single-learner calls with that member's float ε_C (the single-learner path is itself checked
    against the literal rule in tests/pitorch/optim/test_tipi.py). ε_C = 0 must switch the member's whole update
    off, damping included; a float ε_C for the stack must equal the same ε_C per member."""
    from pitorch.optim.tipi import tipi_update
    P, B, m, n = 3, 2, 2, 3
    bufs = _tipi_buffers(P, tau, B, m, n, seed=tau)
    C, h, A, S, s, a, z, xi, Sigma = bufs
    hyper = dict(damping=0.05, native=1.1, sense=0.8, bias_factor=0.7, clip_C=0.01, clip_h=0.02)
    lrs = torch.tensor([3.0, 0.0, 20.0], dtype=torch.float64)
    dC, dh, Sig, ds = tipi_update(*bufs, lr=lrs, **hyper)
    dCf, dhf, Sigf, dsf = tipi_update(*bufs, lr=3.0, **hyper)
    for p in range(P):
        one = (C[p], h[p], A[p], S[p], s[:, p], a[:, p], z[:, p], xi[:, p], Sigma[p])
        rC, rh, rS, rds = tipi_update(*one, lr=float(lrs[p]), **hyper)
        torch.testing.assert_close(dC[p], rC, rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(dh[p], rh, rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(Sig[p], rS, rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(ds[p], rds, rtol=1e-12, atol=1e-15)
        fC, fh, _, _ = tipi_update(*one, lr=3.0, **hyper)
        torch.testing.assert_close(dCf[p], fC, rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(dhf[p], fh, rtol=1e-12, atol=1e-15)
    assert torch.count_nonzero(dC[1]) == 0 and torch.count_nonzero(dh[1]) == 0
    assert torch.count_nonzero(dC[0]) == m * n and torch.count_nonzero(dh[2]) == m


def test_tipi_update_buffer_errors_name_the_buffer_and_what_it_got():
    """The argument checks of tipi_update against the messages written out by hand: the buffer's name, the shape
    it must have, and what it got (a shape, or the type of a non-tensor)."""
    from pitorch.optim.tipi import tipi_update
    C, h, A, S, s, a, z, xi, Sigma = (x[:, 0] if i in (4, 5, 6, 7) else x[0]
                                      for i, x in enumerate(_tipi_buffers(1, 2, 1, 2, 2, seed=0)))
    args = dict(C=C, h=h, A=A, S=S, s=s, a=a, z=z, xi=xi, Sigma=Sigma)
    cases = [("h", [0.0, 0.0], "h must be a tensor of shape (2,), got list"),
             ("h", h[:1], "h must be a tensor of shape (2,), got (1,)"),
             ("S", S[:1], "S must be a tensor of shape (2, 2), got (1, 2)"),
             ("a", a[:, :, :1], "a must be a tensor of shape (2, 1, 2), got (2, 1, 1)"),
             ("z", z.unsqueeze(0), "z must be a tensor of shape (2, 1, 2), got (1, 2, 1, 2)"),
             ("Sigma", Sigma[:1], "Sigma must be a tensor of shape (2, 2), got (1, 2)"),
             ("s", s[:1], "s must be a tensor of shape (tau, B, 2) with tau >= 2, got (1, 1, 2)"),
             ("s", "x", "s must be a tensor of shape (tau, B, 2) with tau >= 2, got str")]
    for name, value, message in cases:
        with pytest.raises(ValueError) as info:
            tipi_update(**{**args, name: value})
        assert str(info.value) == message
    with pytest.raises(ValueError) as info:
        tipi_update(**args, lr=torch.tensor([0.1]))
    assert str(info.value) == "lr: one rate per member needs stacked members (C of shape (P, m, n))"
    Ps = _tipi_buffers(2, 2, 1, 2, 2, seed=0)
    with pytest.raises(ValueError) as info:
        tipi_update(*Ps[:4], Ps[4][0], *Ps[5:])
    assert str(info.value) == "s must be a tensor of shape (tau, 2, B, 2) with tau >= 2, got (2, 1, 2)"
