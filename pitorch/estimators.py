r"""Predictive information from samples: the Gaussian plug-in and the KSG k-nearest-neighbour estimates.

Each estimator takes a sensor stream and estimates I(S_{t+τ}; S_t) in nats, the predictive information of the
stationary sensor process (Eq. 7 for τ = 1). For the linear loop s_{t+1} = R s_t + ξ, ξ ~ N(0, D) its closed
form is Eq. 18 (τ = 1) and Eq. 55 (any τ), :func:`pitorch.predictive_information`; these estimators are what
one measures on a real or nonlinear loop, where no closed form exists.

* :func:`gaussian_pi`: the plug-in Gaussian estimate from the sample covariances of x = s_t and y = s_{t+τ},

  .. math::
      \hat I = \tfrac12\ln|\hat\Sigma_x| + \tfrac12\ln|\hat\Sigma_y| - \tfrac12\ln|\hat\Sigma_{xy}|
             = -\tfrac12 \ln\bigl|\mathbb 1 - \hat W \hat W^\top\bigr|,
      \qquad \hat W = \hat L_x^{-1} \hat\Sigma_{x,y} \hat L_y^{-\top},

  with Σ̂_xy the 2n × 2n joint covariance and L̂ Cholesky factors. Ŵ is the sample version of the whitened
  operator of Eq. 26 / 57 and its singular values are the canonical correlations of x and y, so this is the
  sample counterpart of Eq. 56. Consistent for Gaussian processes; for nonlinear loops it sees only the
  linear (second-moment) dependence.
* :func:`ksg_pi`: the Kraskov–Stögbauer–Grassberger estimator (A. Kraskov, H. Stögbauer, P. Grassberger,
  "Estimating mutual information", Phys. Rev. E 69, 066138 (2004), algorithm 1, Eq. 8 there) with the
  max-norm; it needs no Gaussian assumption.
(The streaming estimate a training loop keeps, :class:`pitorch.online.OnlineGaussianPI`, lives in
:mod:`pitorch.online`.)

Pooling: samples of shape (T, n) are one trajectory; samples of shape (T, B, n) are B independent
trajectories of the same stationary process (time first, batch second, as a loop produces them when its
(B, n) sensor batches are stacked). The estimate is then the one from the N = (T − τ)·B pairs
(s^b_t, s^b_{t+τ}), t < T − τ, pooled into one sample: pairs never straddle two trajectories (so it is *not*
the estimate of the reshaped (T·B, n) series), and means are pooled too. A (T, 1, n) input gives exactly
the (T, n) estimate.

Both functions return a 0-dimensional float64 tensor (on the device of a tensor input, else the CPU).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .checks import check_finite
from .checks import check_int as _check_int

__all__ = ["gaussian_pi", "ksg_pi", "gaussian_mi_from_cov"]


def _as_samples(samples) -> torch.Tensor:
    """Validate ``samples`` ((T, n) or (T, B, n)) and return it detached as (T, B, n)."""
    if not isinstance(samples, torch.Tensor):
        try:
            samples = torch.as_tensor(np.asarray(samples))
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"samples must be a tensor or array of floats, got {type(samples).__name__}") \
                from exc
    if not samples.is_floating_point():
        raise ValueError(f"samples must have a floating dtype (float32 or float64), got {samples.dtype}")
    if samples.ndim not in (2, 3) or 0 in samples.shape[1:]:
        raise ValueError(f"samples must have shape (T, n) or (T, B, n) with n, B >= 1, got shape "
                         f"{tuple(samples.shape)}")
    samples = samples.detach()
    return samples.unsqueeze(1) if samples.ndim == 2 else samples


def _lagged_pairs(samples: torch.Tensor, tau: int, min_pairs: int, why: str):
    """The pooled pairs x = s_t, y = s_{t+τ} of (T, B, n) samples, each (N, n), N = (T − τ)·B >= min_pairs."""
    T, B, n = samples.shape
    pairs = max(T - tau, 0) * B
    if pairs < min_pairs:
        need = tau + math.ceil(min_pairs / B)
        raise ValueError(f"samples must have at least {need} time steps for tau={tau}, got {T} ({why} needs "
                         f"N >= {min_pairs} pairs (s_t, s_t+tau); B = {B} trajectories of T time steps give "
                         f"N = (T - tau) * B = {pairs})")
    check_finite(samples, "samples")
    return samples[:-tau].reshape(-1, n), samples[tau:].reshape(-1, n)


def gaussian_mi_from_cov(cxx: torch.Tensor, cyy: torch.Tensor, cxy: torch.Tensor):
    """−½ ln|1 − W Wᵀ| with W = Lx⁻¹ Σ_xy Ly⁻ᵀ; returns (mi, ok) without host synchronisation.

    Only ``cholesky_ex`` and triangular solves (no LAPACK error checks, so nothing waits for the device).
    ``ok`` is False where a marginal covariance is not positive definite (mi is then 0, a placeholder). A
    singular joint covariance with regular marginals (an exact linear relation) gives +inf.
    """
    Lx, ix = torch.linalg.cholesky_ex(cxx)
    Ly, iy = torch.linalg.cholesky_ex(cyy)
    ok = (ix == 0) & (iy == 0)
    okm = ok[..., None, None]   # per matrix of a batch
    Lx = torch.where(okm, Lx, torch.eye(cxx.shape[-1], dtype=cxx.dtype, device=cxx.device))
    Ly = torch.where(okm, Ly, torch.eye(cyy.shape[-1], dtype=cyy.dtype, device=cyy.device))
    W = torch.linalg.solve_triangular(Lx, cxy, upper=False)
    W = torch.linalg.solve_triangular(Ly, W.mT, upper=False).mT
    W = torch.where((ok & torch.isfinite(W).all(-1).all(-1))[..., None, None], W, torch.zeros_like(W))
    M = torch.eye(W.shape[-2], dtype=W.dtype, device=W.device) - W @ W.mT
    L, info = torch.linalg.cholesky_ex(0.5 * (M + M.mT))
    mi = -torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    mi = torch.where(info == 0, mi, torch.full_like(mi, math.inf))
    return torch.where(ok, mi, torch.zeros_like(mi)), ok


def _cov_blocks(x: torch.Tensor, y: torch.Tensor):
    xc = x - x.mean(0)
    yc = y - y.mean(0)
    N = x.shape[0]
    return xc.mT @ xc / N, yc.mT @ yc / N, xc.mT @ yc / N


def gaussian_pi(samples, tau: int = 1) -> torch.Tensor:
    r"""Plug-in Gaussian estimate of the predictive information I(S_{t+τ}; S_t), in nats.

    .. math::
        \hat I = \tfrac12\ln|\hat\Sigma_x| + \tfrac12\ln|\hat\Sigma_y| - \tfrac12\ln|\hat\Sigma_{xy}|

    from the sample covariances of x = s_t, y = s_{t+τ} and of the joint (x, y) (means removed), computed in
    the equivalent form −½ ln|1 − Ŵ Ŵᵀ| (module docstring; the sample version of Eq. 56) from Cholesky
    factors. For the linear Gaussian loop it converges to the closed form of Eq. 18 (τ = 1) and
    Eq. 55 (:func:`pitorch.predictive_information`); the PI itself is defined in Eq. 7.

    Args:
        samples: sensor values, a tensor or array of shape (T, n) (one trajectory) or (T, B, n)
            (B independent trajectories of one stationary process, pooled: the estimate uses the
            (T − τ)·B within-trajectory pairs and their pooled means; see the module docstring).
            float32 or float64; the estimate is computed in float64.
        tau: time lag τ ≥ 1 (default 1).

    Returns:
        0-dimensional float64 tensor on the device of ``samples``. Not meant to be differentiated. It is
        +inf when s_{t+τ} is (numerically) an exact linear function of s_t (singular joint covariance).

    Raises:
        ValueError: samples not floating, not finite, of the wrong shape, or with fewer than N = 2n + 1
            pairs (T < tau + (2n + 1) / B time steps), which a nonsingular 2n × 2n joint covariance needs;
            a marginal covariance is singular (a constant sensor or linearly dependent sensors); tau not an
            integer >= 1.

    Examples:
        >>> import torch, pitorch
        >>> from pitorch.estimators import gaussian_pi
        >>> g = torch.Generator().manual_seed(0)
        >>> R = 0.9 * pitorch.rotation(torch.tensor(torch.pi / 2, dtype=torch.float64))
        >>> D = torch.diag(torch.tensor([0.2, 1.8], dtype=torch.float64))
        >>> s, xi = torch.zeros(256, 2, dtype=torch.float64), D.sqrt()
        >>> traj = []
        >>> for _ in range(600):
        ...     s = s @ R.mT + torch.randn(256, 2, dtype=torch.float64, generator=g) @ xi
        ...     traj.append(s)
        >>> est = gaussian_pi(torch.stack(traj[100:]))  # (500, 256, 2): pooled over B
        >>> exact = pitorch.predictive_information(R, D)  # 2.168 nats (Eq. 18)
        >>> bool(abs(est - exact) < 0.02)
        True
    """
    tau = _check_int(tau, "tau")
    samples = _as_samples(samples)
    n = samples.shape[-1]
    x, y = _lagged_pairs(samples, tau, 2 * n + 1, f"the Gaussian estimate for n = {n} sensors (a nonsingular "
                                                   f"{2 * n} x {2 * n} joint covariance)")
    x, y = x.to(torch.float64), y.to(torch.float64)
    mi, ok = gaussian_mi_from_cov(*_cov_blocks(x, y))
    if not bool(ok):
        raise ValueError("samples have a singular covariance (a constant sensor, or sensors that are linearly "
                         "dependent): the Gaussian predictive information is undefined")
    return mi


def ksg_pi(samples, k: int = 4, tau: int = 1, *, standardize: bool = True, workers: int = 1) -> torch.Tensor:
    r"""Kraskov–Stögbauer–Grassberger estimate of the predictive information I(S_{t+τ}; S_t), in nats.

    Kraskov, Stögbauer, Grassberger (2004), "Estimating mutual information", Phys. Rev. E 69, 066138,
    algorithm 1 (their Eq. 8), with the max-norm:

    .. math::
        \hat I = \psi(k) + \psi(N) - \bigl\langle \psi(n_x + 1) + \psi(n_y + 1) \bigr\rangle,

    where for each pair i, ε_i is the max-norm distance to its k-th nearest neighbour in the joint space
    z = (x, y), x = s_t, y = s_{t+τ}, and n_x(i), n_y(i) count the other points strictly closer than ε_i in
    each marginal space (max-norm there too). Needs no Gaussian assumption; for the linear Gaussian loop it
    converges to Eq. 18 / 55 (:func:`pitorch.predictive_information`), the PI of Eq. 7.

    Accuracy (k = 4, N = 20000 pairs, linear Gaussian loops, measured against :func:`gaussian_pi` on the
    same data): bias between −0.02 and +0.013 nats (the paper's oscillator, 2.17 nats at τ = 1: +0.001;
    τ = 2: +0.012; a 3-d non-normal loop: −0.018 / −0.004), standard deviation 0.01-0.025 nats depending on
    how correlated neighbouring pairs are. Independent samples give 0.003 ± 0.003 (the estimate can be
    negative; it is not clipped); a deterministic relation gives a large value growing like ln N (7.1 for
    y = 2x + 1, N = 5000). Samples close in time are not excluded from the neighbour search (no Theiler
    window). The search uses scipy's cKDTree on the CPU, O(N log N): about 0.3 s for N = 20000 in 4 joint
    dimensions, 1 s in 6.

    Args:
        samples: tensor or array of shape (T, n) or (T, B, n), pooled over B as in :func:`gaussian_pi`.
        k: number of neighbours, 1 <= k < N (default 4; larger k: less variance, more bias).
        tau: time lag τ ≥ 1 (default 1).
        standardize: scale each coordinate of x and of y to unit (pooled) standard deviation before the
            search (default True). MI is invariant under this; it keeps the max-norm balls from being
            dominated by the widest sensor (customary; scikit-learn does the same).
        workers: threads for the cKDTree queries (-1: all cores; default 1).

    Returns:
        0-dimensional float64 tensor (on the device of a tensor input, else the CPU).

    Raises:
        ValueError: samples not floating, not finite, of the wrong shape, with fewer than 2 pairs, or with
            k + 1 identical pairs (ε_i = 0: the estimator assumes continuous data; add small noise to
            discrete data); a sensor that is constant (with ``standardize``); tau or k out of range.
    """
    tau = _check_int(tau, "tau")
    k = _check_int(k, "k")
    x, y = _lagged_pairs(_as_samples(samples), tau, 2, "the KSG estimate")
    device = x.device
    N = x.shape[0]
    if k >= N:
        raise ValueError(f"k must be smaller than the number of pairs (s_t, s_t+tau), N = {N}, got k={k}")
    x = x.cpu().to(torch.float64).numpy()
    y = y.cpu().to(torch.float64).numpy()
    if standardize:
        sx, sy = x.std(0), y.std(0)
        if not ((sx > 0).all() and (sy > 0).all()):
            raise ValueError("samples have a constant sensor: its standard deviation is 0, so it cannot be "
                             "standardized (drop it, or pass standardize=False)")
        x, y = x / sx, y / sy
    from scipy.spatial import cKDTree  # here, not at import: SciPy's spatial module costs 0.3 s of every start-up
    from scipy.special import digamma

    joint = np.concatenate([x, y], axis=1)
    dist, _ = cKDTree(joint).query(joint, k=[k + 1], p=np.inf, workers=workers)  # k+1: the point itself
    eps = dist[:, 0]
    if not (eps > 0).all():
        raise ValueError(f"samples contain {int((eps == 0).sum())} pairs (s_t, s_t+tau) with at least k={k} exact "
                         f"duplicates: the KSG estimator assumes continuous data (add small noise)")
    radius = np.nextafter(eps, 0)  # strictly closer than ε_i
    nx = cKDTree(x).query_ball_point(x, radius, p=np.inf, return_length=True, workers=workers) - 1
    ny = cKDTree(y).query_ball_point(y, radius, p=np.inf, return_length=True, workers=workers) - 1
    mi = digamma(k) + digamma(N) - np.mean(digamma(nx + 1) + digamma(ny + 1))
    return torch.tensor(float(mi), dtype=torch.float64, device=device)
