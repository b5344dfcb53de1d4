"""models.GymWorld on MuJoCo Swimmer-v5 (the optional extra `mujoco`), and the message when it is missing."""

import sys

import pytest
import torch

import models
from models.gym import MissingExtraError


def test_missing_extra_names_the_pip_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # import gymnasium now raises ImportError
    with pytest.raises(MissingExtraError, match=r"pip install 'pitorch\[mujoco\]'"):
        models.GymWorld("Swimmer-v5", batch=2)
    assert issubclass(MissingExtraError, ImportError)


mujoco = pytest.importorskip("mujoco", reason="the optional extra mujoco is not installed")


def test_swimmer_batch_of_two():
    world = models.GymWorld("Swimmer-v5", batch=2, seed=3)
    try:
        assert (world.n_sensors, world.n_motors) == (2, 2)   # the two joint angles, two joint motors
        s = world.reset()
        assert s.shape == (2, 2) and s.dtype == torch.float64
        for _ in range(200):
            s = world.step(torch.tanh(torch.randn(2, 2, dtype=torch.float64)))
        assert s.shape == (2, 2) and bool(torch.isfinite(s).all())
        assert world.distance.shape == (2,)
        assert world.x_position.shape == (2,)
    finally:
        world.close()


def test_seed_reproduces_and_actions_are_scaled():
    runs = []
    for _ in range(2):
        world = models.GymWorld("Swimmer-v5", batch=2, seed=5, velocities=True)
        s = world.reset()
        for t in range(50):
            s = world.step(torch.full((2, 2), 0.5 if t % 10 < 5 else -0.5, dtype=torch.float64))
        runs.append(s.clone())
        assert world.n_sensors == 4
        assert world.scale_action(torch.tensor([[2.0, -1.0]])).tolist() == [[1.0, -1.0]]  # clipped, Box [-1, 1]
        world.close()
    assert torch.equal(runs[0], runs[1])


def test_resets_are_marked():
    world = models.GymWorld("Swimmer-v5", batch=2, seed=0, env_kwargs={"max_episode_steps": 30})
    world.reset()
    dones = []
    for _ in range(31):
        world.step(torch.zeros(2, 2, dtype=torch.float64))
        dones.append(world.done.copy())
    world.close()
    assert not any(d.any() for d in dones[:29]) and dones[29].all()


def test_bad_input():
    with pytest.raises(ValueError, match="batch must be"):
        models.GymWorld("Swimmer-v5", batch=0)
    with pytest.raises(ValueError, match="sensors must be indices"):
        models.GymWorld("Swimmer-v5", batch=1, sensors=[99])
    with pytest.raises(ValueError, match="cannot be made"):
        models.GymWorld("NoSuchEnv-v0", batch=1)
    world = models.GymWorld("Swimmer-v5", batch=2)
    world.reset()
    with pytest.raises(ValueError, match=r"a must have shape \(2, 2\)"):
        world.step(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="finite"):
        world.step(torch.full((2, 2), float("nan")))
    world.close()


def test_swimmer_resume_is_bit_identical(tmp_path):
    """The loop's checkpoint restores the MuJoCo bodies (qpos, qvel): a resumed run equals an uninterrupted one."""
    import json

    from train.config import apply_overrides
    from train.experiments import EXPERIMENTS
    from train.runner import run_experiment

    exp = EXPERIMENTS["swimmer"]
    base = {"variants": "tipi", "batch": 2, "warmup": 5, "log_every": 5, "checkpoint_every": 20}
    full = apply_overrides(exp.config(), base | {"steps": 60})
    run_experiment(exp, full, tmp_path / "full", progress=False)
    run_experiment(exp, apply_overrides(exp.config(), base | {"steps": 30}), tmp_path / "cut", progress=False)
    run_experiment(exp, full, tmp_path / "cut", resume=True, progress=False)
    a = (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()
    b = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x) for x in a] == [json.loads(x) for x in b]
