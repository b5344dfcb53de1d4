r"""The streaming estimate of the predictive information that a training loop keeps: :class:`OnlineGaussianPI`,
an exponentially weighted version of :func:`pitorch.estimators.gaussian_pi`, fed one batch of sensor values per
time step.

The joint moments of (s_{t−τ}, s_t) are updated in place at every step; the estimate is read from them on demand
(:meth:`OnlineGaussianPI.value`), from the same closed form of the Gaussian mutual information as the batch
estimator (:func:`pitorch.estimators.gaussian_mi_from_cov`). With ``members=P`` it keeps P independent estimates,
each from its own member's rows (a loop's population).
"""

from __future__ import annotations

import numbers

import torch
from torch import nn

from .checks import check_int as _check_int
from .estimators import gaussian_mi_from_cov
from .small import IMPLS, Views, fits, numpy_view
from .xp import NUMPY, TORCH

__all__ = ["OnlineGaussianPI", "moments_update"]


def moments_update(xp, s, history, history_mean, history_cov, mean, cov, steps: int, tau: int, decay: float) -> None:
    r"""One step of :class:`OnlineGaussianPI`'s moments, in place, written once over the backend ``xp`` of
    :mod:`pitorch.xp`: NumPy arrays (:data:`pitorch.xp.NUMPY`, on views of the buffers) or torch tensors
    (:data:`pitorch.xp.TORCH`); leading dimensions are members.

    ``s`` (…, B, n) is the new batch s_t; the ring ``history`` (τ, …, B, n) holds the last τ batches centred by
    their means, ``history_mean`` (τ, …, n) and ``history_cov`` (τ, …, n, n) their means and (1/B) covariances;
    ``mean`` (…, 2n) and ``cov`` (…, 2n, 2n) are the joint moments of z = (s_{t−τ}, s_t), updated once ``steps``
    (the updates before this one) ≥ τ with α_u = (1 − β)/(1 − βᵘ), u = steps − τ + 1 (the class docstring). The
    batch's covariance S_z is assembled from the kept blocks of s_{t−τ} and the two new ones (half the products).
    """
    B = s.shape[-2]
    slot = steps % tau
    one = B == 1   # one trajectory: the batch is its own mean, its centred rows and covariances exact zeros
    ybar = s[..., 0, :] if one else s.sum(-2) / B           # (…, n)
    if not one:
        yc = s - ybar[..., None, :]                         # (…, B, n), centred
        yy = xp.matmul(yc.mT, yc) / B                       # (…, n, n)
    if steps >= tau:
        u = steps - tau + 1
        alpha = 1.0 / u if decay == 1.0 else (1.0 - decay) / (1.0 - decay ** u)
        delta = xp.concat([history_mean[slot], ybar], -1) - mean
        new = (1.0 - alpha) * cov + ((1.0 - alpha) * alpha) * (delta[..., :, None] * delta[..., None, :])
        if not one:   # S_z (for B = 1 it is zero)
            xy = xp.matmul(history[slot].mT, yc) / B        # cross block ⟨(s_{t−τ} − m)(s_t − m)ᵀ⟩
            new += alpha * xp.concat([xp.concat([history_cov[slot], xy], -1), xp.concat([xy.mT, yy], -1)], -2)
        cov[...] = new
        mean += alpha * delta
    history_mean[slot] = ybar
    if not one:
        history[slot] = yc
        history_cov[slot] = yy


class OnlineGaussianPI(nn.Module):
    r"""Exponentially weighted online Gaussian estimate of I(S_{t+τ}; S_t) for a training loop.

    Call :meth:`update` once per time step with the sensor batch s_t of shape (B, n). The module keeps a ring
    buffer of the last τ batches and, from the (τ+1)-th step on, exponentially weighted moments of the
    joint vector z = (s_{t−τ}, s_t) ∈ ℝ²ⁿ, pooled over the B trajectories of each batch:

    .. math::
        \alpha_u = \frac{1 - \beta}{1 - \beta^u},\quad
        m \leftarrow m + \alpha_u(\bar z - m),\quad
        C \leftarrow (1-\alpha_u)\bigl(C + \alpha_u(\bar z - m_{\mathrm{old}})(\bar z - m_{\mathrm{old}})^\top\bigr)
                     + \alpha_u S_z,

    with β = ``decay``, u the number of joint updates, z̄ and S_z the batch mean and (1/B) covariance. This is
    the bias-corrected exponentially weighted mean and covariance (weights ∝ β^age, no start-up bias), in
    the centred form that does not cancel. :meth:`value` is −½ ln|1 − W Wᵀ| of C, exactly as in
    :func:`gaussian_pi`; it tracks the closed form of Eq. 18 / 55 (the PI of Eq. 7) for a linear loop.
    ``decay=1`` weights every step equally (α_u = 1/u): after T updates :meth:`value` then equals
    ``gaussian_pi`` of the stacked (T, B, n) batches.

    :meth:`update` does not synchronise with the host (no ``.item()``, no data-dependent branch), so it can
    run every step on a GPU. It also does not check its input for NaN or inf (that would synchronise): a
    non-finite sensor value poisons the moments until :meth:`reset`.

    Args:
        n: sensor dimension, >= 1.
        tau: time lag τ ≥ 1 (default 1).
        decay: β in [0, 1] (default 0.99: a window of about 1/(1 − β) = 100 steps, i.e. 100·B pairs).
        dtype: dtype of the moments (default float64; float32 works).
        device: device of the buffers (default: torch's default device). ``.to()`` moves them.

    State: buffers ``history`` (τ, B, n) (the last τ batches, each centred by its batch mean; allocated at the
    first update), ``history_mean`` (τ, n) and ``history_cov`` (τ, n, n) (those batches' means and (1/B)
    covariances, so that each update forms only the cross block and the new batch's block of S_z),
    ``mean`` (2n,), ``cov`` (2n, 2n), and in the extra state the step count and B; :meth:`state_dict` /
    :meth:`load_state_dict` round-trip them (B may differ from the module's current one).

    Examples:
        >>> est = OnlineGaussianPI(n=2, tau=1, decay=0.999)
        >>> for s in sensor_batches:          # doctest: +SKIP
        ...     est.update(s)                 # s: (B, 2)
        >>> est.value()                       # doctest: +SKIP
        tensor(2.1652, dtype=torch.float64)
    """

    def __init__(self, n: int, tau: int = 1, decay: float = 0.99, dtype: torch.dtype = torch.float64,
                 device=None, *, members: int | None = None):
        super().__init__()
        n = _check_int(n, "n")
        tau = _check_int(tau, "tau")
        if isinstance(decay, bool) or not isinstance(decay, numbers.Real) or not 0.0 <= decay <= 1.0:
            raise ValueError(f"decay must be a number in [0, 1], got {decay!r}")
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating dtype (float32 or float64), got {dtype}")
        self.n, self.tau, self.decay = n, tau, float(decay)
        self.members = None if members is None else _check_int(members, "members")
        lead = () if members is None else (self.members,)
        self.steps = 0  # update() calls so far (a Python int: reading it never synchronises)
        self.batch_size: int | None = None
        self.register_buffer("history", torch.zeros(tau, *lead, 0, n, dtype=dtype, device=device))
        self.register_buffer("history_mean", torch.zeros(tau, *lead, n, dtype=dtype, device=device))
        self.register_buffer("history_cov", torch.zeros(tau, *lead, n, n, dtype=dtype, device=device))
        self.register_buffer("mean", torch.zeros(*lead, 2 * n, dtype=dtype, device=device))
        self.register_buffer("cov", torch.zeros(*lead, 2 * n, 2 * n, dtype=dtype, device=device))
        self._views = Views()          # NumPy views of the buffers for the small path (pitorch.small)
        self._numpy: bool | None = None   # whether update() runs in NumPy on those views: chosen at the first update
        self._impl: str | None = None     # the backend a training loop set (set_impl), kept through reset and loads

    def extra_repr(self) -> str:
        return f"n={self.n}, tau={self.tau}, decay={self.decay}"

    @property
    def num_updates(self) -> int:
        """Joint moment updates so far: max(0, steps − τ)."""
        return max(0, self.steps - self.tau)

    @property
    def ready(self) -> bool:
        """Whether enough pairs were seen for a nonsingular joint covariance: num_updates · B >= 2n + 1."""
        return self.batch_size is not None and self.num_updates * self.batch_size >= 2 * self.n + 1

    def reset(self) -> None:
        """Forget all data (keeps n, tau, decay, dtype and device)."""
        self.steps, self.batch_size, self._numpy = 0, None, None
        self.history = self.history.new_zeros(self.history.shape[:-2] + (0, self.n))
        self.history_mean.zero_()
        self.history_cov.zero_()
        self.mean.zero_()
        self.cov.zero_()

    def update(self, s: torch.Tensor) -> None:
        """Feed the sensor batch s_t of shape (B, n); B must stay the same between calls (or :meth:`reset`).
        With ``members=P`` the batch is (P, B, n) and each member's moments come from its own B rows."""
        lead = () if self.members is None else (self.members,)
        if not isinstance(s, torch.Tensor) or not s.is_floating_point():
            raise ValueError(f"s must be a floating tensor of shape ({self._want(lead)}), got "
                             f"{getattr(s, 'dtype', type(s).__name__)}")
        if s.ndim != 2 + len(lead) or tuple(s.shape[:-2]) != lead or s.shape[-1] != self.n or s.shape[-2] == 0:
            raise ValueError(f"s must have shape ({self._want(lead)}) with B >= 1, got shape {tuple(s.shape)}")
        B = s.shape[-2]
        if self.batch_size is None:
            self.batch_size = B
            self.history = self._new_history(B)
        elif B != self.batch_size:
            raise ValueError(f"s must keep the batch size of the earlier updates, B = {self.batch_size}, got "
                             f"shape {tuple(s.shape)} (call reset() to start over)")
        if self._numpy is None:   # chosen once per batch size and device: the loop's choice, else pitorch.small's rule
            mean, one = self._buffers["mean"], not lead or lead == (1,)
            impl = self.__dict__.get("_impl")
            self.__dict__["_numpy"] = one and (fits(mean, B, self.n) if impl is None else
                                                impl == "numpy" and fits(mean, 0, 0))
        bufs = self._buffers
        moments = (bufs["history"], bufs["history_mean"], bufs["history_cov"], bufs["mean"], bufs["cov"])
        if self._numpy and s.dtype == bufs["mean"].dtype and s.is_cpu:
            arrays = self._views.get(*moments)
            moments_update(NUMPY, numpy_view(s), *arrays, self.steps, self.tau, self.decay)
        else:
            with torch.no_grad():
                s = s.detach().to(dtype=bufs["mean"].dtype, device=bufs["mean"].device)
                moments_update(TORCH, s, *moments, self.steps, self.tau, self.decay)
        self.__dict__["steps"] = self.steps + 1   # a plain int attribute: skip nn.Module.__setattr__ (µs per step)

    @property
    def impl(self) -> str | None:
        """The backend of :meth:`update`: the one :meth:`set_impl` set, else the one chosen at the first update
        (None before it)."""
        impl = self.__dict__.get("_impl")
        if impl is not None or self._numpy is None:
            return impl
        return "numpy" if self._numpy else "torch"

    def set_impl(self, impl: str = "auto") -> None:
        """Run :meth:`update` on ``impl``'s backend (``"numpy"`` where the moments are one learner's CPU
        float tensors, else ``"torch"``) instead of choosing by the batch at the first update (``"auto"``, the
        default); the training loop sets it once for all its pieces. The choice holds through :meth:`reset`, a
        load and ``.to()`` (which only check again that NumPy can view the moments)."""
        if impl not in IMPLS:
            raise ValueError(f"Invalid impl: {impl!r} (expected one of {', '.join(map(repr, IMPLS))})")
        self.__dict__["_impl"] = None if impl == "auto" else impl
        self.__dict__["_numpy"] = None   # decided at the next update

    def _want(self, lead: tuple) -> str:
        """The batch's expected shape, as the errors of :meth:`update` name it."""
        return ", ".join(map(str, (*("P = " + str(p) for p in lead), "B", self.n)))

    def _apply(self, fn, *args, **kwargs):
        out = super()._apply(fn, *args, **kwargs)
        self.__dict__["_numpy"] = None   # .to(): choose again at the next update
        return out

    @torch.no_grad()
    def value(self) -> torch.Tensor:
        """Current estimate in nats, a 0-dim tensor of the module's dtype and device (no host synchronisation).

        0 until :attr:`ready` (fewer than 2n + 1 pooled pairs seen), and 0 where a marginal covariance is
        singular (a constant sensor); +inf for an exact linear relation between s_{t−τ} and s_t. Never NaN
        for finite inputs.
        """
        zero = self.mean.new_zeros(self.mean.shape[:-1])   # () or, with members=P, (P,)
        if not self.ready:
            return zero
        n = self.n
        C = self.cov
        mi, ok = gaussian_mi_from_cov(C[..., :n, :n], C[..., n:, n:], C[..., :n, n:])
        return torch.where(ok, mi, zero)

    def _new_history(self, B: int) -> torch.Tensor:
        """Zeros of shape (τ, [P,] B, n) stored batch-last ((τ, [P,] n, B) in memory: the cross block's product
        reads the rows as columns)."""
        lead = () if self.members is None else (self.members,)
        return self.history.new_zeros(self.tau, *lead, self.n, B).transpose(-1, -2)

    def get_extra_state(self):
        return {"steps": self.steps, "batch_size": self.batch_size, "n": self.n, "tau": self.tau,
                "members": self.members}

    def set_extra_state(self, state) -> None:
        if state["n"] != self.n or state["tau"] != self.tau:
            raise ValueError(f"state_dict is for n={state['n']}, tau={state['tau']}, but this estimator has "
                             f"n={self.n}, tau={self.tau}")
        self.steps, self.batch_size = int(state["steps"]), state["batch_size"]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # the history buffer's B is data-dependent: take the saved shape before the default copy
        key = prefix + "history"
        if key in state_dict and state_dict[key].shape != self.history.shape:
            shape = tuple(state_dict[key].shape)
            fits_layout = len(shape) == self.history.ndim and shape[0] == self.tau and shape[-1] == self.n
            self.history = self._new_history(shape[-2]) if fits_layout else self.history.new_zeros(shape)
        self.__dict__["_numpy"] = None
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
