r"""Worlds s_{t+1} = T s_t + V a_t + ξ, ξ ~ N(0, D1) (Eq. 4, 8): the linear world, its presets, a ring chain.

With the controller a = C s + θ, θ ~ N(0, D2) the sensor process is s_{t+1} = R s_t + ξ' with R = T + V C
(Eq. 10) and ξ' ~ N(0, D), D = D1 + V D2 Vᵀ (Eq. 9); its stationary covariance is ``pitorch.lyapunov(R, D)``.
A world simulates B independent copies of the loop at once (batch first, s of shape (B, n)). The batches it
returns are stored batch-last in memory ((B, n) views of (n, B) tensors): products with small matrices are
several times faster that way on a CPU (see :func:`models.tensors.affine`); to torch code they are
ordinary (B, n) tensors.
"""

from __future__ import annotations

import torch
from torch import nn

from pitorch.checks import check_finite, check_spd
from pitorch.oscillator import anisotropic_noise, rotation

from .tensors import affine, gaussian, matrix, scalar

__all__ = ["LinearWorld", "ChainWorld"]


def _check_batch(batch) -> int:
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
    return batch


def _check_rows(x, name: str, shape: tuple[int, ...], dtype: torch.dtype,
                device: torch.device) -> torch.Tensor:
    """A batch tensor of exactly ``shape``, the world's dtype and device, finite."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a tensor of shape {shape}, got {type(x).__name__}")
    if tuple(x.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")
    if x.dtype != dtype:
        raise ValueError(f"{name} must have the world's dtype {dtype}, got {x.dtype}")
    if x.device != device:
        raise ValueError(f"{name} must be on the world's device {device}, got {x.device}")
    check_finite(x, name)
    return x


class LinearWorld(nn.Module):
    r"""The linear world s_{t+1} = T s_t + V a_t + ξ, ξ ~ N(0, D1) (Eq. 8), B copies at once.

    The true T, V, D1 are buffers (``.T``, ``.V``, ``.D1``); they feed only diagnostics such as the true PI,
    the controller learns on a forward model. The noise is drawn through a Cholesky factor of D1 computed
    once (``D1`` is fixed after construction).

    Args:
        T: world matrix (n, n).
        V: motor response (n, m); its n rows must match T.
        D1: world-noise covariance (n, n), symmetric positive definite.
        batch: number B ≥ 1 of independent copies.
        generator: source of ξ; a seeded ``torch.Generator`` reproduces a run bit for bit (``None``: torch's
            global generator).
        check: validate the shapes and finiteness of what ``step`` and ``reset`` get (turn off in hot loops
            on a GPU: each check synchronizes).

    Examples:
        >>> import torch
        >>> world = LinearWorld.random(batch=3, generator=torch.Generator().manual_seed(0))
        >>> s = world.reset()
        >>> world.step(torch.zeros(3, 2, dtype=torch.float64)).shape
        torch.Size([3, 2])
    """

    def __init__(self, T, V, D1, batch: int = 1, generator: torch.Generator | None = None, *,
                 check: bool = True):
        super().__init__()
        T = matrix(T, "T", square=True)
        n = T.shape[0]
        V = matrix(V, "V")
        if V.shape[0] != n:
            raise ValueError(f"V must have n = {n} rows to match T of shape {tuple(T.shape)}, got shape "
                             f"{tuple(V.shape)}")
        D1 = matrix(D1, "D1", square=True)
        if tuple(D1.shape) != (n, n):
            raise ValueError(f"D1 must have shape ({n}, {n}) to match T, got {tuple(D1.shape)}")
        if len({T.device, V.device, D1.device}) != 1:
            raise ValueError(f"T, V and D1 must be on one device, got {T.device}, {V.device}, {D1.device}")
        dtype = torch.promote_types(torch.promote_types(T.dtype, V.dtype), D1.dtype)
        T, V, D1 = (x.detach().to(dtype).clone() for x in (T, V, D1))
        check_spd(D1, "D1")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        self.batch = _check_batch(batch)
        self.n_sensors, self.n_motors = n, V.shape[1]
        self.generator = generator
        self.check = bool(check)
        self.register_buffer("T", T)
        self.register_buffer("V", V)
        self.register_buffer("D1", D1)
        self.register_buffer("D1_cholesky", torch.linalg.cholesky(D1))
        # batch-last in memory, like every state step() returns (see models.tensors.affine): a resumed run computes
        # with the same layouts, hence the same rounding, as an uninterrupted one
        self.register_buffer("state", torch.zeros(n, self.batch, dtype=dtype, device=T.device).mT)

    # -- simulation -------------------------------------------------------------------------------------

    def sample_noise(self) -> torch.Tensor:
        """One draw ξ ~ N(0, D1) per copy, shape (B, n); (P, B, n) for a population's stacked world."""
        members = getattr(self, "members", None)
        shape = (self.batch,) if members is None else (members, self.batch)
        return gaussian(shape, self.D1_cholesky, self.generator)

    def reset(self, s: torch.Tensor | None = None) -> torch.Tensor:
        """Start every copy afresh and return the state, shape (B, n).

        Args:
            s: the initial state (B, n); default a draw of the noise, s_0 = ξ ~ N(0, D1) (the state one step
                after s = 0 with a = 0). Until the first ``reset`` the state is zero.
        """
        if s is None:
            self.state = self.sample_noise()
        else:
            if self.check:
                lead = (self.batch,) if getattr(self, "members", None) is None else (self.members, self.batch)
                _check_rows(s, "s", (*lead, self.n_sensors), self.T.dtype, self.T.device)
            self.state = torch.empty_like(s.mT, memory_format=torch.contiguous_format).copy_(s.detach().mT).mT
        return self.state

    def step(self, a: torch.Tensor, s: torch.Tensor | None = None) -> torch.Tensor:
        r"""s_{t+1} = T s_t + V a_t + ξ (Eq. 8); stores and returns s_{t+1}, shape (B, n).

        Args:
            a: motor values a_t, shape (B, m).
            s: the state s_t to step from, shape (B, n); default the current ``state``. The result is
                differentiable in ``a`` and ``s``; the stored ``state`` is detached.
        """
        s = self.state if s is None else s
        if self.check:
            lead = (self.batch,) if getattr(self, "members", None) is None else (self.members, self.batch)
            _check_rows(a, "a", (*lead, self.n_motors), self.T.dtype, self.T.device)
            _check_rows(s, "s", (*lead, self.n_sensors), self.T.dtype, self.T.device)
        # (T sᵀ + V aᵀ + ξᵀ)ᵀ, accumulated into the noise draw: batch-last products (see models.tensors.affine)
        s_next = affine(a, self.V, affine(s, self.T, self.sample_noise()))
        self.state = s_next.detach()
        return s_next

    def forward(self, a: torch.Tensor, s: torch.Tensor | None = None) -> torch.Tensor:
        """Same as :meth:`step`."""
        return self.step(a, s)

    # -- the linear-loop quantities (Eq. 9, 10) ---------------------------------------------------------

    def closed_loop(self, C) -> torch.Tensor:
        """R = T + V C (Eq. 10) for C (..., m, n) or a controller with ``.C``; returns (..., n, n)."""
        C = getattr(C, "C", C)
        m, n = self.n_motors, self.n_sensors
        if not isinstance(C, torch.Tensor) or C.ndim < 2 or tuple(C.shape[-2:]) != (m, n):
            shape = tuple(C.shape) if isinstance(C, torch.Tensor) else type(C).__name__
            raise ValueError(f"C must have shape (..., {m}, {n}), got {shape}")
        return self.T + self.V @ C

    def noise_covariance(self, D2: torch.Tensor | None = None) -> torch.Tensor:
        """D = D1 + V D2 Vᵀ (Eq. 9), the effective noise of the loop with actuator noise θ ~ N(0, D2)."""
        if D2 is None:
            return self.D1.clone()
        m = self.n_motors
        if not isinstance(D2, torch.Tensor) or tuple(D2.shape[-2:]) != (m, m):
            shape = tuple(D2.shape) if isinstance(D2, torch.Tensor) else type(D2).__name__
            raise ValueError(f"D2 must have shape ({m}, {m}), got {shape}")
        return self.D1 + self.V @ D2 @ self.V.mT

    def extra_repr(self) -> str:
        return f"n_sensors={self.n_sensors}, n_motors={self.n_motors}, batch={self.batch}"

    # -- the paper's presets ----------------------------------------------------------------------------

    @classmethod
    def random(cls, n: int = 2, m=0.0, sigma2=1.0, batch: int = 1, generator: torch.Generator | None = None,
               *, check: bool = True) -> LinearWorld:
        r"""The random world T = 0, V = 1 ("Controlling a random world", before Eq. 27), so R = C (Eq. 28).

        Args:
            n: sensors = motors.
            m: noise anisotropy |m| < 1, D1 = σ² diag(1 − m, 1 + m); only for n = 2 (m = 0: D1 = σ² 1).
            sigma2: noise level σ² > 0.
            batch, generator, check: as in :class:`LinearWorld`.
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be an integer >= 1, got {n!r}")
        D1 = _noise(n, m, sigma2)
        T, V = torch.zeros(n, n, dtype=D1.dtype), torch.eye(n, dtype=D1.dtype)
        return LinearWorld(T, V, D1, batch=batch, generator=generator, check=check)

    @classmethod
    def oscillator(cls, w, omega, m=0.0, sigma2=1.0, V=None, batch: int = 1,
                   generator: torch.Generator | None = None, *, check: bool = True) -> LinearWorld:
        r"""The oscillator world T = w U(ω) (Eq. 32, U from Eq. 27), n = m = 2.

        With C = c U(φ) and V = 1 the loop is R = c U(φ) + w U(ω) (Eq. 32), resonant at φ = ω (Eq. 34).

        Args:
            w: damping of the world's own oscillation (|w| < 1 for a stable world).
            omega: its angle per step ω (radians).
            m, sigma2: noise D1 = σ² diag(1 − m, 1 + m), |m| < 1, σ² > 0.
            V: motor response (2, m) (default the identity, as in the paper).
            batch, generator, check: as in :class:`LinearWorld`.
        """
        w_t = scalar(w, "w")
        omega_t = scalar(omega, "omega", w_t)
        T = w_t * rotation(omega_t)
        D1 = _noise(2, m, sigma2).to(T.dtype)
        V = torch.eye(2, dtype=T.dtype) if V is None else V
        return LinearWorld(T, V, D1, batch=batch, generator=generator, check=check)


def _noise(n: int, m, sigma2) -> torch.Tensor:
    if n == 2:
        return anisotropic_noise(m, sigma2)
    if float(scalar(m, "m")) != 0.0:
        raise ValueError(f"m (the noise anisotropy diag(1 - m, 1 + m)) is defined for n = 2 only, got "
                         f"m = {m} with n = {n}")
    s2 = scalar(sigma2, "sigma2")
    if not bool(s2 > 0):
        raise ValueError(f"sigma2 must be > 0, got {sigma2}")
    return s2 * torch.eye(n, dtype=s2.dtype)


class ChainWorld(LinearWorld):
    r"""Sensors on a ring: x_i ← k x_i + (1 − k) a_i + q x_{i+1} + σ ξ_i (indices mod n), ξ_i ~ N(0, 1).

    Each sensor follows its own motor with inertia k and is pulled by its neighbour with coupling q, so the
    modes of the ring (the Fourier modes of the shift P) are latent in the world. It is linear in (x, a), a
    :class:`LinearWorld` with T = k 1 + q P ((P x)_i = x_{i+1}), V = (1 − k) 1, D1 = σ² 1 (Eq. 8). The
    eigenvalues of T are k + q e^{2πij/n}; the defaults (k = 0.5, q = 0.3, σ = 0.05) make the world alone
    stable (k + |q| = 0.8 < 1), while a controller of gain g has R = k 1 + q P + (1 − k) g near s = 0: a tanh
    controller with g > 0.4 excites the slowest mode first and then saturates.

    Args:
        n: number of sensors = motors, n ≥ 2.
        batch, generator: as in :class:`LinearWorld`.
        inertia: k, 0 ≤ k < 1 (k = 1 would cut the motors off).
        coupling: q, any finite number (|q| < 1 − k keeps the world alone stable).
        noise: σ > 0, the standard deviation of each sensor's noise.
    """

    def __init__(self, n: int, batch: int = 1, generator: torch.Generator | None = None,
                 inertia: float = 0.5, coupling: float = 0.3, noise: float = 0.05, *, check: bool = True):
        if isinstance(n, bool) or not isinstance(n, int) or n < 2:
            raise ValueError(f"n must be an integer >= 2 (a ring), got {n!r}")
        k, q, sigma = (float(scalar(x, name)) for x, name in
                       ((inertia, "inertia"), (coupling, "coupling"), (noise, "noise")))
        if not 0 <= k < 1:
            raise ValueError(f"inertia must satisfy 0 <= inertia < 1, got {inertia}")
        if not sigma > 0:
            raise ValueError(f"noise must be > 0, got {noise}")
        eye = torch.eye(n, dtype=torch.float64)
        shift = torch.roll(eye, shifts=1, dims=1)  # (P x)_i = x_{i+1 mod n}
        super().__init__(k * eye + q * shift, (1 - k) * eye, sigma**2 * eye, batch=batch, generator=generator,
                         check=check)
        self.inertia, self.coupling, self.noise_std = k, q, sigma

    member_attributes = ("inertia", "coupling", "noise_std")
    """Plain attributes that may differ between the members of a population (they only describe the
    matrices); a stacked world holds the tuple of the members' values."""

    def extra_repr(self) -> str:
        return (f"{super().extra_repr()}, inertia={self.inertia}, coupling={self.coupling}, "
                f"noise={self.noise_std}")

