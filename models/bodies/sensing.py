"""What a body senses: the joints' angles, the muscles' lengths or the observation vector, chosen once from the
MuJoCo model (:func:`choose_sensors`), and the effector site its measures follow."""

from __future__ import annotations

from types import SimpleNamespace

import torch

from .joints import driven_joints, joint_sensors, up_axis
from .muscles import is_muscle_body

__all__ = ["choose_sensors", "site_id", "dep_inverse_model"]


def dep_inverse_model(joints, n_sensors: int, n_motors: int, sign: float) -> torch.Tensor:
    """DEP's inverse model M (m, n), float64: ``sign`` times the actuator-joint incidence for joint sensors (each
    actuator reads its own joint's angle; zeros for velocities and tilt; ``joints`` a
    :class:`models.bodies.JointSensors`), times the identity for muscle lengths or observations (``joints`` None:
    each motor reads its own sensor). +1 for torque joints, −1 for muscles (:mod:`models.bodies.muscles`)."""
    base = torch.eye(n_motors, n_sensors, dtype=torch.float64) if joints is None else \
        torch.as_tensor(joints.incidence(n_sensors), dtype=torch.float64)
    return float(sign) * base


def site_id(model, name: str, env_id: str = "this body") -> int:
    """The id of the MuJoCo site ``name`` of ``model`` (an effector); ValueError naming it and the body's sites."""
    import mujoco

    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
    if site < 0:
        names = [model.site(i).name for i in range(model.nsite)]
        raise ValueError(f"effector {name!r} is not a site of {env_id}; its sites: "
                         f"{', '.join(names[:30])}{' ...' if len(names) > 30 else ''}")
    return int(site)


def choose_sensors(bodies, env_id: str, n_obs: int, sensors, velocities: bool, orientation: bool,
                   effector: str | None) -> SimpleNamespace:
    """The sensing of a :class:`models.GymWorld` (its arguments ``sensors``, ``velocities``, ``orientation``,
    ``effector``; ``bodies``: its unwrapped MuJoCo environments or None; ``n_obs``: the observation's size).

    Returns the world's attributes: ``joints`` (:class:`models.bodies.JointSensors` of joint sensing, else None),
    ``up_axis``, ``driven`` (the joints the measures read), ``muscles`` (muscle-length sensing), ``sensors`` (the
    observation indices, else None), ``n_sensors``, ``effector`` and ``_site`` (its MuJoCo site id, or None).

    Raises:
        ValueError: a sensor set the body cannot have, naming the argument and the body.
    """
    out = SimpleNamespace()
    muscle_body = bodies is not None and is_muscle_body(bodies[0].model)
    if sensors is None:
        sensors = ("muscles" if muscle_body else "joints") if bodies is not None else "observation"
    out.joints, out.up_axis, out.driven, out.muscles = None, None, None, False
    out.effector, out._site = effector, None
    if effector is not None:
        if bodies is None:
            raise ValueError(f"effector={effector!r} needs a MuJoCo body; {env_id} is not one")
        out._site = site_id(bodies[0].model, effector, env_id)
    if sensors == "muscles":
        if not muscle_body:
            raise ValueError(f"sensors='muscles' needs a muscle body (every actuator a MuJoCo muscle); {env_id} "
                             f"is not one")
        if velocities or orientation:
            raise ValueError(f"{'velocities' if velocities else 'orientation'}=True needs sensors='joints'; "
                             f"a muscle body senses its muscles' lengths")
        out.muscles = True
        out.sensors = None
        out.n_sensors = int(bodies[0].model.nu)
        out.driven = driven_joints(bodies[0].model, bodies[0].data)
    elif sensors == "joints":
        if bodies is None:
            raise ValueError(f"sensors='joints' needs a MuJoCo body; {env_id} is not one (use "
                             f"sensors='observation' or observation indices)")
        out.joints = joint_sensors(bodies[0].model, env_id)
        out.sensors = None
        out.n_sensors = len(out.joints.names) * (2 if velocities else 1)
        out.up_axis = up_axis(bodies[0].model, env_id) if orientation else None
        out.n_sensors += len(out.up_axis.components) if orientation else 0
        out.driven = out.joints
    elif velocities or orientation:
        raise ValueError(f"{'velocities' if velocities else 'orientation'}=True needs sensors='joints' (the "
                         f"driven joints' angles and the body's own state)")
    else:
        idx = list(range(n_obs)) if sensors == "observation" else sensors
        if isinstance(idx, str):
            raise ValueError(f"sensors must be 'joints', 'muscles', 'observation' or a list of observation "
                             f"indices, got {sensors!r}")
        idx = [int(i) for i in idx]
        if not idx or min(idx) < 0 or max(idx) >= n_obs:
            raise ValueError(f"sensors must be indices into the {n_obs} observations of {env_id}, got {idx}")
        out.sensors = idx
        out.n_sensors = len(idx)
    return out
