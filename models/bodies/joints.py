"""The sensors of a MuJoCo body: the angles of the joints its actuators drive, scaled by the joints' ranges
(LpzRobots' set-up: each servo's own angle in [−1, 1]), found from the MuJoCo model itself."""

from __future__ import annotations

import numpy as np

__all__ = ["JointSensors", "actuator_name", "joint_sensors", "driven_joints", "RootFreedom", "root_freedom", "UpAxis",
           "up_axis"]


class JointSensors:
    """Where the actuated joints of a MuJoCo model live and how their angles are scaled (:func:`joint_sensors`).

    Attributes (numpy arrays, one entry per distinct driven joint, in the order of the first actuator that drives
    it): ``names`` (joint names), ``qpos`` (indices into ``data.qpos``), ``qvel`` (indices into ``data.qvel``),
    ``low``, ``high`` (the joint ranges, ``jnt_range``). ``actuator_joint``: for each actuator, the index of its
    joint in ``names`` (an overactuated body drives one joint with several actuators; None where the joints were
    not found through actuators). ``scale(q)`` maps angles q ∈ [low, high] affinely onto [−1, 1].
    """

    def __init__(self, names, qpos, qvel, low, high, actuator_joint=None):
        self.names, self.qpos, self.qvel = list(names), np.asarray(qpos), np.asarray(qvel)
        self.low, self.high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        self.center, self.half = 0.5 * (self.low + self.high), 0.5 * (self.high - self.low)
        self.actuator_joint = None if actuator_joint is None else np.asarray(actuator_joint, dtype=np.int64)

    def scale(self, q: np.ndarray) -> np.ndarray:
        return (q - self.center) / self.half

    def incidence(self, n_sensors: int | None = None) -> np.ndarray:
        """The (m, n) matrix with a 1 where actuator a drives the joint of sensor j (the first len(names) sensors
        are the joints' angles; any further sensors, velocities or tilt, get zeros): DEP's inverse model M = +1 of
        torque joints, generalized to several actuators per joint (each reads its own joint's angle)."""
        if self.actuator_joint is None:
            raise ValueError("these joints were not found through actuators: no actuator-joint incidence")
        n = len(self.names) if n_sensors is None else int(n_sensors)
        out = np.zeros((len(self.actuator_joint), n))
        out[np.arange(len(self.actuator_joint)), self.actuator_joint] = 1.0
        return out


def actuator_name(model, a: int) -> str:
    """Actuator ``a``'s name in ``model`` (``#a`` for an unnamed one), as the errors name it."""
    import mujoco

    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"


def joint_sensors(model, env_id: str = "this body") -> JointSensors:
    """The joints that ``model``'s actuators drive, read from the MuJoCo model itself: ``actuator_trnid`` names
    each actuator's joint, ``jnt_qposadr`` / ``jnt_dofadr`` its place in qpos / qvel, ``jnt_range`` its limits.
    A joint driven by several actuators (an overactuated body) is one sensor; ``actuator_joint`` maps each
    actuator to it.

    Raises:
        ValueError: the body has no actuators, an actuator drives something other than a hinge joint (a
            tendon, a site, a slide or ball joint), or a driven joint has no range (``limited`` off).
    """
    import mujoco

    if model.nu == 0:
        raise ValueError(f"{env_id} has no actuators: joint-angle sensors need hinge actuators")
    names, qpos, qvel, low, high, owner = [], [], [], [], [], []
    for a in range(model.nu):
        aname = actuator_name(model, a)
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
        if jname in names:
            owner.append(names.index(jname))
            continue
        owner.append(len(names))
        names.append(jname)
        qpos.append(int(model.jnt_qposadr[j]))
        qvel.append(int(model.jnt_dofadr[j]))
        low.append(lo)
        high.append(hi)
    return JointSensors(names, qpos, qvel, low, high, owner)


def driven_joints(model, data) -> JointSensors:
    """The hinge joints with a range on which some actuator has a moment arm (MuJoCo's ``actuator_moment`` at
    the current state, ``data``): the joints that a muscle body's tendons cross, whose angles its measures
    read (a muscle drives a tendon, not a joint, so :func:`joint_sensors` does not apply). Slide joints
    (e.g. the knee's coupled translations) and joints without a range are left out."""
    import mujoco

    mujoco.mj_forward(model, data)
    moment = np.zeros((model.nu, model.nv))
    mujoco.mju_sparse2dense(moment, data.actuator_moment, data.moment_rownnz, data.moment_rowadr,
                            data.moment_colind)
    dofs = np.flatnonzero(np.abs(moment).sum(0) > 0)
    joints = sorted({int(model.dof_jntid[v]) for v in dofs})
    joints = [j for j in joints if int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE)
              and bool(model.jnt_limited[j]) and model.jnt_range[j, 1] > model.jnt_range[j, 0]]
    if not joints:
        raise ValueError("no actuator of this body has a moment arm on a hinge joint with a range")
    return JointSensors([mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}" for j in joints],
                        [int(model.jnt_qposadr[j]) for j in joints], [int(model.jnt_dofadr[j]) for j in joints],
                        [float(model.jnt_range[j, 0]) for j in joints], [float(model.jnt_range[j, 1]) for j in joints])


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


def _quat_matrix(q) -> np.ndarray:
    """The rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class UpAxis:
    """The root body's up-axis (the z axis of its frame, in world coordinates) from the root's own coordinates in
    qpos (:func:`up_axis`): ``up(qpos)`` maps rows of qpos (N, nq) to (N, len(components)), the components of the
    axis that can change (x, y, z for a free root; the two outside a hinge's axis for a planar runner)."""

    def __init__(self, kind: str, adr: int, axis=None, frame=None, components=(0, 1, 2), ref: float = 0.0):
        self.kind, self.adr, self.components, self.ref = kind, int(adr), tuple(components), float(ref)
        self.axis = None if axis is None else np.asarray(axis, dtype=np.float64)
        self.frame = None if frame is None else np.asarray(frame, dtype=np.float64)

    def up(self, qpos: np.ndarray) -> np.ndarray:
        if self.kind == "free":                       # the third column of the quaternion's rotation matrix
            w, x, y, z = (qpos[:, self.adr + 3 + k] for k in range(4))   # after the position x, y, z
            s = 2 / (w * w + x * x + y * y + z * z)   # the rotation of q / |q|, as MuJoCo normalizes it
            full = np.stack([s * (x * z + w * y), s * (y * z - w * x), 1 - s * (x * x + y * y)], 1)
        else:                                         # Rodrigues' rotation of the frame's z about the hinge's axis
            theta = qpos[:, self.adr][:, None] - self.ref          # the hinge turns by qpos − qpos0
            u, v = self.axis, self.frame[:, 2]
            full = v * np.cos(theta) + np.cross(u, v) * np.sin(theta) + u * (u @ v) * (1 - np.cos(theta))
        return full[:, list(self.components)]


def up_axis(model, env_id: str = "the body") -> UpAxis:
    """The :class:`UpAxis` of ``model``'s root (body 1): a free joint (its quaternion in qpos), or slides with one
    hinge about a horizontal axis (a planar runner: HalfCheetah, Hopper, Walker2d). ValueError for a root that
    does not tilt or tilts otherwise (a ball joint, several hinges)."""
    import mujoco

    if model.nbody < 2:
        raise ValueError(f"orientation=True needs a body whose root tilts; {env_id} has no body but the world")
    start, count = int(model.body_jntadr[1]), max(int(model.body_jntnum[1]), 0)
    kinds = [int(model.jnt_type[j]) for j in range(start, start + count)]
    if kinds == [int(mujoco.mjtJoint.mjJNT_FREE)]:
        return UpAxis("free", model.jnt_qposadr[start])
    hinges = [j for j, k in zip(range(start, start + count), kinds, strict=True)
              if k == int(mujoco.mjtJoint.mjJNT_HINGE)]
    others = set(kinds) - {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}
    frame = _quat_matrix(model.body_quat[1])          # the root's frame at qpos = 0, in the world's
    if len(hinges) == 1 and not others:
        axis = frame @ np.asarray(model.jnt_axis[hinges[0]], dtype=np.float64)
        axis /= np.linalg.norm(axis)
        if abs(axis[2]) < 1 - 1e-9:                   # a horizontal component: the hinge tilts the root
            components = tuple(i for i in range(3) if abs(abs(axis[i]) - 1) > 1e-9)
            adr = int(model.jnt_qposadr[hinges[0]])
            return UpAxis("hinge", adr, axis, frame, components, ref=float(model.qpos0[adr]))
    raise ValueError(f"orientation=True needs a body whose root tilts through a free joint or one hinge about a "
                     f"horizontal axis; the root of {env_id} does not")
