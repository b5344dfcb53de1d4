"""models.GymWorld on MuJoCo bodies (the optional extra `mujoco`): joint sensing read from the MuJoCo model,
coloured noise, continuity, checkpoints; and the message when the extra is missing (which runs everywhere)."""

import importlib.util
import json
import math
import sys

import numpy as np
import pytest
import torch

from pitorch import models
from pitorch.models.bodies import MissingExtraError, colored_noise_step

needs_mujoco = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None,
                                  reason="the optional extra mujoco is not installed")


def test_missing_extra_names_the_pip_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # import gymnasium now raises ImportError
    with pytest.raises(MissingExtraError, match=r"pip install 'pitorch\[mujoco\]'"):
        models.GymWorld("Swimmer-v5", batch=2)
    assert issubclass(MissingExtraError, ImportError)


# -- coloured noise: n <- n + sqrt(r) U(-1, 1) - r n (LpzRobots' ColorUniformNoise) --------------------------------

@pytest.mark.parametrize("rate", [0.1, 0.5, 1.0])
def test_colored_noise_has_the_stated_statistics(rate):
    """An AR(1) process n_{t+1} = (1 - r) n_t + sqrt(r) u, u ~ U(-1, 1) (variance 1/3): stationary mean 0,
    variance r (1/3) / (1 - (1 - r)^2) = 1 / (3 (2 - r)), lag-k autocorrelation (1 - r)^k."""
    g = torch.Generator().manual_seed(0)
    chains = 40000
    n = torch.zeros(chains, 1, dtype=torch.float64)
    for _ in range(300):                      # (1 - r)^300 < 1e-13: stationary
        n = colored_noise_step(n, rate, g)
    trail = [n]
    for _ in range(5):
        trail.append(colored_noise_step(trail[-1], rate, g))
    x = torch.cat(trail, 1)                   # (chains, 6): n_t ... n_{t+5}
    var = 1.0 / (3.0 * (2.0 - rate))
    assert abs(x[:, 0].mean().item()) < 4 * math.sqrt(var / chains)
    assert x[:, 0].var().item() == pytest.approx(var, rel=0.03)
    for k in (1, 2, 5):
        corr = torch.corrcoef(torch.stack([x[:, 0], x[:, k]]))[0, 1].item()
        assert corr == pytest.approx((1 - rate) ** k, abs=0.02)
    assert x.abs().max().item() <= 1 / math.sqrt(rate)   # |n| <= sqrt(r) sum_k (1 - r)^k = 1 / sqrt(r)


# -- joint sensing from the MuJoCo model -------------------------------------------------------------------------

def _actuated_joints(model):
    """An independent read of the model: for each actuator its joint's name, qpos address and range."""
    out = []
    for a in range(model.nu):
        joint = model.joint(int(model.actuator(a).trnid[0]))
        out.append((joint.name, int(joint.qposadr[0]), float(joint.range[0]), float(joint.range[1])))
    return out


@needs_mujoco
@pytest.mark.parametrize("env_id,expect", [
    ("Swimmer-v5", [("motor1_rot", -100.0, 100.0), ("motor2_rot", -100.0, 100.0)]),   # degrees, swimmer.xml
    ("HalfCheetah-v5", [("bthigh", -0.52, 1.05), ("bshin", -0.785, 0.785), ("bfoot", -0.4, 0.785),
                        ("fthigh", -1.0, 0.7), ("fshin", -1.2, 0.87), ("ffoot", -0.5, 0.5)]),  # radians
])
def test_joint_sensors_are_the_actuated_angles_scaled_by_the_joint_ranges(env_id, expect):
    world = models.GymWorld(env_id, batch=2, seed=1)
    try:
        body = world.envs.envs[0].unwrapped
        joints = _actuated_joints(body.model)
        assert world.joints.names == [j[0] for j in joints] == [e[0] for e in expect]
        unit = math.pi / 180 if env_id.startswith("Swimmer") else 1.0
        for (name, _, lo, hi), (_, lo_xml, hi_xml) in zip(joints, expect, strict=True):
            assert (lo, hi) == pytest.approx((lo_xml * unit, hi_xml * unit), abs=1e-12), name
        assert (world.n_sensors, world.n_motors) == (len(expect), len(expect))
        world.reset()
        # put body 0's joints at lo, hi and the middle of the range: the sensors read -1, +1 and 0 (noise off)
        for q_of, want in ((lambda lo, hi: lo, -1.0), (lambda lo, hi: hi, 1.0), (lambda lo, hi: 0.5 * (lo + hi), 0.0),
                           (lambda lo, hi: lo + 0.25 * (hi - lo), -0.5)):
            for _, adr, lo, hi in joints:
                body.data.qpos[adr] = q_of(lo, hi)
            s = world.sense_again()
            assert s[0].tolist() == pytest.approx([want] * len(joints), abs=1e-12)
    finally:
        world.close()


@needs_mujoco
def test_joint_velocities_are_scaled_by_the_half_range():
    world = models.GymWorld("Swimmer-v5", batch=1, seed=2, velocities=True, velocity_scale=0.2)
    try:
        world.reset()
        for _ in range(30):
            world.step(torch.tensor([[0.8, -0.6]], dtype=torch.float64))
        body = world.envs.envs[0].unwrapped
        half = math.radians(100.0)
        qvel = [body.data.qvel[body.model.joint(n).dofadr[0]] for n in world.joints.names]
        assert world.n_sensors == 4
        assert world.state[0, 2:].tolist() == pytest.approx([v * 0.2 / half for v in qvel], rel=1e-12)
    finally:
        world.close()


@needs_mujoco
@pytest.mark.parametrize("env_id,match", [
    ("Reacher-v5", "joint 'joint0' of Reacher-v5 .* has no joint range"),
    ("InvertedPendulum-v5", "drives joint 'slider', a mjJNT_SLIDE joint, not a hinge"),
])
def test_bodies_without_ranges_or_hinges_are_refused(env_id, match):
    with pytest.raises(ValueError, match=match):
        models.GymWorld(env_id, batch=1)


@needs_mujoco
def test_sensor_noise_is_the_colored_process_on_top_of_the_angles():
    world = models.GymWorld("Swimmer-v5", batch=3, seed=4, noise=0.1, noise_rate=0.2,
                            generator=torch.Generator().manual_seed(9))
    try:
        g = torch.Generator().manual_seed(9)
        n = torch.zeros(3, 2, dtype=torch.float64)
        s = world.reset()
        n = colored_noise_step(n, 0.2, g)
        torch.testing.assert_close(s - world.clean, 0.1 * n, rtol=0, atol=1e-15)
        for _ in range(20):
            s = world.step(torch.zeros(3, 2, dtype=torch.float64))
            n = colored_noise_step(n, 0.2, g)
        torch.testing.assert_close(s - world.clean, 0.1 * n, rtol=0, atol=1e-15)
    finally:
        world.close()


@needs_mujoco
def test_no_time_limit_reset_and_no_health_termination_by_default():
    world = models.GymWorld("Swimmer-v5", batch=1, seed=0)        # gymnasium's own limit is 1000 steps
    try:
        world.reset()
        for _ in range(1010):
            world.step(torch.zeros(1, 2, dtype=torch.float64))
            assert not world.done.any()
    finally:
        world.close()
    hopper = models.GymWorld("Hopper-v5", batch=1)
    try:
        assert hopper.envs.envs[0].unwrapped._terminate_when_unhealthy is False
    finally:
        hopper.close()


@needs_mujoco
def test_resets_are_marked():
    world = models.GymWorld("Swimmer-v5", batch=2, seed=0, env_kwargs={"max_episode_steps": 30})
    world.reset()
    dones = []
    for _ in range(31):
        world.step(torch.zeros(2, 2, dtype=torch.float64))
        dones.append(world.done.copy())
    world.close()
    assert not any(d.any() for d in dones[:29]) and dones[29].all()


@needs_mujoco
def test_seed_reproduces_and_actions_are_scaled():
    runs = []
    for _ in range(2):
        world = models.GymWorld("Swimmer-v5", batch=2, seed=5, noise=0.05, generator=torch.Generator().manual_seed(1))
        s = world.reset()
        for t in range(50):
            s = world.step(torch.full((2, 2), 0.5 if t % 10 < 5 else -0.5, dtype=torch.float64))
        runs.append(s.clone())
        assert world.scale_action(torch.tensor([[2.0, -1.0]])).tolist() == [[1.0, -1.0]]  # clipped, Box [-1, 1]
        world.close()
    assert torch.equal(runs[0], runs[1])


@needs_mujoco
def test_speed_and_amplitude_measures():
    """world/speed is |sum of dx| over the window per simulated second; the amplitude the std of the scaled angles."""
    world = models.GymWorld("Swimmer-v5", batch=2, seed=3)
    try:
        world.reset()
        for t in range(200):
            phase = 2 * math.pi * t / 25
            world.step(torch.tensor([[math.sin(phase), math.sin(phase - 1.2)]] * 2, dtype=torch.float64))
        path = world.path()
        assert path.shape == (201, 2, 2)
        dx = path[-1, :, 0] - path[-101, :, 0]
        assert world.speed(100) == pytest.approx(np.mean(np.abs(dx)) / (100 * world.dt), rel=1e-12)
        assert world.distance.tolist() == pytest.approx((path[-1, :, 0] - path[0, :, 0]).tolist(), rel=1e-12)
        angles = np.stack(world._angles[-100:])
        assert world.joint_amplitude(100) == pytest.approx(float(angles.std(0).mean()), rel=1e-12)
        assert world.joint_amplitude(100) > 0.1 and world.speed(100) > 0
    finally:
        world.close()


@needs_mujoco
def test_bad_input():
    with pytest.raises(ValueError, match="batch must be"):
        models.GymWorld("Swimmer-v5", batch=0)
    with pytest.raises(ValueError, match="sensors must be indices"):
        models.GymWorld("Swimmer-v5", batch=1, sensors=[99])
    with pytest.raises(ValueError, match="noise_rate must be a finite number with 0.0 < noise_rate <= 1.0, got 0.0"):
        models.GymWorld("Swimmer-v5", batch=1, noise_rate=0.0)
    with pytest.raises(ValueError, match="noise must be a finite number with 0.0 <= noise, got -0.1"):
        models.GymWorld("Swimmer-v5", batch=1, noise=-0.1)
    with pytest.raises(ValueError, match="velocity_scale must be a finite number with 0.0 < velocity_scale"):
        models.GymWorld("Swimmer-v5", batch=1, velocity_scale=float("nan"))
    with pytest.raises(ValueError, match="cannot be made"):
        models.GymWorld("NoSuchEnv-v0", batch=1)
    world = models.GymWorld("Swimmer-v5", batch=2)
    world.reset()
    with pytest.raises(ValueError, match=r"a must have shape \(2, 2\)"):
        world.step(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="finite"):
        world.step(torch.full((2, 2), float("nan")))
    world.close()


@pytest.mark.slow
@needs_mujoco
@pytest.mark.parametrize("variant", ["tipi", "dep"])
def test_body_resume_is_bit_identical(variant, tmp_path):
    """Killed after step 35 (past the checkpoint at step 20) and resumed: the loop's checkpoint restores the MuJoCo
    bodies, the sensor noise and the behaviour histories, so the run equals an uninterrupted one."""
    import os
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    args = [sys.executable, "-m", "train", "--experiment", "swimmer", "--steps", "60", "--batch", "2", "--no-progress",
            "--set", f"variants={variant}", "--set", "warmup=5", "--set", "log_every=5", "--set", "checkpoint_every=20",
            "--set", "clip_steps=0"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    subprocess.run(args + ["--logdir", str(tmp_path / "full")], cwd=root, env=env, check=True, capture_output=True)
    cut = subprocess.run(args + ["--logdir", str(tmp_path / "cut")], cwd=root, capture_output=True,
                         env=dict(env, PITORCH_FAULT="SIGKILL@35"))
    assert cut.returncode == -9, cut.stderr
    (full_dir,) = (tmp_path / "full").iterdir()
    (cut_dir,) = (tmp_path / "cut").iterdir()
    subprocess.run([sys.executable, "-m", "train", "--resume", str(cut_dir), "--no-progress"], cwd=root, env=env,
                   check=True, capture_output=True)
    a = [json.loads(x) for x in (full_dir / "metrics.jsonl").read_text().splitlines()]
    b = [json.loads(x) for x in (cut_dir / "metrics.jsonl").read_text().splitlines()]
    assert a == b
    assert "world/speed" in a[-1] and "world/joint_amplitude" in a[-1]


@pytest.mark.slow
@needs_mujoco
def test_render_writes_an_animation_of_a_moving_body(tmp_path):
    """`python -m train.render RUN_DIR` drives the body with the run's final controller and writes a GIF whose
    frames differ (the body moves); the run itself logged the clip (world/clip) and the paths figure."""
    import os
    import subprocess
    from pathlib import Path

    import imageio.v3 as iio
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    subprocess.run([sys.executable, "-m", "train", "--experiment", "swimmer", "--steps", "120", "--no-progress",
                    "--set", "variants=random", "--set", "random_gain=3", "--set", "clip_steps=20",
                    "--logdir", str(tmp_path / "runs")], cwd=root, env=env, check=True, capture_output=True)
    (run_dir,) = (tmp_path / "runs").iterdir()
    acc = EventAccumulator(str(run_dir), size_guidance={"images": 0})
    acc.Reload()
    assert {"world/clip", "figures/paths"} <= set(acc.Tags()["images"])
    out = tmp_path / "body.gif"
    done = subprocess.run([sys.executable, "-m", "train.render", str(run_dir), "--steps", "40", "--every", "4",
                           "--size", "160x120", "--out", str(out)], cwd=root, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    frames = iio.imread(out, index=None)
    assert frames.shape[:3] == (10, 120, 160)
    diffs = [np.abs(frames[k + 1].astype(float) - frames[k].astype(float)).mean() for k in range(9)]
    assert min(diffs) > 0.5, diffs   # every frame differs from the one before: the body moves
    bad = subprocess.run([sys.executable, "-m", "train.render", str(tmp_path)], cwd=root, env=env,
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "not a run directory" in bad.stderr


@needs_mujoco
@pytest.mark.slow
def test_dep_swims_at_the_default_budget_on_a_seed_no_study_saw(tmp_path):
    """The swimmer's defaults (servos, DEP's kappa 2: chosen on tuning seeds 1-8, evaluated on 101-108, 7 of 8 in
    docs/defaults.md), run as a user runs them on seed 109, which neither saw: DEP swims at >= 3 x the floor's
    speed (the best of uniform, coloured and pink random actions and a fixed random C, on the same servos) over
    the last fifth of the run, and the claim says so."""
    import os
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    floors = ("uniform", "colored", "pink", "random")
    subprocess.run([sys.executable, "-m", "train", "--experiment", "swimmer", "--seed", "109", "--no-progress",
                    "--set", f"variants=dep,{','.join(floors)}", "--set", "clip_steps=0", "--logdir",
                    str(tmp_path)], cwd=root, env=dict(os.environ, OMP_NUM_THREADS="1"), check=True,
                   capture_output=True)
    (run_dir,) = tmp_path.iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["config"]["actuation"] == "servo"
    speed = {v: r["world/speed"] for v, r in summary["variants"].items()}
    floor = max(speed[v] for v in floors)
    assert speed["dep"] >= 3 * floor and summary["floor"]["world/speed"]["value"] == floor, speed
    assert speed["dep"] > 0.08, speed                      # a travelling wave (0.10-0.13 m/s in every studied seed)
    assert summary["to_floor"]["dep"]["world/speed"] == speed["dep"] / floor
    (claim,) = [c for c in summary["claims"] if c["claim"].startswith("DEP moves faster than random actions")]
    assert claim["holds"] is True and claim["status"] == "ok"
