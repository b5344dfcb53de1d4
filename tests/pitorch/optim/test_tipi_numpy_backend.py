"""pitorch.optim.TiPI on the NumPy backend: its checks, and a run in which the model's
tensors, C's and h's storage and the hyperparameters change, against the torch implementation."""

import pytest
import torch
from small_references import small_paths

# --- TiPI on the NumPy backend: the checks ---------------------------------------


class _ModelObject:
    """A forward model object (A, S, b attributes), as models.forward.LinearForwardModel exposes them."""

    def __init__(self, n=2, m=2, dtype=torch.float64):
        self.A = torch.eye(n, m, dtype=dtype)
        self.S = 0.1 * torch.eye(n, dtype=dtype)
        self.b = torch.zeros(n, dtype=dtype)


def _small_tipi(dtype=torch.float64, model=None):
    from pitorch.optim import TiPI
    C = torch.nn.Parameter(torch.tensor([[0.8, -0.3], [0.2, 0.9]], dtype=dtype))
    h = torch.nn.Parameter(torch.tensor([0.1, -0.2], dtype=dtype))
    opt = TiPI([C, h], model=_ModelObject(dtype=dtype) if model is None else model)
    return C, h, opt


def test_small_path_checks_the_action_with_its_documented_tolerance_and_message():
    """TiPI.step(s, a) on the small (NumPy) path against the action computed here, tanh(C s + h), and the
    documented acceptance test (|a − tanh(C s + h)| <= 1e-5 + 1e-5 |tanh(C s + h)| elementwise): an a within it,
    also in float32, is accepted; one off by more is refused, with the largest deviation in the message."""
    C, h, opt = _small_tipi()
    s = torch.tensor([[0.4, -0.7]], dtype=torch.float64)
    act = torch.tanh(s @ C.detach().T + h.detach())
    assert bool((act.abs() > 0.2).all())
    opt.step(s, a=act + 9e-6)                         # inside 1e-5 + 1e-5 |act|, outside 1e-8 + 1e-5 |act|
    opt.step(s, a=(act + 1e-6).to(torch.float32))     # another dtype, converted before the comparison
    assert opt.impl == "numpy", "the small path was not taken"
    act = torch.tanh(s @ C.detach().T + h.detach())
    bad = act.clone()
    bad[0, 1] = 0.5 * act[0, 1]                       # off by half of |act|: far outside the tolerance
    with pytest.raises(ValueError) as info:
        opt.step(s, a=bad)
    err = float((bad - act).abs().max())
    assert str(info.value) == (f"Invalid a: it differs from tanh(C s + h) by up to {err:.3g}; pass the noiseless "
                               f"controller output computed with the current C, h (or omit a)")
    with pytest.raises(ValueError) as info:
        opt.step(s, a=act[:, :1])
    assert str(info.value) == "Invalid a: expected a tensor of shape (1, 2), got (1, 1)"
    with pytest.raises(ValueError) as info:
        opt.step(s, a=act.tolist())
    assert str(info.value) == "Invalid a: expected a tensor of shape (1, 2), got list"


@pytest.mark.parametrize("name", ["A", "S", "b"])
def test_small_path_names_the_non_finite_model_matrix(name):
    """The small path's model check against the matrix made non-finite here: the message names exactly that
    matrix (A, S or b, as the model object calls it), on the first step and on a later step that reuses the
    cached views."""
    C, h, opt = _small_tipi()
    _, _, fresh = _small_tipi(model=opt.model)
    s = torch.tensor([[0.4, -0.7]], dtype=torch.float64)
    opt.step(s)
    assert opt.impl == "numpy", "the small path was not taken"
    getattr(opt.model, name).view(-1)[-1] = float("nan")
    with pytest.raises(ValueError) as info:
        opt.step(s)
    assert str(info.value) == f"model {name} must be finite, found NaN or inf"
    with pytest.raises(ValueError) as info:
        fresh.step(s)
    assert str(info.value) == f"model {name} must be finite, found NaN or inf"


# --- TiPI on the NumPy backend: the views follow replaced tensors and changed hyperparameters ----------


def _replacing_run(use_small: bool, monkeypatch, steps=36):
    """TiPI (m = 2 motors, n = 3 sensors, τ = 3, one robot) on a model object, through the small path or the
    torch path; along the way the model's A, S and b, then C's and h's storage, are replaced, native changes,
    and every other step passes the noiseless action a."""
    from pitorch.optim import TiPI
    monkeypatch.setattr(small_paths, "SMALL_ROWS", 4 if use_small else 0)
    F64 = torch.float64
    g = torch.Generator().manual_seed(7)
    C = torch.nn.Parameter(0.8 * torch.eye(2, 3, dtype=F64) + 0.3 * torch.randn(2, 3, dtype=F64, generator=g))
    h = torch.nn.Parameter(0.1 * torch.randn(2, dtype=F64, generator=g))
    model = _ModelObject(n=3, m=2)
    model.A = model.A + 0.2 * torch.randn(3, 2, dtype=F64, generator=g)
    opt = TiPI([C, h], model=model, tau=3, lr=0.5, damping=1e-2, impl="numpy" if use_small else "torch")
    for t in range(steps):
        s = 0.5 * torch.randn(1, 3, dtype=F64, generator=g)
        a = torch.tanh(s @ C.detach().T + h.detach()) if t % 2 else None
        opt.step(s, a=a)
        if t == 8:
            model.A = model.A + 0.1 * torch.randn(3, 2, dtype=F64, generator=g)
        elif t == 12:
            model.S = model.S + 0.05 * torch.randn(3, 3, dtype=F64, generator=g)
        elif t == 16:
            model.b = model.b + 0.05 * torch.randn(3, dtype=F64, generator=g)
        elif t == 20:
            C.data = C.data.clone()
        elif t == 24:
            h.data = h.data + 0.01
        elif t == 28:
            opt.param_groups[0]["native"] = 1.6
    assert (opt.impl == "numpy") == use_small, "the step did not take the path asked for"
    return C.detach().clone(), h.detach().clone(), opt.state[C]["Sigma"].clone()


def test_small_path_follows_replaced_model_tensors_parameters_and_native(monkeypatch):
    """The small (NumPy) path against the torch path (pitorch.optim.tipi_update, checked against the literal rule
    in tests/pitorch/optim/test_tipi.py) on a run in which the model's A, S, b are replaced by new tensors, C and h
    get new storage, and the group's native changes: the cached NumPy views and constants must follow each change, so
    the two runs agree to rounding."""
    C1, h1, S1 = _replacing_run(True, monkeypatch)
    C2, h2, S2 = _replacing_run(False, monkeypatch)
    torch.testing.assert_close(C1, C2, rtol=1e-11, atol=1e-13)
    torch.testing.assert_close(h1, h2, rtol=1e-11, atol=1e-13)
    torch.testing.assert_close(S1, S2, rtol=1e-11, atol=1e-13)
