"""pitorch.optim.TiPI's NumPy implementation computes what its torch implementation computes, step by step, and
what a plain NumPy implementation of the rule written from its equations computes (benchmarks/numpy_tipi.py)."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import pitorch.small as small_paths
from benchmarks.numpy_tipi import NumpyTiPI  # noqa: E402
from pitorch.optim import TiPI

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


STATE_KEYS = ("s", "a", "z", "xi", "Sigma", "delta_s")


class _Model:
    """A forward model object whose A, S, b change in place between steps (as a learned model does)."""

    def __init__(self, n, m, gen, dtype=torch.float64):
        self.A = torch.eye(n, m, dtype=dtype) + 0.2 * torch.randn(n, m, dtype=dtype, generator=gen)
        self.S = 0.1 * torch.randn(n, n, dtype=dtype, generator=gen)
        self.b = 0.05 * torch.randn(n, dtype=dtype, generator=gen)

    def drift(self, gen):
        self.A.add_(0.01 * torch.randn(self.A.shape, dtype=self.A.dtype, generator=gen))


def _run(small: bool, monkeypatch, *, n=3, m=2, B=1, tau=2, steps=60, dtype=torch.float64, seed=0, **kw):
    monkeypatch.setattr(small_paths, "SMALL_ROWS", 4 if small else 0)
    monkeypatch.setattr(small_paths, "SMALL_DIM", 8 if small else 0)
    gen = torch.Generator().manual_seed(seed)
    C = torch.nn.Parameter(0.8 * torch.eye(m, n, dtype=dtype) + 0.3 * torch.randn(m, n, dtype=dtype, generator=gen))
    h = torch.nn.Parameter(0.1 * torch.randn(m, dtype=dtype, generator=gen))
    model = _Model(n, m, gen, dtype)
    opt = TiPI([C, h], model=model, tau=tau, **kw)
    for _ in range(steps):
        opt.step(0.5 * torch.randn(B, n, dtype=dtype, generator=gen))
        model.drift(gen)
    assert (opt.impl == "numpy") == small, "the step did not take the path asked for"
    return C.detach().clone(), h.detach().clone(), {k: opt.state[C][k].clone() for k in STATE_KEYS + ("step",)}


CASES = {
    "tau 2, one robot": dict(tau=2, B=1),
    "tau 3, one robot": dict(tau=3, B=1),
    "tau 5, three robots": dict(tau=5, B=3),
    "no metric, alpha 0.5": dict(tau=3, B=2, metric=False, sense=0.5),
    "clips of h, delta s, damping off": dict(tau=2, B=1, lr=1.0, clip_h=float("inf"), clip_delta=float("inf"),
                                             clip_damp=float("inf"), damping=1e-3),
    "lr 0: only Sigma learns": dict(tau=2, B=1, lr=0.0),
    "bias factor 0, no damping": dict(tau=4, B=1, bias_factor=0.0, damping=0.0),
    "square 4 x 4": dict(n=4, m=4, tau=2, B=1, lr=1.0),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_tipi_numpy_path_equals_torch_path(case, monkeypatch):
    kw = dict(CASES[case])
    kw.setdefault("lr", 0.5)
    C1, h1, st1 = _run(True, monkeypatch, **kw)
    C2, h2, st2 = _run(False, monkeypatch, **kw)
    torch.testing.assert_close(C1, C2, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(h1, h2, rtol=1e-12, atol=1e-13)
    for key in STATE_KEYS:
        torch.testing.assert_close(st1[key], st2[key], rtol=1e-11, atol=1e-13, msg=f"state {key!r}")
    assert int(st1["step"]) == int(st2["step"]) == 60
    if kw["lr"] == 0:
        assert not torch.equal(st1["Sigma"], 0.01 * torch.eye(3, dtype=torch.float64))


def test_tipi_numpy_path_float32(monkeypatch):
    C1, h1, _ = _run(True, monkeypatch, dtype=torch.float32, lr=0.5)
    C2, h2, _ = _run(False, monkeypatch, dtype=torch.float32, lr=0.5)
    assert C1.dtype == torch.float32
    torch.testing.assert_close(C1, C2, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(h1, h2, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("tau", [2, 3])
def test_tipi_equals_a_plain_numpy_implementation(tau):
    """The benchmark's plain NumPy TiPI (vectors and lists, np.linalg.solve, np.clip: written from the rule's
    equations, not from pitorch's code) and pitorch's TiPI agree to rounding over 300 steps of one robot."""
    rng = np.random.default_rng(tau)
    C0 = np.eye(2) + 0.2 * rng.standard_normal((2, 2))
    A, S, b = np.eye(2) + 0.1 * rng.standard_normal((2, 2)), 0.05 * np.eye(2), 0.01 * rng.standard_normal(2)
    ref = NumpyTiPI(C0, lr=0.3, tau=tau)
    C = torch.nn.Parameter(torch.tensor(C0))
    h = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
    opt = TiPI([C, h], lr=0.3, tau=tau, model=tuple(torch.tensor(x) for x in (A, S, b)))
    for _ in range(300):
        s = 0.4 * rng.standard_normal(2)
        ref.step(s, A, S, b)
        opt.step(torch.tensor(s)[None])
    assert np.abs(ref.C - C0).max() > 0.05, "the controller did not learn: the comparison would be empty"
    np.testing.assert_allclose(C.detach().numpy(), ref.C, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(h.detach().numpy(), ref.h, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(opt.state[C]["Sigma"].numpy(), ref.Sigma, rtol=1e-12, atol=1e-15)


def test_tipi_numpy_path_state_dict_is_a_snapshot_and_resumes_exactly():
    """The small path updates its buffers in place; the tensors of a state_dict taken earlier must not change
    (torch's state_dict shares the state's dict, not a copy: the tensors it held then are what was saved), an
    optimizer loaded from it must continue exactly as the original does, and neither may write into the
    other."""
    gen = torch.Generator().manual_seed(3)
    steps = [0.5 * torch.randn(1, 2, dtype=torch.float64, generator=gen) for _ in range(40)]

    def make():
        C = torch.nn.Parameter(torch.eye(2, dtype=torch.float64))
        h = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
        model = (torch.eye(2, dtype=torch.float64), 0.05 * torch.eye(2, dtype=torch.float64),
                 torch.zeros(2, dtype=torch.float64))
        return C, h, TiPI([C, h], lr=1.0, tau=3, model=model)

    C, h, opt = make()
    for s in steps[:20]:
        opt.step(s)
    saved = opt.state_dict()
    held = dict(saved["state"][0])                      # the tensor objects the state_dict holds now
    frozen = {k: v.clone() for k, v in held.items()}
    params = C.detach().clone(), h.detach().clone()
    for s in steps[20:]:
        opt.step(s)
    for k, v in held.items():
        assert torch.equal(v, frozen[k]), f"the saved state's {k!r} was written into by later steps"
    saved["state"][0] = held
    C2, h2, opt2 = make()
    with torch.no_grad():
        C2.copy_(params[0])
        h2.copy_(params[1])
    opt2.load_state_dict(saved)
    for s in steps[20:]:
        opt2.step(s)
    assert torch.equal(C2, C) and torch.equal(h2, h)
    for k in STATE_KEYS:
        assert torch.equal(opt2.state[C2][k], opt.state[C][k])


def test_tipi_numpy_path_runs_hooks_profiles_and_bumps_versions():
    C = torch.nn.Parameter(torch.eye(2, dtype=torch.float64))
    h = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
    opt = TiPI([C, h], lr=1.0, model=(torch.eye(2, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64)))
    calls = []
    pre = opt.register_step_pre_hook(lambda o, args, kwargs: calls.append("pre"))
    post = opt.register_step_post_hook(lambda o, args, kwargs: calls.append("post"))
    s = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    opt.step(s)
    assert calls == ["pre", "post"]
    pre.remove()
    post.remove()
    opt.step(s)
    assert calls == ["pre", "post"]
    from torch.optim.optimizer import register_optimizer_step_post_hook

    glob = register_optimizer_step_post_hook(lambda o, args, kwargs: calls.append("global"))
    try:
        opt.step(s)
    finally:
        glob.remove()
    assert calls[-1] == "global"
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        opt.step(s)
    assert any("Optimizer.step#TiPI.step" in e.key for e in prof.key_averages())
    version = C._version
    opt.step(0.5 * s)
    assert C._version > version, "an update through the NumPy view must count as an in-place change of C"


def test_tipi_numpy_path_keeps_the_batch_size_check():
    C = torch.nn.Parameter(torch.eye(2, dtype=torch.float64))
    h = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
    opt = TiPI([C, h], model=(torch.eye(2, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64)))
    opt.step(torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="B=1 robots, got B=2"):
        opt.step(torch.zeros(2, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="B=1 robots, got B=16"):
        opt.step(torch.zeros(16, 2, dtype=torch.float64))      # the torch path checks the same
    opt.reset_buffers()
    opt.step(torch.zeros(16, 2, dtype=torch.float64))
    opt.reset_buffers()
    opt.step(torch.zeros(1, 2, dtype=torch.float64))
    assert opt.state[C]["s"].shape == (2, 1, 2)


@pytest.mark.parametrize("impl", ["numpy", "torch"])
def test_a_copied_or_unpickled_tipi_steps_on_as_the_original(impl):
    """copy.deepcopy and pickle of a TiPI in mid-run (its window filled, C updated) give an optimizer that steps
    on exactly as the original does, on each backend, and writes only its own state. Found while writing the
    step once over pitorch.xp: torch.optim's __getstate__ keeps only defaults, state and param groups, so a copy
    had lost its model and implementation and raised AttributeError at its first step."""
    import copy
    import pickle

    gen = torch.Generator().manual_seed(3)
    C = torch.nn.Parameter(torch.eye(2, dtype=torch.float64))
    h = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
    model = _Model(2, 2, gen)
    opt = TiPI([C, h], model=model, lr=5.0, impl=impl)
    sensors = 0.5 * torch.randn(12, 1, 2, dtype=torch.float64, generator=gen)
    for s in sensors[:6]:
        opt.step(s)
    copies = [copy.deepcopy(opt), pickle.loads(pickle.dumps(opt))]
    held = opt.state[C]["Sigma"].clone()
    for s in sensors[6:]:
        opt.step(s)
        for other in copies:
            other.step(s)
    assert not torch.equal(C.detach(), torch.eye(2, dtype=torch.float64)), "the run never updated C"
    for other in copies:
        C2 = other.param_groups[0]["params"][0]
        assert other.impl == impl
        torch.testing.assert_close(C2, C, rtol=0, atol=0)
        torch.testing.assert_close(other.state[C2]["Sigma"], opt.state[C]["Sigma"], rtol=0, atol=0)
    assert not torch.equal(held, opt.state[C]["Sigma"])


@pytest.mark.parametrize("impl", ["numpy", "torch"])
def test_an_optimizer_loaded_from_an_earlier_state_dict_is_not_written_by_the_original(impl):
    """sd = opt.state_dict(); opt steps; opt2.load_state_dict(sd); opt steps again: opt2's state must not move.
    torch's state_dict holds the per-parameter dicts themselves, so the copy TiPI makes after a state_dict used to
    land in the caller's dict, and opt2 then shared the tensors opt writes (found in review; the NumPy path of
    576bced had the same bug)."""
    gen = torch.Generator().manual_seed(4)

    def make():
        C = torch.nn.Parameter(torch.eye(2, dtype=torch.float64))
        h = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
        return TiPI([C, h], model=model, lr=5.0, impl=impl), C

    model = _Model(2, 2, gen)
    opt, C = make()
    sensors = 0.5 * torch.randn(8, 1, 2, dtype=torch.float64, generator=gen)
    for s in sensors[:5]:
        opt.step(s)
    sd = opt.state_dict()
    opt.step(sensors[5])
    opt2, C2 = make()
    opt2.load_state_dict(sd)
    held = {k: v.clone() for k, v in opt2.state[C2].items()}
    opt.step(sensors[6])
    opt.step(sensors[7])
    for k, v in held.items():
        assert torch.equal(opt2.state[C2][k], v), k
