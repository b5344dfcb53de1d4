r"""DEP: differential extrinsic plasticity (Der & Martius 2015, PNAS, "Novel plasticity rule can explain the
development of sensorimotor intelligence"), as a torch optimizer over a normalized tanh controller.

The controller (:class:`models.DEPController`) is y = tanh(κ q / ‖q‖ + h), q = C x. DEP has no gradient and
no learning rate: at every step it *recomputes* C from the time-delayed correlation of sensor velocities
ẋ_u = x_u − x_{u−1} through an inverse model M (motor space ← sensor space),

.. math::
    C_t = \sum_{k=1}^{K} M\,\dot x_{t-k}\;\dot x_{t-k-\theta}^\top, \qquad K = \min(t - \theta,\ \tau) - 2,

averaged over the batch of bodies, then normalizes each row i to κ / ‖(C Mᵀ)_i‖ (each motor neuron on its own,
as LpzRobots' ``dep.cpp`` normalizes; see below on depRL), and moves the bias against the
last motor values, h ← h − clip(r_b ⟨y_{t−1}⟩, ±0.05) − 0.001 h. The sum runs over the τ − 2 lags before the
newest velocity (the newest, ẋ_t, is the immediate response to y_{t−1} and is left out, as in depRL). For
angle sensors of torque or position joints M = +1: a motor value moves its own joint angle the same way.
(depRL's default M = −1 is for muscle lengths, which shorten when the muscle is activated.)

Why it organizes behaviour: a body that moves a little makes ẋ_{t−θ} predict ẋ_t; C then feeds each joint's
past velocity back into the motors, which amplifies the modes in which the body itself carries the motion
from one step to the next (its natural oscillations), and the row normalization keeps the loop at the edge.

Row, not column. martius-lab/depRL, the maintained implementation of DEP-RL, calls its normalization
"independent" and computes the row factors f_i = κ / ‖(C Mᵀ)_i‖ as here, but applies them with
``einsum("ijk,ik->ijk", C, f)``: entry (j, k) of C is multiplied by f_k, the factor of row *k*, so column k is
scaled by row k's factor. That is an index slip: it needs n = m (the einsum fails otherwise), and it agrees with the
row normalization only where all rows have the same norm. pitorch scales rows, C̃_{jk} = f_j C_{jk}, as LpzRobots'
``dep.cpp`` does ("individual normalization for each motor neuron"); ``tests/pitorch/optim/test_dep_normalization.py``
runs depRL's indexing beside it and shows where the two part. An independent run of depRL's code on the same
sensor streams agrees with this module to 6e-8 in everything but this one step.

* :func:`dep_matrix` — C from a window of sensor values (a plain function, the formula above);
* :func:`dep_normalize` — the row normalization;
* :class:`DEP` — the ``torch.optim.Optimizer`` that keeps the window, writes C and h of the controller.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.autograd.graph import increment_version
from torch.optim import Optimizer

from .. import small
from ..checks import all_finite, check_hyperparameter
from ..small import numpy_view, one_learner

IMPLS = ("auto", "torch", "numpy")
"""The implementations of :class:`DEP` (its ``impl`` argument)."""

__all__ = ["DEP", "IMPLS", "dep_matrix", "dep_normalize"]

BIAS_CLIP = 0.05
"""The bias step is clipped elementwise to ±0.05 (depRL)."""

BIAS_DECAY = 0.001
"""The bias decays by 0.1 % per step (depRL)."""


def dep_matrix(x: torch.Tensor, M: torch.Tensor, tau: int, time_dist: int) -> torch.Tensor:
    r"""C = Σ_{k=1}^{K} M ẋ_{t−k} ẋ_{t−k−θ}ᵀ averaged over the batch, K = min(t − θ, τ) − 2 (module docstring).

    Args:
        x: the window of sensor values, oldest first, shape (L, B, n): x[-1] is x_t, and L − 1 plays t, the
            number of earlier steps seen (the window holds at most τ + θ of them, all that the sum reads).
        M: the inverse model (m, n).
        tau: τ, the window of lags. time_dist: θ ≥ 1, the delay between the correlated velocities.

    Returns:
        C, shape (m, n); zeros while the window is too short (K < 1). A population's window (L, P, B, n) gives
        one C per member, (P, m, n).
    """
    L = x.shape[0]
    K = min(L - 1 - time_dist, tau) - 2
    C = torch.zeros(*x.shape[1:-2], M.shape[0], x.shape[-1], dtype=x.dtype, device=x.device)
    if K < 1:
        return C
    v = x[1:] - x[:-1]                      # v[j] = ẋ at window index j + 1; ẋ_{t−k} = v[L − 2 − k]
    ks = torch.arange(1, K + 1, device=x.device)
    now = v[L - 2 - ks]                     # (K, B, n): ẋ_{t−k}
    past = v[L - 2 - ks - time_dist]        # (K, B, n): ẋ_{t−k−θ}
    mu = now @ M.mT                         # (K, B, m): M ẋ_{t−k}
    if x.ndim == 4:   # members: (K, P, B, ·)
        return torch.einsum("kpbi,kpbj->pij", mu, past) / x.shape[-2]
    return torch.einsum("kbi,kbj->ij", mu, past) / x.shape[1]


def dep_normalize(C: torch.Tensor, M: torch.Tensor, kappa: float, regularization: float = 1e-12) -> torch.Tensor:
    r"""C̃_i = κ C_i / (‖(C Mᵀ)_i‖ + δ): each row scaled so that the motor-space response R = C Mᵀ has row norm κ."""
    R = C @ M.mT
    return C * (kappa / (torch.linalg.vector_norm(R, dim=-1, keepdim=True) + regularization))


class DEP(Optimizer):
    r"""Differential extrinsic plasticity (Der & Martius 2015) as an optimizer over a DEP controller's C and h.

    ``step(x, y_prev)`` takes the newest sensor batch x_t (B, n) and the motor values y_{t−1} (B, m) that
    produced it, appends x_t to the window, recomputes C (:func:`dep_matrix`, :func:`dep_normalize`) once the
    window is long enough, writes it into the controller's C and steps the bias h (module docstring).

    Args:
        params: ``[C, h]`` of a :class:`models.DEPController` (C (m, n), h (m,)), or ``[C]`` alone.
        kappa: κ > 0 of the row normalization (default 10; depRL's 100 is for muscles).
        tau: τ ≥ 3, lags in the correlation window (default 20, depRL's).
        time_dist: θ ≥ 1, the delay between the correlated velocities (default 5).
        bias_rate: r_b ≥ 0 of the bias step (default 2e-5, depRL's).
        inverse_model: M (m, n); default ``torch.eye(m, n)``: each motor reads its own joint's angle, the
            first m sensors (M = +1 for angle sensors of torque or position joints).
        regularization: δ of the normalization (default 1e-12).
        check_finite: test the sensor batch for NaN/inf at every step (default True: a named ValueError, never a
            silent NaN); one host synchronisation per test on a GPU, so a caller that checks at its own
            boundary, as ``python -m train``'s loop does, passes False.
        impl: ``"auto"`` (default), ``"torch"`` or ``"numpy"``, chosen once here: NumPy on views of the same
            memory for one learner on the CPU with m, n ≤ :data:`pitorch.small.SMALL_DIM` (a step of a few
            tiny products costs a third of torch's there), torch for anything else; ``"auto"`` takes NumPy
            wherever it can run. Both give the same window and C to rounding.

    Leading dimensions are members: C (P, m, n) and h (P, m) are P independent learners, x is (P, B, n) and the
    window (L, P, B, n): each member's C comes from its own window.

    Examples:
        >>> import math, torch
        >>> from pitorch.models import DEPController
        >>> ctrl = DEPController(torch.zeros(2, 2, dtype=torch.float64), kappa=10.0)
        >>> opt = DEP([ctrl.C, ctrl.h], kappa=10.0, tau=8, time_dist=2)
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.zeros(1, 2, dtype=torch.float64)
        >>> for t in range(40):     # a body oscillating by itself: joint 1 follows joint 0 by a quarter period
        ...     x = torch.tensor([[math.sin(0.3 * t), math.sin(0.3 * t - math.pi / 2)]], dtype=torch.float64)
        ...     opt.step(x, ctrl(x))
        >>> bool(torch.linalg.matrix_norm(ctrl.C) > 0)
        True
    """

    def __init__(self, params, kappa: float = 10.0, *, tau: int = 20, time_dist: int = 5, bias_rate: float = 2e-5,
                 inverse_model: torch.Tensor | None = None, regularization: float = 1e-12, check_finite: bool = True,
                 impl: str = "auto"):
        if impl not in IMPLS:
            raise ValueError(f"Invalid impl: {impl!r} (expected one of {', '.join(map(repr, IMPLS))})")
        kappa = check_hyperparameter(kappa, "kappa", 0.0, low_open=True)
        if isinstance(tau, bool) or not isinstance(tau, int) or tau < 3:
            raise ValueError(f"Invalid tau: {tau!r} (must be an integer >= 3: the sum has tau - 2 terms)")
        if isinstance(time_dist, bool) or not isinstance(time_dist, int) or time_dist < 1:
            raise ValueError(f"Invalid time_dist: {time_dist!r} (must be an integer >= 1)")
        bias_rate = check_hyperparameter(bias_rate, "bias_rate", 0.0)
        regularization = check_hyperparameter(regularization, "regularization", 0.0)
        if not isinstance(check_finite, bool):
            raise ValueError(f"Invalid check_finite flag: {check_finite!r}")
        self.check_finite = check_finite
        defaults = dict(kappa=kappa, tau=tau, time_dist=time_dist, bias_rate=bias_rate, regularization=regularization)
        super().__init__(params, defaults)
        if len(self.param_groups) != 1 or not 1 <= len(self.param_groups[0]["params"]) <= 2:
            raise ValueError("DEP takes one parameter group [C, h] (or [C]) of a DEP controller")
        C = self.param_groups[0]["params"][0]
        if C.ndim not in (2, 3):
            raise ValueError(f"the first parameter must be the controller matrix C (m, n), or (P, m, n) for P "
                             f"members, got shape {tuple(C.shape)}")
        m, n = C.shape[-2:]
        if len(self.param_groups[0]["params"]) == 2 and \
                tuple(self.param_groups[0]["params"][1].shape) != tuple(C.shape[:-1]):
            raise ValueError(f"the second parameter must be the bias h of shape ({m},), got "
                             f"{tuple(self.param_groups[0]['params'][1].shape)}")
        if inverse_model is None:
            inverse_model = torch.eye(m, n, dtype=C.dtype, device=C.device)
        if not isinstance(inverse_model, torch.Tensor) or tuple(inverse_model.shape) != (m, n):
            got = tuple(inverse_model.shape) if isinstance(inverse_model, torch.Tensor) else type(inverse_model)
            raise ValueError(f"inverse_model must be a tensor of shape ({m}, {n}), got {got}")
        self.inverse_model = inverse_model.detach().to(dtype=C.dtype, device=C.device)
        if impl == "numpy" and not one_learner(C):
            raise ValueError(f"Invalid impl: 'numpy' runs one learner (C of shape (m, n) or (1, m, n)) on the CPU in "
                             f"float32 or float64; got C of shape {tuple(C.shape)}, {C.dtype} on {C.device}")
        self.impl = impl if impl != "auto" else \
            ("numpy" if one_learner(C) and max(m, n) <= small.SMALL_DIM else "torch")

    @property
    def window(self) -> torch.Tensor | None:
        """The sensor values kept, oldest first, (L, B, n); None before the first step."""
        return self.state[self.param_groups[0]["params"][0]].get("x")

    @torch.no_grad()
    def step(self, x: torch.Tensor, y_prev: torch.Tensor | None = None, closure=None):
        """Append x_t, recompute C, step h with y_{t−1} (the motor values that led to x_t; None: no bias step)."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        group = self.param_groups[0]
        C = group["params"][0]
        h = group["params"][1] if len(group["params"]) == 2 else None
        m, n = C.shape[-2:]
        lead = tuple(C.shape[:-2])   # (P,) for a population's stacked members
        if not isinstance(x, torch.Tensor) or x.ndim != 2 + len(lead) or tuple(x.shape[:-2]) != lead \
                or x.shape[-1] != n:
            got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"x must have shape ({', '.join(map(str, lead + ('B', n)))}), got {got}")
        if self.impl == "numpy":
            self._step_numpy(C, h, x, y_prev, group)
            return loss
        if self.check_finite and not all_finite(x):
            raise ValueError("x must be finite, found NaN or inf in the sensor values")
        state = self.state[C]
        keep = group["tau"] + group["time_dist"]
        x = x.detach().to(C.dtype).unsqueeze(0)
        window = state.get("x")
        if window is not None and window.shape[1:] != x.shape[1:]:
            raise ValueError(f"x must keep its batch shape {tuple(window.shape[1:])}, got {tuple(x.shape[1:])}")
        window = x.clone() if window is None else torch.cat([window, x])[-(keep + 1):]
        state["x"] = window
        if window.shape[0] < group["time_dist"] + 3:
            return loss
        raw = dep_matrix(window, self.inverse_model, group["tau"], group["time_dist"])
        C.copy_(dep_normalize(raw, self.inverse_model, group["kappa"], group["regularization"]))
        if h is not None and y_prev is not None:
            y = y_prev.detach().to(h.dtype).reshape(*lead, -1, m).mean(-2)
            h.sub_((group["bias_rate"] * y).clamp(-BIAS_CLIP, BIAS_CLIP) + BIAS_DECAY * h)
        return loss

    def _step_numpy(self, C: torch.Tensor, h: torch.Tensor | None, x: torch.Tensor, y_prev, group: dict) -> None:
        """:meth:`step` of one small learner on the CPU in NumPy (:mod:`pitorch.small`): the same window, the
        same C (:func:`dep_matrix`, :func:`dep_normalize`) and bias step. The window is a new tensor every step,
        as on the torch path."""
        xn = numpy_view(x) if x.dtype == C.dtype else numpy_view(x.detach().to(C.dtype))
        if self.check_finite and not np.isfinite(xn).all():
            raise ValueError("x must be finite, found NaN or inf in the sensor values")
        state = self.state[C]
        tau, time_dist = group["tau"], group["time_dist"]
        window = state.get("x")
        if window is not None and tuple(window.shape[1:]) != xn.shape:
            raise ValueError(f"x must keep its batch shape {tuple(window.shape[1:])}, got {tuple(xn.shape)}")
        keep = tau + time_dist
        w = xn[None].copy() if window is None else np.concatenate([numpy_view(window), xn[None]])[-(keep + 1):]
        state["x"] = torch.from_numpy(w)
        L = w.shape[0]
        if L < time_dist + 3:
            return
        M = numpy_view(self.inverse_model)
        K = min(L - 1 - time_dist, tau) - 2
        v = w[1:] - w[:-1]                             # v[j] = ẋ at window index j + 1; ẋ_{t−k} = v[L − 2 − k]
        ks = np.arange(1, K + 1)
        now, past = v[L - 2 - ks], v[L - 2 - ks - time_dist]
        B = w.shape[-2]
        raw = (now @ M.T).reshape(-1, M.shape[0]).T @ past.reshape(-1, past.shape[-1]) / B
        R = raw @ M.T
        Cn = raw * (group["kappa"] / (np.sqrt(np.add.reduce(R * R, -1, keepdims=True)) + group["regularization"]))
        numpy_view(C)[...] = Cn
        increment_version(C)
        if h is not None and y_prev is not None:
            y = numpy_view(y_prev.detach().to(h.dtype)).reshape(-1, Cn.shape[0])
            y = np.add.reduce(y, 0) / y.shape[0]
            step = np.minimum(np.maximum(group["bias_rate"] * y, -BIAS_CLIP), BIAS_CLIP)
            hn = numpy_view(h)
            hn[...] = hn - (step + BIAS_DECAY * hn)
            increment_version(h)
