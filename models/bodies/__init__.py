"""MuJoCo bodies (through gymnasium) as worlds of the sensorimotor loop, one concern per module:

* :mod:`.environment` — the optional extra, MuJoCo's OpenGL back-end, making an environment;
* :mod:`.joints` — the sensors: the actuated joints' angles scaled by their ranges;
* :mod:`.noise` — coloured sensor noise;
* :mod:`.measures` — a body's per-step history and the measures of behaviour read from it;
* :mod:`.state` — MuJoCo's integration state, for exact checkpoints;
* :mod:`.physics` — the bodies advanced by ``mj_step`` without gymnasium's step, on a thread pool;
* :mod:`.stack` — :class:`BodyStack`, the one step of P ≥ 1 worlds on (P, B, ...) arrays;
* :mod:`.world` — :class:`GymWorld`, the batched world (its step is its stack of one);
* :mod:`.render` — offscreen rendering of a body driven by a controller (clips, animations).
"""

from .environment import NO_TIME_LIMIT, MissingExtraError, default_gl
from .joints import JointSensors, joint_sensors
from .measures import Rows, joint_amplitude, speed
from .noise import colored_noise_step
from .physics import Physics
from .stack import BodyStack
from .world import GymWorld

__all__ = ["GymWorld", "BodyStack", "Physics", "MissingExtraError", "JointSensors", "joint_sensors",
           "colored_noise_step", "default_gl", "NO_TIME_LIMIT", "Rows", "speed", "joint_amplitude"]
