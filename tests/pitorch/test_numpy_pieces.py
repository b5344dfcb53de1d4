"""The loop's other pieces for one small learner on the CPU compute in NumPy what they compute in torch: the
controllers' forward, the SGD model, the online PI, DEP, a body's sensing, a whole swimmer run."""

import numpy as np
import pytest
import torch

import pitorch.small as small_paths
from pitorch.optim import TiPI

# -- the loop's other pieces -----------------------------------------------------------------------------------


def _both(monkeypatch, fn):
    """fn() with the small paths on, then with them off (torch): both results."""

    monkeypatch.setattr(small_paths, "SMALL_ROWS", 4)
    monkeypatch.setattr(small_paths, "SMALL_DIM", 8)   # what the optimizers and modules choose at construction
    first = fn()
    monkeypatch.setattr(small_paths, "SMALL_ROWS", 0)
    monkeypatch.setattr(small_paths, "SMALL_DIM", 0)
    return first, fn()


@pytest.mark.parametrize("B", [1, 3])
def test_tanh_and_dep_controllers_numpy_path_equal_torch_path(B, monkeypatch):
    from pitorch.models import DEPController, TanhController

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
    from pitorch.models import LinearForwardModel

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
    from pitorch.train.config import apply_overrides
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.runner import run_experiment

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

    from pitorch.models import GymWorld
    from pitorch.models.bodies import NO_TIME_LIMIT, colored_noise_step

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
    from pitorch.models import DEPController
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
    from pitorch.models.bodies import Rows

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

    from pitorch import OnlineGaussianPI
    from pitorch.models import LinearForwardModel, TanhController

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
