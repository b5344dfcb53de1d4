"""Torch modules of the sensorimotor loop: controllers (Eq. 5, 8, 27), worlds (Eq. 8, 32), the forward model.

Imports point one way: ``models`` uses ``pitorch`` and never ``train``.
"""

from .bodies import GymWorld, MissingExtraError
from .controllers import DEPController, LinearController, RotationController, TanhController
from .forward import LinearForwardModel
from .worlds import ChainWorld, LinearWorld

__all__ = [
    "ChainWorld",
    "DEPController",
    "GymWorld",
    "LinearController",
    "LinearForwardModel",
    "LinearWorld",
    "MissingExtraError",
    "RotationController",
    "TanhController",
]
