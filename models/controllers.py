r"""Controllers a = K(s) + θ (Eq. 5): linear a = C s (Eq. 8), rotation C = c U(φ) (Eq. 27, 28), tanh.

All are batch-first modules: ``forward(s)`` maps sensors of shape (B, n) (or (..., n)) to motors (B, m).
Actuator noise θ ~ N(0, D2) is added when ``D2`` is given; it enters the loop as V θ, so the effective noise
is D = D1 + V D2 Vᵀ (Eq. 9). Every draw goes through ``generator``: pass a seeded ``torch.Generator`` to
reproduce a run bit for bit (``None`` uses torch's global generator, reproducible by ``torch.manual_seed``).
"""

from __future__ import annotations

import torch
from torch import nn

from pitorch import small
from pitorch.checks import check_finite, check_spd
from pitorch.oscillator import scaled_rotation
from pitorch.small import Views, numpy_view
from pitorch.xp import NUMPY, TORCH

from .tensors import affine, gaussian, matrix, scalar

__all__ = ["LinearController", "RotationController", "TanhController", "DEPController"]


def _members(generator) -> bool:
    """A list of member generators (a population, :func:`models.tensors.draw_normal`)."""
    return isinstance(generator, (list, tuple)) and len(generator) > 0 and \
        all(isinstance(g, torch.Generator) for g in generator)


class _Controller(nn.Module):
    """Shared parts: sensor/motor counts, the actuator noise θ ~ N(0, D2) (Eq. 5) and its generator."""

    def __init__(self, n_sensors: int, n_motors: int, D2, generator: torch.Generator | None,
                 dtype: torch.dtype, device: torch.device):
        super().__init__()
        self.n_sensors, self.n_motors = n_sensors, n_motors
        self._views = Views()          # NumPy views of C, h for the small path (pitorch.small)
        if generator is not None and not isinstance(generator, torch.Generator) and not _members(generator):
            raise ValueError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        self.generator = generator
        if D2 is None:
            self.register_buffer("D2", None)
            self.register_buffer("D2_cholesky", None)
        else:
            D2 = matrix(D2, "D2", (n_motors, n_motors)).to(dtype=dtype, device=device)
            check_spd(D2, "D2")
            self.register_buffer("D2", D2.clone())
            self.register_buffer("D2_cholesky", torch.linalg.cholesky(D2))

    def _check_s(self, s: torch.Tensor) -> None:
        if not isinstance(s, torch.Tensor) or s.ndim < 1 or s.shape[-1] != self.n_sensors:
            shape = tuple(s.shape) if isinstance(s, torch.Tensor) else type(s).__name__
            raise ValueError(f"s must have shape (B, {self.n_sensors}), got {shape}")

    impl = "torch"
    """How ``forward`` computes outside autograd: ``"numpy"`` (one small learner on the CPU, :mod:`pitorch.small`)
    or ``"torch"``, chosen by :meth:`set_impl`."""

    def set_impl(self, impl: str = "auto") -> None:
        """Choose, once, how ``forward`` computes outside autograd: ``"numpy"`` on views of C and h for one learner
        (C of shape (m, n), or one member (1, m, n)) on the CPU, ``"torch"`` otherwise; ``"auto"`` by
        :func:`pitorch.small.choose` for one row (at construction, after ``.to()`` and when members are stacked).
        The rule is :func:`pitorch.small.resolve`: the training loop passes its choice for the run, and a
        controller without a NumPy form (no C and h) stays torch."""
        C, h = self._parameters.get("C"), self._parameters.get("h")
        has = C is not None and h is not None
        self.__dict__["impl"] = small.resolve(impl, C, "C", "(m, n) or (1, m, n)", has_numpy=has)

    def _apply(self, fn, *args, **kwargs):
        out = super()._apply(fn, *args, **kwargs)
        self.set_impl()   # .to(), .double(), .cuda(): the tensors may have moved
        return out

    def _small(self, s) -> bool:
        """Whether ``forward(s)`` takes the NumPy path: the NumPy implementation chosen, no autograd, and s a small
        CPU batch (at most :data:`pitorch.small.SMALL_ROWS` rows) of C's dtype and shape."""
        if self.impl != "numpy" or not isinstance(s, torch.Tensor) or torch.is_grad_enabled():
            return False
        C = self._parameters["C"]
        return (s.ndim == C.ndim and (C.ndim == 2 or C.shape[0] == 1) and s.dtype == C.dtype
                and s.shape[-1] == C.shape[-1] and s.is_cpu
                and s.shape[-2] <= small.SMALL_ROWS)

    def _small_views(self, s):
        """NumPy views of C, h and s for the small path; one member's (1, …) stack is viewed without its P."""
        C, h = self._views.get(self._parameters["C"], self._parameters["h"])
        x = numpy_view(s)
        return (C[0], h[0], x[0]) if C.ndim == 3 else (C, h, x)

    def _act(self, s: torch.Tensor) -> torch.Tensor:
        """a = tanh(z) (+ θ) with the subclass's pre-activation ``_z``, written once over :mod:`pitorch.xp`: on
        NumPy views for one small robot outside autograd (:meth:`_small`), in torch otherwise."""
        if self._small(s):
            C, h, x = self._small_views(s)
            a = torch.from_numpy(NUMPY.tanh(self._z(NUMPY, x, C, h))).reshape(*s.shape[:-1], C.shape[0])
        else:
            a = torch.tanh(self.pre_activation(s))
        return self._noisy(a)

    def _noisy(self, a: torch.Tensor) -> torch.Tensor:
        if self.D2_cholesky is None:
            return a
        return a + gaussian(tuple(a.shape[:-1]), self.D2_cholesky, self.generator)

    def _affine_noisy(self, s: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
        """C s (+ θ) with the noise added inside the product (:func:`affine`)."""
        if self.D2_cholesky is None or s.ndim not in (2, 3):
            return self._noisy(affine(s, C))
        return affine(s, C, gaussian(tuple(s.shape[:-1]), self.D2_cholesky, self.generator))

    def extra_repr(self) -> str:
        return f"n_sensors={self.n_sensors}, n_motors={self.n_motors}, noise={self.D2 is not None}"


class LinearController(_Controller):
    r"""The linear controller a = C s + θ, θ ~ N(0, D2) (Eq. 5, 8).

    Args:
        C: controller matrix, shape (m, n); becomes the parameter ``C``.
        D2: actuator-noise covariance (m, m), symmetric positive definite, or None for a = C s exactly.
        generator: source of θ (see the module docstring).
        learnable: whether ``C`` requires grad.

    Examples:
        >>> import torch
        >>> ctrl = LinearController(torch.eye(2, dtype=torch.float64))
        >>> ctrl(torch.ones(4, 2, dtype=torch.float64)).shape
        torch.Size([4, 2])
    """

    def __init__(self, C, D2=None, generator: torch.Generator | None = None, learnable: bool = True):
        C = matrix(C, "C")
        super().__init__(C.shape[1], C.shape[0], D2, generator, C.dtype, C.device)
        self.C = nn.Parameter(C.detach().clone(), requires_grad=learnable)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """a = C s (+ θ) for s of shape (B, n); returns (B, m)."""
        self._check_s(s)
        return self._affine_noisy(s, self.C)


class RotationController(_Controller):
    r"""The paper's oscillator controller C = c U(φ) (Eq. 27, 28), n = m = 2; a = C s + θ.

    In the random world (T = 0, V = 1) it makes R = c U(φ) (Eq. 28), in the oscillator world
    R = c U(φ) + w U(ω) (Eq. 32).

    Args:
        c: gain (scalar); becomes the parameter ``c``. |c| < 1 keeps the random world stable.
        phi: rotation angle φ (scalar, radians); becomes the parameter ``phi``.
        learn_c, learn_phi: whether ``c`` resp. ``phi`` require grad.
        D2: actuator-noise covariance (2, 2), or None.
        generator: source of θ.
    """

    def __init__(self, c, phi, learn_c: bool = True, learn_phi: bool = True, D2=None,
                 generator: torch.Generator | None = None):
        c_t = scalar(c, "c", phi if isinstance(phi, torch.Tensor) and phi.is_floating_point() else None)
        phi_t = scalar(phi, "phi", c_t)
        dtype = torch.promote_types(c_t.dtype, phi_t.dtype)
        super().__init__(2, 2, D2, generator, dtype, c_t.device)
        self.c = nn.Parameter(c_t.to(dtype), requires_grad=learn_c)
        self.phi = nn.Parameter(phi_t.to(dtype=dtype, device=c_t.device), requires_grad=learn_phi)

    @property
    def C(self) -> torch.Tensor:
        """C = c U(φ) (Eq. 27, 28), shape (2, 2); differentiable in ``c`` and ``phi``."""
        return scaled_rotation(self.phi, self.c, check=False)   # c, φ (P,) in a population: (P, 2, 2)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """a = c U(φ) s (+ θ) for s of shape (B, 2); returns (B, 2)."""
        self._check_s(s)
        return self._affine_noisy(s, self.C)


class TanhController(_Controller):
    r"""The nonlinear controller a = g(C s + h) + θ with g = tanh (Martius, Der, Ay 2013; docs/rules.md).

    Linearized at z = C s + h it is a linear controller with gain diag(g′(z)) C, so the loop's linear
    response is L = V diag(g′(z)) C + T (the tanh analogue of Eq. 10).

    Args:
        C: controller matrix (m, n); becomes the parameter ``C``.
        h: bias (m,); becomes the parameter ``h`` (default zeros).
        D2: actuator-noise covariance (m, m), added after the tanh (Eq. 5), or None.
        generator: source of θ.
    """

    def __init__(self, C, h=None, D2=None, generator: torch.Generator | None = None):
        C = matrix(C, "C")
        m = C.shape[0]
        super().__init__(C.shape[1], m, D2, generator, C.dtype, C.device)
        if h is None:
            h = torch.zeros(m, dtype=C.dtype, device=C.device)
        else:
            h = torch.as_tensor(h, dtype=C.dtype, device=C.device) if not isinstance(h, torch.Tensor) else h
            if tuple(h.shape) != (m,):
                raise ValueError(f"h must have shape ({m},), got {tuple(h.shape)}")
            check_finite(h, "h")
            h = h.detach().clone().to(dtype=C.dtype, device=C.device)
        self.C = nn.Parameter(C.detach().clone())
        self.h = nn.Parameter(h)
        self.set_impl()

    def pre_activation(self, s: torch.Tensor) -> torch.Tensor:
        """z = C s + h, shape (B, m)."""
        self._check_s(s)
        return self._z(TORCH, s, self.C, self.h)

    @staticmethod
    def _z(xp, s, C, h):
        """z = C s + h over the backend ``xp`` (:mod:`pitorch.xp`); h (P, m) of a population broadcasts over B."""
        return xp.affine(s, C) + (h if h.ndim == 1 else h[..., None, :])

    def derivative(self, s: torch.Tensor) -> torch.Tensor:
        """g′(z) = 1 − tanh²(z) at z = C s + h, shape (B, m)."""
        return 1 - torch.tanh(self.pre_activation(s)) ** 2

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """a = tanh(C s + h) (+ θ) for s of shape (B, n); returns (B, m)."""
        return self._act(s)


class DEPController(_Controller):
    r"""The controller of differential extrinsic plasticity (Der & Martius 2015): a = tanh(κ q / ‖q‖ + h) + θ,
    q = C s, with ‖q‖ the Euclidean norm over the motors of each batch row (+ δ = 1e-12).

    The pre-activation has norm κ whatever the scale of C, so only C's direction and the relative size of its
    rows matter; :class:`pitorch.optim.DEP` recomputes C every step. With C = 0 (before DEP has seen any
    motion) a = tanh(h).

    Args:
        C: controller matrix (m, n); becomes the parameter ``C`` (written by DEP, not by gradients).
        h: bias (m,); becomes the parameter ``h`` (default zeros).
        kappa: κ > 0 (default 10).
        D2: actuator-noise covariance (m, m), or None. generator: source of θ.
    """

    REGULARIZATION = 1e-12

    def __init__(self, C, h=None, kappa: float = 10.0, D2=None, generator: torch.Generator | None = None):
        C = matrix(C, "C")
        m = C.shape[0]
        super().__init__(C.shape[1], m, D2, generator, C.dtype, C.device)
        if isinstance(kappa, bool) or not isinstance(kappa, (int, float)) or not 0 < kappa < float("inf"):
            raise ValueError(f"kappa must be a finite number > 0, got {kappa!r}")
        self.kappa = float(kappa)
        h = torch.zeros(m, dtype=C.dtype, device=C.device) if h is None else \
            matrix(torch.as_tensor(h, dtype=C.dtype).reshape(1, -1), "h", (1, m))[0]
        self.C = nn.Parameter(C.detach().clone(), requires_grad=False)
        self.h = nn.Parameter(h.detach().clone().to(device=C.device), requires_grad=False)
        self.set_impl()

    def pre_activation(self, s: torch.Tensor) -> torch.Tensor:
        """z = κ q / (‖q‖ + δ) + h with q = C s, shape (B, m)."""
        self._check_s(s)
        return self._z(TORCH, s, self.C, self.h)

    def _z(self, xp, s, C, h):
        """z = κ q / (‖q‖ + δ) + h over the backend ``xp``; h (P, m) of a population broadcasts over B."""
        q = xp.affine(s, C)
        return q * (self.kappa / (xp.row_norm(q) + self.REGULARIZATION)) + (h if h.ndim == 1 else h[..., None, :])

    def gain(self, s: torch.Tensor) -> torch.Tensor:
        r"""The batch-mean linear response ∂a/∂s = diag(g′(z)) κ/‖q‖ (1 − q̂ q̂ᵀ) C, shape (m, n)."""
        self._check_s(s)
        q = affine(s, self.C)
        norm = torch.linalg.vector_norm(q, dim=-1, keepdim=True) + self.REGULARIZATION
        qh = q / norm
        gp = 1 - torch.tanh(self.pre_activation(s)) ** 2
        eye = torch.eye(self.n_motors, dtype=q.dtype, device=q.device)
        J = (gp * self.kappa / norm).unsqueeze(-1) * (eye - qh.unsqueeze(-1) * qh.unsqueeze(-2))
        return (J @ self.C.unsqueeze(-3)).mean(-3)   # the mean over the batch (of each member)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """a = tanh(κ q/‖q‖ + h) (+ θ) for s of shape (B, n); returns (B, m)."""
        return self._act(s)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", kappa={self.kappa}"
