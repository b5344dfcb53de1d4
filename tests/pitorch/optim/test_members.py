"""The optimizers with stacked members (a leading P): each member's step equals the step of the optimizer on
that member alone — HebbianPI, PullbackGradient, MetricGradient (SGD), TiPI and DEP, with one learning rate (and
damping) per member, and pi_objective_grad with one damping per member."""

import torch

import pitorch
from pitorch.optim import HebbianPI, MetricGradient, PullbackGradient, TiPI


def _stack(xs):
    return torch.nn.Parameter(torch.stack([x.detach() for x in xs]))


def test_pullback_members_equal_single_steps():
    g = torch.Generator().manual_seed(0)
    P, n = 3, 3
    Vs = [torch.eye(n, dtype=torch.float64) + 0.3 * torch.randn(n, n, generator=g, dtype=torch.float64)
          for _ in range(P)]
    C0 = [0.2 * torch.randn(n, n, generator=g, dtype=torch.float64) for _ in range(P)]
    grads = [torch.randn(n, n, generator=g, dtype=torch.float64) for _ in range(P)]
    lrs = [0.1, 0.05, 0.2]
    singles = []
    for C0k, V, G, lr in zip(C0, Vs, grads, lrs, strict=True):
        C = torch.nn.Parameter(C0k.clone())
        C.grad = G.clone()
        PullbackGradient([C], lr=lr, response=V).step()
        singles.append(C.detach())
    S = _stack(C0)
    S.grad = torch.stack(grads)
    PullbackGradient([S], lr=torch.tensor(lrs, dtype=torch.float64), response=torch.stack(Vs)).step()
    for k in range(P):
        torch.testing.assert_close(S[k].detach(), singles[k], rtol=0, atol=1e-14)


def test_metric_gradient_members_is_sgd_per_member():
    C = torch.nn.Parameter(torch.zeros(2, 2, 2, dtype=torch.float64))
    C.grad = torch.ones(2, 2, 2, dtype=torch.float64)
    MetricGradient([C], lr=torch.tensor([0.1, 0.3], dtype=torch.float64)).step()
    assert torch.equal(C.detach()[0], torch.full((2, 2), -0.1, dtype=torch.float64))
    assert torch.equal(C.detach()[1], torch.full((2, 2), -0.3, dtype=torch.float64))


def test_hebbian_members_equal_single_steps():
    g = torch.Generator().manual_seed(1)
    P, n, B = 3, 2, 16
    V = [torch.eye(n, dtype=torch.float64) + 0.2 * torch.randn(n, n, generator=g, dtype=torch.float64)
         for _ in range(P)]
    C0 = [0.3 * torch.randn(n, n, generator=g, dtype=torch.float64) for _ in range(P)]
    s = [torch.randn(B, n, generator=g, dtype=torch.float64) for _ in range(P)]
    damp, lrs = [0.0, 0.3, 0.5], [0.01, 0.02, 0.05]
    singles = []
    for k in range(P):
        C = torch.nn.Parameter(C0[k].clone())
        HebbianPI([C], lr=lrs[k], response=V[k], damping=damp[k]).step(s[k])
        singles.append(C.detach())
    S = _stack(C0)
    HebbianPI([S], lr=torch.tensor(lrs, dtype=torch.float64), response=torch.stack(V),
              damping=torch.tensor(damp, dtype=torch.float64)).step(torch.stack(s))
    for k in range(P):
        torch.testing.assert_close(S[k].detach(), singles[k], rtol=0, atol=1e-14)


def test_tipi_members_equal_single_steps():
    """TiPI with stacked members (its own model, window, Σ and ε_C per member) takes each member's single step."""
    g = torch.Generator().manual_seed(2)
    P, n, B, T = 3, 3, 4, 12
    models = [(torch.eye(n, dtype=torch.float64) + 0.1 * torch.randn(n, n, generator=g, dtype=torch.float64),
               0.1 * torch.randn(n, n, generator=g, dtype=torch.float64), torch.zeros(n, dtype=torch.float64))
              for _ in range(P)]
    C0 = [torch.eye(n, dtype=torch.float64) + 0.1 * torch.randn(n, n, generator=g, dtype=torch.float64)
          for _ in range(P)]
    stream = [[torch.randn(B, n, generator=g, dtype=torch.float64) for _ in range(T)] for _ in range(P)]
    lrs = [0.1, 0.0, 0.5]
    singles = []
    for k in range(P):
        C, h = torch.nn.Parameter(C0[k].clone()), torch.nn.Parameter(torch.zeros(n, dtype=torch.float64))
        opt = TiPI([C, h], lr=lrs[k], model=models[k], tau=3)
        for s in stream[k]:
            opt.step(s)
        singles.append((C.detach(), h.detach(), opt.state[C]["Sigma"]))
    C, h = _stack(C0), torch.nn.Parameter(torch.zeros(P, n, dtype=torch.float64))
    stacked = tuple(torch.stack([m[i] for m in models]) for i in range(3))
    opt = TiPI([C, h], lr=torch.tensor(lrs, dtype=torch.float64), model=stacked, tau=3)
    for t in range(T):
        opt.step(torch.stack([stream[k][t] for k in range(P)]))
    for k in range(P):
        torch.testing.assert_close(C[k].detach(), singles[k][0], rtol=0, atol=1e-13)
        torch.testing.assert_close(h[k].detach(), singles[k][1], rtol=0, atol=1e-13)
        torch.testing.assert_close(opt.state[C]["Sigma"][k], singles[k][2], rtol=0, atol=1e-13)
    assert torch.equal(C[1].detach(), C0[1])   # ε_C = 0 switches that member off, damping included


def test_pi_objective_grad_with_one_damping_per_member():
    g = torch.Generator().manual_seed(3)
    R = 0.4 * torch.randn(4, 3, 3, generator=g, dtype=torch.float64)
    D = torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
    lam = torch.tensor([0.0, 0.1, 0.2, 0.5], dtype=torch.float64)
    K, G = pitorch.pi_objective_grad(R, D, lam)
    for k in range(4):
        Kk, Gk = pitorch.pi_objective_grad(R[k], D[k], float(lam[k]))
        torch.testing.assert_close(K[k], Kk, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(G[k], Gk, rtol=1e-10, atol=1e-12)




def test_dep_members_equal_single_steps():
    from pitorch.optim import DEP

    g = torch.Generator().manual_seed(4)
    P, n, B, T = 3, 3, 2, 40
    xs = [[torch.randn(B, n, generator=g, dtype=torch.float64) for _ in range(T)] for _ in range(P)]
    ys = [[torch.randn(B, n, generator=g, dtype=torch.float64) for _ in range(T)] for _ in range(P)]
    singles = []
    for k in range(P):
        C = torch.nn.Parameter(torch.zeros(n, n, dtype=torch.float64), requires_grad=False)
        h = torch.nn.Parameter(torch.zeros(n, dtype=torch.float64), requires_grad=False)
        opt = DEP([C, h], kappa=2.0, tau=8, time_dist=2, bias_rate=1e-2)
        for t in range(T):
            opt.step(xs[k][t], ys[k][t])
        singles.append((C.detach().clone(), h.detach().clone()))
    C = torch.nn.Parameter(torch.zeros(P, n, n, dtype=torch.float64), requires_grad=False)
    h = torch.nn.Parameter(torch.zeros(P, n, dtype=torch.float64), requires_grad=False)
    opt = DEP([C, h], kappa=2.0, tau=8, time_dist=2, bias_rate=1e-2)
    for t in range(T):
        opt.step(torch.stack([xs[k][t] for k in range(P)]), torch.stack([ys[k][t] for k in range(P)]))
    for k in range(P):
        torch.testing.assert_close(C[k], singles[k][0], rtol=0, atol=1e-13)
        torch.testing.assert_close(h[k], singles[k][1], rtol=0, atol=1e-15)
