"""pitorch.optim.TiPI's NumPy implementation: its views of the model, of C and h follow every replaced tensor
and changed hyperparameter, against the torch implementation."""

import numpy as np
import pytest
import torch
from tipi_references import F64, Model, make_opt, problem, ref_run, took

from pitorch.optim import TiPI

# -- the small path's views of the model, C and h ---------------------------------------------------------------------

def test_small_path_follows_each_model_tensor_replaced():
    """A model object whose A, S, b are replaced between steps, by a new tensor or by a view of the same storage
    read differently (A.T, S.T, a stride-0 b): ξ_t of each step against s_t − (A a_{t−1} + S s_{t−1} + b)
    with the model as it is at that step."""
    C, h, (A, S, b), sensors = problem(B=1, T=8, seed=3)
    model = Model(A, S, b)
    Cp, hp, opt = make_opt(C, h, model, lr=0.0)                  # lr 0: C, h stay, a_t = tanh(C s_t + h)
    changes = [lambda: setattr(model, "A", model.A.T), lambda: setattr(model, "S", model.S.T),
               lambda: setattr(model, "b", torch.as_strided(model.b, (2,), (0,))),
               lambda: setattr(model, "S", 0.5 * model.S), lambda: setattr(model, "A", model.A + 0.1),
               lambda: setattr(model, "b", model.b + 0.2), lambda: None]
    opt.step(sensors[0])
    for t, change in enumerate(changes, start=1):
        change()
        opt.step(sensors[t])
        a_prev = np.tanh(sensors[t - 1].numpy() @ C.numpy().T + h.numpy())
        want = sensors[t].numpy() - (a_prev @ model.A.numpy().T + sensors[t - 1].numpy() @ model.S.numpy().T
                                     + model.b.numpy())
        np.testing.assert_allclose(opt.state[Cp]["xi"][0].numpy(), want, rtol=1e-13, atol=1e-15, err_msg=str(t))
    took(opt, "small")


@pytest.mark.parametrize(("name", "value", "message"), [
    ("A", torch.eye(2, dtype=torch.int64), "model A must be a floating tensor, got torch.int64"),
    ("A", [[1.0, 0.0], [0.0, 1.0]], "model A must be a floating tensor, got list"),
    ("ASb", torch.ones(2, 2, dtype=torch.int64), "model A must be a floating tensor, got torch.int64"),
    ("A", torch.zeros(3, 2, dtype=F64), "model A must have shape (2, 2) for C of shape (2, 2), got (3, 2)"),
    ("S", torch.zeros(2, 3, dtype=F64), "model S must have shape (2, 2) for C of shape (2, 2), got (2, 3)"),
    ("b", torch.zeros(3, dtype=F64), "model b must have shape (2,) for C of shape (2, 2), got (3,)"),
], ids=["A-int", "A-list", "all-int", "A-shape", "S-shape", "b-shape"])
def test_small_path_checks_a_model_object_changed_after_construction(name, value, message):
    C, h, model, sensors = problem(B=1, T=2)
    obj = Model(*model)
    Cp, hp, opt = make_opt(C, h, obj)
    opt.step(sensors[0])
    for x in name:                                           # "ASb": all three, S (2, 2) and b (2,) of ints
        setattr(obj, x, value[0] if x == "b" and name == "ASb" else value)
    with pytest.raises(ValueError) as info:
        opt.step(sensors[1])
    assert str(info.value) == message
    took(opt, "small")


class _VSb:
    def __init__(self, V, S, b):
        self.V, self.S, self.b = V, S, b


def test_small_path_takes_a_model_that_calls_a_V():
    """An object with V (for A), S and b, as the docstring allows, on the small path."""
    C, h, (A, S, b), sensors = problem(B=1, T=5)
    Cp, hp, opt = make_opt(C, h, _VSb(A, S, b), lr=2.0)
    for s in sensors:
        opt.step(s)
    took(opt, "small")
    rC, rh, _, _ = ref_run(C, h, (A, S, b), sensors, lr=2.0)
    np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(hp.detach().numpy(), rh, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("which", ["C", "h"])
def test_small_path_follows_new_storage_of_c_or_h_alone(which):
    """C (or h) alone gets new storage between steps (``p.data = p.data.clone()``): the updates land in it."""
    C, h, model, sensors = problem(B=1, T=8)
    Cp, hp, opt = make_opt(C, h, model, lr=2.0, damping=0.01)
    for t, s in enumerate(sensors):
        opt.step(s)
        if t == 4:
            p = Cp if which == "C" else hp
            p.data = p.data.clone()
    took(opt, "small")
    rC, rh, _, _ = ref_run(C, h, model, sensors, lr=2.0, damping=0.01)
    np.testing.assert_allclose(Cp.detach().numpy(), rC, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(hp.detach().numpy(), rh, rtol=1e-12, atol=1e-14)


def test_one_member_with_a_rate_per_member_takes_the_numpy_implementation():
    """A stack of one member (1, m, n) with its rate as a (1,) tensor (what the loop's schedule sets) runs in NumPy
    and steps as the torch implementation with the same tensor rate and as one learner with the float rate."""
    g = torch.Generator().manual_seed(3)
    C0 = torch.eye(2, dtype=F64) + 0.2 * torch.randn(2, 2, dtype=F64, generator=g)
    A, S, b = torch.eye(2, dtype=F64), 0.05 * torch.eye(2, dtype=F64), torch.zeros(2, dtype=F64)
    sensors = [0.5 * torch.randn(1, 1, 2, dtype=F64, generator=g) for _ in range(8)]
    out = {}
    for impl in ("numpy", "torch"):
        C = torch.nn.Parameter(C0[None].clone())
        h = torch.nn.Parameter(torch.zeros(1, 2, dtype=F64))
        opt = TiPI([C, h], lr=0.0, model=(A[None], S[None], b[None]), impl=impl)
        opt.param_groups[0]["lr"] = torch.tensor([0.5], dtype=F64)
        for s in sensors:
            opt.step(s)
        out[impl] = C.detach()[0].clone()
    C1 = torch.nn.Parameter(C0.clone())
    h1 = torch.nn.Parameter(torch.zeros(2, dtype=F64))
    one = TiPI([C1, h1], lr=0.5, model=(A, S, b), impl="numpy")
    for s in sensors:
        one.step(s[0])
    assert not torch.equal(out["numpy"], C0), "the rate must move C"
    torch.testing.assert_close(out["numpy"], out["torch"], rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(out["numpy"], C1.detach(), rtol=0, atol=0)
