r"""The learned forward model ŝ_{t+1} = A a_t + S s_t + b: the estimate of V, T (Eq. 8) and D (Eq. 9).

A plays V and S plays T (LpzRobots' names; ``.V`` and ``.T`` return them). One model serves the whole batch:
the B worlds are samples of the same loop. Two online estimators:

* ``"rls"``: exponentially weighted least squares from sufficient statistics. With regressors
  x = [a; s; 1] and targets y = s_{t+1}, per step

  .. math::
      R_{xx} \leftarrow \lambda R_{xx} + \textstyle\sum_b x x^\top,\qquad
      R_{xy} \leftarrow \lambda R_{xy} + \textstyle\sum_b x y^\top,\qquad
      (R_{xx} + \delta 1)\,W = R_{xy} + \delta W_0,

  W = [A S b]ᵀ, solved with ``torch.linalg.solve``. The ridge δ pulls W towards its initial value W₀, so the
  solution exists from the first step and stays bounded when the excitation dies out.
* ``"sgd"``: the gradient step of TiPI, averaged over the batch:
  A += ε ⟨ξ aᵀ⟩, S += ε ⟨ξ sᵀ⟩, b += ε ⟨ξ⟩, with the prediction error ξ = s_{t+1} − ŝ_{t+1}.
* ``"lpz"``: LpzRobots' model step (its Sox and PiMax controllers): the same gradient with every step clipped
  to ±0.1 (:data:`LPZ_CLIP`), weak cubic damping d towards the native A_native = A₀, b and S damped towards 0,
  and the "cause-aware" action ŷ = a + c_a A⁺ ξ in place of a:

  .. math::
      A \mathrel{+}= \operatorname{clip}(\epsilon \langle \xi \hat y^\top\rangle), \quad
      A \mathrel{+}= \operatorname{clip}(d\,(A_\text{native} - A)^{\circ 3}), \quad
      b \mathrel{+}= \operatorname{clip}(\epsilon \langle\xi\rangle - d\, b), \quad
      S \mathrel{+}= \operatorname{clip}(\epsilon \langle \xi s^\top\rangle - 10\, d\, S).

The noise covariance D is the exponentially weighted mean of ξ ξᵀ over the batch,
D ← (1 − r) D + r (⟨ξ ξᵀ⟩ + ν 1), D₀ = ``noise_init`` · 1; as a convex combination of positive definite
matrices it stays symmetric positive definite (λ_min ≥ min(noise_init, ν), ν = ``NOISE_FLOOR``).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.autograd.graph import increment_version

from pitorch import small
from pitorch.checks import cached_eye, check_finite
from pitorch.checks import check_int as _positive_int
from pitorch.checks import check_number as _number
from pitorch.small import Views, numpy_view
from pitorch.xp import NUMPY, TORCH, matmul

from .tensors import affine, matrix

__all__ = ["LinearForwardModel"]

NOISE_FLOOR = 1e-9
"""ν: the floor added to each ⟨ξ ξᵀ⟩ so that the estimate D stays positive definite."""

LPZ_CLIP = 0.1
"""The clip radius of every step of the ``"lpz"`` estimator (LpzRobots' model step)."""

ESTIMATORS = ("rls", "sgd", "lpz")
"""The estimators of :class:`LinearForwardModel`."""


def sgd_learn(xp, A, S, b, s, a, s_next, *, lr: float, learn_world: bool):
    r"""The ``"sgd"`` step written once over the backend ``xp`` (:mod:`pitorch.xp`), in place: ξ = s' − (A a +
    S s + b), then A ← A + (ε/B) ξᵀa, S ← S + (ε/B) ξᵀs (with ``learn_world``), b ← b + ε ⟨ξ⟩; leading
    dimensions are members. Returns ξ (…, B, n), the error before the update."""
    B = s.shape[-2]
    xi = s_next - xp.affine(s, S, xp.affine(a, A, b[..., None, :]))
    xp.axpy(A, xi.mT @ a, lr / B)
    if learn_world:
        xp.axpy(S, xi.mT @ s, lr / B)
    xp.axpy(b, xi.sum(-2) / B, lr)
    return xi


def noise_update(xp, D, xi, rate: float) -> None:
    r"""D̂ ← (1 − r) D̂ + r (ξᵀξ / B + ν 1), then symmetrized exactly, in place, over the backend ``xp``; every
    estimator's last step."""
    B, n = xi.shape[-2:]
    Dn = xp.addmm(D, xi.mT, xi, 1 - rate, rate / B)
    Dn = Dn + (rate * NOISE_FLOOR) * xp.eye(n, n, Dn)
    D[...] = (Dn + Dn.mT) * 0.5


class LinearForwardModel(nn.Module):
    r"""ŝ_{t+1} = A a_t + S s_t + b, learned online from (s_t, a_t, s_{t+1}) (Eq. 8; ξ and D as in Eq. 9).

    Args:
        n_sensors: n.
        n_motors: m.
        estimator: ``"rls"`` (exponentially weighted least squares, default), ``"sgd"`` or ``"lpz"`` (see the
            module).
        forgetting: λ ∈ (0, 1] of RLS (an effective memory of 1 / (1 − λ) steps); unused by SGD.
        learn_world: learn S (the model of T); with False S stays at ``S0``.
        lr: ε > 0 of SGD and of the lpz step; unused by RLS.
        damping: d ≥ 0 of the lpz step (default 1e-5, LpzRobots').
        cause_aware: c_a ≥ 0 of the lpz step's ŷ = a + c_a A⁺ ξ (default 0; LpzRobots' Sox takes 0.01 with S
            learned).
        ridge: δ > 0 of RLS, the weight of the pull towards the initial (A0, S0, b0).
        noise_rate: r ∈ (0, 1], the weight of each step's ⟨ξ ξᵀ⟩ in D.
        noise_init: D₀ = noise_init · 1 (> 0).
        A0: initial A (n, m), default the (rectangular) identity, as in LpzRobots.
        S0: initial S (n, n), default 0.
        b0: initial b (n,), default 0.
        check: validate the shapes, dtypes and finiteness of what ``predict`` and ``learn`` get.
        dtype, device: of the state (default float64 on the default device).

    The state (A, S, b, D, the RLS statistics and the update count) lives in buffers, so ``state_dict``
    round-trips and ``.to()`` moves it.

    Examples:
        >>> import torch
        >>> model = LinearForwardModel(2, 2)
        >>> s, a = torch.randn(8, 2, dtype=torch.float64), torch.randn(8, 2, dtype=torch.float64)
        >>> xi = model.learn(s, a, 0.5 * s + a)
        >>> xi.shape, model.V.shape, model.T.shape
        (torch.Size([8, 2]), torch.Size([2, 2]), torch.Size([2, 2]))
    """

    def __init__(self, n_sensors: int, n_motors: int, *, estimator: str = "rls", forgetting: float = 0.999,
                 learn_world: bool = True, lr: float = 0.05, ridge: float = 1e-3, noise_rate: float = 0.01,
                 noise_init: float = 0.01, damping: float = 1e-5, cause_aware: float = 0.0, A0=None, S0=None,
                 b0=None, check: bool = True,
                 dtype: torch.dtype = torch.float64, device: torch.device | str | None = None):
        super().__init__()
        n = self.n_sensors = _positive_int(n_sensors, "n_sensors")
        m = self.n_motors = _positive_int(n_motors, "n_motors")
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be 'rls', 'sgd' or 'lpz', got {estimator!r}")
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        self.estimator = estimator
        self.forgetting = _number(forgetting, "forgetting", 0.0, 1.0)
        self.learn_world = bool(learn_world)
        self.lr = _number(lr, "lr", 0.0)
        self.ridge = _number(ridge, "ridge", 0.0)
        self.noise_rate = _number(noise_rate, "noise_rate", 0.0, 1.0)
        self.noise_init = _number(noise_init, "noise_init", 0.0)
        self.damping = _number(damping, "damping", 0.0, low_open=False)
        self.cause_aware = _number(cause_aware, "cause_aware", 0.0, low_open=False)
        self.check = bool(check)
        self._views = Views()          # NumPy views of the buffers for the small path (pitorch.small)
        kw = {"dtype": dtype, "device": device}
        A0 = torch.eye(n, m, **kw) if A0 is None else matrix(A0, "A0", (n, m)).to(**kw)
        S0 = torch.zeros(n, n, **kw) if S0 is None else matrix(S0, "S0", (n, n)).to(**kw)
        if b0 is None:
            b0 = torch.zeros(n, **kw)
        else:
            b0 = torch.as_tensor(b0, **kw)   # a list of Python floats in the model's dtype, not torch's default
            if tuple(b0.shape) != (n,):
                raise ValueError(f"b0 must have shape ({n},), got {tuple(b0.shape)}")
            check_finite(b0, "b0")
        self.register_buffer("A", A0.detach().clone())
        self.register_buffer("S", S0.detach().clone())
        self.register_buffer("b", b0.detach().clone())
        self.register_buffer("D", self.noise_init * torch.eye(n, **kw))
        self.register_buffer("n_updates", torch.zeros((), dtype=torch.int64, device=device))
        if estimator == "rls":
            p = m + (n if self.learn_world else 0) + 1
            self.register_buffer("Rxx", torch.zeros(p, p, **kw))
            self.register_buffer("Rxy", torch.zeros(p, n, **kw))
            self.register_buffer("prior", self._weights().clone())
        if estimator == "lpz":
            self.register_buffer("A_native", A0.detach().clone())
        self.set_impl()

    impl = "torch"
    """How :meth:`learn` computes: ``"numpy"`` (the SGD estimator of one small learner on the CPU,
    :mod:`pitorch.small`) or ``"torch"``, chosen by :meth:`set_impl`."""

    def set_impl(self, impl: str = "auto") -> None:
        """Choose, once, how :meth:`learn` computes: ``"numpy"`` on views of the buffers for the SGD estimator of
        one learner (A of shape (n, m), or one member (1, n, m)) on the CPU, ``"torch"`` otherwise; ``"auto"`` by
        :func:`pitorch.small.choose` for one row (at construction, after ``.to()`` and when members are stacked).
        The rule is :func:`pitorch.small.resolve`: the training loop passes its choice for the run, and an
        estimator without a NumPy form (RLS, lpz) stays torch."""
        self.__dict__["impl"] = small.resolve(impl, self._buffers["A"], "A", "(n, m) or (1, n, m)",
                                              has_numpy=self.estimator == "sgd")

    def _apply(self, fn, *args, **kwargs):
        out = super()._apply(fn, *args, **kwargs)
        self.set_impl()   # .to(), .double(), .cuda(): the buffers may have moved
        return out

    # -- the model --------------------------------------------------------------------------------------

    @property
    def V(self) -> torch.Tensor:
        """Â = the model of V, shape (n, m)."""
        return self.A

    @property
    def T(self) -> torch.Tensor:
        """Ŝ = the model of T, shape (n, n)."""
        return self.S

    def predict(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """ŝ_{t+1} = A a_t + S s_t + b for s (B, n), a (B, m); returns (B, n), differentiable in s and a."""
        if self.check:
            self._check(s=s, a=a)
        return self._predict(s, a)

    def _predict(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        A, S, b = self.A, self.S, self.b
        if s.ndim == a.ndim == A.ndim and s.ndim in (2, 3) and s.shape[:-2] == A.shape[:-2]:
            # batch-last products (see models.tensors.affine); (P, B, ·) against the members' (P, ·, ·)
            return affine(s, S, affine(a, A, b.unsqueeze(-2).expand(*s.shape[:-1], -1)))
        b = b if b.ndim == 1 else b.unsqueeze(-2)    # (P, n) in a population's stacked model
        return a @ A.mT + s @ S.mT + b

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`predict`."""
        return self.predict(s, a)

    def closed_loop(self, C: torch.Tensor) -> torch.Tensor:
        """R̂ = Ŝ + Â C, the model's Eq. 10, for C of shape (..., m, n)."""
        C = getattr(C, "C", C)
        return self.S + matmul(self.A, C)

    # -- learning ---------------------------------------------------------------------------------------

    def learn(self, s: torch.Tensor, a: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        """One online update from a batch of transitions (s_t, a_t, s_{t+1}), each (B, n) / (B, m) / (B, n).

        Returns:
            the prediction error ξ = s_{t+1} − ŝ_{t+1}, shape (B, n), computed before the update.
        """
        if self.check:
            self._check(s=s, a=a, s_next=s_next)
        if self.impl == "numpy" and self._small(s, a, s_next):
            return self._learn_sgd_numpy(s, a, s_next)
        with torch.no_grad():
            return self._learn_torch(s.detach(), a.detach(), s_next.detach())

    def _learn_torch(self, s: torch.Tensor, a: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        # one body for one learner, (B, ·) batches, and for a population's stacked model, (P, B, ·) batches and a
        # leading P on every buffer (member k is updated from its own rows only, as its single run would be);
        # for one learner every product is batch-last (sᵀ, aᵀ are (n, B) / (m, B); see models.tensors.affine)
        B = s.shape[-2]
        if self.estimator == "rls":
            xi = s_next - self._predict(s, a)
            parts = [a, s] if self.learn_world else [a]
            y = s_next if self.learn_world else s_next - affine(s, self.S)
            ones = torch.ones(*s.shape[:-2], 1, B, dtype=s.dtype, device=s.device)
            Z = torch.cat([*(x.mT for x in parts), ones, y.mT], dim=-2)   # (…, p + n, B): rows x, then y
            p = Z.shape[-2] - self.n_sensors
            G = matmul(Z[..., :p, :], Z.mT)                               # [xᵀx | xᵀy] in one product
            lam = self.forgetting
            self.Rxx.mul_(lam).add_(G[..., :p, :p])
            self.Rxy.mul_(lam).add_(G[..., :p, p:])
            lhs = torch.add(self.Rxx, cached_eye(p, s.dtype, s.device), alpha=self.ridge)
            rhs = torch.add(self.Rxy, self.prior, alpha=self.ridge)
            # Rxx + δ1 is symmetric positive definite for δ > 0: no singularity check (and no host sync) needed
            W = torch.linalg.solve_ex(lhs, rhs)[0] if self.ridge > 0 else torch.linalg.solve(lhs, rhs)
            self._set_weights(W)
        elif self.estimator == "lpz":
            xi = s_next - self._predict(s, a)
            self._learn_lpz(s, a, xi)
        else:
            xi = sgd_learn(TORCH, self.A, self.S, self.b, s, a, s_next, lr=self.lr, learn_world=self.learn_world)
        noise_update(TORCH, self.D, xi, self.noise_rate)
        self.n_updates.add_(1)
        return xi

    def _learn_lpz(self, s: torch.Tensor, a: torch.Tensor, xi: torch.Tensor) -> None:
        """The ``"lpz"`` step (module docstring), batch means before the clips."""
        B, c, d, eps = s.shape[-2], LPZ_CLIP, self.damping, self.lr
        y = a if self.cause_aware == 0 else a + self.cause_aware * (xi @ torch.linalg.pinv(self.A).mT)
        self.A.add_((xi.mT @ y).mul_(eps / B).clamp_(-c, c))
        self.A.add_((d * (self.A_native - self.A) ** 3).clamp_(-c, c))
        self.b.add_((eps * xi.mean(-2) - d * self.b).clamp_(-c, c))
        if self.learn_world:
            self.S.add_(((xi.mT @ s).mul_(eps / B) - 10 * d * self.S).clamp_(-c, c))

    def _small(self, s: torch.Tensor, a: torch.Tensor, s_next: torch.Tensor) -> bool:
        """Whether this batch suits the NumPy implementation: one learner's buffers (also where a caller replaced
        them without choosing again), at most :data:`pitorch.small.SMALL_ROWS` rows on the CPU, of the model's dtype
        and shape."""
        A = self.A
        return (s.ndim == a.ndim == s_next.ndim == A.ndim and (A.ndim == 2 or A.shape[0] == 1)
                and s.shape[-2] <= small.SMALL_ROWS
                and s.dtype == a.dtype == s_next.dtype == A.dtype
                and s.is_cpu and a.is_cpu and s_next.is_cpu)

    def _learn_sgd_numpy(self, s: torch.Tensor, a: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        """:meth:`learn` with the SGD estimator on NumPy's backend, in place on views of the buffers:
        :func:`sgd_learn` and :func:`noise_update`, as on torch's."""
        bufs = self._buffers
        A, S, b, D, count = self._views.get(bufs["A"], bufs["S"], bufs["b"], bufs["D"], bufs["n_updates"])
        sn, an, yn = numpy_view(s), numpy_view(a), numpy_view(s_next)
        stacked = A.ndim == 3   # one member of a stack: its (1, …) buffers and batches
        if stacked:
            A, S, b, D, sn, an, yn = A[0], S[0], b[0], D[0], sn[0], an[0], yn[0]
        xi = sgd_learn(NUMPY, A, S, b, sn, an, yn, lr=self.lr, learn_world=self.learn_world)
        noise_update(NUMPY, D, xi, self.noise_rate)
        count += 1
        # as a torch in-place update would (autograd's checks), all five buffers in one call
        increment_version([bufs[k] for k in ("A", "S", "b", "D", "n_updates")])
        return torch.from_numpy(xi)[None] if stacked else torch.from_numpy(xi)

    def _weights(self) -> torch.Tensor:
        """W = [A S b]ᵀ (S only when ``learn_world``), shape (p, n)."""
        parts = [self.A.mT, self.S.mT] if self.learn_world else [self.A.mT]
        return torch.cat([*parts, self.b.unsqueeze(0)], dim=0)

    def _set_weights(self, W: torch.Tensor) -> None:
        m, n = self.n_motors, self.n_sensors
        self.A.copy_(W[..., :m, :].mT)
        if self.learn_world:
            self.S.copy_(W[..., m:m + n, :].mT)
        self.b.copy_(W[..., -1, :])

    def _check(self, **tensors: torch.Tensor) -> None:
        s = tensors["s"]
        dims = {"s": self.n_sensors, "a": self.n_motors, "s_next": self.n_sensors}
        lead = tuple(self.A.shape[:-2])   # the members of a stacked model: (P,)
        for name, x in tensors.items():
            if not isinstance(x, torch.Tensor) or x.ndim != 2 + len(lead) or tuple(x.shape[:-2]) != lead \
                    or x.shape[-1] != dims[name]:
                shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
                want = ", ".join(map(str, (*lead, "B", dims[name])))
                raise ValueError(f"{name} must have shape ({want}), got {shape}")
            if x.shape[-2] != s.shape[-2]:
                want = ", ".join(map(str, (*lead, s.shape[-2], dims[name])))
                raise ValueError(f"{name} must have shape ({want}) to match s, got {tuple(x.shape)}")
            if x.dtype != self.A.dtype:
                raise ValueError(f"{name} must have the model's dtype {self.A.dtype}, got {x.dtype}")
        for name, x in tensors.items():
            check_finite(x, name)

    def extra_repr(self) -> str:
        return (f"n_sensors={self.n_sensors}, n_motors={self.n_motors}, estimator={self.estimator!r}, "
                f"learn_world={self.learn_world}")
