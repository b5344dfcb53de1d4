"""One step of the TiPI rule as a plain function (:func:`tipi_update`), with its constants, for the optimizer
:class:`pitorch.optim.TiPI` (Martius, Der, Ay 2013; LpzRobots' ``pimax.cpp``; docs/rules.md, "TiPI")."""

from __future__ import annotations

import torch

from ..xp import TORCH

__all__ = ["tipi_update", "tipi_core", "tipi_step", "g_prime", "G_PRIME_OFFSET", "SIGMA_INIT", "SIGMA_REGULARIZATION",
           "RATE_SCALE"]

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

    if isinstance(lr, torch.Tensor):
        lr = lr.to(device=C.device)
    dC, dh, Sigma, ds0 = tipi_core(TORCH, C, h, A, S, s, a, z, xi, Sigma, lr=lr, sense=sense, damping=damping,
                                   native=native, metric=metric, cov_rate=cov_rate, bias_factor=bias_factor,
                                   clip_C=clip_C, clip_h=clip_h, clip_damp=clip_damp, clip_delta=clip_delta)
    if dC is None:
        dC, dh = torch.zeros_like(C), torch.zeros_like(h)
    return dC, dh, Sigma, ds0


def tipi_core(xp, C, h, A, S, s, a, z, xi, Sigma, *, lr, sense: float, damping: float, native: float,
              metric: bool, cov_rate: float, bias_factor: float, clip_C: float, clip_h: float, clip_damp: float,
              clip_delta: float):
    r"""Steps 2-6 of the rule (:func:`tipi_update`'s formulas, in the same order), written once over the backend
    ``xp`` (:mod:`pitorch.xp`) for NumPy arrays or torch tensors with any leading member dimensions; ``lr`` is a
    number or one rate per member, an array (P,) of C's backend. Returns (ΔC, Δh, new Σ, clipped δs_t), with
    ΔC = Δh = None where no update is taken (ε_C = 0, a number); nothing is written in place."""
    tau = s.shape[0]
    B = s.shape[-2]
    m, n = C.shape[-2:]
    gp = G_PRIME_OFFSET - xp.tanh(z) ** 2                               # g′_{t−l}, (τ, …, B, m)
    CT, AT, ST = C.mT, A.mT, S.mT
    # L_{t−l} = A diag(g′_{t−l}) C + S per lag and robot, applied without forming it (rows of a batch):
    # L v = A (g′ ⊙ C v) + S v and Lᵀ u = Cᵀ (g′ ⊙ Aᵀ u) + Sᵀ u — O(B n m) instead of O(B n² m).
    # Step 2: δs_{t−τ} = 0, δs_{t−l} = L_{t−l−1} δs_{t−l−1} + ξ_{t−l} for l = τ−1 … 0.
    ds = [None] * tau
    prev = ds[tau - 1] = xi[tau - 1]
    for lag in range(tau - 2, -1, -1):
        prev = ds[lag] = ((prev @ CT) * gp[lag + 1]) @ AT + prev @ ST + xi[lag]
    ds0 = ds[0] = xp.clip(ds[0], clip_delta)
    # Step 3: Σ ← Σ + ε_Σ (⟨δs_t δs_tᵀ⟩ − Σ).
    Sigma = Sigma + cov_rate * (ds0.mT @ ds0 / B - Sigma)
    # Step 4: δu_1 = (Σ + λ1)⁻¹ δs_t (an LU solve), δu_l = L_{t−l}ᵀ δu_{l−1}.
    try:
        du = [None, xp.solve(Sigma + SIGMA_REGULARIZATION * xp.eye(n, n, Sigma), ds0.mT).mT]
    except torch.linalg.LinAlgError as e:
        raise torch.linalg.LinAlgError(f"TiPI: Sigma + {SIGMA_REGULARIZATION:g} * 1 is singular ({e}); "
                                       f"Sigma = {Sigma.tolist()}") from None
    members_lr = not isinstance(lr, (int, float))
    if not members_lr and lr == 0:   # after the solve: a singular Σ + λ1 raises with ε_C = 0 too
        return None, None, Sigma, ds0
    for lag in range(2, tau):
        u = du[lag - 1]
        du.append(((u @ A) * gp[lag]) @ C + u @ S)
    rate = lr / (RATE_SCALE * (tau - 1))
    if members_lr:   # one ε_C per member, (P,), formed in its own precision and then cast to C's
        rate = xp.like(rate, C)
    rate_C, rate_h = rate / B, -rate * bias_factor
    if members_lr:   # viewed to broadcast over ΔC (P, m, n) and Δh (P, m)
        rate_C, rate_h = rate_C.reshape(-1, 1, 1), rate_h.reshape(-1, 1)
    sense2 = 2.0 * sense
    dC = dh = None
    # Step 5, per lag: μ = g′ ⊙ Aᵀ δu_l, ρ = 2α (C δs_{t−l}) ⊙ μ, the metric m = 1/g′², the clipped batch means.
    for lag in range(1, tau):
        g = gp[lag]
        mu = g * (du[lag] @ A)
        rho_a = sense2 * (ds[lag] @ CT) * mu * a[lag]
        if metric:
            w = 1.0 / (g * g)
            mu, rho_a = w * mu, w * rho_a
        step_C = xp.clip(rate_C * (mu.mT @ ds[lag] - rho_a.mT @ s[lag]), clip_C)
        step_h = xp.clip(rate_h * (rho_a.sum(-2) / B), clip_h)
        dC = step_C if dC is None else dC + step_C
        dh = step_h if dh is None else dh + step_h
    # Step 6: damping towards C_native = native · eye(m, n), after the learning increments.
    if damping:
        e = native * xp.eye(m, n, C) - (C + dC)
        dC = dC + xp.clip(damping * (e * e * e), clip_damp)
    if members_lr:   # ε_C = 0 switches a member's whole update off, damping included, as for one learner
        on = lr != 0
        dC, dh = dC * on.reshape(-1, 1, 1), dh * on.reshape(-1, 1)
    return dC, dh, Sigma, ds0


def tipi_step(xp, buf: dict, C, h, A, S, b, s, group: dict, lr):
    r"""One :meth:`TiPI.step` over the backend ``xp``: buffer s_t, a_t = tanh(C s_t + h), z_t and
    ξ_t = s_t − (A a_{t−1} + S s_{t−1} + b) in the window, take z_{t−1} again with the C, h of now
    (``recompute_g``, pimax.cpp's ``gs_buffer``) and, once τ + 1 steps are in, steps 2-6 (:func:`tipi_core`).

    ``buf`` holds the optimizer's state as arrays of the backend, updated in place: the windows ``s``, ``xi``
    (τ, …, B, n), ``a``, ``z`` (τ, …, B, m) (lag 0 = now), ``Sigma`` (…, n, n), ``delta_s`` (…, B, n) and
    ``step`` (a 0-d int64 NumPy view of the state's CPU counter). C (…, m, n) and h (…, m) are only read; ``lr``
    is ε_C, a number or one rate per member (an array (P,) of the backend).

    Returns:
        (ΔC, Δh) to add to C and h, or None while the window is filling and with ε_C = 0 (no update).
    """
    tau = group["tau"]
    CT, hb = C.mT, h[..., None, :]
    z = s @ CT + hb
    act = xp.tanh(z)
    sb, ab, zb, xib = buf["s"], buf["a"], buf["z"], buf["xi"]
    t = int(buf["step"])
    # ξ_t = s_t − (A a_{t−1} + S s_{t−1} + b); 0 before there is a previous step
    xi = s - (ab[0] @ A.mT + sb[0] @ S.mT + b[..., None, :]) if t >= 1 else xp.zeros_like(s)
    for window, new in ((sb, s), (ab, act), (zb, z), (xib, xi)):
        xp.push(window, new)
    if t >= 1 and group["recompute_g"]:   # z_{t−1} again with the C, h of now (pimax.cpp's gs_buffer)
        zb[1] = sb[1] @ CT + hb
    buf["step"] += 1
    if t + 1 < tau + 1:
        return None
    dC, dh, Sigma, ds0 = tipi_core(
        xp, C, h, A, S, sb, ab, zb, xib, buf["Sigma"], lr=lr, sense=group["sense"],
        damping=group["damping"], native=group["native"], metric=group["metric"], cov_rate=group["cov_rate"],
        bias_factor=group["bias_factor"], clip_C=group["clip_C"], clip_h=group["clip_h"],
        clip_damp=group["clip_damp"], clip_delta=group["clip_delta"])
    buf["Sigma"][...] = Sigma
    buf["delta_s"][...] = ds0
    return None if dC is None else (dC, dh)
