"""One step of the TiPI rule as a plain function (:func:`tipi_update`), with its constants, for the optimizer
:class:`pitorch.optim.TiPI` (Martius, Der, Ay 2013; LpzRobots' ``pimax.cpp``; docs/rules.md, "TiPI")."""

from __future__ import annotations

import math

import torch

from ..members import per_member

__all__ = ["tipi_update", "g_prime", "G_PRIME_OFFSET", "SIGMA_INIT", "SIGMA_REGULARIZATION", "RATE_SCALE"]

G_PRIME_OFFSET = 1.05
"""g′(z) is taken as 1.05 − tanh²(z) (LpzRobots' regularized derivative, kept away from zero)."""

SIGMA_INIT = 0.01
"""Σ₀ = 0.01 · 1, the initial running covariance of δs."""

SIGMA_REGULARIZATION = 1e-4
"""λ of δu₁ = (Σ + λ 1)⁻¹ δs_t."""

RATE_SCALE = 100.0
"""The learning rate enters as ε_C / (100 (τ − 1)) (LpzRobots' normalization)."""


def g_prime(z: torch.Tensor) -> torch.Tensor:
    """The regularized derivative of tanh used by the rule: 1.05 − tanh²(z) (never below 0.05)."""
    return G_PRIME_OFFSET - torch.tanh(z) ** 2


def _clip(x: torch.Tensor, r: float) -> torch.Tensor:
    """clip_r: each element to [−r, r] (r may be inf: no clipping)."""
    return x if math.isinf(r) else x.clamp(-r, r)


def _check_buffer(x, name: str, shape: tuple[int | None, ...]) -> torch.Tensor:
    if not isinstance(x, torch.Tensor) or x.ndim != len(shape) or any(
            want is not None and got != want for got, want in zip(x.shape, shape, strict=True)):
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        want = tuple("?" if w is None else w for w in shape)
        raise ValueError(f"{name} must be a tensor of shape {want}, got {got}")
    return x


def tipi_update(C: torch.Tensor, h: torch.Tensor, A: torch.Tensor, S: torch.Tensor, s: torch.Tensor,
                a: torch.Tensor, z: torch.Tensor, xi: torch.Tensor, Sigma: torch.Tensor, *, lr: float = 0.1,
                sense: float = 1.0, damping: float = 1e-5, native: float = 1.2, metric: bool = True,
                cov_rate: float = 0.01, bias_factor: float = 1.0, clip_C: float = 0.015, clip_h: float = 0.05,
                clip_damp: float = 0.05, clip_delta: float = 0.1):
    r"""One step of the TiPI rule (docs/rules.md, "TiPI", steps 1-6): returns (ΔC, Δh, new Σ, δs_t).

    The buffers are indexed by the lag: ``s[l]`` is s_{t−l}, for l = 0 … τ−1, and τ is their length. With
    g′ = 1.05 − tanh²(z), L_{t−l} = A diag(g′(z_{t−l})) C + S and ⟨·⟩ the mean over the batch of B robots:

    .. math::
        \begin{aligned}
        &\delta s_{t-\tau} = 0, \quad \delta s_{t-l} = L_{t-l-1}\,\delta s_{t-l-1} + \xi_{t-l}
            \;(l = \tau-1 \ldots 0), \quad \delta s_t \leftarrow \operatorname{clip}_{0.1}(\delta s_t) \\
        &\Sigma \leftarrow \Sigma + \varepsilon_\Sigma\,(\langle \delta s_t \delta s_t^\top \rangle - \Sigma), \quad
            \delta u_1 = (\Sigma + 10^{-4}\,\mathbb 1)^{-1} \delta s_t, \quad
            \delta u_l = L_{t-l}^\top \delta u_{l-1} \;(l = 2 \ldots \tau-1) \\
        &\mu = g'_{t-l} \odot A^\top \delta u_l, \quad \rho = 2\alpha\, (C\,\delta s_{t-l}) \odot \mu, \quad
            m = 1/g'^2_{t-l} \;(\text{or } 1) \\
        &\Delta C = \sum_{l=1}^{\tau-1} \operatorname{clip}_{0.015}\Big(\tfrac{\varepsilon}{100(\tau-1)}
            \big\langle \operatorname{diag}(m)\,(\mu\,\delta s_{t-l}^\top - (\rho \odot a_{t-l})\, s_{t-l}^\top)
            \big\rangle\Big)
            + \operatorname{clip}_{0.05}\big(d\,(C_\text{native} - C - \Delta C_\text{learn})^{\circ 3}\big) \\
        &\Delta h = \sum_{l=1}^{\tau-1} \operatorname{clip}_{0.05}\Big(-\tfrac{\varepsilon}{100(\tau-1)}\, f_h\,
            \big\langle m \odot \rho \odot a_{t-l} \big\rangle\Big)
        \end{aligned}

    Index conventions (how the ambiguities of the published rule are resolved):

    * at lag l the rule takes a, s and g′ at time t−l, with ``a[l]`` the action emitted then and
      g′_{t−l} = g′(``z[l]``). :class:`TiPI` buffers z as LpzRobots' ``pimax.cpp`` does (its ``gs_buffer``):
      z_{t−l} = C s_{t−l} + h with the C, h of step t−l+1, the step after a_{t−l} was emitted, so that lag 1
      is taken with the current C, h (pimax.cpp recomputes tanh(C s_{t−1} + h) at every step) and a later lag
      keeps the value of the step at which it was lag 1. ``s[0]``, ``a[0]`` and ``z[0]`` are not used (ξ_t in
      ``xi[0]`` already carries s_t).
    * every L is formed from the *current* A, S, C and the buffered g′ (LpzRobots buffers L with the A, C of
      the step it was formed at; for τ = 2, the only L used is L_{t−1}, formed now in both).
    * δu_l = L_{t−l}ᵀ δu_{l−1} exactly as LpzRobots writes it (pimax.cpp) (exact backpropagation would use
      L_{t−l+1}ᵀ; the two agree for a loop whose L does not change over the window, and for τ = 2).
    * ρ uses the C of the start of the step at every lag (LpzRobots adds each lag's increment to C before the
      next lag; the difference is of order ε/(100(τ−1)), and nil for τ = 2); only δs_t is clipped, the
      δs_{t−l} of step 5 are not.
    * each lag's ⟨·⟩ over the batch is taken before its clip, so the clips bound the step actually taken.
    * the damping is applied to C after the learning increments (as LpzRobots), C_native = native · eye(m, n).
    * ``lr = 0`` switches the whole controller update off (damping included), as ε_C = 0 in LpzRobots; Σ still
      updates.

    Args:
        C: controller matrix (m, n).  h: bias (m,).
        A: model response (n, m).  S: model world matrix (n, n).
        s: sensors (τ, B, n).  a: actions (τ, B, m).  z: pre-activations C s + h of g′ (τ, B, m), above.
        xi: prediction errors ξ_{t−l} = s_{t−l} − (A a_{t−l−1} + S s_{t−l−1} + b), (τ, B, n).
        Sigma: running covariance of δs_t (n, n).
        lr: ε_C.  sense: α.  damping: d.  native: the diagonal of C_native.  metric: use m = 1/g′².
        cov_rate: ε_Σ.  bias_factor: f_h.  clip_C, clip_h, clip_damp, clip_delta: the clip radii (inf: off).

    Returns:
        ΔC (m, n) and Δh (m,) to add to C and h, the updated Σ (n, n), and the clipped δs_t (B, n).

    Examples:
        One robot, τ = 2:

        >>> import torch
        >>> C, h, A, S = torch.eye(2), torch.zeros(2), torch.eye(2), 0.05 * torch.eye(2)
        >>> s = torch.tensor([[[0.2, -0.1]], [[0.1, 0.3]]])        # s_t, s_{t−1}
        >>> z = s @ C.T + h
        >>> xi = torch.tensor([[[0.05, -0.02]], [[0.01, 0.03]]])   # ξ_t, ξ_{t−1}
        >>> dC, dh, Sigma, ds = tipi_update(C, h, A, S, s, torch.tanh(z), z, xi, 0.01 * torch.eye(2))
        >>> dC.shape, dh.shape, ds.shape
        (torch.Size([2, 2]), torch.Size([2]), torch.Size([1, 2]))
    """
    m, n = C.shape[-2:]
    lead = tuple(C.shape[:-2])          # () for one learner; (P,) for a population's stacked members
    tau = s.shape[0] if isinstance(s, torch.Tensor) and s.ndim == 3 + len(lead) else None
    if tau is None or tau < 2:
        raise ValueError(f"s must be a tensor of shape (tau, {', '.join(map(str, lead + ('B', n)))}) with "
                         f"tau >= 2, got {tuple(s.shape) if isinstance(s, torch.Tensor) else type(s).__name__}")
    B = s.shape[-2]
    _check_buffer(h, "h", (*lead, m))
    _check_buffer(A, "A", (*lead, n, m))
    _check_buffer(S, "S", (*lead, n, n))
    _check_buffer(s, "s", (tau, *lead, B, n))
    _check_buffer(a, "a", (tau, *lead, B, m))
    _check_buffer(z, "z", (tau, *lead, B, m))
    _check_buffer(xi, "xi", (tau, *lead, B, n))
    _check_buffer(Sigma, "Sigma", (*lead, n, n))
    if isinstance(lr, torch.Tensor) and not lead:
        raise ValueError("lr: one rate per member needs stacked members (C of shape (P, m, n))")

    gp = g_prime(z)                                                     # g′_{t−l}, (τ, B, m)
    # L_{t−l} = A diag(g′_{t−l}) C + S per lag and robot, applied without forming it (rows of a batch):
    # L v = A (g′ ⊙ C v) + S v and Lᵀ u = Cᵀ (g′ ⊙ Aᵀ u) + Sᵀ u — O(B n m) instead of O(B n² m).

    def L_apply(lag, v):
        return ((v @ C.mT) * gp[lag]) @ A.mT + v @ S.mT

    def LT_apply(lag, u):
        return ((u @ A) * gp[lag]) @ C + u @ S

    # Step 2: δs_{t−τ} = 0, δs_{t−l} = L_{t−l−1} δs_{t−l−1} + ξ_{t−l} for l = τ−1 … 0.
    ds = [None] * tau
    prev = torch.zeros_like(xi[0])
    for lag in range(tau - 1, -1, -1):
        prev = xi[lag] if lag == tau - 1 else L_apply(lag + 1, prev) + xi[lag]
        ds[lag] = prev
    ds[0] = _clip(ds[0], clip_delta)

    # Step 3: Σ ← Σ + ε_Σ (⟨δs_t δs_tᵀ⟩ − Σ).
    Sigma = Sigma + cov_rate * (ds[0].mT @ ds[0] / B - Sigma)

    # Step 4: δu_1 = (Σ + λ1)⁻¹ δs_t (a solve), δu_l = L_{t−l}ᵀ δu_{l−1}.
    eye = torch.eye(n, dtype=Sigma.dtype, device=Sigma.device)
    du = [None, torch.linalg.solve(Sigma + SIGMA_REGULARIZATION * eye, ds[0].mT).mT]
    for lag in range(2, tau):
        du.append(LT_apply(lag, du[lag - 1]))

    dC = torch.zeros_like(C)
    dh = torch.zeros_like(h)
    members_lr = isinstance(lr, torch.Tensor)
    if not members_lr and lr == 0:
        return dC, dh, Sigma, ds[0]
    rate = lr / (RATE_SCALE * (tau - 1))
    rate_h = rate
    if members_lr:   # one ε_C per member: (P,) viewed to broadcast over ΔC (P, m, n) and Δh (P, m)
        rate, rate_h = per_member(rate, C), per_member(rate, h)
    # Step 5, per lag: μ, ρ, the metric, and the batch means of the two increments, each clipped.
    for lag in range(1, tau):
        g = gp[lag]
        mu = g * (du[lag] @ A)                                         # g′ ⊙ Aᵀ δu_l, (B, m)
        rho = 2.0 * sense * (ds[lag] @ C.mT) * mu                      # 2α (C δs_{t−l}) ⊙ μ
        w = 1.0 / g ** 2 if metric else torch.ones_like(g)
        rho_a = rho * a[lag]
        X = (w * mu).mT @ ds[lag] - (w * rho_a).mT @ s[lag]            # Σ_b diag(m)(μ δsᵀ − (ρ⊙a) sᵀ)
        dC = dC + _clip(rate / B * X, clip_C)
        dh = dh + _clip(-rate_h * bias_factor * (w * rho_a).mean(-2), clip_h)
    # Step 6: damping towards C_native, after the learning increments.
    if damping:
        C_native = native * torch.eye(m, n, dtype=C.dtype, device=C.device)
        dC = dC + _clip(damping * (C_native - (C + dC)) ** 3, clip_damp)
    if members_lr:   # ε_C = 0 switches a member's whole update off, damping included, as for one learner
        on = lr != 0
        dC, dh = dC * per_member(on, C), dh * per_member(on, h)
    return dC, dh, Sigma, ds[0]
