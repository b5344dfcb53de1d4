"""The NumPy paths for one small learner on the CPU compute what the torch paths compute.

A single robot's loop is made of 2 × 2 products, where torch's per-operation dispatch (1-3 µs) dominates; the
optimizer :class:`pitorch.optim.TiPI` and the loop's pieces therefore take a NumPy path for small problems
(:mod:`pitorch.small`). Each test runs the same steps through both paths (the torch path forced by
setting the size limit to zero) and compares every number: the two differ only by the rounding of small matrix
products, a few ulps per step.
"""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import pitorch.small as small_paths
from pitorch.optim import TiPI

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from benchmarks.numpy_tipi import NumpyTiPI  # noqa: E402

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
    monkeypatch.setitem(TiPI.__init__.__kwdefaults__, "impl", "numpy" if small else "torch")
    gen = torch.Generator().manual_seed(seed)
    C = torch.nn.Parameter(0.8 * torch.eye(m, n, dtype=dtype) + 0.3 * torch.randn(m, n, dtype=dtype, generator=gen))
    h = torch.nn.Parameter(0.1 * torch.randn(m, dtype=dtype, generator=gen))
    model = _Model(n, m, gen, dtype)
    opt = TiPI([C, h], model=model, tau=tau, **kw)
    for _ in range(steps):
        opt.step(0.5 * torch.randn(B, n, dtype=dtype, generator=gen))
        model.drift(gen)
    assert (opt._np_buffers is not None) == small, "the step did not take the path asked for"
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


# -- the loop's other pieces -----------------------------------------------------------------------------------


def _both(monkeypatch, fn):
    """fn() with the small paths on, then with them off (torch): both results."""
    from pitorch.optim import DEP

    monkeypatch.setattr(small_paths, "SMALL_ROWS", 4)
    for opt in (TiPI, DEP):   # the optimizers choose their implementation at construction
        monkeypatch.setitem(opt.__init__.__kwdefaults__, "impl", "numpy")
    first = fn()
    monkeypatch.setattr(small_paths, "SMALL_ROWS", 0)
    for opt in (TiPI, DEP):
        monkeypatch.setitem(opt.__init__.__kwdefaults__, "impl", "torch")
    return first, fn()


@pytest.mark.parametrize("B", [1, 3])
def test_tanh_and_dep_controllers_numpy_path_equal_torch_path(B, monkeypatch):
    from models import DEPController, TanhController

    gen = torch.Generator().manual_seed(B)
    C = torch.randn(2, 3, dtype=torch.float64, generator=gen)
    h = torch.randn(2, dtype=torch.float64, generator=gen)
    s = torch.randn(B, 3, dtype=torch.float64, generator=gen)
    for ctrl in (TanhController(C, h), DEPController(C, h, kappa=2.0)):
        with torch.no_grad():
            small, big = _both(monkeypatch, lambda c=ctrl: c(s))
        torch.testing.assert_close(small, big, rtol=1e-14, atol=1e-15)
    with torch.enable_grad():     # with autograd on, the forward stays in torch (differentiable)
        out = TanhController(C, h)(s)
    assert out.grad_fn is not None


@pytest.mark.parametrize("learn_world", [False, True])
def test_forward_model_sgd_numpy_path_equals_torch_path(learn_world, monkeypatch):
    from models import LinearForwardModel

    def run():
        gen = torch.Generator().manual_seed(7)
        model = LinearForwardModel(3, 2, estimator="sgd", lr=0.1, learn_world=learn_world, noise_rate=0.05,
                                   S0=0.1 * torch.eye(3, dtype=torch.float64))
        errors = []
        for _ in range(80):
            s = torch.randn(1, 3, dtype=torch.float64, generator=gen)
            a = torch.tanh(torch.randn(1, 2, dtype=torch.float64, generator=gen))
            s_next = 0.3 * s + a @ torch.tensor([[1.0, 0.2, 0.0], [0.0, 0.8, 0.5]], dtype=torch.float64)
            errors.append(model.learn(s, a, s_next))
        return model.state_dict(), torch.cat(errors)

    (small, xi_small), (big, xi_big) = _both(monkeypatch, run)
    torch.testing.assert_close(xi_small, xi_big, rtol=1e-12, atol=1e-14)
    for key in ("A", "S", "b", "D", "n_updates"):
        torch.testing.assert_close(small[key], big[key], rtol=1e-12, atol=1e-14, msg=key)
    assert int(small["n_updates"]) == 80
    assert torch.equal(small["D"], small["D"].mT)


@pytest.mark.parametrize("tau,B,decay", [(1, 1, 0.99), (3, 2, 0.95), (2, 4, 1.0)])
def test_online_gaussian_pi_numpy_path_equals_torch_path(tau, B, decay, monkeypatch):
    from pitorch import OnlineGaussianPI

    def run():
        gen = torch.Generator().manual_seed(tau)
        est = OnlineGaussianPI(2, tau=tau, decay=decay)
        s = torch.zeros(B, 2, dtype=torch.float64)
        R = torch.tensor([[0.6, -0.5], [0.5, 0.6]], dtype=torch.float64)
        for _ in range(120):
            s = s @ R.T + torch.randn(B, 2, dtype=torch.float64, generator=gen)
            est.update(s)
        return est.state_dict(), est.value()

    (small, v_small), (big, v_big) = _both(monkeypatch, run)
    for key in ("history", "history_mean", "history_cov", "mean", "cov"):
        torch.testing.assert_close(small[key], big[key], rtol=1e-12, atol=1e-14, msg=key)
    torch.testing.assert_close(v_small, v_big, rtol=1e-12, atol=1e-14)
    assert float(v_small) > 0.1


def test_swimmer_run_small_path_equals_torch_path(tmp_path, monkeypatch):
    """A whole TiPI run on Swimmer-v5 (one body) with every small path on, and with all of them off: the same
    summary to 1e-6 (the paths differ by ulps per step, and a chaotic body amplifies them only slowly)."""
    pytest.importorskip("mujoco")
    from train.config import apply_overrides
    from train.experiments import EXPERIMENTS
    from train.runner import run_experiment

    exp = EXPERIMENTS["swimmer"]
    cfg = apply_overrides(exp.config(), {"steps": 300, "variants": "tipi", "clip_steps": 0, "lr": 1.0})
    counter = iter(range(2))

    def run():
        return run_experiment(exp, cfg, tmp_path / str(next(counter)), progress=False)["scalars"]

    small, big = _both(monkeypatch, run)
    assert sorted(small) == sorted(big)
    for key, value in big.items():
        assert small[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key


def test_gym_world_steps_its_bodies_as_gymnasiums_vector_env_does():
    """GymWorld steps each body of its vector env itself (no batching of observations and infos): the sensors
    equal those of gymnasium's SyncVectorEnv (same seeds, same actions) with the coloured noise of
    :func:`models.bodies.colored_noise_step` drawn from an equally seeded generator."""
    pytest.importorskip("mujoco")
    import gymnasium as gym

    from models import GymWorld
    from models.bodies import NO_TIME_LIMIT, colored_noise_step

    world = GymWorld("Swimmer-v5", batch=2, seed=5, noise=0.1, noise_rate=0.3,
                     generator=torch.Generator().manual_seed(11))
    ref = gym.make_vec("Swimmer-v5", num_envs=2, vectorization_mode="sync", max_episode_steps=NO_TIME_LIMIT,
                       vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})
    gen = torch.Generator().manual_seed(11)
    try:
        world.reset()
        ref.reset(seed=5)
        color = torch.zeros(2, world.n_sensors, dtype=torch.float64)
        color = colored_noise_step(color, 0.3, gen)              # the reset's draw
        actions = torch.tanh(torch.randn(40, 2, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2)))
        for a in actions:
            s = world.step(a)
            ref.step(world.scale_action(a))
            q = np.stack([e.unwrapped.data.qpos[world.joints.qpos] for e in ref.envs])
            color = colored_noise_step(color, 0.3, gen)
            want = torch.from_numpy(world.joints.scale(q)) + 0.1 * color
            torch.testing.assert_close(s, want, rtol=0, atol=1e-15)
        assert float(world.distance.__abs__().sum()) > 0
    finally:
        world.close()
        ref.close()


@pytest.mark.parametrize("B,tau,time_dist", [(1, 20, 8), (3, 5, 2)])
def test_dep_numpy_path_equals_torch_path(B, tau, time_dist, monkeypatch):
    from models import DEPController
    from pitorch.optim import DEP

    def run():
        gen = torch.Generator().manual_seed(B)
        ctrl = DEPController(torch.zeros(2, 3, dtype=torch.float64), kappa=1.5)
        opt = DEP([ctrl.C, ctrl.h], kappa=1.5, tau=tau, time_dist=time_dist, bias_rate=0.01)
        Cs = []
        for t in range(60):
            phase = 0.3 * t + torch.arange(3, dtype=torch.float64)
            x = torch.sin(phase).expand(B, 3) + 0.1 * torch.randn(B, 3, dtype=torch.float64, generator=gen)
            with torch.no_grad():
                y = ctrl(x)
            opt.step(x, y)
            Cs.append(ctrl.C.detach().clone())
        return torch.stack(Cs), ctrl.h.detach().clone(), opt.window.clone()

    (C1, h1, w1), (C2, h2, w2) = _both(monkeypatch, run)
    assert float(C1[-1].abs().max()) > 0.1
    torch.testing.assert_close(C1, C2, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(h1, h2, rtol=1e-12, atol=1e-15)
    assert torch.equal(w1, w2)


def test_rows_grow_and_window_like_a_list():
    """models.bodies.Rows (a body's per-step history) holds what a list of the rows would, past its first doublings."""
    from models.bodies import Rows

    rng = np.random.default_rng(0)
    rows, ref = Rows((2, 3)), []
    for _ in range(2500):
        x = rng.standard_normal((2, 3))
        rows.append(x)
        ref.append(x)
    assert len(rows) == 2500
    np.testing.assert_array_equal(rows.array(), np.stack(ref))
    np.testing.assert_array_equal(rows.last(7), np.stack(ref[-7:]))
    np.testing.assert_array_equal(rows.last(10**6), np.stack(ref))
    again = Rows((2, 3), rows.array().copy())
    again.append(ref[0])
    np.testing.assert_array_equal(again.array(), np.stack(ref + ref[:1]))
    assert Rows((4,)).last(3).shape == (0, 4)


def test_copied_and_unpickled_modules_step_on_their_own_views():
    """deepcopy and torch.save/load of the modules that cache NumPy views give modules whose small path works and
    writes into their own tensors, not the original's."""
    import copy
    import io

    from models import LinearForwardModel, TanhController
    from pitorch import OnlineGaussianPI

    s = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    ctrl = TanhController(torch.eye(2, dtype=torch.float64))
    with torch.no_grad():
        ctrl(s)
        twin = copy.deepcopy(ctrl)
        twin.C.add_(1.0)
        assert not torch.equal(twin(s), ctrl(s))
    model = LinearForwardModel(2, 2, estimator="sgd")
    model.learn(s, s, 2 * s)
    buf = io.BytesIO()
    torch.save(model, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=False)
    before = model.A.clone()
    loaded.learn(s, s, 3 * s)
    assert torch.equal(model.A, before) and not torch.equal(loaded.A, before)
    est = OnlineGaussianPI(2)
    est.update(s)
    other = copy.deepcopy(est)
    other.update(2 * s)
    assert est.steps == 1 and other.steps == 2


def test_tipi_numpy_path_sees_a_model_tensor_given_new_storage():
    """A model tensor that keeps its identity but gets new storage (``x.data = ...``, ``share_memory_()``) is read
    anew, as the torch path reads it."""
    C = torch.nn.Parameter(torch.eye(2, dtype=torch.float64))
    h = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))

    class Model:
        pass

    model = Model()
    model.A, model.S, model.b = torch.eye(2, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64), \
        torch.zeros(2, dtype=torch.float64)
    opt = TiPI([C, h], lr=1.0, model=model)
    s = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    opt.step(s)
    model.A.data = 2 * torch.eye(2, dtype=torch.float64)
    opt.step(0.5 * s)
    # ξ_t = s_t − (A a_{t−1} + S s_{t−1} + b) with the new A
    a_prev = torch.tanh(s @ torch.eye(2, dtype=torch.float64))
    torch.testing.assert_close(opt.state[C]["xi"][0], 0.5 * s - a_prev @ (2 * torch.eye(2, dtype=torch.float64)))


def test_tipi_numpy_path_names_a_changed_tau():
    C = torch.nn.Parameter(torch.eye(2, dtype=torch.float64))
    h = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
    opt = TiPI([C, h], model=(torch.eye(2, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64)), tau=3)
    opt.step(torch.zeros(1, 2, dtype=torch.float64))
    opt.param_groups[0]["tau"] = 2
    with pytest.raises(ValueError, match="tau=3 steps of B=1 robots, got B=1 with tau=2"):
        opt.step(torch.zeros(1, 2, dtype=torch.float64))
