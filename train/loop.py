"""The one training loop: act, step the worlds, learn the forward model, take the controller's PI step, log.

Only the pieces differ between experiments: a world (``reset``, ``step``; optionally the true ``T``, ``V``,
``D1`` for diagnostics), a controller module, a forward model (``learn``, ``V``, ``T``, ``D``) and a rule
that updates the controller from the model. The rule never sees the world's true matrices; those feed only
the ``info/pi_true`` and ``model/*_error`` logs.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch

import pitorch
from pitorch._checks import all_finite
from pitorch.estimators import OnlineGaussianPI

from .checkpoint import checkpoint_path, load, save_atomic
from .logging import RunLogger

SPECTRUM_STEPS = 256
PHASE_STEPS = 500
CHECKPOINT_SECONDS = 30.0
"""A checkpoint is written after the first step, every ``checkpoint_every`` steps, and at least this often."""
STOP = threading.Event()
"""Set by the CLI's SIGINT/SIGTERM handler: the loop stops at the next step boundary after a checkpoint."""
FAULT_ENV = "PITORCH_FAULT"
"""Fault injection for tests of interruption and resume: ``PITORCH_FAULT=SIGKILL@k`` (or ``SIGINT@k``,
``SIGTERM@k``) makes the process send itself that signal right after loop step k, once its logs are flushed
(a crash after events past the last checkpoint reached the disk). Deterministic, unlike a timer."""


def _fault_plan() -> tuple[int, int] | None:
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return None
    try:
        name, step = spec.split("@")
        return int(getattr(signal, name)), int(step)
    except (ValueError, AttributeError):
        raise ValueError(f"{FAULT_ENV} must look like SIGKILL@120 (a signal name and a loop step), "
                         f"got {spec!r}") from None

__all__ = ["STOP", "Rule", "GradientRule", "HebbianRule", "TiPIRule", "DEPRule", "LinearizedPIRule", "linearized_loop",
           "Setup", "Loop", "WorldDivergedError", "diagnostics"]


class _Ring:
    """The last ``capacity`` rows pushed, oldest first (``value()``), at one in-place copy per push."""

    def __init__(self, capacity: int, shape: tuple[int, ...], dtype, device):
        self.buf = torch.zeros(capacity, *shape, dtype=dtype, device=device)
        self.count = 0

    def push(self, row: torch.Tensor) -> None:
        self.buf[self.count % self.buf.shape[0]] = row
        self.count += 1

    def value(self) -> torch.Tensor:
        cap = self.buf.shape[0]
        if self.count <= cap:
            return self.buf[:self.count].clone()
        return torch.roll(self.buf, -(self.count % cap), 0)

    def load(self, rows: torch.Tensor) -> None:
        rows = rows[-self.buf.shape[0]:].to(self.buf)
        self.buf.zero_()
        self.buf[:rows.shape[0]] = rows
        self.count = rows.shape[0]


class WorldDivergedError(RuntimeError):
    """The world returned NaN, inf or a sensor value beyond ``max_abs_sensor``: the run stops after
    checkpointing the last good state."""


class Rule(Protocol):
    """Updates the controller once per loop step from the model; returns guard counters to log."""

    def step(self, s: torch.Tensor, a: torch.Tensor, s_next: torch.Tensor) -> dict[str, int]: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


class _GuardedRule:
    """The loop's numerical guard around a controller update (see the README's Reliability section).

    After the update, the model's loop R̂ = T̂ + V̂ C must keep spectral radius < ``max_radius`` and move by at
    most ``max_delta`` (Frobenius norm of ΔR̂). Otherwise the step is scaled back by halves (the rules here
    take steps proportional to their learning rate: SGD without momentum, MetricGradient, PullbackGradient,
    HebbianPI), up to ``retries`` times, and dropped if none is acceptable. ``guard/shrunk`` counts the
    steps that were shrunk, ``guard/rejected`` those dropped, ``guard/unstable_model`` the steps skipped
    because the learned model itself has no stationary state.
    """

    def __init__(self, optimizer, controller, model, *, max_radius: float = 0.995, max_delta: float = 0.05,
                 retries: int = 6, scheduler=None):
        self.optimizer, self.controller, self.model = optimizer, controller, model
        self.max_radius, self.max_delta, self.retries = max_radius, max_delta, retries
        self.scheduler = scheduler
        self.params = [p for g in optimizer.param_groups for p in g["params"]]

    def _update(self, s, a, s_next) -> dict[str, int] | None:
        raise NotImplementedError

    @torch.no_grad()
    def _acceptable(self, R_before) -> bool:
        R = self.model.closed_loop(self.controller.C)
        return bool((pitorch.spectral_radius(R) < self.max_radius)
                    & (torch.linalg.matrix_norm(R - R_before) <= self.max_delta))   # one host synchronisation

    def step(self, s, a, s_next) -> dict[str, int]:
        with torch.no_grad():
            R_before = self.model.closed_loop(self.controller.C).detach()
        before = [p.detach().clone() for p in self.params]
        skipped = self._update(s, a, s_next)
        if self.scheduler is not None:
            self.scheduler.step()
        if skipped:
            return skipped
        if self._acceptable(R_before):
            return {}
        with torch.no_grad():
            delta = [p.detach() - b for p, b in zip(self.params, before, strict=True)]
            for _ in range(self.retries):
                delta = [0.5 * d for d in delta]
                for p, b, d in zip(self.params, before, delta, strict=True):
                    p.copy_(b + d)
                if self._acceptable(R_before):
                    return {"guard/shrunk": 1}
            for p, b in zip(self.params, before, strict=True):
                p.copy_(b)
        return {"guard/rejected": 1}

    def state_dict(self) -> dict:
        out = {"optimizer": self.optimizer.state_dict()}
        if self.scheduler is not None:
            out["scheduler"] = self.scheduler.state_dict()
        return out

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        if self.scheduler is not None:
            self.scheduler.load_state_dict(state["scheduler"])


class GradientRule(_GuardedRule):
    r"""Gradient ascent on K = I − damping · tr Σ (Eq. 37) of the *model's* loop R̂ = T̂ + V̂ C with D̂.

    Any torch optimizer does the step (``torch.optim.SGD``: the naive rule, Eq. 36, 38;
    :class:`pitorch.optim.PullbackGradient` with ``response=lambda: model.V``: the consistent rule, Eq. 43, 44).
    The PI grows without bound towards spectral radius 1 (the paper: the rule holds "as long as all
    eigenvalues of RRᵀ are less than one"), so undamped ascent meets the guard of :class:`_GuardedRule`
    instead of NaN.
    """

    def __init__(self, optimizer, controller, model, *, damping: float = 0.0, tau: int = 1, **guard):
        super().__init__(optimizer, controller, model, **guard)
        self.damping, self.tau = damping, tau

    def objective(self) -> torch.Tensor:
        R = self.model.closed_loop(self.controller.C)
        # the model's D̂ is symmetric positive definite by construction: skip the input validation (the
        # stability check still runs); a non-finite value is caught below
        return pitorch.pi_objective(R, self.model.D, damping=self.damping, tau=self.tau, check=False)

    def _update(self, s, a, s_next):
        self.optimizer.zero_grad()
        try:
            if self.tau == 1:
                # ∂K/∂R by the hand-written adjoint (no autograd graph through the Lyapunov solve), then
                # ∂K/∂C = V̂ᵀ ∂K/∂R (Eq. 61) and through C(p) by autograd (c and φ of a rotation controller)
                C = self.controller.C
                _, dK_dR = pitorch.pi_objective_grad(self.model.closed_loop(C.detach()), self.model.D,
                                                     self.damping, check=False, value=False)
                grad_C = -(self.model.V.mT @ dK_dR)
                if not all_finite(grad_C):
                    return {"guard/unstable_model": 1}
                if C.is_leaf and C.requires_grad:   # a LinearController's C: set the gradient, no autograd
                    C.grad = grad_C if C.grad is None else C.grad + grad_C
                else:
                    C.backward(grad_C)
                    if not self._grads_finite():
                        return {"guard/unstable_model": 1}
            else:
                loss = -self.objective()
                if not bool(torch.isfinite(loss)):
                    return {"guard/unstable_model": 1}
                loss.backward()
                if not self._grads_finite():
                    return {"guard/unstable_model": 1}
        except (pitorch.UnstableDynamicsError, ValueError):
            return {"guard/unstable_model": 1}
        self.optimizer.step()
        return None

    def _grads_finite(self) -> bool:
        return all(p.grad is None or all_finite(p.grad) for p in self.params)


class HebbianRule(_GuardedRule):
    """The local rule (Eq. 52, 53): :class:`pitorch.optim.HebbianPI` fed with each step's sensor batch s_{t+1}."""

    def _update(self, s, a, s_next):
        self.optimizer.step(s_next)
        return None


class TiPIRule:
    """The TiPI rule (Martius, Der, Ay 2013) driving a tanh controller: :class:`pitorch.optim.TiPI` is fed the
    sensor batch s_t the controller acted on, and an optional learning-rate ``scheduler`` is stepped after each
    update. TiPI clips its own steps, so no guard is added."""

    def __init__(self, optimizer, scheduler=None):
        self.optimizer, self.scheduler = optimizer, scheduler

    def step(self, s, a, s_next) -> dict[str, int]:
        self.optimizer.step(s)
        if self.scheduler is not None:
            self.scheduler.step()
        return {}

    def state_dict(self) -> dict:
        out = {"optimizer": self.optimizer.state_dict()}
        if self.scheduler is not None:
            out["scheduler"] = self.scheduler.state_dict()
        return out

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        if self.scheduler is not None:
            self.scheduler.load_state_dict(state["scheduler"])


class DEPRule:
    """Differential extrinsic plasticity (:class:`pitorch.optim.DEP`) driving a :class:`models.DEPController`:
    after each world step it is fed the new sensors s_{t+1} and the motor values a_t that led to them. DEP
    rewrites C from its window every step, so there is no learning rate to schedule and no guard."""

    def __init__(self, optimizer):
        self.optimizer = optimizer

    def step(self, s, a, s_next) -> dict[str, int]:
        self.optimizer.step(s_next, a)
        return {}

    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])


def linearized_loop(controller, model, s: torch.Tensor) -> torch.Tensor:
    r"""R_b = Â diag(g′(z_b)) C + Ŝ at the states s_b (B, n), z = C s + h, g′ = 1 − tanh²: (B, n, n).

    The tanh loop's linear response at each state (the nonlinear counterpart of Eq. 10), differentiable in
    the controller's C and h."""
    z = s @ controller.C.mT + controller.h
    gp = 1 - torch.tanh(z) ** 2
    return model.S + (model.A * gp.unsqueeze(-2)) @ controller.C


class LinearizedPIRule(_GuardedRule):
    r"""The generic alternative to TiPI from the linear machinery: ascent on the mean over recent states of the
    time-local PI of the loop linearized at each state, ½ ln|Σ_{τ|0}(R_b, D̂)| − ½ ln|D̂|
    (:func:`pitorch.time_local_pi`), R_b = Â diag(g′(z_b)) C + Ŝ (:func:`linearized_loop`), differentiated by
    autograd in C and h, stepped with :class:`pitorch.optim.PullbackGradient` whose response is the effective
    motor response Â diag(⟨g′⟩) (its (VᵀV)⁻¹ is TiPI's 1/g′² metric when Â = 1).

    The stationary PI (Eq. 18) would not do: it does not exist where the linearization is unstable, which is
    exactly where a bounded tanh loop oscillates. The steps are clipped elementwise like TiPI's (±``clip_C``
    for C, ±``clip_h`` for h), so that the comparison with TiPI is one of directions.
    """

    def __init__(self, optimizer, controller, model, *, tau: int = 2, window: int = 4, clip_C: float = 0.015,
                 clip_h: float = 0.05, **guard):
        super().__init__(optimizer, controller, model, **guard)
        self.tau, self.window, self.clip_C, self.clip_h = tau, window, clip_C, clip_h
        self.recent: list[torch.Tensor] = []

    def _acceptable(self, R_before) -> bool:
        return True  # the time-local PI exists for every R; the steps are clipped instead

    def _update(self, s, a, s_next):
        self.recent = (self.recent + [s.detach()])[-self.window:]
        states = torch.cat(self.recent, 0)
        C, h = self.controller.C, self.controller.h
        before = C.detach().clone(), h.detach().clone()
        self.optimizer.zero_grad()
        R = linearized_loop(self.controller, self.model, states)
        (-pitorch.time_local_pi(R, self.model.D, self.tau).mean()).backward()
        self.optimizer.step()
        with torch.no_grad():
            C.copy_(before[0] + (C - before[0]).clamp(-self.clip_C, self.clip_C))
            h.copy_(before[1] + (h - before[1]).clamp(-self.clip_h, self.clip_h))
        return None

    def state_dict(self) -> dict:
        return super().state_dict() | {"recent": [x.cpu() for x in self.recent]}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        device = self.model.D.device
        self.recent = [x.to(device) for x in state["recent"]]


@dataclass
class Setup:
    """The pieces of one run. ``extra_scalars(loop)`` may add experiment-specific scalars at log steps;
    ``figures(loop)`` may return {tag: matplotlib figure} at the end."""

    world: Any
    controller: torch.nn.Module
    model: Any
    rule: Any
    generator: torch.Generator
    extra_scalars: Any = None
    figures: Any = None
    info: dict = field(default_factory=dict)


def _dominant_angle(R: torch.Tensor) -> float:
    lam = torch.linalg.eigvals(R)
    top = lam[lam.abs().argmax()]
    return abs(math.atan2(top.imag.item(), top.real.item()))


def _pi_or_nan(R, D) -> float:
    # D is a learned D̂ or a world's D1 + V D2 Vᵀ, symmetric positive definite by construction: the input
    # validation is skipped (a third of a log step); the stability check and the Cholesky factors still run
    try:
        return pitorch.predictive_information(R, D, check=False).item()
    except (pitorch.UnstableDynamicsError, ValueError):
        return float("nan")


def effective_gain(controller, s: torch.Tensor | None) -> torch.Tensor:
    """C for a linear controller; diag(⟨g′(C s + h)⟩) C, the batch-mean linearization, for a tanh controller;
    the controller's own ``gain(s)`` where it has one (the DEP controller's normalized response)."""
    C = controller.C.detach()
    if s is not None and hasattr(controller, "gain"):
        return controller.gain(s.to(C.dtype)).detach()
    if s is not None and hasattr(controller, "derivative"):
        C = controller.derivative(s).mean(0).unsqueeze(-1) * C
    return C


@torch.no_grad()
def diagnostics(world, controller, model, s: torch.Tensor | None = None) -> dict[str, float]:
    """The contract scalars for the current controller (one host synchronisation point). For a tanh
    controller the loop is linearized at the current states (batch-mean gain g′)."""
    C = effective_gain(controller, s)
    out: dict[str, float] = {}
    R_model = model.closed_loop(C)
    out["info/pi_model"] = _pi_or_nan(R_model, model.D)
    true_R = None
    if all(hasattr(world, k) for k in ("T", "V", "D1")):
        true_R = world.closed_loop(C)
        D2 = getattr(controller, "D2", None)
        out["info/pi_true"] = _pi_or_nan(true_R, world.noise_covariance(D2))
        out["model/response_error"] = torch.linalg.matrix_norm(model.V - world.V).item()
        out["model/world_error"] = torch.linalg.matrix_norm(model.T - world.T).item()
    R = true_R if true_R is not None else R_model
    out["controller/spectral_radius"] = pitorch.spectral_radius(R).item()
    out["controller/normality"] = torch.linalg.matrix_norm(R @ R.mT - R.mT @ R).item()
    if R.shape[-1] >= 2:
        out["controller/phi"] = _dominant_angle(R)
    # a PI that does not exist (the loop, or its linearization, has spectral radius >= 1) is not logged
    out = {k: v for k, v in out.items() if math.isfinite(v)}
    if hasattr(controller, "phi") and hasattr(controller, "c"):
        out["controller/angle"] = controller.phi.item()
        out["controller/c"] = controller.c.item()
    return out


class Loop:
    """Runs a :class:`Setup` for a number of steps with logging and checkpoints in ``run_dir``.

    Args:
        setup: the pieces.
        run_dir: where TensorBoard events, ``metrics.jsonl`` and ``checkpoint.pt`` go.
        cfg: the experiment config (fields of :class:`train.config.BaseConfig` are used).
        progress: show a tqdm bar.
    """

    def __init__(self, setup: Setup, run_dir: str | Path, cfg, *, progress: bool = True):
        self.setup, self.run_dir, self.cfg, self.progress = setup, Path(run_dir), cfg, progress
        self.step = 0
        n = setup.model.n_sensors
        dtype = setup.model.D.dtype
        device = setup.model.D.device
        self.pi_estimate = OnlineGaussianPI(n, tau=1, decay=cfg.pi_decay, dtype=dtype, device=device)
        self._phase = _Ring(PHASE_STEPS, (n,), dtype, device)
        self._recent = _Ring(SPECTRUM_STEPS, (min(setup.world.batch, 8), n), dtype, device)
        self.trajectory: list[dict[str, float]] = []
        self.guards: dict[str, int] = {}
        self.err_sum = torch.zeros((), dtype=dtype, device=device)
        self.err_count = 0
        self.stop_requested = False
        self.loop_seconds = 0.0
        self.steps_run = 0

    # -- checkpoints ------------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        su = self.setup
        return {
            "step": self.step,
            "world": su.world.state_dict(),
            "controller": su.controller.state_dict(),
            "model": su.model.state_dict(),
            "rule": su.rule.state_dict(),
            "generator": su.generator.get_state(),
            "pi_estimate": self.pi_estimate.state_dict(),
            "phase": self.phase.cpu(),
            "recent": self.recent.cpu(),   # oldest first, as read back by load_state_dict
            "trajectory": list(self.trajectory),
            "guards": dict(self.guards),
            "err_sum": self.err_sum.cpu(),
            "err_count": self.err_count,
        }

    def load_state_dict(self, state: dict) -> None:
        su = self.setup
        device = su.model.D.device
        self.step = int(state["step"])
        su.world.load_state_dict(state["world"])
        su.controller.load_state_dict(state["controller"])
        su.model.load_state_dict(state["model"])
        su.rule.load_state_dict(state["rule"])
        su.generator.set_state(state["generator"])
        self.pi_estimate.load_state_dict(state["pi_estimate"])
        self._phase.load(state["phase"].to(device))
        self._recent.load(state["recent"].to(device))
        self.trajectory = list(state["trajectory"])
        self.guards = dict(state["guards"])
        self.err_sum = state["err_sum"].to(device)
        self.err_count = int(state["err_count"])

    def save(self) -> None:
        save_atomic(self.state_dict(), checkpoint_path(self.run_dir))

    def resume(self) -> None:
        self.load_state_dict(load(checkpoint_path(self.run_dir)))

    @property
    def phase(self) -> torch.Tensor:
        """The first world's last PHASE_STEPS sensor states, oldest first, shape (≤ PHASE_STEPS, n)."""
        return self._phase.value()

    @property
    def recent(self) -> torch.Tensor:
        """Up to 8 worlds' last SPECTRUM_STEPS states, oldest first, shape (≤ SPECTRUM_STEPS, ≤ 8, n)."""
        return self._recent.value()

    def dominant_frequency(self) -> float | None:
        """Frequency (cycles per step, in (0, ½]) of the largest peak of the sensors' power spectrum over the
        last SPECTRUM_STEPS steps (Hann window, mean removed, summed over sensors and up to 8 worlds)."""
        x = self.recent
        if x.shape[0] < SPECTRUM_STEPS // 2:
            return None
        x = x - x.mean(0)
        w = torch.hann_window(x.shape[0], periodic=False, dtype=x.dtype, device=x.device)
        power = torch.fft.rfft(x * w[:, None, None], dim=0).abs().pow(2).sum((1, 2))
        k = int(power[1:].argmax()) + 1
        return k / x.shape[0]

    # -- the loop ---------------------------------------------------------------------------------------

    def _log(self, logger: RunLogger) -> None:
        su = self.setup
        values = diagnostics(su.world, su.controller, su.model, su.world.state)
        freq = self.dominant_frequency()
        if freq is not None:
            values["sensors/dominant_frequency"] = freq
        if hasattr(su.world, "distance"):
            values["world/distance"] = float(su.world.distance.mean())
        values["info/pi_estimate"] = self.pi_estimate.value().item()
        if self.err_count:
            values["model/prediction_error"] = (self.err_sum / self.err_count).item()
        self.err_sum.zero_()
        self.err_count = 0
        for k, v in self.guards.items():
            values[k] = float(v)
        optimizer = getattr(su.rule, "optimizer", None)
        if optimizer is not None and "lr" in optimizer.param_groups[0]:   # the next update's rate, as a curve
            values["controller/lr"] = float(optimizer.param_groups[0]["lr"])
        if su.extra_scalars is not None:
            values.update(su.extra_scalars(self))
        bad = [k for k, v in values.items() if not math.isfinite(v)]
        if bad:   # e.g. a PI estimate of +inf for an exactly linear sensor relation: never logged as a value
            self.guards["guard/nonfinite_scalars"] = self.guards.get("guard/nonfinite_scalars", 0) + len(bad)
            values = {k: v for k, v in values.items() if k not in bad}
            values["guard/nonfinite_scalars"] = float(self.guards["guard/nonfinite_scalars"])
        logger.scalars(self.step, values)
        self.trajectory.append({"step": self.step, **{k: v for k, v in values.items()
                                                      if isinstance(v, float) and math.isfinite(v)}})
        if self.step % self.cfg.histogram_every == 0:
            logger.histogram("controller/C", su.controller.C.detach().cpu(), self.step)

    def run(self, total_steps: int, logger: RunLogger) -> str:
        """Run until ``total_steps``; returns "done" or "interrupted" (after a checkpoint)."""
        from tqdm.auto import tqdm

        su, cfg = self.setup, self.cfg
        if self.step == 0 and not self.trajectory:
            su.world.reset()
            self._log(logger)
        s = su.world.state
        bar = tqdm(total=total_steps, initial=self.step, disable=not self.progress, desc=self.run_dir.name,
                   dynamic_ncols=True, leave=False)
        t0 = last_save = time.perf_counter()
        start_step = self.step
        fault = _fault_plan()
        status = "done"
        try:
            while self.step < total_steps:
                if self.stop_requested or STOP.is_set():
                    status = "interrupted"
                    break
                with torch.no_grad():
                    a = su.controller(s)
                    s_next = su.world.step(a)
                lo, hi = torch.aminmax(s_next.mT if s_next.mT.is_contiguous() else s_next)   # NaN: fails below
                if not bool((lo >= -cfg.max_abs_sensor) & (hi <= cfg.max_abs_sensor)):
                    bad = (~(s_next.abs() <= cfg.max_abs_sensor)).nonzero()[0].tolist()
                    su.world.state = s          # the last good state
                    self.save()
                    what = "a non-finite" if not bool(torch.isfinite(s_next[bad[0]]).all()) else \
                        f"a diverging (|s| > max_abs_sensor = {cfg.max_abs_sensor:g})"
                    raise WorldDivergedError(
                        f"the world returned {what} sensor value at step {self.step + 1}: "
                        f"s[{bad[0]}] = {s_next[bad[0]].tolist()} (the last good state is checkpointed in "
                        f"{checkpoint_path(self.run_dir)})")
                done = getattr(su.world, "done", None)
                if done is not None and done.any():   # reset copies: no transition to learn from
                    keep = torch.as_tensor(~done, device=s.device)
                    xi = su.model.learn(s[keep], a[keep], s_next[keep]) if bool(keep.any()) else s_next[:0]
                else:
                    xi = su.model.learn(s, a, s_next)
                if xi.shape[0]:
                    self.err_sum += (xi * xi).sum(-1).mean()
                    self.err_count += 1
                self.pi_estimate.update(s_next)
                if self.step >= cfg.warmup and (self.step - cfg.warmup) % cfg.update_every == 0:
                    for k, v in su.rule.step(s, a, s_next).items():
                        self.guards[k] = self.guards.get(k, 0) + v
                s = s_next
                self.step += 1
                self._phase.push(s[0].detach())
                self._recent.push(s[:self._recent.buf.shape[1]].detach())
                if self.step % cfg.log_every == 0 or self.step == total_steps:
                    self._log(logger)
                    bar.update(self.step - bar.n)
                due = self.step % cfg.checkpoint_every == 0 or self.step == 1 or \
                    time.perf_counter() - last_save > CHECKPOINT_SECONDS
                if due and self.step < total_steps:
                    logger.flush()      # the logs up to the checkpoint are on disk before it is
                    self.save()
                    last_save = time.perf_counter()
                if fault is not None and self.step == fault[1]:
                    logger.flush()
                    os.kill(os.getpid(), fault[0])
        finally:
            self.loop_seconds += time.perf_counter() - t0
            self.steps_run += self.step - start_step
            bar.close()
        logger.flush()
        self.save()
        return status
