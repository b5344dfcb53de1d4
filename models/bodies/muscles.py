"""Muscle bodies (MyoSuite): the muscles' lengths as sensors, normalized by their running range as depRL does.

A muscle body is driven by MuJoCo muscle actuators: each pulls on a tendon, not on a joint, and its control is an
excitation in [0, 1] that MuJoCo's activation dynamics low-pass into the muscle's activation. DEP-RL (Schumacher
et al. 2023) senses such a body through its muscles' lengths (``data.actuator_length``), each normalized by the
range it has shown so far (depRL's ``muscle_states``):

    s_i = 2 ((l_i − min_i) / (max_i − min_i + δ) − 1/2),   δ = 0.1,

where min_i and max_i are the smallest and largest lengths of muscle i seen up to and including this step. The
first step therefore senses −1 everywhere, and s_i ∈ [−1, 1) after it. depRL starts its running range at
(min, max) = (100, 0) and skips an update whose lengths hold a NaN; :func:`normalize_lengths` starts at
(+inf, −inf), which gives the same numbers for any length below 100 m.

A muscle shortens when it is excited: a motor value raises its own sensor's velocity with the opposite sign,
so DEP's inverse model for muscle lengths is M = −1 (depRL's default), where a torque joint's angle has M = +1.
"""

from __future__ import annotations

import contextlib

import numpy as np

__all__ = ["is_muscle_body", "normalize_lengths", "LENGTH_REGULARIZATION", "PROVIDERS", "provider_module",
           "DEFAULT_EFFECTORS", "quiet_making"]

LENGTH_REGULARIZATION = 0.1
"""δ of :func:`normalize_lengths` (depRL's; in the lengths' unit, metres)."""

PROVIDERS = {"myo": ("myosuite", "myo"), "pitorch/": ("pitorch.models.bodies.arm", "mujoco")}
"""Environment-id prefixes whose environments a module registers when it is imported: prefix → (module, the
pitorch extra that installs what it needs). ``pitorch/`` ids are pitorch's own bodies (the overactuated arm)."""


DEFAULT_EFFECTORS = {"myoArmReachRandom-v0": "IFtip", "myoArmReachFixed-v0": "IFtip", "myoLegWalk-v0": "TOE_r",
                     "myoHandReachRandom-v0": "IFtip_r", "myoHandReachFixed-v0": "IFtip_r",
                     "myoElbowPose1D6MRandom-v0": "wrist", "myoElbowPose1D6MFixed-v0": "wrist",
                     "pitorch/OveractuatedArm-v0": "hand"}
"""The site whose 2 cm cells are counted on each of these bodies (a fingertip, a toe, the wrist, the arm's hand)."""


def provider_module(env_id: str) -> None:
    """Import the module that registers ``env_id`` with gymnasium (MyoSuite for ``myo…`` ids, pitorch's own
    bodies for ``pitorch/…``), or raise
    :class:`models.bodies.MissingExtraError` naming the extra that installs it."""
    import importlib

    from .environment import MissingExtraError

    for prefix, (module, extra) in PROVIDERS.items():
        if env_id.startswith(prefix):
            try:
                importlib.import_module(module)
            except ImportError as exc:
                raise MissingExtraError(f"{env_id} needs {exc.name or module}, which is not installed: install the "
                                        f"optional extra with pip install 'pitorch[{extra}]'") from exc


_MYOSUITE_NOISE = "Attaching a spec with an empty prefix"
"""MyoSuite 3.0 composes its models from parts and MuJoCo warns, twice per body made, that the composed spec has
an empty prefix: harmless for a model that is never saved, and noise in every run's output."""


@contextlib.contextmanager
def quiet_making(env_id: str):
    """Making a MyoSuite body (``myo…`` ids) without :data:`_MYOSUITE_NOISE`, MuJoCo's warning and its Python
    twin; every other warning is shown as before, and MuJoCo's own handler is put back afterwards."""
    if not env_id.startswith("myo"):
        yield
        return
    import warnings

    import mujoco

    previous = mujoco.get_mju_user_warning()

    def warn(message: str) -> None:
        if _MYOSUITE_NOISE in message:
            return
        if previous is not None:
            previous(message)
        else:                       # MuJoCo's default: the message on standard output
            print(f"WARNING: {message}\n", flush=True)

    mujoco.set_mju_user_warning(warn)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_MYOSUITE_NOISE)
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


def is_muscle_body(model) -> bool:
    """Whether every actuator of ``model`` is a MuJoCo muscle (muscle activation dynamics)."""
    import mujoco

    return model.nu > 0 and bool(np.all(model.actuator_dyntype == int(mujoco.mjtDyn.mjDYN_MUSCLE)))


def normalize_lengths(lengths: np.ndarray, low: np.ndarray, high: np.ndarray,
                      regularization: float = LENGTH_REGULARIZATION) -> np.ndarray:
    """depRL's normalization of muscle lengths (module docstring), for rows of bodies at once.

    Args:
        lengths: (N, n) muscle lengths of N bodies.
        low, high: (N, n) running minimum and maximum, updated in place (a body whose row holds a NaN keeps its
            range, as depRL skips such an update).
        regularization: δ.

    Returns:
        (N, n) normalized lengths in [−1, 1).
    """
    ok = np.isfinite(lengths).all(-1)
    if ok.all():
        np.minimum(low, lengths, out=low)
        np.maximum(high, lengths, out=high)
    else:
        low[ok] = np.minimum(low[ok], lengths[ok])
        high[ok] = np.maximum(high[ok], lengths[ok])
    return 2.0 * ((lengths - low) / (high - low + regularization) - 0.5)
