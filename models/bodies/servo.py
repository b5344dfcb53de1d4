"""Position servos, as LpzRobots' motors: each joint actuator of a MuJoCo body made a PD servo towards a target angle.

In LpzRobots a robot's motor value is the set point of a servo on its joint, not a torque. ``make_servos`` turns
each actuator of a MuJoCo model that drives a hinge joint into such a servo through MuJoCo's own affine actuator
(``gaintype`` fixed, ``biastype`` affine; the ``<position>`` actuator of MJCF): with the actuator's gear g, its
length l = g q and velocity g q̇, the actuator force is

    F = k (c − l) − d g q̇,     c = g θ*,

clamped to the motor's own control range [c_lo, c_hi] (``forcelimited``), and the joint torque is τ = g F. With
k = k_p / g² and d = k_v / g² this is the joint-space PD law

    τ = k_p (θ* − q) − k_v q̇,     |τ| ≤ |g| max(|c_lo|, |c_hi|),

so the servo body is no stronger than the torque body: its torque is limited to the torque range of the motor it
replaces. The control range becomes the joint's range in actuator units, c ∈ g [q_lo, q_hi], so a motor value
a ∈ [−1, 1] (mapped affinely onto the control range, :meth:`models.GymWorld.scale_action`) is a target angle
across the joint's whole range, and a random action is a random target angle.

The gains are given relative to the body: ``kp`` is the torque at an angle error of the joint's half range, as a
multiple of the motor's largest torque (k_p = kp · τ_max / half range; kp = 4 saturates the motor at a quarter of
the half range), and ``kv`` is the damping time in seconds (k_v = kv · k_p).
"""

from __future__ import annotations

import numpy as np

from pitorch.checks import check_number

from .joints import JointSensors, actuator_name, joint_sensors

__all__ = ["ACTUATIONS", "SERVO_KP", "SERVO_KV", "make_servos", "servo_bodies"]

ACTUATIONS = ("torque", "servo")
"""``torque``: the body's own motors (the default); ``servo``: PD position servos on the same joints."""
SERVO_KP = 4.0
"""The default proportional gain: the motor's largest torque at a quarter of the joint's half range."""
SERVO_KV = 0.05
"""The default damping time, seconds."""


def _force_range(model) -> np.ndarray:
    """(nu, 2): the force range of each plain motor, its control range (gain 1) within its force range where that
    is limited: what bounds its servo's force."""
    force = np.array(model.actuator_ctrlrange, dtype=np.float64)
    limited = model.actuator_forcelimited.astype(bool)
    force[limited, 0] = np.maximum(force[limited, 0], model.actuator_forcerange[limited, 0])
    force[limited, 1] = np.minimum(force[limited, 1], model.actuator_forcerange[limited, 1])
    return force


def _gains(model, joints: JointSensors, force: np.ndarray, kp: float, kv: float) -> tuple[np.ndarray, np.ndarray]:
    """The joint-space gains (k_p in N m / rad, k_v in N m s / rad) of each actuator's servo: τ_max = |g| · the
    largest force of the motor's range (:func:`_force_range` of the torque model)."""
    kp = check_number(kp, "servo_kp", 0.0)
    kv = check_number(kv, "servo_kv", 0.0, low_open=False)
    gear = np.asarray(model.actuator_gear[:, 0], dtype=np.float64)
    tau_max = np.abs(gear) * np.abs(force).max(1)
    half = joints.half[joints.actuator_joint]
    k_p = kp * tau_max / half
    return k_p, kv * k_p


def make_servos(model, joints: JointSensors, kp: float, kv: float, env_id: str = "this body") -> tuple[np.ndarray,
                                                                                                           np.ndarray]:
    """Make every actuator of ``model`` (in place) a PD position servo on the joint it drives (module docstring).

    Args:
        model: the body's ``MjModel``; every actuator drives a hinge joint with a range (``joints`` was read from
            it by :func:`models.bodies.joints.joint_sensors`).
        joints: the driven joints (their ranges and ``actuator_joint``).
        kp: the proportional gain relative to the body (> 0); kv: the damping time in seconds (≥ 0).

    Returns:
        the new control range's low and high (nu,): each joint's range in actuator units.

    Raises:
        ValueError: an actuator has activation dynamics (a muscle, a filter), no control range or a zero gear.
    """
    import mujoco

    if joints.actuator_joint is None or len(joints.actuator_joint) != model.nu:
        raise ValueError(f"servo actuation needs every actuator of {env_id} to drive a hinge joint")
    for a in range(model.nu):
        name = actuator_name(model, a)
        if int(model.actuator_dyntype[a]) != int(mujoco.mjtDyn.mjDYN_NONE):
            raise ValueError(f"actuator {name!r} of {env_id} has activation dynamics "
                             f"({mujoco.mjtDyn(int(model.actuator_dyntype[a])).name}): servo actuation replaces "
                             f"plain motors only")
        lo, hi = model.actuator_ctrlrange[a]
        if not bool(model.actuator_ctrllimited[a]) or not hi > lo:
            raise ValueError(f"actuator {name!r} of {env_id} has no control range: its torque range, which "
                             f"limits the servo, is unknown")
        if model.actuator_gear[a, 0] == 0:
            raise ValueError(f"actuator {name!r} of {env_id} has gear 0")
        plain = int(model.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED) and \
            model.actuator_gainprm[a, 0] == 1 and int(model.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE)
        if not plain:   # the torque range below is the control range times the gear only for a plain motor
            raise ValueError(f"actuator {name!r} of {env_id} is not a plain motor (gain 1, no bias): its torque "
                             f"range is not its control range times its gear")
    force = _force_range(model)            # the motor's range bounds the servo's force
    k_p, k_v = _gains(model, joints, force, kp, kv)
    gear = np.asarray(model.actuator_gear[:, 0], dtype=np.float64)
    low, high = joints.low[joints.actuator_joint], joints.high[joints.actuator_joint]
    model.actuator_gaintype[:] = int(mujoco.mjtGain.mjGAIN_FIXED)
    model.actuator_biastype[:] = int(mujoco.mjtBias.mjBIAS_AFFINE)
    model.actuator_gainprm[:] = 0.0
    model.actuator_biasprm[:] = 0.0
    model.actuator_gainprm[:, 0] = k_p / gear ** 2
    model.actuator_biasprm[:, 1] = -k_p / gear ** 2
    model.actuator_biasprm[:, 2] = -k_v / gear ** 2
    model.actuator_forcelimited[:] = 1
    model.actuator_forcerange[:] = force
    model.actuator_ctrllimited[:] = 1
    model.actuator_ctrlrange[:, 0] = np.minimum(gear * low, gear * high)
    model.actuator_ctrlrange[:, 1] = np.maximum(gear * low, gear * high)
    return model.actuator_ctrlrange[:, 0].copy(), model.actuator_ctrlrange[:, 1].copy()


def servo_bodies(bodies, kp: float, kv: float, env_id: str = "this body") -> tuple[np.ndarray, np.ndarray]:
    """Every body's actuators (the MuJoCo envs of one world, one model each) made PD position servos
    (:func:`make_servos`); the new control range, onto which the motor values are mapped.

    Raises:
        ValueError: naming why the body cannot have servos (no MuJoCo body, tendon actuators, ...).
    """
    import mujoco

    if bodies is None:
        raise ValueError(f"servo actuation needs a MuJoCo body; {env_id} is not one")
    model = bodies[0].model
    tendons = [a for a in range(model.nu) if int(model.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT)]
    if tendons:
        name = actuator_name(model, tendons[0])
        raise ValueError(f"servo actuation cannot be used on {env_id}: {len(tendons)} of its {model.nu} actuators "
                         f"(the first {name!r}) do not drive a joint; a servo sets a hinge's angle")
    try:
        joints = joint_sensors(model, env_id)
        ranges = [make_servos(b.model, joints, kp, kv, env_id) for b in bodies]
    except ValueError as exc:
        raise ValueError(f"servo actuation cannot be used on {env_id}: {exc}") from exc
    return ranges[0]
