"""models.bodies.servo: ``actuation="servo"`` makes each joint actuator a PD position servo through MuJoCo's own
affine actuator. The joint torque MuJoCo applies is checked against the PD law computed here from the joint's
state, range and the motor's torque range; the torque never exceeds the motor's; a held target is reached."""

import numpy as np
import pytest
import torch

pytest.importorskip("mujoco", reason="the optional extra mujoco is not installed")

import mujoco  # noqa: E402

from pitorch.models import GymWorld  # noqa: E402
from pitorch.models.bodies.joints import joint_sensors  # noqa: E402
from pitorch.models.bodies.render import body_copy  # noqa: E402

F64 = torch.float64


def _torque_model(env_id: str):
    """The body's unchanged model: its motors' gears, control ranges and joints."""
    w = GymWorld(env_id, batch=1)
    model = w.mujoco_envs()[0].model
    out = (np.array(model.actuator_gear[:, 0]), np.array(model.actuator_ctrlrange), joint_sensors(model, env_id))
    w.close()
    return out


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "Ant-v5"])
def test_the_torque_is_the_pd_law_within_the_motors_range(env_id):
    gear, ctrl, joints = _torque_model(env_id)
    kp, kv = 3.0, 0.07
    w = GymWorld(env_id, batch=1, actuation="servo", servo_kp=kp, servo_kv=kv)
    body = w.mujoco_envs()[0]
    model, data = body.model, body.data
    tau_max = np.abs(gear) * np.abs(ctrl).max(1)
    half = joints.half[joints.actuator_joint]
    k_p = kp * tau_max / half                                  # N m / rad: tau_max at an error of the half range
    qpos_adr = joints.qpos[joints.actuator_joint]
    dof = joints.qvel[joints.actuator_joint]
    rng = np.random.default_rng(0)
    saturated = unsaturated = 0
    for _ in range(20):
        a = rng.uniform(-1.2, 1.2, w.n_motors)                 # beyond ±1 is clipped to the joint's range
        data.ctrl[:] = w.scale_action(a)
        data.qpos[qpos_adr] = rng.uniform(joints.low, joints.high)[joints.actuator_joint]
        data.qvel[dof] = rng.normal(0.0, 2.0, len(dof))
        mujoco.mj_forward(model, data)
        target = joints.low[joints.actuator_joint] + (np.clip(a, -1, 1) + 1) * half   # the target angle
        target = np.where(gear > 0, target, joints.low[joints.actuator_joint] + joints.high[joints.actuator_joint]
                          - target)
        # the controls are float32: at the ends of the range MuJoCo clamps their rounding back into it
        angle = np.clip(data.ctrl, model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]) / gear
        np.testing.assert_allclose(angle, target, atol=1e-5)
        tau = k_p * (angle - data.qpos[qpos_adr]) - kv * k_p * data.qvel[dof]
        lo, hi = np.abs(gear) * ctrl[:, 0], np.abs(gear) * ctrl[:, 1]
        expected = np.clip(tau, lo, hi)
        np.testing.assert_allclose(data.qfrc_actuator[dof], expected, rtol=1e-9, atol=1e-9 * tau_max.max())
        saturated += int(np.sum(np.abs(tau) > tau_max))
        unsaturated += int(np.sum(np.abs(tau) < tau_max))
    assert saturated and unsaturated                           # both branches of the limit were exercised
    w.close()


def test_a_held_target_angle_is_reached_and_the_torque_stays_in_range():
    gear, ctrl, _ = _torque_model("Swimmer-v5")
    w = GymWorld("Swimmer-v5", batch=1, actuation="servo")
    w.reset()
    data = w.mujoco_envs()[0].data
    target = torch.tensor([[0.5, -0.3]], dtype=F64)
    peak = 0.0
    for _ in range(150):
        s = w.step(target)
        peak = max(peak, float(np.abs(data.qfrc_actuator[data.qfrc_actuator != 0]).max(initial=0.0)))
    np.testing.assert_allclose(w.clean.numpy()[0], [0.5, -0.3], atol=0.02)   # the scaled joint angles
    assert s.shape == (1, 2)
    assert peak <= np.abs(gear).max() * np.abs(ctrl).max() * (1 + 1e-12)
    w.close()


def test_torque_actuation_is_the_body_unchanged():
    gear, ctrl, _ = _torque_model("Hopper-v5")
    w = GymWorld("Hopper-v5", batch=1, actuation="torque")
    model = w.mujoco_envs()[0].model
    np.testing.assert_array_equal(model.actuator_ctrlrange, ctrl)
    assert (model.actuator_biastype == int(mujoco.mjtBias.mjBIAS_NONE)).all()
    np.testing.assert_array_equal(w.low, ctrl[:, 0])
    w.close()


def test_a_copy_of_a_servo_body_has_servos():
    w = GymWorld("Swimmer-v5", batch=1, actuation="servo", servo_kp=2.5, servo_kv=0.1)
    w.reset()
    copy = body_copy(w)
    assert (copy.actuation, copy.servo_kp, copy.servo_kv) == ("servo", 2.5, 0.1)
    servo = (x.mujoco_envs()[0].model.actuator_biasprm for x in (copy, w))
    np.testing.assert_array_equal(*servo)
    copy.close()
    w.close()


@pytest.mark.parametrize("kwargs, match", [
    ({"actuation": "position"}, "actuation must be one of torque, servo, got 'position'"),
    ({"actuation": "servo", "servo_kp": 0.0}, "servo_kp must be a finite number with 0.0 < servo_kp"),
    ({"actuation": "servo", "servo_kv": -1.0}, "servo_kv must be a finite number with 0.0 <= servo_kv"),
])
def test_bad_servo_arguments_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GymWorld("Swimmer-v5", batch=1, **kwargs)


def test_only_plain_motors_become_servos():
    from pitorch.models.bodies.servo import make_servos

    w = GymWorld("Swimmer-v5", batch=1, actuation="servo")
    body = w.mujoco_envs()[0]
    with pytest.raises(ValueError, match="is not a plain motor"):   # a servo already: its range is not a torque
        make_servos(body.model, w.joints, 4.0, 0.05, "Swimmer-v5")
    w.close()
