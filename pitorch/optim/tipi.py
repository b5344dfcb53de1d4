r"""TiPI: maximization of the time-local predictive information of a tanh loop (Martius, Der, Ay 2013).

The nonlinear rule of docs/rules.md ("TiPI"), as published by Martius, Der and Ay (2013, PLoS ONE,
"Information driven self-organization of complex robotic behaviors") and implemented in LpzRobots' PiMax
controller. The controller is a = g(C s + h) with g = tanh; a forward model ŝ_{t+1} = A a_t + S s_t + b
(A plays V, S plays T of the linear theory) linearizes the loop around the recent past,

.. math::
    s_{t+1} \approx L_t\, s_t + \ldots, \qquad L_t = A\, \operatorname{diag}(g'(z_t))\, C + S

(the tanh analogue of Eq. 10), and the rule ascends ½ ln|Σ_δs|, the entropy of the prediction errors
accumulated over a window of τ steps: in the linear Gaussian limit the time-local PI
I(S_t; S_{t−1} | S_{t−τ}) = ½ ln|Σ_{τ|0}| − ½ ln|D| with Σ_{τ|0} = Σ_{k<τ} R^k D R^kᵀ (Eq. 12), which tends to
the stationary PI of Eq. 18 as τ → ∞. The steps 2-5 of the rule are its backpropagation through the window.

* :func:`tipi_update` — one step of the rule as a plain function of the controller, the model and the buffers
  (in :mod:`pitorch.optim.tipi_update`, with the rule's constants);
* :class:`TiPI` — the ``torch.optim.Optimizer`` around it, which keeps the buffers and the running Σ.
"""

from __future__ import annotations

import torch
from torch.autograd.graph import increment_version

from .. import small
from ..checks import check_hyperparameter as _finite_number
from ..checks import check_lr as _check_lr
from ..members import check_member_values
from ..small import Views, numpy_view
from ..xp import NUMPY, backend
from .base import Optimizer
from .forward_model import ModelArrays, model_fitting, model_matrices
from .tipi_update import G_PRIME_OFFSET, RATE_SCALE, SIGMA_INIT, SIGMA_REGULARIZATION, g_prime, tipi_step, tipi_update

IMPLS = small.IMPLS
"""The implementations of :class:`TiPI` (its ``impl`` argument)."""

__all__ = ["TiPI", "IMPLS", "model_matrices", "model_fitting", "check_action", "g_prime", "tipi_update",
           "G_PRIME_OFFSET", "SIGMA_INIT", "SIGMA_REGULARIZATION", "RATE_SCALE"]

WINDOW_KEYS = ("s", "a", "z", "xi")
"""The state's windows (τ, …, B, ·), lag first."""
STATE_KEYS = (*WINDOW_KEYS, "delta_s", "Sigma", "step")
"""The state of C that a step writes."""

class TiPI(Optimizer):
    r"""The TiPI rule of Martius, Der and Ay (2013) for a tanh controller a = tanh(C s + h), step by step.

    .. math::
        \Delta C \propto \operatorname{diag}(m) \big(\mu\, \delta s_{t-l}^\top - (\rho \odot a)\, s^\top\big), \quad
        \mu = g' \odot A^\top \delta u_l, \quad \rho = 2\alpha\, (C \delta s_{t-l}) \odot \mu, \quad
        \delta u_1 = (\Sigma + 10^{-4} \mathbb 1)^{-1} \delta s_t,

    gradient ascent on ½ ln|Σ_δs| of the loop linearized by the forward model, L = A diag(g′) C + S: in full
    in :func:`tipi_update` and docs/rules.md ("TiPI", steps 1-6). Step 7 (learning the forward model)
    is not part of this optimizer: the model learns itself elsewhere (e.g. ``LinearForwardModel.learn``), and
    the optimizer reads its current A, S, b at every step. For LpzRobots' order (pimax.cpp's ``step``): when s_t
    arrives, emit a_t = tanh(C s_t + h) first, then call ``step(s_t)``, then let the model learn the transition
    (s_{t−1}, a_{t−1}) → s_t; ξ_t and A are then the model's before it learns what ξ_t measures (``python -m
    train``'s loop does this, ``tipi_order=lpzrobots``).

    **Calling it.** Once per time step, ``opt.step(s)`` with the current sensors s_t of shape (B, n). The step
    computes z_t = C s_t + h and a_t = tanh(z_t) with C, h as they are *before* this step's update (so a_t is
    the action the controller emitted, if it acted on s_t before the call), buffers s_t, a_t, z_t and the
    prediction error ξ_t = s_t − (A a_{t−1} + S s_{t−1} + b), takes z_{t−1} = C s_{t−1} + h again with these C,
    h (pimax.cpp's g′ of lag 1, ``recompute_g``), and then updates C and h. Until τ + 1 steps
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
    **Members.** Leading dimensions are members: ``C`` (P, m, n) and ``h`` (P, m) are P independent learners,
    ``s`` is (P, B, n), the model's A, S, b carry the same leading P, ``lr`` may be a tensor (P,) of one ε_C
    per member, and every buffer gets the leading P.

    **Implementations.** The step is written once (:func:`pitorch.optim.tipi_update.tipi_step`) over a backend
    of :mod:`pitorch.xp`; ``impl`` chooses it once, in the constructor, as torch.optim chooses its
    ``foreach``/``fused`` variants: ``"torch"`` (any members, any device) or ``"numpy"``, the same code on NumPy
    views of the same memory for one learner (a 2-D C, or P = 1) on the CPU with m, n ≤
    :data:`pitorch.small.SMALL_DIM`, where a step is some hundred products of tiny matrices and NumPy's call
    costs a third of torch's. ``"auto"`` (the default) takes NumPy wherever it can run. Both update the buffers
    in place, as torch's own optimizers do with theirs (a reference kept to ``state[C]["Sigma"]`` follows the
    steps; clone it for a snapshot); a ``state_dict()`` taken earlier is never written into: the first step
    after it copies the buffers. The two agree to rounding (``tests/pitorch/optim/test_tipi_backends.py``).

    Args:
        params: ``[C, h]`` in this order: the controller matrix (m, n) and bias (m,), e.g.
            ``[controller.C, controller.h]``; one parameter group.
        lr: ε_C ≥ 0 (default 0.1); it enters as ε_C / (100 (τ − 1)).
        model: the forward model: an object with attributes ``A`` (or ``V``) (n, m), ``S`` (or ``T``) (n, n)
            and ``b`` (n,) (such as ``pitorch.models.LinearForwardModel``; b defaults to 0 when absent), or a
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
        recompute_g: take g′_{t−1} from C s_{t−1} + h with the C, h of the step (default True, pimax.cpp's
            convention, :func:`tipi_update`); False keeps the pre-activation a_{t−1} was emitted at, one update
            older (the convention of this library's earlier versions).
        check_finite: test the sensor batch and the model for NaN/inf at every step (default True: a named
            ValueError, never a silent NaN); one host synchronisation per test on a GPU, so a caller that checks
            at its own boundary, as ``python -m train``'s loop does, passes False.
        impl: ``"auto"`` (default), ``"torch"`` or ``"numpy"`` (above).

    Examples:
        Four robots in the linear world s' = tanh(C s + h) + 0.05 s + noise, the model exact:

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
                 clip_delta: float = 0.1, recompute_g: bool = True, check_finite: bool = True, impl: str = "auto"):
        if impl not in IMPLS:
            raise ValueError(f"Invalid impl: {impl!r} (expected one of {', '.join(map(repr, IMPLS))})")
        lr = check_member_values(lr, "learning rate") if isinstance(lr, torch.Tensor) and lr.ndim == 1 \
            else _check_lr(lr)
        if not isinstance(check_finite, bool):
            raise ValueError(f"Invalid check_finite flag: {check_finite!r}")
        self.check_finite = check_finite
        if isinstance(tau, bool) or not isinstance(tau, int) or tau < 2:
            raise ValueError(f"Invalid tau: {tau!r} (expected an integer >= 2)")
        if not isinstance(metric, bool):
            raise ValueError(f"Invalid metric flag: {metric!r}")
        if not isinstance(recompute_g, bool):
            raise ValueError(f"Invalid recompute_g flag: {recompute_g!r}")
        cov_rate = _finite_number(cov_rate, "cov_rate", 0.0)
        if cov_rate > 1:
            raise ValueError(f"Invalid cov_rate: {cov_rate!r} (expected a number in [0, 1])")
        defaults = dict(lr=lr, tau=tau, sense=_finite_number(sense, "sense", 0.0),
                        damping=_finite_number(damping, "damping", 0.0), native=_finite_number(native, "native"),
                        metric=metric, recompute_g=recompute_g, cov_rate=cov_rate,
                        bias_factor=_finite_number(bias_factor, "bias_factor", 0.0))
        for name, r in (("clip_C", clip_C), ("clip_h", clip_h), ("clip_damp", clip_damp),
                        ("clip_delta", clip_delta)):
            defaults[name] = _finite_number(r, name, 0.0, allow_inf=True, low_open=True)
        super().__init__(params, defaults)
        if len(self.param_groups) != 1 or len(self.param_groups[0]["params"]) != 2:
            shapes = [[tuple(p.shape) for p in g["params"]] for g in self.param_groups]
            raise ValueError(f"Invalid params: TiPI needs params=[C, h] (one group, C of shape (m, n) then h of "
                             f"shape (m,)), got parameter shapes {shapes}")
        C, h = self.param_groups[0]["params"]
        if C.ndim not in (2, 3) or not C.is_floating_point() or C.shape[-2] == 0 or C.shape[-1] == 0:
            raise ValueError(f"Invalid params: the first parameter must be the controller matrix C of shape "
                             f"(m, n), or (P, m, n) for P members, got shape {tuple(C.shape)} and dtype {C.dtype}")
        lead = "P, " if C.ndim == 3 else ""
        if tuple(h.shape) != tuple(C.shape[:-1]) or h.dtype != C.dtype or h.device != C.device:
            raise ValueError(f"Invalid params: the second parameter must be the bias h of shape ({lead}"
                             f"{C.shape[-2]},) with C's dtype {C.dtype}, got shape {tuple(h.shape)} and dtype "
                             f"{h.dtype}")
        if isinstance(lr, torch.Tensor) and (C.ndim != 3 or lr.shape[0] != C.shape[0]):
            raise ValueError(f"Invalid learning rate: one rate per member needs C of shape (P, m, n) with P = "
                             f"{lr.shape[0]}, got C of shape {tuple(C.shape)}")
        if model is None:
            raise ValueError("Invalid model: TiPI needs model= (the forward model's A, S, b)")
        self.model = model
        self._model(C)                                   # fail early on a model that does not fit C
        self.set_impl(impl)

    def set_impl(self, impl: str = "auto") -> None:
        """Run the step on ``impl``'s backend (``"numpy"`` or ``"torch"``, :mod:`pitorch.xp`; ``"auto"`` by
        :func:`pitorch.small.choose`) from now on, by the rule of :func:`pitorch.small.resolve`; the training loop
        sets it once for all its pieces. The state carries over."""
        C = self.param_groups[0]["params"][0]
        impl = small.resolve(impl, C, "C", "(m, n) or (1, m, n)")
        lr = self.param_groups[0]["lr"]
        if impl == "numpy" and isinstance(lr, torch.Tensor) and lr.numel() != 1:
            raise ValueError(f"Invalid impl: 'numpy' runs one learner, got {lr.numel()} members' learning rates")
        self.impl = impl
        self._xp = backend(impl)
        # the backend's arrays of the state (owned: copied once after a state_dict), of the model and of C, h
        self._buffers, self._param_views = None, Views()
        self._model_arrays = ModelArrays(self, self._xp)   # the model's A, S, b as the backend's arrays

    def _model(self, C: torch.Tensor):
        return model_fitting(self.model, C, self.check_finite)

    def reset_buffers(self) -> None:
        """Forget the buffered window (s, a, z, ξ, δs and the step count); the running Σ is kept."""
        self._buffers = None
        for state in self.state.values():
            for key in ("s", "a", "z", "xi", "delta_s", "step"):
                state.pop(key, None)

    def _state(self, C: torch.Tensor, B: int) -> dict:
        """The state of C with its buffers for B robots (made at the first step; Σ survives reset_buffers)."""
        group = self.param_groups[0]
        tau = group["tau"]
        m, n = C.shape[-2:]
        lead = tuple(C.shape[:-2])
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
        return state

    def state_dict(self) -> dict:
        self._buffers = None          # the next step copies the buffers before writing into them
        out = super().state_dict()    # torch's holds the per-parameter dicts themselves: give the caller its own
        out["state"] = {k: dict(v) for k, v in out["state"].items()}
        return out

    def load_state_dict(self, state_dict: dict) -> None:
        self._buffers = None
        super().load_state_dict(state_dict)

    def __getstate__(self) -> dict:   # torch.optim keeps its own three; a copy also needs the model and the backend
        return {**super().__getstate__(), "model": self.model, "check_finite": self.check_finite,
                "impl": self.impl}

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        for group in self.param_groups:          # a state_dict saved before recompute_g existed: its convention
            group.setdefault("recompute_g", False)
        self.__dict__.setdefault("impl", "torch")
        self._xp = backend(self.impl)
        self._buffers, self._param_views = None, Views()   # a copy makes its own arrays
        self._model_arrays = ModelArrays(self, self._xp)

    def step(self, s, a=None, closure=None):
        """One time step with the sensor batch ``s`` (B, n), or (P, B, n) for members: buffer s, a, z, ξ and,
        once τ + 1 steps are in, update C and h in place. ``a`` of the same leading shape, if given, is checked
        against tanh(C s + h)."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        group = self.param_groups[0]
        C, h = group["params"]
        m, n = C.shape[-2:]
        lead = tuple(C.shape[:-2])
        if not isinstance(s, torch.Tensor) or s.ndim != 2 + len(lead) or tuple(s.shape[:-2]) != lead \
                or s.shape[-1] != n or s.shape[-2] == 0:
            got = tuple(s.shape) if isinstance(s, torch.Tensor) else type(s).__name__
            raise ValueError(f"Invalid s: expected a tensor of shape ({', '.join(map(str, lead + ('B', n)))}), "
                             f"got {got}")
        B = s.shape[-2]
        if self._xp is NUMPY:
            self._step(C, h, s, a, group, lead, B)
        else:
            with torch.no_grad():
                self._step(C, h, s, a, group, lead, B)
        return loss

    def _step(self, C, h, s, a, group, lead, B) -> None:
        """:meth:`step` on the chosen backend: the arrays of s, C, h, the model and the state, then
        :func:`tipi_step`, and C, h updated in place."""
        xp = self._xp
        m, n = C.shape[-2:]
        if s.dtype != C.dtype or s.device != C.device:
            s = s.to(dtype=C.dtype, device=C.device)
        if xp is NUMPY:
            sx = numpy_view(s).reshape(B, n)
        else:
            # row-major: the rule's products over the window are written for (B, n) rows (a batch-last s from a
            # world would make every one of them a strided product; one copy here is cheaper)
            sx = s.contiguous()
        if self.check_finite and not xp.all_finite(sx):
            raise ValueError("Invalid s: it must be finite, found NaN or inf in the sensor batch")
        Cx, hx = self._params(C, h)
        A, S, b = self._model_arrays.get(C)
        if a is not None:
            act = xp.tanh(sx @ Cx.mT + hx[..., None, :])
            check_action(a, torch.from_numpy(act).reshape(*lead, B, m) if xp is NUMPY else act, (*lead, B, m))
        buf = self._window(C, B)
        lr = group["lr"]
        if isinstance(lr, torch.Tensor):   # one rate per member: a float for NumPy's one learner
            lr = float(lr) if xp is NUMPY else lr.to(device=C.device)
        step = tipi_step(xp, buf, Cx, hx, A, S, b, sx, group, lr)
        if step is not None:
            Cx += step[0]
            hx += step[1]
            if xp is NUMPY:   # written through views: bump the versions as a torch in-place operation does
                increment_version((C, h))

    def _params(self, C: torch.Tensor, h: torch.Tensor):
        """C and h as the backend's arrays: the parameters themselves for torch, NumPy views of their memory
        (:class:`pitorch.small.Views`; one learner, without its member dimension)."""
        if self._xp is not NUMPY:
            return C, h
        Cn, hn = self._param_views.get(C, h)
        return (Cn[0], hn[0]) if Cn.ndim == 3 else (Cn, hn)

    def _window(self, C: torch.Tensor, B: int) -> dict:
        """The state of C as the backend's arrays, written in place by the step. The state's tensors are replaced
        by private copies once (after a ``state_dict()`` or a load, so that a state taken earlier, or an
        optimizer loaded from it, is not written into); NumPy views drop one learner's member dimension."""
        buf = self._buffers
        state = self.state[C]
        tau = self.param_groups[0]["tau"]
        if buf is not None and state.get("s") is buf["tensor"] and buf["s"].shape[-2] == B \
                and buf["s"].shape[0] == tau:
            return buf
        state = self._state(C, B)
        numpy = self._xp is NUMPY
        lead = C.ndim - 2 if numpy else 0   # a member dimension of 1 that the NumPy views drop
        buf = {}
        for key in STATE_KEYS:   # the counter is kept on the host (a state loaded onto another device moves it)
            x = state[key] = state[key].to("cpu" if key == "step" else state[key].device).clone(
                memory_format=torch.contiguous_format)
            if key == "step":
                buf[key] = numpy_view(x)                     # the host-side counter, on either backend
            elif not numpy:
                buf[key] = x
            elif not lead:
                buf[key] = numpy_view(x)
            else:                                            # the windows are lag-first: (τ, 1, B, ·)
                buf[key] = numpy_view(x)[:, 0] if key in WINDOW_KEYS else numpy_view(x)[0]
        buf["tensor"] = state["s"]
        self._buffers = buf
        return buf

def check_action(a, act: torch.Tensor, shape: tuple[int, ...]) -> None:
    """``a`` (if given to :meth:`TiPI.step`) must be the noiseless tanh(C s + h) ``act`` of that shape."""
    if not isinstance(a, torch.Tensor) or tuple(a.shape) != tuple(shape):
        got = tuple(a.shape) if isinstance(a, torch.Tensor) else type(a).__name__
        raise ValueError(f"Invalid a: expected a tensor of shape {tuple(shape)}, got {got}")
    if not torch.allclose(a.detach().to(act), act, rtol=1e-5, atol=1e-5):
        err = (a.detach().to(act) - act).abs().max().item()
        raise ValueError(f"Invalid a: it differs from tanh(C s + h) by up to {err:.3g}; pass the "
                         f"noiseless controller output computed with the current C, h (or omit a)")
