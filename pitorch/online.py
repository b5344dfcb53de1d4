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

import numpy as np
import torch
from torch import nn

from .checks import check_int as _check_int
from .estimators import gaussian_mi_from_cov
from .small import Views, fits, numpy_view

__all__ = ["OnlineGaussianPI"]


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

    Example:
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
        self.steps, self.batch_size = 0, None
        self.history = self.history.new_zeros(self.tau, 0, self.n)
        self.history_mean.zero_()
        self.history_cov.zero_()
        self.mean.zero_()
        self.cov.zero_()

    def update(self, s: torch.Tensor) -> None:
        """Feed the sensor batch s_t of shape (B, n); B must stay the same between calls (or :meth:`reset`).
        With ``members=P`` the batch is (P, B, n) and each member's moments come from its own B rows."""
        if self.members is not None:
            if self.members == 1 and self._one_small_member(s):   # NumPy moments on views of its buffers
                if self.batch_size is None:
                    self.batch_size = s.shape[1]
                    self.history = self.history.new_zeros(self.tau, 1, s.shape[1], self.n)
                return self._update_numpy(numpy_view(s)[0], lead=1)
            with torch.no_grad():
                return self._update_members(s)
        if not isinstance(s, torch.Tensor) or not s.is_floating_point():
            raise ValueError(f"s must be a floating tensor of shape (B, {self.n}), got "
                             f"{getattr(s, 'dtype', type(s).__name__)}")
        if s.ndim != 2 or s.shape[1] != self.n or s.shape[0] == 0:
            raise ValueError(f"s must have shape (B, {self.n}) with B >= 1, got shape {tuple(s.shape)}")
        B = s.shape[0]
        if self.batch_size is None:
            self.batch_size = B
            self.history = self._new_history(B)
        elif B != self.batch_size:
            raise ValueError(f"s must keep the batch size of the earlier updates, B = {self.batch_size}, got "
                             f"shape {tuple(s.shape)} (call reset() to start over)")
        mean = self._buffers["mean"]
        if s.dtype == mean.dtype and fits(s, B, self.n) and mean.device.type == "cpu":
            return self._update_numpy(numpy_view(s))
        with torch.no_grad():
            self._update_torch(s.detach().to(dtype=mean.dtype, device=mean.device), B)

    def _one_small_member(self, s) -> bool:
        """Whether ``s`` is one member's small CPU batch (1, B, n) of the buffers' dtype, with the batch size of
        the earlier updates (anything else takes the members' torch path, which also names a bad input)."""
        return (isinstance(s, torch.Tensor) and s.ndim == 3 and s.shape[0] == 1 and s.shape[2] == self.n
                and s.dtype == self.mean.dtype and self.mean.device.type == "cpu" and fits(s, s.shape[1], self.n)
                and self.batch_size in (None, s.shape[1]))

    def _update_torch(self, s: torch.Tensor, B: int) -> None:
        slot = self.steps % self.tau
        # s_t centred by its batch mean, batch-last (n, B), and its (1/B) covariance: the s_t-block of the joint
        # covariance now, and the s_{t−τ}-block τ steps from now (kept, not recomputed: half the products)
        ybar = s.mT.mean(1)
        yc = s.mT - ybar.unsqueeze(1)
        yy = torch.mm(yc, yc.mT).div_(B)
        if self.steps >= self.tau:
            u = self.steps - self.tau + 1
            alpha = 1.0 / u if self.decay == 1.0 else (1.0 - self.decay) / (1.0 - self.decay ** u)
            xy = self.history[slot].mT @ yc.mT                # cross block, B ⟨(s_{t−τ} − mean)(s_t − mean)ᵀ⟩
            batch_cov = torch.cat([torch.cat([self.history_cov[slot], xy.div_(B)], 1), torch.cat([xy.mT, yy], 1)], 0)
            delta = torch.cat([self.history_mean[slot], ybar]).sub_(self.mean)
            self.cov.mul_(1.0 - alpha).addr_(delta, delta, alpha=(1.0 - alpha) * alpha).add_(batch_cov, alpha=alpha)
            self.mean.add_(delta, alpha=alpha)
        self.history[slot] = yc.mT
        self.history_mean[slot] = ybar
        self.history_cov[slot] = yy
        self.steps += 1

    def _update_numpy(self, s: np.ndarray, lead: int = 0) -> None:
        """:meth:`update` for a small batch on the CPU (:mod:`pitorch.small`): the same moments in NumPy, in place
        on views of the buffers (of its one member's, ``lead`` = 1)."""
        bufs = self._buffers
        history, hmean, hcov, mean, cov = self._views.get(bufs["history"], bufs["history_mean"], bufs["history_cov"],
                                                          bufs["mean"], bufs["cov"])
        if lead:
            history, hmean, hcov, mean, cov = history[:, 0], hmean[:, 0], hcov[:, 0], mean[0], cov[0]
        B = s.shape[0]
        steps, tau = self.steps, self.tau
        slot = steps % tau
        one = B == 1      # one trajectory: the batch is its own mean, its centred rows and covariances are 0
        ybar = s[0] if one else np.add.reduce(s, 0) / B
        if not one:
            yc = s - ybar
            yy = (yc.T @ yc) / B
        if steps >= tau:
            u = steps - tau + 1
            alpha = 1.0 / u if self.decay == 1.0 else (1.0 - self.decay) / (1.0 - self.decay ** u)
            delta = np.concatenate([hmean[slot], ybar]) - mean
            new = (1.0 - alpha) * cov + ((1.0 - alpha) * alpha) * np.outer(delta, delta)
            if not one:   # (for B = 1 these blocks add exact zeros)
                n = self.n
                xy = (history[slot].T @ yc) / B
                new[:n, :n] += alpha * hcov[slot]
                new[:n, n:] += alpha * xy
                new[n:, :n] += alpha * xy.T
                new[n:, n:] += alpha * yy
            cov[...] = new
            mean += alpha * delta
        hmean[slot] = ybar
        if not one:
            history[slot] = yc
            hcov[slot] = yy
        self.__dict__["steps"] = steps + 1     # a plain int attribute: skip nn.Module.__setattr__ (µs per step)

    def _update_members(self, s: torch.Tensor) -> None:
        """:meth:`update` of P independent estimators at once (a population, ``members=P``)."""
        P, n = self.members, self.n
        if not isinstance(s, torch.Tensor) or s.ndim != 3 or s.shape[0] != P or s.shape[2] != n or s.shape[1] == 0:
            got = tuple(s.shape) if isinstance(s, torch.Tensor) else type(s).__name__
            raise ValueError(f"s must have shape (P = {P}, B, {n}) with B >= 1, got {got}")
        B = s.shape[1]
        if self.batch_size is None:
            self.batch_size = B
            self.history = self.history.new_zeros(self.tau, P, B, n)
        elif B != self.batch_size:
            raise ValueError(f"s must keep the batch size of the earlier updates, B = {self.batch_size}, got "
                             f"shape {tuple(s.shape)} (call reset() to start over)")
        s = s.detach().to(dtype=self.mean.dtype, device=self.mean.device)
        slot = self.steps % self.tau
        ybar = s.mean(-2)                                   # (P, n)
        yc = s - ybar.unsqueeze(-2)                         # (P, B, n)
        yy = (yc.mT @ yc).div_(B)
        if self.steps >= self.tau:
            u = self.steps - self.tau + 1
            alpha = 1.0 / u if self.decay == 1.0 else (1.0 - self.decay) / (1.0 - self.decay ** u)
            xy = (self.history[slot].mT @ yc).div_(B)
            batch_cov = torch.cat([torch.cat([self.history_cov[slot], xy], -1), torch.cat([xy.mT, yy], -1)], -2)
            delta = torch.cat([self.history_mean[slot], ybar], -1).sub_(self.mean)
            outer = delta.unsqueeze(-1) * delta.unsqueeze(-2)
            self.cov.mul_(1.0 - alpha).add_(outer, alpha=(1.0 - alpha) * alpha).add_(batch_cov, alpha=alpha)
            self.mean.add_(delta, alpha=alpha)
        self.history[slot] = yc
        self.history_mean[slot] = ybar
        self.history_cov[slot] = yy
        self.steps += 1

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
        """Zeros of shape (τ, B, n) stored batch-last ((τ, n, B) in memory): see :meth:`update`."""
        return self.history.new_zeros(self.tau, self.n, B).transpose(1, 2)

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
        if key in state_dict and state_dict[key].shape != self.history.shape and self.members is not None:
            self.history = self.history.new_zeros(state_dict[key].shape)
        elif key in state_dict and state_dict[key].shape != self.history.shape:
            shape = state_dict[key].shape
            self.history = self._new_history(shape[1]) if len(shape) == 3 and shape[0] == self.tau \
                and shape[2] == self.n else self.history.new_zeros(shape)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
