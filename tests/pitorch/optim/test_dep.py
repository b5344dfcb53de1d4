"""pitorch.optim.DEP (Der & Martius 2015) against a literal computation on a hand-made buffer, the DEP controller's
normalized action and its linear response, the state_dict round trip and the error paths.

The reference follows the maintained implementation's indexing (martius-lab/depRL, ``dep_controller.py``): a
buffer of observations, newest last; at time t (t earlier observations) the sum runs over s = 2 … min(t − θ, τ) − 1
of (M χ_s) v_sᵀ with χ_s = x[−s] − x[−s−1] and v_s = x[−s−θ] − x[−s−1−θ], rows normalized to κ / ‖(C Mᵀ)_i‖, and
the bias steps by −clip(r_b y_{t−1}, ±0.05) − 0.001 b. Written with Python lists and loops, one body."""

import math

import pytest
import torch

from pitorch.models import DEPController
from pitorch.optim import DEP, dep_matrix, dep_normalize

F64 = torch.float64


def literal_dep(buffer, M, tau, theta, kappa, reg=1e-12):
    """C-tilde from a list of observation vectors (oldest first), by depRL's buffer indexing."""
    t = len(buffer) - 1
    m, n = len(M), len(M[0])
    C = [[0.0] * n for _ in range(m)]
    for s in range(2, min(t - theta, tau)):
        x, xx = buffer[-s], buffer[-s - 1]
        x_t, xx_t = buffer[-s - theta], buffer[-s - 1 - theta]
        chi = [x[j] - xx[j] for j in range(n)]
        v = [x_t[j] - xx_t[j] for j in range(n)]
        mu = [sum(M[i][j] * chi[j] for j in range(n)) for i in range(m)]
        for i in range(m):
            for j in range(n):
                C[i][j] += mu[i] * v[j]
    R = [[sum(C[i][k] * M[p][k] for k in range(n)) for p in range(m)] for i in range(m)]
    out = []
    for i in range(m):
        norm = math.sqrt(sum(r * r for r in R[i]))
        out.append([c * kappa / (norm + reg) for c in C[i]])
    return out


def _buffer(T, n, seed):
    g = torch.Generator().manual_seed(seed)
    steps = 0.3 * torch.randn(T, n, dtype=F64, generator=g)
    return torch.cumsum(steps, 0)   # a random walk: velocities are the drawn steps


@pytest.mark.parametrize("T,tau,theta", [(12, 6, 2), (30, 8, 3), (30, 20, 5), (9, 20, 5), (40, 5, 1)])
def test_dep_step_equals_the_formula_on_a_hand_made_buffer(T, tau, theta):
    n = m = 3
    x = _buffer(T, n, seed=T + tau)
    M = [[1.0, 0.2, 0.0], [0.0, 1.0, -0.3], [0.1, 0.0, 0.9]]
    C = torch.zeros(m, n, dtype=F64, requires_grad=False)
    h = torch.tensor([0.1, -0.2, 0.05], dtype=F64)
    opt = DEP([C, h], kappa=2.5, tau=tau, time_dist=theta, bias_rate=0.3, inverse_model=torch.tensor(M, dtype=F64))
    y_prev = torch.tensor([[0.9, -0.4, 0.2]], dtype=F64)
    h_ref = h.clone()
    for k in range(T):
        learning = k + 1 >= theta + 3          # depRL learns once its buffer holds more than 2 + θ entries
        opt.step(x[k:k + 1], y_prev)
        if learning:
            h_ref = h_ref - (0.3 * y_prev[0]).clamp(-0.05, 0.05) - 0.001 * h_ref
    want = literal_dep([row.tolist() for row in x], M, tau, theta, 2.5)
    torch.testing.assert_close(C, torch.tensor(want, dtype=F64), rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(h, h_ref, rtol=1e-14, atol=1e-15)
    if min(T - 1 - theta, tau) - 2 >= 1:
        R = C @ torch.tensor(M, dtype=F64).mT
        torch.testing.assert_close(torch.linalg.vector_norm(R, dim=-1), torch.full((m,), 2.5, dtype=F64))


def test_dep_matrix_averages_the_batch_and_matches_the_literal_per_body():
    tau, theta = 7, 2
    bodies = [_buffer(25, 2, seed=s) for s in range(3)]
    x = torch.stack(bodies, 1)                                     # (L, B, n)
    M = torch.eye(2, dtype=F64)
    got = dep_matrix(x, M, tau, theta)
    raw = []
    for b in bodies:   # the unnormalized literal sum: normalize with kappa = 1 row norms undone
        rows = [row.tolist() for row in b]
        C = [[0.0, 0.0], [0.0, 0.0]]
        t = len(rows) - 1
        for s in range(2, min(t - theta, tau)):
            chi = [rows[-s][j] - rows[-s - 1][j] for j in range(2)]
            v = [rows[-s - theta][j] - rows[-s - 1 - theta][j] for j in range(2)]
            for i in range(2):
                for j in range(2):
                    C[i][j] += chi[i] * v[j]
        raw.append(C)
    mean = [[sum(c[i][j] for c in raw) / 3 for j in range(2)] for i in range(2)]
    torch.testing.assert_close(got, torch.tensor(mean, dtype=F64), rtol=1e-12, atol=1e-15)
    assert dep_normalize(got, M, 4.0).norm(dim=-1).tolist() == pytest.approx([4.0, 4.0])


def test_window_is_bounded_and_state_dict_round_trips():
    C = torch.zeros(2, 2, dtype=F64)
    h = torch.zeros(2, dtype=F64)
    opt = DEP([C, h], tau=6, time_dist=2)
    x = _buffer(50, 2, seed=1)
    for k in range(30):
        opt.step(x[k:k + 1], torch.zeros(1, 2, dtype=F64))
    assert opt.window.shape == (6 + 2 + 1, 1, 2)
    C2, h2 = C.clone(), h.clone()
    opt2 = DEP([C2, h2], tau=6, time_dist=2)
    opt2.load_state_dict(opt.state_dict())
    for k in range(30, 50):
        opt.step(x[k:k + 1], torch.full((1, 2), 0.5, dtype=F64))
        opt2.step(x[k:k + 1], torch.full((1, 2), 0.5, dtype=F64))
    assert torch.equal(C, C2) and torch.equal(h, h2)


def test_dep_controller_action_and_gain():
    C = torch.tensor([[0.5, -1.0], [2.0, 0.3]], dtype=F64)
    ctrl = DEPController(C, h=[0.1, -0.2], kappa=3.0)
    s = torch.tensor([[0.4, -0.7], [0.1, 0.2], [-1.0, 0.5]], dtype=F64)
    q = s @ C.T
    want = torch.tanh(3.0 * q / (q.norm(dim=-1, keepdim=True) + 1e-12) + torch.tensor([0.1, -0.2], dtype=F64))
    torch.testing.assert_close(ctrl(s), want, rtol=1e-13, atol=1e-15)
    # gain = batch mean of the Jacobian of a(s), against autograd
    jac = torch.stack([torch.autograd.functional.jacobian(lambda x: ctrl(x.unsqueeze(0))[0], row) for row in s])
    torch.testing.assert_close(ctrl.gain(s), jac.mean(0), rtol=1e-10, atol=1e-12)
    assert ctrl(torch.zeros(1, 2, dtype=F64))[0].tolist() == pytest.approx([math.tanh(0.1), math.tanh(-0.2)])


@pytest.mark.parametrize("kwargs,match", [
    ({"kappa": 0.0}, "Invalid kappa"),
    ({"tau": 2}, "Invalid tau"),
    ({"time_dist": 0}, "Invalid time_dist"),
    ({"bias_rate": -1.0}, "Invalid bias_rate"),
    ({"inverse_model": torch.eye(3)}, r"inverse_model must be a tensor of shape \(2, 2\)"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DEP([torch.zeros(2, 2), torch.zeros(2)], **kwargs)


def test_bad_sensor_batches():
    opt = DEP([torch.zeros(2, 2, dtype=F64), torch.zeros(2, dtype=F64)])
    with pytest.raises(ValueError, match=r"x must have shape \(B, 2\)"):
        opt.step(torch.zeros(1, 3, dtype=F64))
    with pytest.raises(ValueError, match="finite"):
        opt.step(torch.full((1, 2), float("nan"), dtype=F64))
    opt.step(torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match="batch shape"):
        opt.step(torch.zeros(3, 2, dtype=F64))
