"""models.LinearForwardModel learns V and T (RLS and SGD) and its noise covariance D-hat."""

import pytest
import torch
from model_references import F64, V_SKEW, gen

from pitorch.models import (
    LinearForwardModel,
    LinearWorld,
)

# -- the forward model ---------------------------------------------------------------------------------


def _learning_errors(estimator: str, batch: int, steps: int, seed: int = 0, **kw) -> list[float]:
    """Max-abs errors of (T̂, V̂) after each step on the oscillator world driven by a ~ N(0, 1)."""
    world = LinearWorld.oscillator(0.6, 0.7, m=0.5, sigma2=0.1, V=V_SKEW, batch=batch, generator=gen(seed))
    model = LinearForwardModel(2, 2, estimator=estimator, **kw)
    ga = gen(seed + 1000)
    s, errors = world.reset(), []
    for _ in range(steps):
        a = torch.randn(batch, 2, dtype=F64, generator=ga)
        s_next = world.step(a)
        model.learn(s, a, s_next)
        s = s_next
        errors.append(max((model.T - world.T).abs().max().item(), (model.V - world.V).abs().max().item()))
    return errors


def _first_within(errors: list[float], tol: float = 0.05) -> int | None:
    return next((t + 1 for t, e in enumerate(errors) if e < tol), None)


def test_rls_recovers_T_and_V():
    """RLS recovers T, V to 0.05 within 500 steps at batch 1 and stays there.

    Measured (10 seeds, oscillator world w = 0.6, ω = 0.7, V skewed, D1 = 0.1 diag(0.5, 1.5), a ~ N(0, 1)):
    below 0.05 for good from step 175 (median; worst 479) at batch 1, from step 4 (worst 8) at batch 64.
    """
    errors = _learning_errors("rls", batch=1, steps=600)
    assert max(errors[499:]) < 0.05
    errors = _learning_errors("rls", batch=64, steps=20)
    assert max(errors[9:]) < 0.05


def test_rls_needs_fewer_steps_than_sgd():
    """At batch 64 RLS reaches 0.05 within 10 steps, SGD (lr = 0.05) only after 30 (measured: 34-39).

    At batch 1 SGD with lr = 0.05 does not stay below 0.05 at all (its steady-state fluctuation is about
    √(lr σ²), 0.1-0.2 max-abs), while RLS does from step 500 on.
    """
    rls = _first_within(_learning_errors("rls", batch=64, steps=80))
    sgd = _first_within(_learning_errors("sgd", batch=64, steps=80, lr=0.05))
    assert rls is not None and sgd is not None
    assert rls <= 10 < 30 < sgd
    rls1 = _learning_errors("rls", batch=1, steps=600)
    sgd1 = _learning_errors("sgd", batch=1, steps=600, lr=0.05)
    assert max(rls1[499:]) < 0.05 < max(sgd1[499:])


@pytest.mark.parametrize("estimator", ["rls", "sgd"])
def test_forward_model_noise_estimate(estimator):
    world = LinearWorld.oscillator(0.6, 0.7, m=0.5, sigma2=0.1, V=V_SKEW, batch=64, generator=gen(0))
    model = LinearForwardModel(2, 2, estimator=estimator)
    assert torch.equal(model.D, 0.01 * torch.eye(2, dtype=F64))
    ga = gen(1)
    s = world.reset()
    for _ in range(400):
        a = torch.randn(64, 2, dtype=F64, generator=ga)
        s_next = world.step(a)
        predicted = model.predict(s, a)
        xi = model.learn(s, a, s_next)
        # the error before the update (to rounding: at B = 64 learn runs on NumPy's backend, predict on torch's)
        torch.testing.assert_close(xi, s_next - predicted, rtol=1e-13, atol=1e-14)
        s = s_next
    assert torch.equal(model.D, model.D.mT)
    assert ((model.D - world.D1).abs() / world.D1.diagonal().max()).max() < 0.1
    assert model.n_updates.item() == 400


def test_forward_model_noise_stays_positive_definite_at_batch_1():
    model = LinearForwardModel(3, 1, noise_rate=0.5)
    g = gen(0)
    for _ in range(50):
        s, a = torch.randn(1, 3, dtype=F64, generator=g), torch.randn(1, 1, dtype=F64, generator=g)
        model.learn(s, a, s)  # each ⟨ξ ξᵀ⟩ is rank 1
        assert torch.equal(model.D, model.D.mT)
        assert torch.linalg.eigvalsh(model.D).min() > 0


@pytest.mark.parametrize("estimator", ["rls", "sgd"])
def test_forward_model_learn_world_false_keeps_S(estimator):
    S0 = 0.05 * torch.eye(2, dtype=F64)
    world = LinearWorld.oscillator(0.6, 0.7, m=0.5, sigma2=0.1, V=V_SKEW, batch=64, generator=gen(0))
    model = LinearForwardModel(2, 2, estimator=estimator, learn_world=False, S0=S0)
    ga = gen(1)
    s = world.reset()
    for _ in range(100):
        a = torch.randn(64, 2, dtype=F64, generator=ga)
        s_next = world.step(a)
        model.learn(s, a, s_next)
        s = s_next
    assert torch.equal(model.T, S0)
    assert (model.V - world.V).abs().max() < 0.05   # a is independent of s, so A stays unbiased


@pytest.mark.parametrize("estimator", ["rls", "sgd"])
def test_forward_model_state_dict_round_trip(estimator):
    def batch(g):
        s, a = torch.randn(8, 2, dtype=F64, generator=g), torch.randn(8, 3, dtype=F64, generator=g)
        return s, a, s @ torch.full((2, 2), 0.2, dtype=F64) + a[:, :2] + 0.1

    model = LinearForwardModel(2, 3, estimator=estimator)
    g = gen(0)
    for _ in range(5):
        model.learn(*batch(g))
    copy = LinearForwardModel(2, 3, estimator=estimator)
    copy.load_state_dict(model.state_dict())
    data = batch(g)
    assert torch.equal(model.learn(*data), copy.learn(*data))
    for name in ["A", "S", "b", "D"]:
        assert torch.equal(getattr(model, name), getattr(copy, name))
    assert model.V.shape == (2, 3) and model.T.shape == (2, 2) and model.b.shape == (2,)


def test_forward_model_predict_and_closed_loop():
    A0 = torch.tensor([[1.0], [2.0]], dtype=F64)
    S0 = torch.tensor([[0.1, 0.2], [0.3, 0.4]], dtype=F64)
    model = LinearForwardModel(2, 1, A0=A0, S0=S0, b0=[0.5, -0.5])
    s, a = torch.ones(3, 2, dtype=F64), torch.full((3, 1), 2.0, dtype=F64)
    assert torch.allclose(model.predict(s, a), a @ A0.T + s @ S0.T + torch.tensor([0.5, -0.5], dtype=F64))
    C = torch.tensor([[0.3, -0.1]], dtype=F64)
    assert torch.allclose(model.closed_loop(C), S0 + A0 @ C)
