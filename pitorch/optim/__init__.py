"""The paper's learning rules as ``torch.optim.Optimizer`` subclasses.

* naive rule (Eq. 36, 38): ``torch.optim.SGD`` on ``-pitorch.pi_objective`` — no class needed;
* :class:`MetricGradient` — gradient under any metric of ``pitorch.metrics`` (Eq. 66, 72, 73);
* :class:`PullbackGradient` — the consistent rule (Eq. 43, 44, 65-71);
* :class:`HebbianPI` — the local stochastic rule from sensor values only (Eq. 52, 53);
* :class:`TiPI` — the time-local PI rule for tanh controllers with a learned forward model (Martius, Der, Ay 2013);
* :class:`DEP` — differential extrinsic plasticity (Der & Martius 2015), no gradient: C from the time-delayed
  correlation of sensor velocities;
* :class:`Sox` — homeokinesis (Der & Martius 2012): descent on the time-loop error of a tanh loop with a learned
  forward model.

Examples:
    The naive rule is plain SGD on the negated objective, through R = T + V C:

    >>> import torch, pitorch
    >>> V = torch.tensor([[1.0, 0.5], [0.0, 1.2]], dtype=torch.float64)
    >>> C = torch.nn.Parameter(0.2 * torch.eye(2, dtype=torch.float64))
    >>> opt = torch.optim.SGD([C], lr=0.01)
    >>> loss = -pitorch.pi_objective(V @ C, torch.eye(2, dtype=torch.float64), damping=0.1)
    >>> loss.backward(); opt.step()
    >>> R = (V @ C).detach()
    >>> bool(torch.linalg.matrix_norm(R @ R.T - R.T @ R) > 1e-6)  # it leaves the normal set (section Consistency)
    True
"""

from .dep import DEP, dep_matrix, dep_normalize
from .hebbian import HebbianPI
from .metric_gradient import MetricGradient, PullbackGradient
from .sox import Sox, sox_direction
from .tipi import TiPI, tipi_update

__all__ = ["DEP", "dep_matrix", "dep_normalize", "HebbianPI", "MetricGradient", "PullbackGradient", "Sox",
           "sox_direction", "TiPI", "tipi_update"]
