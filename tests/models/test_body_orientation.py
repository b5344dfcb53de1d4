"""The torso's tilt as extra sensors (``GymWorld(orientation=True)``, the bodies' ``orientation`` field): the root
body's up-axis, checked against the root's own coordinates (the planar pitch angle; the free joint's quaternion
rotated by scipy)."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pitorch import models

pytest.importorskip("mujoco")


def _drive(world, steps=150, seed=0):
    """Random actions in [−1, 1], enough to tilt the body."""
    g = torch.Generator().manual_seed(seed)
    world.reset()
    for _ in range(steps):
        world.step(2 * torch.rand(world.batch, world.n_motors, dtype=torch.float64, generator=g) - 1)


def test_a_planar_body_senses_the_sine_and_cosine_of_its_pitch():
    world = models.GymWorld("HalfCheetah-v5", batch=2, seed=3, velocities=True, orientation=True)
    try:
        assert world.n_sensors == 6 + 6 + 2
        _drive(world)
        for i, env in enumerate(world.mujoco_envs()):
            pitch = env.data.qpos[env.model.joint("rooty").qposadr[0]]
            assert world.clean[i, 12:].tolist() == pytest.approx([math.sin(pitch), math.cos(pitch)], abs=1e-12)
        assert abs(float(world.clean[:, 12].abs().max())) > 0.05     # the body tilted: the check is not at θ = 0
    finally:
        world.close()


def test_a_free_body_senses_its_up_axis():
    world = models.GymWorld("Ant-v5", batch=1, seed=1, orientation=True)
    try:
        assert world.n_sensors == 8 + 3
        _drive(world, steps=100)
        env = world.mujoco_envs()[0]
        w, x, y, z = env.data.qpos[3:7]
        up = Rotation.from_quat([x, y, z, w]).apply([0.0, 0.0, 1.0])
        np.testing.assert_allclose(world.clean[0, 8:].numpy(), up, atol=1e-12)
        assert np.abs(up[:2]).max() > 1e-3
    finally:
        world.close()


def test_the_angles_stay_first_and_the_noise_covers_the_new_sensors():
    world = models.GymWorld("Hopper-v5", batch=1, seed=2, orientation=True, noise=0.1,
                            generator=torch.Generator().manual_seed(4))
    try:
        s = world.reset()
        assert s.shape == (1, 3 + 2)
        assert (s - world.clean).abs()[0, 3:].min() > 0                # noise on the up-axis too
        env = world.mujoco_envs()[0]
        angles = world.joints.scale(env.data.qpos[world.joints.qpos])
        np.testing.assert_allclose(world.clean[0, :3].numpy(), angles, atol=1e-15)
        pitch = env.data.qpos[env.model.joint("rooty").qposadr[0]]
        np.testing.assert_allclose(world.clean[0, 3:].numpy(), [math.sin(pitch), math.cos(pitch)], atol=1e-12)
    finally:
        world.close()


@pytest.mark.parametrize("kwargs,match", [
    (dict(env_id="Swimmer-v5", orientation=True), "orientation=True needs a body whose root tilts"),
    (dict(env_id="Hopper-v5", orientation=True, sensors="observation"), "orientation=True needs sensors='joints'"),
])
def test_orientation_is_refused_where_it_means_nothing(kwargs, match):
    with pytest.raises(ValueError, match=match):
        models.GymWorld(kwargs.pop("env_id"), batch=1, **kwargs)


def test_a_body_experiment_learns_with_the_tilt_sensors(tmp_path):
    """Every rule and floor runs with n = m + 2 sensors on HalfCheetah (a short run: C is (6, 8))."""
    from pitorch.train.config import apply_overrides
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.runner import run_experiment

    exp = EXPERIMENTS["halfcheetah"]
    cfg = apply_overrides(exp.config(), {"steps": 60, "orientation": True, "velocities": False, "clip_steps": 0,
                                         "warmup": 10,
                                         "variants": ("tipi", "dep", "sox", "random", "colored")})
    summary = run_experiment(exp, cfg, tmp_path, progress=False)
    for variant in cfg.variants:
        assert math.isfinite(summary["variants"][variant]["world/speed"]), variant
    assert summary["config"]["orientation"] is True


_TILTED_ROOT = """<mujoco><worldbody><body name="torso" pos="0 0 1" quat="0.9 0.3 0.2 0.1">
  <joint name="slide" type="slide" axis="1 0 0"/><joint name="hinge" type="hinge" axis="1 0 0" ref="0.7"/>
  <geom type="box" size="0.2 0.1 0.05"/></body></worldbody></mujoco>"""


@pytest.mark.parametrize("source", ["HalfCheetah-v5", "Hopper-v5", "Ant-v5", "tilted root"])
def test_up_axis_equals_mujocos_kinematics(source):
    """For random root coordinates, the up-axis from qpos equals the z column of the root's frame as MuJoCo's
    own forward kinematics computes it (mj_kinematics), in the components it reports; a tilted root frame
    (body_quat ≠ 1), a hinge about x with a reference angle (qpos0 ≠ 0) and quaternions off norm 1 (as after
    gymnasium's reset noise) included."""
    import gymnasium as gym
    import mujoco

    from pitorch.models.bodies.joints import up_axis

    if source == "tilted root":
        model = mujoco.MjModel.from_xml_string(_TILTED_ROOT)
    else:
        env = gym.make(source)
        model = env.unwrapped.model
    axis = up_axis(model, source)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    rows, want = [], []
    for _ in range(5):
        data.qpos[:] = rng.uniform(-1.5, 1.5, model.nq)      # a free joint's quaternion not of norm 1
        mujoco.mj_kinematics(model, data)
        rows.append(data.qpos.copy())
        want.append(data.xmat[1].reshape(3, 3)[:, 2][list(axis.components)])
    np.testing.assert_allclose(axis.up(np.stack(rows)), np.stack(want), atol=1e-12)
    assert axis.components == {"HalfCheetah-v5": (0, 2), "Hopper-v5": (0, 2), "Ant-v5": (0, 1, 2),
                               "tilted root": (0, 1, 2)}[source]


@pytest.mark.parametrize("xml,match", [
    ("<mujoco><worldbody><geom type='plane' size='1 1 1'/></worldbody></mujoco>", "has no body but the world"),
    ("<mujoco><worldbody><body><geom size='0.1'/></body></worldbody></mujoco>", "the root of empty does not"),
])
def test_up_axis_names_a_model_without_a_tilting_root(xml, match):
    """A model of the world alone, or whose body 1 has no joint, is a named ValueError, not an IndexError."""
    import mujoco

    from pitorch.models.bodies.joints import up_axis

    with pytest.raises(ValueError, match=match):
        up_axis(mujoco.MjModel.from_xml_string(xml), "empty")
