"""The fixed problem of the TiPI tests against the literal rule (tests/pitorch/optim/test_tipi.py): C, h, the
model, Σ and the buffers of one robot, and the factories of an optimizer and of a sensor sequence."""

import torch

from pitorch.optim.tipi import TiPI

F64 = torch.float64
INF = float("inf")


C0 = [[0.8, -0.4], [0.3, 1.1]]


H0 = [0.1, -0.2]


A0 = [[1.0, 0.2], [-0.1, 0.9]]


S0 = [[0.05, 0.01], [0.0, 0.05]]


SIGMA0 = [[0.02, 0.004], [0.004, 0.012]]
S_BUF = [[0.3, -0.2], [0.1, 0.4], [-0.5, 0.2]]          # s_t, s_{t−1}, s_{t−2}
XI_BUF = [[0.04, -0.03], [0.02, 0.05], [-0.01, 0.03]]   # ξ_t, ξ_{t−1}, ξ_{t−2}


def make_buffers(tau, xi_scale=1.0, C=C0, h=H0):
    """Lag-indexed buffers (τ, 1, ·) with z = C s + h and a = tanh(z)."""
    s = torch.tensor(S_BUF[:tau], dtype=F64).unsqueeze(1)
    z = s @ torch.tensor(C, dtype=F64).T + torch.tensor(h, dtype=F64)
    xi = xi_scale * torch.tensor(XI_BUF[:tau], dtype=F64).unsqueeze(1)
    return s, torch.tanh(z), z, xi


# -- the optimizer: buffers, index conventions, batching --------------------------------------------------------------

def sensor_sequence(steps, B, n=2, seed=0, scale=0.3):
    gen = torch.Generator().manual_seed(seed)
    return [scale * torch.randn(B, n, dtype=F64, generator=gen) for _ in range(steps)]


def make_opt(tau=2, B_params=None, **kw):
    C = torch.nn.Parameter(torch.tensor(C0, dtype=F64))
    h = torch.nn.Parameter(torch.tensor(H0, dtype=F64))
    b = torch.tensor([0.01, -0.02], dtype=F64)
    model = kw.pop("model", (torch.tensor(A0, dtype=F64), torch.tensor(S0, dtype=F64), b))
    return C, h, TiPI([C, h], model=model, tau=tau, **kw)
