r"""TiPI: maximization of the time-local predictive information of a tanh loop (Martius, Der, Ay 2013).

The nonlinear rule of docs/design.md ("TiPI"), as published by Martius, Der and Ay (2013, PLoS ONE,
"Information driven self-organization of complex robotic behaviors") and implemented in LpzRobots' PiMax
controller. The controller is a = g(C s + h) with g = tanh; a forward model ŝ_{t+1} = A a_t + S s_t + b
(A plays V, S plays T of the linear theory) linearizes the loop around the recent past,

.. math::
    s_{t+1} \approx L_t\, s_t + \ldots, \qquad L_t = A\, \operatorname{diag}(g'(z_t))\, C + S

(the tanh analogue of Eq. 10), and the rule ascends ½ ln|Σ_δs|, the entropy of the prediction errors
accumulated over a window of τ steps: in the linear Gaussian limit the time-local PI
I(S_t; S_{t−1} | S_{t−τ}) = ½ ln|Σ_{τ|0}| − ½ ln|D| with Σ_{τ|0} = Σ_{k<τ} R^k D R^kᵀ (Eq. 12), which tends to
the stationary PI of Eq. 18 as τ → ∞. The steps 2-5 of the rule are its backpropagation through the window.

* :func:`tipi_update` — one step of the rule as a plain function of the controller, the model and the buffers;
* :class:`TiPI` — the ``torch.optim.Optimizer`` around it, which keeps the buffers and the running Σ.
"""

from __future__ import annotations

import math

import torch
from torch.optim import Optimizer

from ..checks import all_finite, check_member_values, per_member
from ..checks import check_hyperparameter as _finite_number
from ..checks import check_lr as _check_lr

__all__ = ["TiPI", "g_prime", "tipi_update"]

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
                clip_damp: float = 0.05, clip_delta: float = 0.1, gp: torch.Tensor | None = None):
    r"""One step of the TiPI rule (docs/design.md, "TiPI", steps 1-6): returns (ΔC, Δh, new Σ, δs_t).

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

    * at lag l the rule takes a, s and g′ at time t−l, with ``a[l]`` the action emitted then and ``z[l]`` the
      pre-activation it was emitted at (so a = tanh(z)); ``s[0]``, ``a[0]`` and ``z[0]`` are not used (ξ_t in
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
        s: sensors (τ, B, n).  a: actions (τ, B, m).  z: pre-activations C s + h (τ, B, m).
        xi: prediction errors ξ_{t−l} = s_{t−l} − (A a_{t−l−1} + S s_{t−l−1} + b), (τ, B, n).
        Sigma: running covariance of δs_t (n, n).
        lr: ε_C.  sense: α.  damping: d.  native: the diagonal of C_native.  metric: use m = 1/g′².
        cov_rate: ε_Σ.  bias_factor: f_h.  clip_C, clip_h, clip_damp, clip_delta: the clip radii (inf: off).
        gp: g′(z) (τ, B, m) if already known (default: computed from z); :class:`TiPI` passes 1.05 − a² of its
            buffered noiseless a = tanh z, which saves the second tanh over the window.

    Returns:
        ΔC (m, n) and Δh (m,) to add to C and h, the updated Σ (n, n), and the clipped δs_t (B, n).

    Example (one robot, τ = 2):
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

    gp = g_prime(z) if gp is None else gp                               # g′_{t−l}, (τ, B, m)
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


def _model_matrices(model, dtype: torch.dtype, device: torch.device, check_finite: bool = True):
    """(A, S, b) of the forward model: attributes A/V, S/T, b, or a zero-argument callable, or a tuple."""
    if isinstance(model, (tuple, list)):
        parts = tuple(model)
    elif (hasattr(model, "A") or hasattr(model, "V")) and (hasattr(model, "S") or hasattr(model, "T")):
        A = model.A if hasattr(model, "A") else model.V
        S = model.S if hasattr(model, "S") else model.T
        parts = (A, S, model.b) if hasattr(model, "b") else (A, S)
    elif callable(model):
        parts = model()
        parts = tuple(parts) if isinstance(parts, (tuple, list)) else (parts,)
    else:
        raise ValueError(f"Invalid model: {model!r} (expected an object with attributes A (or V), S (or T) and "
                         f"b, or a zero-argument callable returning (A, S, b))")
    if len(parts) not in (2, 3):
        raise ValueError(f"Invalid model: it gave {len(parts)} matrices, expected (A, S, b) or (A, S)")
    out = []
    for name, x in zip(("A", "S", "b"), parts, strict=False):
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            raise ValueError(f"model {name} must be a floating tensor, got "
                             f"{x.dtype if isinstance(x, torch.Tensor) else type(x).__name__}")
        if check_finite and not all_finite(x):
            raise ValueError(f"model {name} must be finite, found NaN or inf")
        out.append(x.detach().to(dtype=dtype, device=device))
    if len(out) == 2:
        out.append(torch.zeros(out[1].shape[-1], dtype=dtype, device=device))
    return tuple(out)


class TiPI(Optimizer):
    r"""The TiPI rule of Martius, Der and Ay (2013) for a tanh controller a = tanh(C s + h), step by step.

    .. math::
        \Delta C \propto \operatorname{diag}(m) \big(\mu\, \delta s_{t-l}^\top - (\rho \odot a)\, s^\top\big), \quad
        \mu = g' \odot A^\top \delta u_l, \quad \rho = 2\alpha\, (C \delta s_{t-l}) \odot \mu, \quad
        \delta u_1 = (\Sigma + 10^{-4} \mathbb 1)^{-1} \delta s_t,

    gradient ascent on ½ ln|Σ_δs| of the loop linearized by the forward model, L = A diag(g′) C + S: in full
    in :func:`tipi_update` and docs/design.md ("TiPI", steps 1-6). Step 7 (learning the forward model)
    is not part of this optimizer: the model learns itself elsewhere (e.g. ``LinearForwardModel.learn``), and
    the optimizer reads its current A, S, b at every step. For LpzRobots' order, call ``step`` before the
    model's update.

    **Calling it.** Once per time step, ``opt.step(s)`` with the current sensors s_t of shape (B, n). The step
    computes z_t = C s_t + h and a_t = tanh(z_t) with C, h as they are *before* this step's update (so a_t is
    the action the controller emitted, if it acted on s_t before the call), buffers s_t, a_t, z_t and the
    prediction error ξ_t = s_t − (A a_{t−1} + S s_{t−1} + b), and then updates C and h. Until τ + 1 steps
    have been buffered (the window needs ξ_{t−τ+1}, which needs s_{t−τ}) a step only fills the buffers.
    Passing ``a`` is optional and only checks it: it must equal tanh(C s + h) (to 1e-5); actuator noise is not
    part of the buffered action, it reaches the rule through ξ.

    **Batching.** The B rows of s are B robots that share C, h and the model. All quantities are computed per
    robot; ΔC and Δh of each lag are the means over the robots (before their clips), and Σ is one running
    covariance fed by the batch mean of δs_t δs_tᵀ. With B = 1 this is exactly the single-robot rule; with B
    copies of one robot it is the same step. A batch is B samples of the same gradient: the mean step does not
    depend on B and its noise falls as 1/√B.

    **State.** ``state[C]`` holds the buffers ``s`` (τ, B, n), ``a`` and ``z`` (τ, B, m), ``xi`` (τ, B, n),
    indexed by the lag (``s[0]`` = s_t), the running ``Sigma`` (n, n) (Σ₀ = 0.01 · 1), the last clipped
    ``delta_s`` (B, n) and the ``step`` count; all go through ``state_dict()`` / ``load_state_dict()``, so a
    resumed run is bit-identical. :meth:`reset_buffers` forgets the window (at the start of an episode, or to
    change B) and keeps Σ.

    Args:
        params: ``[C, h]`` in this order: the controller matrix (m, n) and bias (m,), e.g.
            ``[controller.C, controller.h]``; one parameter group.
        lr: ε_C ≥ 0 (default 0.1); it enters as ε_C / (100 (τ − 1)).
        model: the forward model: an object with attributes ``A`` (or ``V``) (n, m), ``S`` (or ``T``) (n, n)
            and ``b`` (n,) (such as ``models.LinearForwardModel``; b defaults to 0 when absent), or a
            zero-argument callable returning ``(A, S, b)``, or such a tuple; read at every step, not saved.
        tau: the window τ, an integer ≥ 2 (default 2).
        sense: α ≥ 0, the weight of the nonlinear term ρ (default 1).
        damping: d ≥ 0 of C += clip(d (C_native − C)³) (default 1e-5).
        native: C_native = native · eye(m, n) (default 1.2).
        metric: use the metric m = 1/g′² (default True) or m = 1.
        cov_rate: ε_Σ ∈ [0, 1] of the running covariance (default 0.01).
        bias_factor: f_h ≥ 0, the relative rate of h (default 1).
        clip_C, clip_h, clip_damp, clip_delta: clip radii > 0 of ΔC per lag (0.015), Δh per lag (0.05), the
            damping (0.05) and δs_t (0.1); ``float("inf")`` switches a clip off.
        check_finite: test the sensor batch and the model for NaN/inf at every step (default True: a named
            ValueError, never a silent NaN); one host synchronisation per test on a GPU, so a caller that checks
            at its own boundary, as ``python -m train``'s loop does, passes False.
        members: ``C`` (P, m, n) and ``h`` (P, m) are a population's stacks of P independent learners, ``s`` is
            (P, B, n), the model's A, S, b are stacked the same way, and ``lr`` may be a tensor (P,) of one ε_C
            per member; every buffer gets the leading P.

    Example (four robots in the linear world s' = tanh(C s + h) + 0.05 s + noise, the model exact):
        >>> import torch
        >>> C = torch.nn.Parameter(0.5 * torch.eye(2, dtype=torch.float64))
        >>> h = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
        >>> A, S, b = torch.eye(2, dtype=torch.float64), 0.05 * torch.eye(2, dtype=torch.float64), torch.zeros(2)
        >>> opt = TiPI([C, h], model=(A, S, b), tau=3)
        >>> gen = torch.Generator().manual_seed(0)
        >>> s = torch.zeros(4, 2, dtype=torch.float64)
        >>> for _ in range(10):
        ...     a = torch.tanh(s @ C.detach().T + h.detach())
        ...     opt.step(s, a)
        ...     s = a @ A.T + s @ S.T + 0.05 * torch.randn(4, 2, dtype=torch.float64, generator=gen)
        >>> int(opt.state[C]["step"]), tuple(opt.state[C]["s"].shape)
        (10, (3, 4, 2))
    """

    def __init__(self, params, lr: float = 0.1, *, model=None, tau: int = 2, sense: float = 1.0,
                 damping: float = 1e-5, native: float = 1.2, metric: bool = True, cov_rate: float = 0.01,
                 bias_factor: float = 1.0, clip_C: float = 0.015, clip_h: float = 0.05, clip_damp: float = 0.05,
                 clip_delta: float = 0.1, check_finite: bool = True, members: bool = False):
        if not isinstance(members, bool):
            raise ValueError(f"Invalid members flag: {members!r}")
        self.members = members
        lr = check_member_values(lr, "learning rate") if members and isinstance(lr, torch.Tensor) and lr.ndim == 1 \
            else _check_lr(lr)
        if not isinstance(check_finite, bool):
            raise ValueError(f"Invalid check_finite flag: {check_finite!r}")
        self.check_finite = check_finite
        if isinstance(tau, bool) or not isinstance(tau, int) or tau < 2:
            raise ValueError(f"Invalid tau: {tau!r} (expected an integer >= 2)")
        if not isinstance(metric, bool):
            raise ValueError(f"Invalid metric flag: {metric!r}")
        cov_rate = _finite_number(cov_rate, "cov_rate", 0.0)
        if cov_rate > 1:
            raise ValueError(f"Invalid cov_rate: {cov_rate!r} (expected a number in [0, 1])")
        defaults = dict(lr=lr, tau=tau, sense=_finite_number(sense, "sense", 0.0),
                        damping=_finite_number(damping, "damping", 0.0), native=_finite_number(native, "native"),
                        metric=metric, cov_rate=cov_rate, bias_factor=_finite_number(bias_factor, "bias_factor", 0.0))
        for name, r in (("clip_C", clip_C), ("clip_h", clip_h), ("clip_damp", clip_damp),
                        ("clip_delta", clip_delta)):
            defaults[name] = _finite_number(r, name, 0.0, allow_inf=True, low_open=True)
        super().__init__(params, defaults)
        if len(self.param_groups) != 1 or len(self.param_groups[0]["params"]) != 2:
            shapes = [[tuple(p.shape) for p in g["params"]] for g in self.param_groups]
            raise ValueError(f"Invalid params: TiPI needs params=[C, h] (one group, C of shape (m, n) then h of "
                             f"shape (m,)), got parameter shapes {shapes}")
        C, h = self.param_groups[0]["params"]
        lead = "P, " if members else ""
        if C.ndim != 2 + members or not C.is_floating_point() or C.shape[-2] == 0 or C.shape[-1] == 0:
            raise ValueError(f"Invalid params: the first parameter must be the controller matrix C of shape "
                             f"({lead}m, n), got shape {tuple(C.shape)} and dtype {C.dtype}")
        if tuple(h.shape) != tuple(C.shape[:-1]) or h.dtype != C.dtype or h.device != C.device:
            raise ValueError(f"Invalid params: the second parameter must be the bias h of shape ({lead}"
                             f"{C.shape[-2]},) with C's dtype {C.dtype}, got shape {tuple(h.shape)} and dtype "
                             f"{h.dtype}")
        if model is None:
            raise ValueError("Invalid model: TiPI needs model= (the forward model's A, S, b)")
        self.model = model
        self._model(C)                                   # fail early on a model that does not fit C

    def _model(self, C: torch.Tensor):
        m, n = C.shape[-2:]
        lead = tuple(C.shape[:-2])
        A, S, b = _model_matrices(self.model, C.dtype, C.device, self.check_finite)
        for name, x, shape in (("A", A, (*lead, n, m)), ("S", S, (*lead, n, n)), ("b", b, (*lead, n))):
            if tuple(x.shape) != shape:
                raise ValueError(f"model {name} must have shape {shape} for C of shape {tuple(C.shape)}, got "
                                 f"{tuple(x.shape)}")
        return A, S, b

    def reset_buffers(self) -> None:
        """Forget the buffered window (s, a, z, ξ, δs and the step count); the running Σ is kept."""
        for state in self.state.values():
            for key in ("s", "a", "z", "xi", "delta_s", "step"):
                state.pop(key, None)

    @torch.no_grad()
    def step(self, s, a=None, closure=None):
        """One time step with the sensor batch ``s`` (B, n): buffer s, a, z, ξ and, once τ + 1 steps are in,
        update C and h in place. ``a`` (B, m), if given, is checked against tanh(C s + h)."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        group = self.param_groups[0]
        C, h = group["params"]
        lr, tau = group["lr"], group["tau"]   # lr checked in __init__, as torch.optim does
        m, n = C.shape[-2:]
        lead = tuple(C.shape[:-2])
        if not isinstance(s, torch.Tensor) or s.ndim != 2 + len(lead) or tuple(s.shape[:-2]) != lead \
                or s.shape[-1] != n or s.shape[-2] == 0:
            got = tuple(s.shape) if isinstance(s, torch.Tensor) else type(s).__name__
            raise ValueError(f"Invalid s: expected a tensor of shape ({', '.join(map(str, lead + ('B', n)))}), "
                             f"got {got}")
        # row-major: the rule's products over the window are written for (B, n) rows (a batch-last s from a
        # world would make every one of them a strided product; one copy here is cheaper)
        s = s.detach().to(dtype=C.dtype, device=C.device).contiguous()
        if self.check_finite and not all_finite(s):
            raise ValueError("Invalid s: it must be finite, found NaN or inf in the sensor batch")
        B = s.shape[-2]
        A, S, b = self._model(C)
        z = s @ C.mT + (h.unsqueeze(-2) if lead else h)
        act = torch.tanh(z)
        if a is not None:
            if not isinstance(a, torch.Tensor) or tuple(a.shape) != (*lead, B, m):
                got = tuple(a.shape) if isinstance(a, torch.Tensor) else type(a).__name__
                raise ValueError(f"Invalid a: expected a tensor of shape ({B}, {m}), got {got}")
            if not torch.allclose(a.detach().to(act), act, rtol=1e-5, atol=1e-5):
                err = (a.detach().to(act) - act).abs().max().item()
                raise ValueError(f"Invalid a: it differs from tanh(C s + h) by up to {err:.3g}; pass the "
                                 f"noiseless controller output computed with the current C, h (or omit a)")

        state = self.state[C]
        if "step" not in state:
            kw = {"dtype": C.dtype, "device": C.device}
            # a host-side counter (as torch's optimizers keep "step"): reading it never synchronises a GPU
            state["step"] = torch.zeros((), dtype=torch.int64, device="cpu")
            state["s"] = torch.zeros(tau, *lead, B, n, **kw)
            state["a"] = torch.zeros(tau, *lead, B, m, **kw)
            state["z"] = torch.zeros(tau, *lead, B, m, **kw)
            state["xi"] = torch.zeros(tau, *lead, B, n, **kw)
            state["delta_s"] = torch.zeros(*lead, B, n, **kw)
        if "Sigma" not in state:
            state["Sigma"] = (SIGMA_INIT * torch.eye(n, dtype=C.dtype, device=C.device)).expand(*lead, n, n).clone()
        if state["s"].shape[0] != tau or state["s"].shape[-2] != B:
            raise ValueError(f"Invalid s: the buffers hold tau={state['s'].shape[0]} steps of "
                             f"B={state['s'].shape[-2]} robots, got B={B} with tau={tau}; call reset_buffers() "
                             f"to start a new window")
        t = int(state["step"])
        if t >= 1:
            xi = s - (state["a"][0] @ A.mT + state["s"][0] @ S.mT + (b.unsqueeze(-2) if lead else b))
        else:
            xi = torch.zeros_like(s)
        # New tensors, never in place: an optimizer loaded from this one's state_dict shares its tensors.
        for key, new in (("s", s), ("a", act), ("z", z), ("xi", xi)):
            state[key] = torch.cat([new.unsqueeze(0), state[key][:-1]])
        state["step"] = state["step"] + 1
        if t + 1 < tau + 1:
            return loss
        dC, dh, Sigma, ds = tipi_update(
            C, h, A, S, state["s"], state["a"], state["z"], state["xi"], state["Sigma"], lr=lr,
            sense=group["sense"], damping=group["damping"], native=group["native"], metric=group["metric"],
            cov_rate=group["cov_rate"], bias_factor=group["bias_factor"], clip_C=group["clip_C"],
            clip_h=group["clip_h"], clip_damp=group["clip_damp"], clip_delta=group["clip_delta"],
            gp=G_PRIME_OFFSET - state["a"] ** 2)   # = g_prime(z): state["a"] is tanh(z), bit for bit
        state["Sigma"], state["delta_s"] = Sigma, ds
        C.add_(dC)
        h.add_(dh)
        return loss
