"""The TiPI step for one small learner on the CPU, in NumPy: the same formulas as :func:`tipi_update` and
:meth:`TiPI.step`, for the case that dominates a single robot's loop (one controller, a handful of sensors).

A torch operation on a 2 × 2 tensor costs 1-3 µs of dispatch, a NumPy one 0.3-0.7 µs, and the rule is some
forty of them per step; so for one body the step is done here, on NumPy views of the same tensors (no copies of
C, h or the model), and the optimizer's state stays torch tensors that share this memory. :class:`TiPI` takes
this path where it was chosen (``impl="numpy"``, or ``"auto"`` for one learner on the CPU); the result agrees
with the torch path to rounding (a few ulps per step: NumPy's and torch's small matrix products round
differently), which the tests check step by step.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.autograd.graph import increment_version

from ..small import numpy_view
from .tipi_update import G_PRIME_OFFSET, RATE_SCALE, SIGMA_REGULARIZATION

__all__ = ["constants", "tipi_step_numpy", "check_action", "SmallSteps"]


def _clip(x: np.ndarray, r: float) -> np.ndarray:
    """Each element to [−r, r] (r = inf: unchanged); NaN stays NaN, as with ``torch.clamp``."""
    if r == float("inf"):
        return x
    return np.minimum(np.maximum(x, -r), r)


def constants(group: dict, m: int, n: int, dtype) -> dict:
    """What :func:`tipi_step_numpy` needs besides the state and that changes only with the hyperparameters:
    λ 1 (n, n), C_native = native · eye(m, n), the LAPACK solver for the dtype; build it again when the group
    changes (``key`` says from what it was built)."""
    import scipy.linalg.lapack as lapack

    np_dtype = np.dtype(dtype)
    return {"key": (group["native"], m, n, np_dtype),
            "ridge": SIGMA_REGULARIZATION * np.eye(n, dtype=np_dtype),
            "native": group["native"] * np.eye(m, n, dtype=np_dtype),
            "gesv": lapack.get_lapack_funcs("gesv", dtype=np_dtype)}


def tipi_step_numpy(buf: dict, C: np.ndarray, h: np.ndarray, A: np.ndarray, S: np.ndarray, b: np.ndarray,
                    s: np.ndarray, group: dict, const: dict) -> tuple[np.ndarray, np.ndarray] | None:
    r"""One :meth:`TiPI.step` of one learner on NumPy arrays.

    ``buf`` holds the optimizer's state as arrays that the torch state shares: ``s``, ``xi`` (τ, B, n), ``a``,
    ``z`` (τ, B, m) (lag 0 = now), ``Sigma`` (n, n), ``delta_s`` (B, n) and ``step`` (a 0-d int64 array), all
    updated in place. C (m, n) and h (m,) are only read; the step comes from them, the model's A (n, m),
    S (n, n), b (n,), the sensors s (B, n), the hyperparameters of the parameter group ``group`` and their
    :func:`constants`. Formulas, order and index conventions are those of :func:`pitorch.optim.tipi_update`
    (docs/rules.md, "TiPI", steps 1-6; Martius, Der and Ay 2013; LpzRobots' ``pimax.cpp``).

    Returns:
        (ΔC, Δh) to add to C and h, or None while the window is filling and with ε_C = 0 (no update).
    """
    tau = group["tau"]
    B = s.shape[0]
    CT, AT, ST = C.T, A.T, S.T
    z = s @ CT + h
    act = np.tanh(z)
    sb, ab, zb, xib = buf["s"], buf["a"], buf["z"], buf["xi"]
    t = int(buf["step"])
    # ξ_t = s_t − (A a_{t−1} + S s_{t−1} + b); 0 before there is a previous step
    xi = s - (ab[0] @ AT + sb[0] @ ST + b) if t >= 1 else np.zeros_like(s)
    for x, new in ((sb, s), (ab, act), (zb, z), (xib, xi)):
        x[1:] = x[:-1]          # the window moves one lag back (an overlapping copy, which NumPy handles)
        x[0] = new
    if t >= 1 and group["recompute_g"]:   # z_{t−1} again with the C, h of now (pimax.cpp's gs_buffer)
        zb[1] = sb[1] @ CT + h
    buf["step"] += 1
    if t + 1 < tau + 1:
        return None
    th = np.tanh(zb)
    gp = G_PRIME_OFFSET - th * th                                   # g′_{t−l}, (τ, B, m)
    # Step 2: δs_{t−τ} = 0, δs_{t−l} = L_{t−l−1} δs_{t−l−1} + ξ_{t−l}, L v = A (g′ ⊙ C v) + S v
    ds = [None] * tau
    prev = ds[tau - 1] = xib[tau - 1]
    for lag in range(tau - 2, -1, -1):
        prev = ds[lag] = ((prev @ CT) * gp[lag + 1]) @ AT + prev @ ST + xib[lag]
    ds0 = ds[0] = _clip(ds[0], group["clip_delta"])
    # Step 3: Σ ← Σ + ε_Σ (⟨δs_t δs_tᵀ⟩ − Σ)
    Sigma = buf["Sigma"]
    Sigma += group["cov_rate"] * (ds0.T @ ds0 / B - Sigma)
    buf["delta_s"][...] = ds0
    # Step 4: δu_1 = (Σ + λ1)⁻¹ δs_t (an LU solve, as torch.linalg.solve's), δu_l = L_{t−l}ᵀ δu_{l−1},
    # Lᵀ u = Cᵀ (g′ ⊙ Aᵀ u) + Sᵀ u
    *_, x, info = const["gesv"](Sigma + const["ridge"], ds0.T)
    if info != 0:
        raise torch.linalg.LinAlgError(f"TiPI: Sigma + {SIGMA_REGULARIZATION:g} * 1 is singular (LAPACK gesv info "
                                       f"{info}); Sigma = {Sigma.tolist()}")
    lr = group["lr"]
    if isinstance(lr, torch.Tensor):   # one member's rate (1,) of a schedule over members
        lr = float(lr)
    if lr == 0:                    # after the solve, as on the torch path (a singular Σ + λ1 raises there too)
        return None
    du = [None, x.T]
    for lag in range(2, tau):
        u = du[lag - 1]
        du.append(((u @ A) * gp[lag]) @ C + u @ S)
    rate = lr / (RATE_SCALE * (tau - 1))
    rate_B, rate_h = rate / B, -rate * group["bias_factor"]
    sense2, metric, clip_C, clip_h = 2.0 * group["sense"], group["metric"], group["clip_C"], group["clip_h"]
    dC = dh = None
    # Step 5, per lag: μ = g′ ⊙ Aᵀ δu_l, ρ = 2α (C δs_{t−l}) ⊙ μ, the metric m = 1/g′², the clipped means
    for lag in range(1, tau):
        g = gp[lag]
        mu = g * (du[lag] @ A)
        rho_a = sense2 * (ds[lag] @ CT) * mu * ab[lag]
        if metric:
            w = 1.0 / (g * g)
            mu, rho_a = w * mu, w * rho_a
        step_C = _clip(rate_B * (mu.T @ ds[lag] - rho_a.T @ sb[lag]), clip_C)
        step_h = _clip(rate_h * (np.add.reduce(rho_a, 0) / B), clip_h)
        dC = step_C if dC is None else dC + step_C
        dh = step_h if dh is None else dh + step_h
    # Step 6: damping towards C_native = native · eye(m, n), after the learning increments
    damping = group["damping"]
    if damping:
        e = const["native"] - (C + dC)
        dC = dC + _clip(damping * (e * e * e), group["clip_damp"])
    return dC, dh


def check_action(a, act: torch.Tensor, shape: tuple[int, ...]) -> None:
    """``a`` (if given to :meth:`TiPI.step`) must be the noiseless tanh(C s + h) ``act`` of that shape."""
    if not isinstance(a, torch.Tensor) or tuple(a.shape) != tuple(shape):
        got = tuple(a.shape) if isinstance(a, torch.Tensor) else type(a).__name__
        raise ValueError(f"Invalid a: expected a tensor of shape {tuple(shape)}, got {got}")
    if not torch.allclose(a.detach().to(act), act, rtol=1e-5, atol=1e-5):
        err = (a.detach().to(act) - act).abs().max().item()
        raise ValueError(f"Invalid a: it differs from tanh(C s + h) by up to {err:.3g}; pass the "
                         f"noiseless controller output computed with the current C, h (or omit a)")


class SmallSteps:
    """The small path of :class:`pitorch.optim.TiPI` (its methods, kept here beside the arithmetic): NumPy views
    of the model, of C and h and of the state, cached between steps, and the step itself."""

    def _model_arrays(self, C: torch.Tensor):
        """NumPy views of the model's A, S, b for the small path. A model object's own CPU tensors of C's dtype
        are viewed without a copy, and the views are kept while the object holds the same tensors (a forward
        model learns in place); anything else goes through :meth:`_model` at every step."""
        model = self.model
        cache = self._np_model
        if cache is not None:
            A, S, b = model.A, model.S, model.b
            if A is cache[0] and S is cache[1] and b is cache[2] and cache[4] == (A.data_ptr(), S.data_ptr(),
                                                                                   b.data_ptr()):
                if self.check_finite:
                    self._check_model_finite(cache[3])
                return cache[3]
        parts = None
        m, n = C.shape[-2:]
        lead = tuple(C.shape[:-2])   # () or (1,): one learner
        if not isinstance(model, (tuple, list)) and hasattr(model, "A") and hasattr(model, "S") \
                and hasattr(model, "b"):
            parts = (model.A, model.S, model.b)
            ok = all(isinstance(x, torch.Tensor) and x.dtype == C.dtype and x.device.type == "cpu"
                     and not x.requires_grad for x in parts) and tuple(parts[0].shape) == (*lead, n, m) \
                and tuple(parts[1].shape) == (*lead, n, n) and tuple(parts[2].shape) == (*lead, n)
            if not ok:
                parts = None
        shapes = ((n, m), (n, n), (n,))
        if parts is None:
            self._np_model = None
            return tuple(numpy_view(x).reshape(shape) for x, shape in zip(self._model(C), shapes, strict=True))
        views = tuple(numpy_view(x).reshape(shape) for x, shape in zip(parts, shapes, strict=True))
        self._np_model = (*parts, views, tuple(x.data_ptr() for x in parts))
        if self.check_finite:
            self._check_model_finite(views)
        return views

    @staticmethod
    def _check_model_finite(views) -> None:
        for name, x in zip("ASb", views, strict=True):
            if not np.isfinite(x).all():
                raise ValueError(f"model {name} must be finite, found NaN or inf")

    def _step_numpy(self, C: torch.Tensor, h: torch.Tensor, sn: np.ndarray, a, group: dict) -> None:
        """:meth:`step` of one small learner on the CPU (:mod:`pitorch.optim.tipi_numpy`): the same rule in
        NumPy on views of the same memory. The state's tensors are replaced by private copies once (so that a
        ``state_dict()`` taken earlier, or an optimizer loaded from it, is not written into) and then updated
        in place; C and h are updated in place through their views, with their version counters bumped as a
        torch in-place operation would."""
        A, S, b = self._model_arrays(C)
        m, n = C.shape[-2:]
        lead = C.ndim - 2   # 0, or 1 for one stacked member
        views = self._np_params
        if views is None or views[0] != C.data_ptr() or views[1] != h.data_ptr():
            views = self._np_params = (C.data_ptr(), h.data_ptr(), numpy_view(C).reshape(m, n),
                                       numpy_view(h).reshape(m))
        Cn, hn = views[2], views[3]
        if a is not None:
            B = sn.shape[0]
            check_action(a, torch.from_numpy(np.tanh(sn @ Cn.T + hn)).reshape(*C.shape[:-2], B, m),
                         (*C.shape[:-2], B, m))
        buf = self._np_buffers
        state = self.state[C]
        if buf is None or state.get("s") is not buf["tensor"] or buf["s"].shape[1] != sn.shape[0] \
                or buf["s"].shape[0] != group["tau"]:
            state = self._state(C, sn.shape[0])
            buf = {}
            for key in ("s", "a", "z", "xi", "delta_s", "Sigma", "step"):
                arr = numpy_view(state[key]).copy()
                state[key] = torch.from_numpy(arr)   # the state keeps its leading member dimension
                if lead and key in ("s", "a", "z", "xi"):
                    arr = arr.reshape(arr.shape[0], *arr.shape[2:])
                elif lead and key in ("delta_s", "Sigma"):
                    arr = arr.reshape(arr.shape[1:])
                buf[key] = arr
            buf["tensor"] = state["s"]
            self._np_buffers = buf
        const = self._np_const
        if const is None or const["key"] != (group["native"], m, n, Cn.dtype):
            const = self._np_const = constants(group, m, n, Cn.dtype)
        step = tipi_step_numpy(buf, Cn, hn, A, S, b, sn, group, const)
        if step is not None:
            Cn += step[0]
            hn += step[1]
            increment_version(C)
            increment_version(h)
