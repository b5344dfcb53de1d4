"""pitorch.optim: the paper's rules as torch optimizers — equalities with the closed forms, the paper's claims
(consistency, sweep, resonance), the Hebbian rule, and torch.optim conventions."""

import copy
import math

import pytest
import torch
from conftest import V_NON_NORMAL, normal_matrix

import pitorch
from pitorch import oscillator as osc
from pitorch import rules
from pitorch.metrics import Euclidean, Pullback, SingularMetricError
from pitorch.optim import HebbianPI, MetricGradient, PullbackGradient

F64 = torch.float64
I3 = torch.eye(3, dtype=F64)


def _commutator(R):
    return torch.linalg.matrix_norm(R @ R.mT - R.mT @ R).item()


def _loss(C, V, T=None, damping=0.0, D=I3):
    R = V @ C if T is None else T + V @ C
    return -pitorch.pi_objective(R, D, damping=damping)


@pytest.mark.parametrize("damping", [0.0, 0.1])
@pytest.mark.parametrize("name", ["naive", "consistent"])
def test_steps_equal_the_closed_form_rules(name, damping):
    """Rule 1 needs no class: torch.optim.SGD on −K takes the step ε · Eq. 36 / 38; PullbackGradient takes
    ε · Eq. 43 / 44 (normal R, isotropic noise)."""
    R0 = normal_matrix(3, seed=2)
    C = torch.nn.Parameter(torch.linalg.solve(V_NON_NORMAL, R0))
    if name == "naive":
        opt, rule = torch.optim.SGD([C], lr=0.01), rules.naive_rule
    else:
        opt, rule = PullbackGradient([C], lr=0.01, response=V_NON_NORMAL), rules.consistent_rule
    before = C.detach().clone()
    _loss(C, V_NON_NORMAL, damping=damping).backward()
    opt.step()
    gamma = rules.gamma_from_damping(damping) if damping else None
    torch.testing.assert_close((C.detach() - before) / 0.01, rule(R0, V_NON_NORMAL, gamma),
                               rtol=1e-10, atol=1e-12)


def test_consistency_pullback_keeps_R_normal_naive_does_not():
    """Section "Consistency": non-normal V, isotropic noise, normal R₀. Along 1500 steps the pull-back rule
    keeps ‖[R, Rᵀ]‖ at rounding level; the naive rule leaves the normal set."""
    R0 = 0.5 * torch.tensor([[math.cos(0.4), -math.sin(0.4), 0], [math.sin(0.4), math.cos(0.4), 0], [0, 0, 0.6]],
                            dtype=F64)
    worst = {}
    for name in ("pullback", "naive"):
        C = torch.nn.Parameter(torch.linalg.solve(V_NON_NORMAL, R0))
        opt = PullbackGradient([C], lr=0.01, response=V_NON_NORMAL) if name == "pullback" else \
            torch.optim.SGD([C], lr=0.01)
        worst[name] = 0.0
        for _ in range(1500):
            opt.zero_grad()
            _loss(C, V_NON_NORMAL, damping=0.1).backward()
            opt.step()
            worst[name] = max(worst[name], _commutator((V_NON_NORMAL @ C).detach()))
    assert worst["pullback"] < 1e-13
    assert worst["naive"] > 1e-2


def test_frequency_sweep_to_period_4():
    """Random world, anisotropic noise (m = 0.5), C = c U(φ) with only φ learned from φ₀ = 0.05: φ sweeps up
    monotonically to π/2 (period 4), Eq. 29."""
    phi = torch.nn.Parameter(torch.tensor(0.05, dtype=F64))
    opt = MetricGradient([phi], lr=1.0, metric=Euclidean(), maximize=True)
    D = osc.anisotropic_noise(0.5)
    path = []
    for _ in range(300):
        opt.zero_grad()
        pitorch.predictive_information(0.5 * pitorch.rotation(phi), D).backward()
        opt.step()
        path.append(phi.item())
    assert abs(path[-1] - math.pi / 2) < 1e-6
    assert all(b >= a - 1e-12 for a, b in zip(path, path[1:], strict=False))


def test_no_sweep_with_isotropic_noise():
    """With m = 0 the PI does not depend on φ (Eq. 25: R Rᵀ = c² 1): the gradient in φ vanishes."""
    phi = torch.tensor(0.05, dtype=F64, requires_grad=True)
    pitorch.predictive_information(0.5 * pitorch.rotation(phi), torch.eye(2, dtype=F64)).backward()
    assert abs(phi.grad.item()) < 1e-12


@pytest.mark.parametrize("omega", [0.7, 1.2, 2.5])
def test_resonance_phi_locks_onto_omega(omega):
    """Oscillator world T = w U(ω), isotropic noise, C = c U(φ), only φ learned: φ → ω (Eq. 34)."""
    T = 0.5 * pitorch.rotation(torch.tensor(omega, dtype=F64))
    phi = torch.nn.Parameter(torch.tensor(0.05, dtype=F64))
    opt = torch.optim.SGD([phi], lr=0.5, maximize=True)
    for _ in range(300):
        opt.zero_grad()
        pitorch.predictive_information(T + 0.4 * pitorch.rotation(phi), torch.eye(2, dtype=F64)).backward()
        opt.step()
    assert phi.item() == pytest.approx(omega, abs=1e-6)


def _stationary_samples(R, D, N, seed):
    Sigma = pitorch.lyapunov(R, D)
    z = torch.randn(N, R.shape[0], dtype=F64, generator=torch.Generator().manual_seed(seed))
    return z @ torch.linalg.cholesky(Sigma).T


@pytest.mark.parametrize("backprojection", [True, False])
def test_hebbian_mean_step_points_along_the_rule(backprojection):
    """Over a large batch of stationary samples the Hebbian step points along the consistent rule (Eq. 43)
    with backprojection, and along Eq. 51 (= Vᵀ Σ R) with backpropagation."""
    R0 = normal_matrix(3, seed=5)
    C = torch.nn.Parameter(torch.linalg.solve(V_NON_NORMAL, R0))
    s = _stationary_samples(R0, I3, 200_000, seed=1)
    opt = HebbianPI([C], lr=1e-3, response=V_NON_NORMAL, backprojection=backprojection)
    before = C.detach().clone()
    opt.step(s)
    step = C.detach() - before
    ref = rules.consistent_rule(R0, V_NON_NORMAL) if backprojection else \
        rules.covariance_rule(pitorch.lyapunov(R0, I3), R0, V_NON_NORMAL)
    cos = (step * ref).sum() / step.norm() / ref.norm()
    assert cos > 0.99
    if backprojection:  # and the size: ε σ² times Eq. 43 (σ² = 1)
        assert step.norm().item() == pytest.approx(1e-3 * ref.norm().item(), rel=0.05)


def test_hebbian_damped_mean_step_is_eq44():
    """With damping λ the mean step is ε V⁻¹ Σ (1 − λ Σ) R = ε × Eq. 44 with γ = 1 − λ (σ² = 1)."""
    R0 = normal_matrix(3, seed=5)
    C = torch.nn.Parameter(torch.linalg.solve(V_NON_NORMAL, R0))
    s = _stationary_samples(R0, I3, 400_000, seed=2)
    opt = HebbianPI([C], lr=1.0, response=V_NON_NORMAL, damping=0.3)
    d = opt.direction(C.detach(), s, True, 0.3)
    ref = rules.consistent_rule(R0, V_NON_NORMAL, gamma=0.7)
    assert ((d * ref).sum() / d.norm() / ref.norm()).item() > 0.99


def test_hebbian_run_follows_the_consistent_rule():
    """In a running loop (B = 2000 parallel worlds, one step per time step) the damped Hebbian rule follows
    the deterministic consistent rule Eq. 44 with the same ε, and reaches R Rᵀ ≈ γ 1."""
    V = V_NON_NORMAL
    lr, lam, steps = 0.02, 0.5, 400
    R0 = 0.3 * normal_matrix(3, seed=7)
    C_h = torch.nn.Parameter(torch.linalg.solve(V, R0))
    C_d = torch.nn.Parameter(torch.linalg.solve(V, R0))
    heb = HebbianPI([C_h], lr=lr, response=V, damping=lam)
    gen = torch.Generator().manual_seed(0)
    s = _stationary_samples(R0, I3, 2000, seed=3)
    dist = []
    for _ in range(steps):
        heb.step(s)
        s = s @ (V @ C_h.detach()).T + torch.randn(s.shape, dtype=F64, generator=gen)
        R = (V @ C_d).detach()
        C_d.data += lr * rules.consistent_rule(R, V, gamma=1 - lam)
        dist.append(((V @ C_h - V @ C_d).norm() / (V @ C_d).norm()).item())
    R_h = (V @ C_h).detach()
    assert max(dist) < 0.1
    torch.testing.assert_close(R_h @ R_h.T, (1 - lam) * I3, rtol=0, atol=0.05)


# ---- torch.optim conventions --------------------------------------------------------------------------------

def _make(kind, params, **kw):
    if kind == "metric":
        return MetricGradient(params, **kw)
    if kind == "pullback":
        return PullbackGradient(params, response=kw.pop("response", I3), **kw)
    return HebbianPI(params, response=kw.pop("response", I3), **kw)


@pytest.mark.parametrize("kind", ["metric", "pullback", "hebbian"])
@pytest.mark.parametrize("lr", [-1.0, float("nan"), float("inf"), "0.1"])
def test_invalid_learning_rate(kind, lr):
    with pytest.raises(ValueError, match="Invalid learning rate"):
        _make(kind, [torch.nn.Parameter(torch.zeros(3, 3, dtype=F64))], lr=lr)


def test_invalid_hyperparameters():
    p = [torch.nn.Parameter(torch.zeros(3, 3, dtype=F64))]
    with pytest.raises(ValueError, match="Invalid response"):
        PullbackGradient(p, lr=0.1)
    with pytest.raises(ValueError, match="Invalid response"):
        HebbianPI(p, lr=0.1)
    with pytest.raises(ValueError, match="Invalid metric"):
        MetricGradient(p, lr=0.1, metric="pullback")
    with pytest.raises(ValueError, match="Invalid damping"):
        HebbianPI(p, lr=0.1, response=I3, damping=-1.0)
    with pytest.raises(ValueError, match="Invalid regularization"):
        PullbackGradient(p, lr=0.1, response=I3, regularization=-1.0)


def test_bad_response_shape_singular_and_nonfinite():
    C = torch.nn.Parameter(torch.zeros(3, 3, dtype=F64))
    C.grad = torch.ones(3, 3, dtype=F64)
    with pytest.raises(ValueError, match="does not fit"):
        PullbackGradient([C], lr=0.1, response=torch.eye(2, dtype=F64)).step()
    with pytest.raises(SingularMetricError, match="singular"):
        PullbackGradient([C], lr=0.1, response=torch.zeros(3, 3, dtype=F64)).step()
    C.grad = torch.full((3, 3), float("nan"), dtype=F64)
    with pytest.raises(ValueError, match="not finite"):
        PullbackGradient([C], lr=0.1, response=I3).step()
    heb = HebbianPI([C], lr=0.1, response=I3)
    with pytest.raises(ValueError, match="s must be finite"):
        heb.step(torch.tensor([[0.0, float("inf"), 0.0]], dtype=F64))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        heb.step(torch.zeros(5, 2, dtype=F64))
    with pytest.raises(ValueError, match="response V must have shape"):
        HebbianPI([C], lr=0.1, response=torch.eye(2, dtype=F64)).step(torch.zeros(5, 3, dtype=F64))
    with pytest.raises(ValueError, match="at least 2 samples"):
        HebbianPI([C], lr=0.1, response=I3, damping=0.1).step(torch.zeros(1, 3, dtype=F64))


def test_skips_params_without_grad_and_returns_closure_loss():
    a = torch.nn.Parameter(torch.ones(3, 3, dtype=F64))
    b = torch.nn.Parameter(torch.ones(3, 3, dtype=F64))
    opt = PullbackGradient([a, b], lr=0.1, response=2 * I3)

    def closure():
        opt.zero_grad()
        loss = (a ** 2).sum()
        loss.backward()
        return loss

    loss = opt.step(closure)
    assert loss.item() == 9.0
    torch.testing.assert_close(a.detach(), torch.ones(3, 3, dtype=F64) * (1 - 0.1 * 2 / 4))
    assert torch.equal(b.detach(), torch.ones(3, 3, dtype=F64))


def test_maximize_flag():
    R0 = normal_matrix(3, seed=2)
    out = []
    for maximize in (False, True):
        C = torch.nn.Parameter(torch.linalg.solve(V_NON_NORMAL, R0))
        opt = PullbackGradient([C], lr=0.01, response=V_NON_NORMAL, maximize=maximize)
        loss = _loss(C, V_NON_NORMAL)
        (-loss if maximize else loss).backward()
        opt.step()
        out.append(C.detach())
    torch.testing.assert_close(out[0], out[1], rtol=0, atol=0)


def _train(opt, C, steps, sched=None):
    for _ in range(steps):
        opt.zero_grad()
        _loss(C, V_NON_NORMAL, damping=0.1).backward()
        opt.step()
        if sched is not None:
            sched.step()


@pytest.mark.parametrize("kind", ["metric", "pullback"])
def test_state_dict_round_trip_is_bit_identical(kind):
    R0 = normal_matrix(3, seed=4)
    C = torch.nn.Parameter(torch.linalg.solve(V_NON_NORMAL, R0))
    opt = _make(kind, [C], lr=0.01, **({"response": V_NON_NORMAL} if kind == "pullback" else {}))
    _train(opt, C, 5)
    saved_C, saved_opt = C.detach().clone(), copy.deepcopy(opt.state_dict())
    _train(opt, C, 5)
    C2 = torch.nn.Parameter(saved_C.clone())
    opt2 = _make(kind, [C2], lr=0.5, **({"response": V_NON_NORMAL} if kind == "pullback" else {}))
    opt2.load_state_dict(saved_opt)
    assert opt2.param_groups[0]["lr"] == 0.01
    _train(opt2, C2, 5)
    assert torch.equal(C.detach(), C2.detach())


def test_hebbian_state_dict_round_trip():
    C = torch.nn.Parameter(0.1 * I3.clone())
    opt = HebbianPI([C], lr=0.01, response=V_NON_NORMAL, damping=0.2)
    sd = opt.state_dict()
    opt2 = HebbianPI([torch.nn.Parameter(C.detach().clone())], lr=0.5, response=V_NON_NORMAL)
    opt2.load_state_dict(sd)
    assert opt2.param_groups[0]["lr"] == 0.01 and opt2.param_groups[0]["damping"] == 0.2


def test_scheduler_and_param_groups():
    a = torch.nn.Parameter(torch.zeros(3, 3, dtype=F64))
    b = torch.nn.Parameter(torch.zeros(3, 3, dtype=F64))
    opt = MetricGradient([{"params": [a]}, {"params": [b], "lr": 0.2}], lr=0.1, metric=Pullback(2 * I3))
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.5)
    for _ in range(3):
        a.grad = torch.ones(3, 3, dtype=F64)
        b.grad = torch.ones(3, 3, dtype=F64)
        opt.step()
        sched.step()
    # steps of lr/4 with lr halving: (0.1 + 0.05 + 0.025) / 4 and twice that for b
    torch.testing.assert_close(a.detach(), -torch.full((3, 3), 0.175 / 4, dtype=F64))
    torch.testing.assert_close(b.detach(), -torch.full((3, 3), 0.35 / 4, dtype=F64))


def test_pullback_callable_response_follows_a_learned_model():
    class Model:
        V = I3.clone()

    model = Model()
    C = torch.nn.Parameter(torch.zeros(3, 3, dtype=F64))
    opt = PullbackGradient([C], lr=1.0, response=lambda: model.V)
    C.grad = torch.ones(3, 3, dtype=F64)
    opt.step()
    model.V = 2 * I3
    opt.step()
    torch.testing.assert_close(C.detach(), -torch.full((3, 3), 1.25, dtype=F64))


def test_check_finite_off_skips_only_the_test():
    """check_finite=False (for callers that check at their own boundary) takes the same step on finite input and
    no longer raises on a non-finite gradient; the default raises with the parameter's shape."""
    from pitorch.optim import PullbackGradient

    V = torch.tensor([[1.0, 0.2], [0.0, 0.9]], dtype=torch.float64)
    steps = []
    for check in (True, False):
        C = torch.nn.Parameter(0.3 * torch.eye(2, dtype=torch.float64))
        opt = PullbackGradient([C], lr=0.1, response=V, check_finite=check)
        C.grad = torch.tensor([[0.5, -0.1], [0.2, 0.3]], dtype=torch.float64)
        opt.step()
        steps.append(C.detach().clone())
    assert torch.equal(steps[0], steps[1])
    C = torch.nn.Parameter(torch.zeros(2, 2, dtype=torch.float64))
    C.grad = torch.full((2, 2), float("nan"), dtype=torch.float64)
    with pytest.raises(ValueError, match=r"shape \(2, 2\) is not finite"):
        PullbackGradient([C], lr=0.1, response=V).step()
    with pytest.raises(ValueError, match="Invalid check_finite flag"):
        PullbackGradient([C], lr=0.1, response=V, check_finite="no")
