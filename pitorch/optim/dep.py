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

import torch
from torch.autograd.graph import increment_version

from .. import small
from ..checks import check_hyperparameter
from ..small import Views, numpy_view
from ..xp import NUMPY, TORCH, backend
from .base import Optimizer

IMPLS = small.IMPLS
"""The implementations of :class:`DEP` (its ``impl`` argument)."""

__all__ = ["DEP", "IMPLS", "dep_matrix", "dep_normalize", "dep_core", "dep_normalize_core"]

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
    C = dep_core(TORCH, x, M, tau, time_dist)
    if C is None:   # the window is too short
        return torch.zeros(*x.shape[1:-2], M.shape[0], x.shape[-1], dtype=x.dtype, device=x.device)
    return C


def dep_core(xp, x, M, tau: int, time_dist: int):
    r""":func:`dep_matrix` written once over the backend ``xp`` (:mod:`pitorch.xp`) for NumPy arrays or torch
    tensors, the window (L, …, B, n) with any leading member dimensions; None while the window is too short
    (K < 1). NumPy's backend is one learner: its C is (m, n)."""
    L = x.shape[0]
    K = min(L - 1 - time_dist, tau) - 2
    if K < 1:
        return None
    v = x[1:] - x[:-1]                      # v[j] = ẋ at window index j + 1; ẋ_{t−k} = v[L − 2 − k]
    ks = range(L - 3, L - 3 - K, -1)        # L − 2 − k for k = 1 … K
    now = v[list(ks)]                       # (K, …, B, n): ẋ_{t−k}
    past = v[[k - time_dist for k in ks]]   # (K, …, B, n): ẋ_{t−k−θ}
    return xp.lag_sum(now @ M.mT, past) / x.shape[-2]


def dep_normalize(C: torch.Tensor, M: torch.Tensor, kappa: float, regularization: float = 1e-12) -> torch.Tensor:
    r"""C̃_i = κ C_i / (‖(C Mᵀ)_i‖ + δ): each row scaled so that the motor-space response R = C Mᵀ has row norm κ."""
    return dep_normalize_core(TORCH, C, M, kappa, regularization)


def dep_normalize_core(xp, C, M, kappa: float, regularization: float):
    """:func:`dep_normalize` written once over the backend ``xp``."""
    return C * (kappa / (xp.row_norm(C @ M.mT) + regularization))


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
        impl: ``"auto"`` (default), ``"torch"`` or ``"numpy"``, chosen once here: the backend of
            :mod:`pitorch.xp` that the step (written once, :func:`dep_core`) runs on. NumPy on views of the same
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
        self.set_impl(impl)

    def set_impl(self, impl: str = "auto") -> None:
        """Run the step on ``impl``'s backend (``"numpy"`` or ``"torch"``, :mod:`pitorch.xp`; ``"auto"`` by
        :func:`pitorch.small.choose`) from now on, by the rule of :func:`pitorch.small.resolve`; the training loop
        sets it once for all its pieces. The window carries over."""
        impl = small.resolve(impl, self.param_groups[0]["params"][0], "C", "(m, n) or (1, m, n)")
        self.impl = impl
        self._xp = backend(impl)
        self._views, self._window_view = Views(), None   # NumPy's views of C, M, h and of the last window

    def __getstate__(self) -> dict:   # torch.optim keeps its own three; a copy also needs M and the backend
        return {**super().__getstate__(), "inverse_model": self.inverse_model, "check_finite": self.check_finite,
                "impl": self.impl}

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        self.__dict__.setdefault("impl", "torch")
        self._xp = backend(self.impl)
        self._views, self._window_view = Views(), None   # a copy makes its own views

    @property
    def window(self) -> torch.Tensor | None:
        """The sensor values kept, oldest first, (L, B, n); None before the first step."""
        return self.state[self.param_groups[0]["params"][0]].get("x")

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
        if self._xp is NUMPY:
            self._step(C, h, x, y_prev, group)
        else:
            with torch.no_grad():
                self._step(C, h, x, y_prev, group)
        return loss

    def _step(self, C: torch.Tensor, h: torch.Tensor | None, x: torch.Tensor, y_prev, group: dict) -> None:
        """:meth:`step` on the chosen backend (:mod:`pitorch.xp`): the window grows by x_t (a new tensor every
        step), C is recomputed from it (:func:`dep_core`, :func:`dep_normalize_core`) and written into the
        controller's C, and h takes its bias step; through NumPy views for one small learner, with the
        parameters' versions bumped as a torch in-place operation does."""
        xp = self._xp
        numpy = xp is NUMPY
        x = x.detach()
        if x.dtype != C.dtype:
            x = x.to(C.dtype)
        xa = numpy_view(x) if numpy else x
        if self.check_finite and not xp.all_finite(xa):
            raise ValueError("x must be finite, found NaN or inf in the sensor values")
        state = self.state[C]
        window = state.get("x")
        if window is not None and tuple(window.shape[1:]) != tuple(x.shape):
            raise ValueError(f"x must keep its batch shape {tuple(window.shape[1:])}, got {tuple(x.shape)}")
        keep = group["tau"] + group["time_dist"]
        if numpy:   # the views of C, h, M, kept while they keep their storage, and of the window this step made
            Cx, M, *hx = self._views.get(C, self.inverse_model, *(() if h is None else (h,)))
            last = self._window_view
            wa = None if window is None else (last[1] if last is not None and last[0] is window
                                               else numpy_view(window))
        else:
            Cx, M, hx, wa = C, self.inverse_model, [h], window
        if wa is None:
            w = xa[None].copy() if numpy else xa[None].clone()
        else:
            w = xp.concat([wa, xa[None]])[-(keep + 1):]
        state["x"] = torch.from_numpy(w) if numpy else w
        if numpy:
            self._window_view = (state["x"], w)
        if w.shape[0] < group["time_dist"] + 3:   # depRL learns once its buffer holds more than 2 + θ entries
            return
        raw = dep_core(xp, w, M, group["tau"], group["time_dist"])
        Cx[...] = 0.0 if raw is None else dep_normalize_core(xp, raw, M, group["kappa"], group["regularization"])
        bias = h is not None and y_prev is not None
        if bias:
            y = y_prev.detach()
            if y.dtype != h.dtype:
                y = y.to(h.dtype)
            y = (numpy_view(y) if numpy else y).reshape(*C.shape[:-2], -1, C.shape[-2])
            y = y.sum(-2) / y.shape[-2]
            hx = hx[0]
            hx[...] = hx - (xp.clip(group["bias_rate"] * y, BIAS_CLIP) + BIAS_DECAY * hx)
        if numpy:
            increment_version((C, h) if bias else C)
