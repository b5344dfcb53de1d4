"""Literal readings of LpzRobots' PiMax and Sox controller steps (selforg/controller/pimax.cpp and sox.cpp,
``step``, ``stepNoLearning`` and ``learn`` at georgmartius/lpzrobots 89cc518), in NumPy, for one robot: the
references of the tests that compare TiPI and Sox, fed by hand and in the training loop, with LpzRobots.

Both controllers step alike: when s_t arrives the action a_t = tanh(C s_t + h) is emitted with the C, h of before
(``stepNoLearning``); then ``learn`` forms ξ_t = s_t − (A a_{t−1} + S s_{t−1} + b) from the model *before* it
learns, steps C and h with it and with the model's matrices of before, and steps the model on the transition
(s_{t−1}, a_{t−1}) → s_t (:func:`lpz_model_step`).

PiMax (:func:`pimax_run`):

It keeps pimax.cpp's ring buffers indexed by time: ``a_buf[t]`` the action emitted at t, ``gs_buf[t−1]`` =
g′(C s_{t−1} + h) computed at step t with the C, h of step t, ``L_buf[t−1]`` = A diag(gs) C + S formed at step t,
``xi_buf[t]``; the window's δs_{t−l} = L_buf[t−l−1] δs_{t−l−1} + ξ_{t−l}, and C, h are incremented lag after lag.

The model step of both (``useExtendedModel``: S learned), with â = a + c_a A⁺ ξ (c_a: PiMax's ``causeaware``,
0 here; Sox's 0.01):

    A += clip(ε_A ξ âᵀ, 0.1),  A += clip(d (A_native − A)³, 0.1),
    S += clip(ε_A ξ sᵀ − 10 d S, 0.1),  b += clip(ε_A ξ − d b, 0.1).

Both take the a in â as tanh(C s_{t−1} + h) recomputed with the C, h of step t ("actually the same as a_tm1",
pimax.cpp's comment says: they differ by one update of C); ``model_action="emitted"`` takes a_{t−1} as emitted
instead, which is what a forward model fed the executed transitions learns from (the training loop's).

Two of pitorch's documented conventions (docs/rules.md, "TiPI") differ from pimax.cpp for τ ≥ 3 only, and can be
switched into the port: L formed from the current C with the buffered g′ (``current_L``), and ρ taken with the C of
the start of the step at every lag (``start_C``). The one convention of the fill is pitorch's: the controller's
buffers fill from the step ``start`` (pimax.cpp's first ``step`` call) and it learns from step start + τ on.
"""

import numpy as np
import torch


def _np(x):
    return (x.detach().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)).astype(np.float64)


def _clip(x, r):
    return np.clip(x, -r, r)


def lpz_model_step(A, S, b, A_native, xi, a, s, *, lr, damping, cause_aware=0.0):
    """The model step of both controllers (module docstring): A, S, b after it."""
    a_hat = a + cause_aware * (np.linalg.pinv(A) @ xi)
    A = A + _clip(np.outer(xi, a_hat) * lr, 0.1)
    A = A + _clip((A_native - A) ** 3 * damping, 0.1)
    S = S + _clip(np.outer(xi, s) * lr - 10 * damping * S, 0.1)
    b = b + _clip(xi * lr - damping * b, 0.1)
    return A, S, b


def pimax_run(C, h, model, sensors, *, tau, lr, sense=1.0, damping=1e-5, native=1.2, current_L=False,
              start_C=False, emitted_g=False, model_lr=None, model_action="recomputed", A_native=None, start=0):
    """pimax.cpp's loop over ``sensors`` (one robot, each of shape (n,) or (1, n)).

    Returns a dict: ``C``, ``h`` and the model's ``A``, ``S``, ``b`` at the end, and ``actions`` (T, m), the action
    emitted at each step. ``model_lr=None`` holds the model fixed; otherwise ε_A of the model step above, which
    learns every transition (s_{t−1}, a_{t−1}) → s_t, t ≥ 1, from the first (the controller's buffers start at
    ``start``); ``A_native`` defaults to the initial A. ``emitted_g`` takes g′ as 1.05 − a² of the emitted actions
    instead (this library's former convention)."""
    C, h, A, S, b = (_np(x) for x in (C, h, *model))
    A_native = A.copy() if A_native is None else _np(A_native)
    m, n = C.shape
    s_buf, a_buf, xi_buf, gs_buf, L_buf = {}, {}, {}, {}, {}
    Sigma = 0.01 * np.eye(n)
    C_native = native * np.eye(m, n)
    eps = lr / (100.0 * (tau - 1))
    actions = []
    for t, s_t in enumerate(sensors):
        s_buf[t] = _np(s_t).reshape(n)
        a_buf[t] = np.tanh(C @ s_buf[t] + h)                     # stepNoLearning: a_t with the C, h of now
        actions.append(a_buf[t])
        if t == 0:
            continue
        s, a_tm1 = s_buf[t - 1], a_buf[t - 1]
        xi = s_buf[t] - (A @ a_tm1 + b + S @ s)                  # learn(): ξ_t, the model of before
        z = C @ s + h                                            # z_{t−1} with the C, h of now
        a_hat = np.tanh(z) if model_action == "recomputed" else a_tm1
        learns = t > start                                       # the controller's buffers hold s_start on
        if learns:
            xi_buf[t] = xi
            gs_buf[t - 1] = 1.05 - (a_tm1 ** 2 if emitted_g else np.tanh(z) ** 2)
            L_buf[t - 1] = A @ (C * gs_buf[t - 1][:, None]) + S
        if learns and t - start >= tau:
            def L(k, C=C, A=A, S=S):   # the model of this step, before it learns
                return A @ (C * gs_buf[k][:, None]) + S if current_L else L_buf[k]

            ds = {tau: np.zeros(n)}
            for lag in range(tau - 1, -1, -1):
                ds[lag] = (L(t - lag - 1) @ ds[lag + 1] if lag < tau - 1 else 0.0) + xi_buf[t - lag]
            ds[0] = _clip(ds[0], 0.1)
            Sigma = Sigma + (np.outer(ds[0], ds[0]) - Sigma) * 0.01
            du = {1: np.linalg.solve(Sigma + 1e-4 * np.eye(n), ds[0])}
            for lag in range(2, tau):
                du[lag] = L(t - lag).T @ du[lag - 1]
            C_start = C.copy()
            for lag in range(1, tau):
                al, sl, gs = a_buf[t - lag], s_buf[t - lag], gs_buf[t - lag]
                dmu = (A.T @ du[lag]) * gs
                epsrel = ((C_start if start_C else C) @ ds[lag]) * dmu * 2 * sense
                metric = 1.0 / gs ** 2
                C = C + _clip((np.outer(dmu, ds[lag]) - np.outer(epsrel * al, sl)) * metric[:, None] * eps, 0.015)
                h = h + _clip(epsrel * al * metric * (-eps), 0.05)
            C = C + _clip((C_native - C) ** 3 * damping, 0.05)
        if model_lr is not None:                                 # the model learns last
            A, S, b = lpz_model_step(A, S, b, A_native, xi, a_hat, s, lr=model_lr, damping=damping)
    return {"C": C, "h": h, "A": A, "S": S, "b": b, "actions": np.array(actions)}


def pimax_loop(C, h, model, sensors, **kw):
    """C and h after pimax.cpp's loop over ``sensors`` (:func:`pimax_run`)."""
    out = pimax_run(C, h, model, sensors, **kw)
    return out["C"], out["h"]


def sox_step(C, h, A, S, b, x, y_c, x_f, eps, sense, damping, native, log_error, clip):
    """A literal reading of Sox's controller step (sox.cpp's ``learn``, harmony and creativity 0) for one row, with
    NumPy's pinv (SVD) for L⁺: C, h and the time-loop error E = vᵀv."""
    xi = x_f - (A @ y_c + S @ x + b)
    z = C @ x + h
    y = np.tanh(z)
    gp = 1 - y ** 2
    L = A @ np.diag(gp) @ C + S
    Lp = np.linalg.pinv(L)
    v = Lp @ xi
    chi = Lp.T @ v
    mu = np.diag(gp) @ A.T @ chi
    rho = 2 * sense * (mu * (C @ v))
    E = v @ v
    w = 0.1 / (E + 0.001) if log_error else 1.0
    C = C + np.clip(w * eps * (np.outer(mu, v) - np.outer(rho * y, x)), -clip, clip)
    m, n = C.shape
    C = C + np.clip(damping * (native * np.eye(m, n) - C) ** 3, -clip, clip)
    h = h + np.clip(-w * eps * rho * y, -clip, clip)
    return C, h, E


def sox_run(C, h, model, sensors, *, lr, sense=1.0, damping=1e-5, native=1.2, log_error=False, clip=0.05,
            model_lr, model_damping=1e-5, cause_aware=0.01, model_action="recomputed", A_native=None, start=0):
    """sox.cpp's loop over ``sensors`` (one robot): per step t the action a_t with the C, h of before, then (t ≥ 1)
    the controller step from (s_{t−1}, a_{t−1}, s_t) with the model of before (from t > ``start`` on), then the
    model step (every t ≥ 1). Returns a dict as :func:`pimax_run`."""
    C, h, A, S, b = (_np(x) for x in (C, h, *model))
    A_native = A.copy() if A_native is None else _np(A_native)
    n = C.shape[1]
    prev, actions = None, []
    for t, s_t in enumerate(sensors):
        s_t = _np(s_t).reshape(n)
        a_t = np.tanh(C @ s_t + h)
        actions.append(a_t)
        if prev is not None:
            s, a = prev
            xi = s_t - (A @ a + S @ s + b)
            a_hat = np.tanh(C @ s + h) if model_action == "recomputed" else a
            if t > start:
                C, h, _ = sox_step(C, h, A, S, b, s, a, s_t, lr, sense, damping, native, log_error, clip)
            A, S, b = lpz_model_step(A, S, b, A_native, xi, a_hat, s, lr=model_lr, damping=model_damping,
                                     cause_aware=cause_aware)
        prev = (s_t, a_t)
    return {"C": C, "h": h, "A": A, "S": S, "b": b, "actions": np.array(actions)}
