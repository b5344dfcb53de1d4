"""The sensors of a MuJoCo body: the angles of the joints its actuators drive, scaled by the joints' ranges
(LpzRobots' set-up: each servo's own angle in [−1, 1]), found from the MuJoCo model itself."""

from __future__ import annotations

import numpy as np

__all__ = ["JointSensors", "joint_sensors", "RootFreedom", "root_freedom"]


class JointSensors:
    """Where the actuated joints of a MuJoCo model live and how their angles are scaled (:func:`joint_sensors`).

    Attributes (numpy arrays, one entry per actuator): ``names`` (joint names), ``qpos`` (indices into
    ``data.qpos``), ``qvel`` (indices into ``data.qvel``), ``low``, ``high`` (the joint ranges,
    ``jnt_range``). ``scale(q)`` maps angles q ∈ [low, high] affinely onto [−1, 1].
    """

    def __init__(self, names, qpos, qvel, low, high):
        self.names, self.qpos, self.qvel = list(names), np.asarray(qpos), np.asarray(qvel)
        self.low, self.high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        self.center, self.half = 0.5 * (self.low + self.high), 0.5 * (self.high - self.low)

    def scale(self, q: np.ndarray) -> np.ndarray:
        return (q - self.center) / self.half


def joint_sensors(model, env_id: str = "this body") -> JointSensors:
    """The joints that ``model``'s actuators drive, read from the MuJoCo model itself: ``actuator_trnid`` names
    each actuator's joint, ``jnt_qposadr`` / ``jnt_dofadr`` its place in qpos / qvel, ``jnt_range`` its limits.

    Raises:
        ValueError: the body has no actuators, an actuator drives something other than a hinge joint (a
            tendon, a site, a slide or ball joint), or a driven joint has no range (``limited`` off).
    """
    import mujoco

    if model.nu == 0:
        raise ValueError(f"{env_id} has no actuators: joint-angle sensors need hinge actuators")
    names, qpos, qvel, low, high = [], [], [], [], []
    for a in range(model.nu):
        aname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"
        if int(model.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT):
            raise ValueError(f"actuator {aname!r} of {env_id} does not drive a joint (transmission type "
                             f"{mujoco.mjtTrn(int(model.actuator_trntype[a])).name}): joint-angle sensors need "
                             f"hinge actuators; pass sensors='observation' or observation indices instead")
        j = int(model.actuator_trnid[a, 0])
        jname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}"
        if int(model.jnt_type[j]) != int(mujoco.mjtJoint.mjJNT_HINGE):
            raise ValueError(f"actuator {aname!r} of {env_id} drives joint {jname!r}, a "
                             f"{mujoco.mjtJoint(int(model.jnt_type[j])).name} joint, not a hinge: joint-angle "
                             f"sensors need hinge actuators")
        lo, hi = (float(x) for x in model.jnt_range[j])
        if not bool(model.jnt_limited[j]) or not hi > lo:
            raise ValueError(f"joint {jname!r} of {env_id} (driven by actuator {aname!r}) has no joint range "
                             f"(limited={bool(model.jnt_limited[j])}, range=[{lo:g}, {hi:g}]): the angle cannot "
                             f"be scaled to [-1, 1]")
        names.append(jname)
        qpos.append(int(model.jnt_qposadr[j]))
        qvel.append(int(model.jnt_dofadr[j]))
        low.append(lo)
        high.append(hi)
    return JointSensors(names, qpos, qvel, low, high)


class RootFreedom:
    """How a MuJoCo body's root (the first body after the world) can move, read from its joints
    (:func:`root_freedom`).

    Attributes:
        ground: the world axes (0: x, 1: y) along which the root travels over the ground: (0, 1) for a free
            root or slides along x and y (Ant, Swimmer), (0,) for a planar runner in the x-z plane
            (HalfCheetah, Hopper), () for a fixed base. The cells of ``world/coverage`` are counted over them.
        tilts: whether the root can turn its up-axis away from the vertical (a free or ball joint, a hinge about
            a horizontal axis): only then is ``world/upright`` a measure.
    """

    def __init__(self, ground: tuple[int, ...], tilts: bool):
        self.ground, self.tilts = tuple(ground), bool(tilts)

    def __repr__(self) -> str:
        return f"RootFreedom(ground={self.ground}, tilts={self.tilts})"


def root_freedom(model) -> RootFreedom:
    """The :class:`RootFreedom` of ``model``'s body 1 from the types and axes of its joints (``body_jntadr``,
    ``body_jntnum``, ``jnt_type``, ``jnt_axis``; a root's joint axes are in its own frame, which the bodies of
    gymnasium start aligned with the world's)."""
    import mujoco

    if model.nbody < 2:
        return RootFreedom((), False)
    ground: set[int] = set()
    tilts = False
    start, count = int(model.body_jntadr[1]), int(model.body_jntnum[1])
    for j in range(start, start + max(count, 0)):
        kind = int(model.jnt_type[j])
        axis = np.abs(np.asarray(model.jnt_axis[j], dtype=np.float64))
        if kind == int(mujoco.mjtJoint.mjJNT_FREE):
            ground |= {0, 1}
            tilts = True
        elif kind == int(mujoco.mjtJoint.mjJNT_BALL):
            tilts = True
        elif kind == int(mujoco.mjtJoint.mjJNT_SLIDE):
            ground |= {i for i in (0, 1) if axis[i] > 1e-6}
        elif kind == int(mujoco.mjtJoint.mjJNT_HINGE) and (axis[0] > 1e-6 or axis[1] > 1e-6):
            tilts = True
    return RootFreedom(tuple(sorted(ground)), tilts)
