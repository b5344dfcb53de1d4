"""pitorch: robot controllers that learn by gradient ascent on the predictive information of their sensors.

The mathematics of Ay, Bernigau, Der and Prokopenko (2012), "Information-driven self-organization: the
dynamical system approach to autonomous robot behavior". This package knows nothing of worlds, loops or
logging: see ``models`` and ``train`` for those.
"""

from . import metrics, optim, oscillator, rules
from .estimators import gaussian_pi, ksg_pi
from .info import (
    conditional_covariance,
    isotropic_pi,
    pi_objective,
    pi_objective_grad,
    predictive_information,
    time_local_pi,
    whitened_operator,
)
from .lyapunov import lyapunov
from .online import OnlineGaussianPI
from .oscillator import rotation
from .stability import UnstableDynamicsError, spectral_radius

__all__ = [
    "OnlineGaussianPI",
    "UnstableDynamicsError",
    "conditional_covariance",
    "gaussian_pi",
    "isotropic_pi",
    "ksg_pi",
    "lyapunov",
    "metrics",
    "optim",
    "oscillator",
    "pi_objective",
    "pi_objective_grad",
    "predictive_information",
    "rotation",
    "rules",
    "spectral_radius",
    "time_local_pi",
    "whitened_operator",
]

__version__ = "0.1.0"
