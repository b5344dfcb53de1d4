"""The one training loop: act, step the worlds, learn the forward model and take the controller's step, log.

The order within a step is the rule's (``rule.order``, one of :data:`ORDERS`, read once when the loop is built):

* ``"lpzrobots"`` — LpzRobots' controller step (``pimax.cpp``, ``sox.cpp``): when s_{t+1} arrives the controller
  first emits a_{t+1} on it with the C, h of before; then the rule learns from the transition (s_t, a_t, s_{t+1})
  that ended there, reading ξ and the model as they were before the model learns that transition; then the model
  learns it. The loop keeps the emitted a_{t+1} for the next step (and in its checkpoints). TiPI and Sox take it
  by default.
* ``"rule_first"`` — the rule steps, then the model learns the transition; the next action is emitted after both.
* ``"model_first"`` — the model learns the transition, then the rule steps (DEP, the gradient and Hebbian rules).

It runs P ≥ 1 members at once: every tensor of its set-up carries a leading member dimension P
(:mod:`train.stacking`; a single run is P = 1), and every per-run quantity — the online PI estimate, the
prediction error, the guard counters, the rings behind the spectrum and the phase portrait, the trajectory — is
kept per member, each member's scalars logged to its own logger. Only the pieces differ between experiments: a
world (``reset``, ``step``; optionally the true ``T``, ``V``, ``D1`` for diagnostics), a controller module, a
forward model (``learn``, ``V``, ``T``, ``D``) and a rule (:mod:`train.updates`) that updates the controller
from the model. The rule never sees the world's true matrices; those feed only the ``info/pi_true`` and
``model/*_error`` logs (:mod:`train.diagnostics`).
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from pathlib import Path

import torch

from pitorch.online import OnlineGaussianPI
from pitorch.small import Views, choose, numpy_view
from pitorch.train.checkpoint import CheckpointError, checkpoint_path, load, save_atomic
from pitorch.train.diagnostics import (
    PHASE_STEPS,
    SPECTRUM_DTYPE,
    SPECTRUM_STEPS,
    Ring,
    diagnostics,
    dominant_frequencies,
)
from pitorch.train.rule_specs import RULE_ORDERS as ORDERS  # the orders of a step (module docstring)
from pitorch.train.setup import Setup
from pitorch.train.stacking import BodyStack, member_view, stack_setups
from pitorch.train.tensorboard import RunLogger, RunLoggers, histogram_protos
from pitorch.xp import NUMPY, TORCH

CHECKPOINT_SECONDS = 30.0
"""A checkpoint is written after the first step, every ``checkpoint_every`` steps, and at least this often."""
STOP = threading.Event()
"""Set by the CLI's SIGINT/SIGTERM handler: the loop stops at the next step boundary after a checkpoint."""
FAULT_ONCE_ENV = "PITORCH_FAULT_ONCE"
"""With ``PITORCH_FAULT``: a file path; the fault fires only if the file does not exist yet, and creates it
first, so that a process restarted after the fault (a Ray Tune trial) runs on."""
FAULT_ENV = "PITORCH_FAULT"
"""Fault injection for tests of interruption and resume: ``PITORCH_FAULT=SIGKILL@k`` (or ``SIGINT@k``,
``SIGTERM@k``) makes the process send itself that signal right after loop step k, once its logs are flushed
(a crash after events past the last checkpoint reached the disk). Deterministic, unlike a timer."""


def _fault_armed() -> bool:
    once = os.environ.get(FAULT_ONCE_ENV)
    if not once:
        return True
    marker = Path(once)
    if marker.exists():
        return False
    marker.touch()
    return True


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

__all__ = ["STOP", "FAULT_ENV", "ORDERS", "Loop", "WorldDivergedError"]


class WorldDivergedError(RuntimeError):
    """The world returned NaN, inf or a sensor value beyond ``max_abs_sensor``: the run stops after
    checkpointing the last good state. ``member`` is the index of the member whose world diverged."""

    def __init__(self, message: str, member: int):
        super().__init__(message)
        self.member = member


class Loop:
    """Runs a stacked :class:`train.setup.Setup` of P members for a number of steps, with logging and checkpoints
    in ``run_dir``.

    Args:
        setup: the members' pieces, stacked (:func:`train.stacking.stack_setups`); one member's set-up as its
            builder made it is stacked here, as a population of one (its own modules keep their initial state:
            the loop's are ``loop.setup``'s).
        run_dir: where ``checkpoint.pt`` goes (each member's TensorBoard events go to its own logger).
        cfg: the experiment config (fields of :class:`train.config.BaseConfig` are used; the members share them).
        member_cfgs: each member's own config (default: ``cfg`` for a single member), read by its
            ``extra_scalars`` and ``figures``.
        progress: show a tqdm bar.
        on_log: ``on_log(step, rows)``, called at every logging step with the members' scalars (a study reports
            them).
    """

    def __init__(self, setup: Setup, run_dir: str | Path, cfg, member_cfgs=None, *, progress: bool = True,
                 on_log=None):
        if "members" not in setup.info:   # one member's set-up, as its builder made it: a population of one
            setup = stack_setups([setup])
        self.setup, self.run_dir, self.cfg, self.progress = setup, Path(run_dir), cfg, progress
        self.on_log = on_log
        self.global_step = 0
        n = setup.model.n_sensors
        dtype = setup.model.D.dtype
        device = setup.model.D.device
        P = self.members = setup.controller.members
        self.member_cfgs = list(member_cfgs) if member_cfgs is not None else [cfg] * P
        self.member_extras = [su.extra_scalars for su in setup.info["members"]]
        self.pi_estimate = OnlineGaussianPI(n, tau=1, decay=cfg.pi_decay, dtype=dtype, device=device, members=P)
        self._phase = Ring(PHASE_STEPS, (P, n), dtype, device)
        # the spectrum's window is kept in the spectrum's own precision (SPECTRUM_DTYPE): a float64 window was
        # converted as a whole at every log step (a population of 64 tanh chains: 786k values each time)
        recent_dtype = SPECTRUM_DTYPE if dtype == torch.float64 else dtype
        self._recent = Ring(SPECTRUM_STEPS, (P, min(setup.world.batch, 8), n), recent_dtype, device)
        self.trajectories: list[list[dict]] = [[] for _ in range(P)]
        self.guards: dict[str, torch.Tensor] = {}
        self.err_sum = torch.zeros(P, dtype=dtype, device=device)
        self.err_count = 0
        # the backend (pitorch.xp) of every piece of the run, chosen once here by one rule (pitorch.small.choose):
        # NumPy views for one small learner on the CPU, torch otherwise; the pieces without a NumPy form stay torch
        impl = choose(self.err_sum.reshape(P, 1, 1), setup.world.batch, max(n, getattr(setup.world, "n_motors", n)))
        for piece in (setup.controller, setup.model, getattr(setup.rule, "optimizer", None), self.pi_estimate):
            if callable(getattr(piece, "set_impl", None)):
                piece.set_impl(impl)
        self._xp = NUMPY if impl == "numpy" else TORCH
        self._views = Views()
        # the order of the rule, the model and the next action (ORDERS), chosen once
        order = getattr(setup.rule, "order", "model_first")
        if order not in ORDERS:
            raise ValueError(f"the rule's order must be one of {', '.join(ORDERS)}, got {order!r}")
        self.order = order
        self._rule_first = order in ("lpzrobots", "rule_first")
        self._act_first = order == "lpzrobots"
        self._next_action: torch.Tensor | None = None   # a_{t+1}, emitted before the rule learned (lpzrobots)
        self.stop_requested = False
        self.loop_seconds = 0.0
        self.steps_run = 0

    @property
    def trajectory(self) -> list[dict]:
        """The first member's logged rows (a single run's trajectory)."""
        return self.trajectories[0]

    # -- checkpoints ------------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        su = self.setup
        out = {
            "step": self.global_step,
            "world": su.world.state_dict(),
            "controller": su.controller.state_dict(),
            "model": su.model.state_dict(),
            "rule": su.rule.state_dict(),
            "generator": [m.generator.get_state() for m in su.info["members"]],
            "pi_estimate": self.pi_estimate.state_dict(),
            "phase": self.phase.cpu(),
            "recent": self.recent.cpu(),   # oldest first, as read back by load_state_dict
            "trajectories": [list(t) for t in self.trajectories],
            "guards": {k: v.cpu() for k, v in self.guards.items()},
            "err_sum": self.err_sum.cpu(),
            "err_count": self.err_count,
            # the loop's own time and steps so far, so that a resumed run's env_steps_per_second is the whole run's
            "loop_seconds": self.loop_seconds,
            "steps_run": self.steps_run,
        }
        noise = getattr(su.controller, "generator", None)
        if hasattr(noise, "state_dict"):   # the members' noise drawn ahead (models.tensors.MemberNoise)
            out["noise_ahead"] = noise.state_dict()
        if self._next_action is not None:   # the action already emitted on the world's state (lpzrobots)
            out["next_action"] = self._next_action.cpu()
        return out

    def load_state_dict(self, state: dict) -> None:
        if "trajectories" not in state or not isinstance(state.get("generator"), list):
            raise CheckpointError("the checkpoint was written by a pitorch whose single run was a program of its own "
                                  "(before one program for P >= 1): this version cannot resume it; start the run "
                                  "again")
        su = self.setup
        device = su.model.D.device
        self.global_step = int(state["step"])
        su.world.load_state_dict(state["world"])
        su.controller.load_state_dict(state["controller"])
        su.model.load_state_dict(state["model"])
        su.rule.load_state_dict(state["rule"])
        for m, st in zip(su.info["members"], state["generator"], strict=True):
            m.generator.set_state(st)
        noise = getattr(su.controller, "generator", None)
        if hasattr(noise, "load_state_dict") and "noise_ahead" in state:
            noise.load_state_dict(state["noise_ahead"])
        self.pi_estimate.load_state_dict(state["pi_estimate"])
        self._phase.load(state["phase"].to(device))
        self._recent.load(state["recent"].to(device))
        self.trajectories = [list(t) for t in state["trajectories"]]
        # counters saved on the CPU, added to the rules' outcomes on the device
        self.guards = {k: v.to(device) for k, v in state["guards"].items()}
        self.err_sum = state["err_sum"].to(device)
        self.err_count = int(state["err_count"])
        self.loop_seconds = float(state.get("loop_seconds", 0.0))
        self.steps_run = int(state.get("steps_run", 0))
        action = state.get("next_action") if self._act_first else None
        self._next_action = action.to(device) if action is not None else None

    def save(self) -> None:
        save_atomic(self.state_dict(), checkpoint_path(self.run_dir))

    def resume(self) -> None:
        self.load_state_dict(load(checkpoint_path(self.run_dir)))

    @property
    def phase(self) -> torch.Tensor:
        """Each member's first world's last PHASE_STEPS sensor states, oldest first, (≤ PHASE_STEPS, P, n)."""
        return self._phase.value()

    @property
    def recent(self) -> torch.Tensor:
        """Up to 8 worlds' last SPECTRUM_STEPS states per member, oldest first, (≤ SPECTRUM_STEPS, P, ≤ 8, n)."""
        return self._recent.value()

    # -- the loop ---------------------------------------------------------------------------------------

    def _log(self, loggers: RunLoggers) -> None:
        su, P = self.setup, self.members
        values = diagnostics(su.world, su.controller, su.model, su.world.state)
        values["info/pi_estimate"] = self.pi_estimate.value()
        if self.err_count:
            values["model/prediction_error"] = self.err_sum / self.err_count
        self.err_sum.zero_()
        self.err_count = 0
        optimizer = getattr(su.rule, "optimizer", None)
        if optimizer is not None and "lr" in optimizer.param_groups[0]:   # the next update's rate, as a curve
            lr = optimizer.param_groups[0]["lr"]
            values["controller/lr"] = lr if isinstance(lr, torch.Tensor) else torch.full((P,), float(lr), device="cpu")
        if isinstance(su.world, BodyStack) and hasattr(su.world.worlds[0], "distance"):
            values["world/distance"] = torch.tensor([float(w.distance.mean()) for w in su.world.worlds], device="cpu")
        freq = dominant_frequencies(self._recent.buf[:self._recent.count], self._recent.count)
        if freq is not None:
            values["sensors/dominant_frequency"] = freq
        host = {k: v.detach().cpu().to(torch.float64).tolist() for k, v in values.items()}
        guards = {tag: v.tolist() for tag, v in self.guards.items()}
        C = histogram_protos(su.controller.C.detach().cpu().numpy()) \
            if self.global_step % self.cfg.histogram_every == 0 else None
        for k in range(P):
            row = {tag: float(v[k]) for tag, v in host.items()}
            row = {tag: v for tag, v in row.items() if not math.isnan(v)}   # e.g. a PI that does not exist
            for tag, v in guards.items():   # a counter appears once it counts
                if v[k] > 0:
                    row[tag] = float(v[k])
            extra = self.member_extras[k]
            if extra is not None:
                row.update({t: float(v) for t, v in extra(member_view(self, k)).items()})
            bad = [tag for tag, v in row.items() if not math.isfinite(v)]
            if bad:   # e.g. a PI estimate of +inf for an exactly linear sensor relation: never logged as a value
                tag = "guard/nonfinite_scalars"
                counts = self.guards.setdefault(tag, torch.zeros(P, dtype=torch.int64, device=self.err_sum.device))
                counts[k] += len(bad)
                row = {t: v for t, v in row.items() if t not in bad}
                row[tag] = float(counts[k])
            loggers.loggers[k].scalars(self.global_step, row)
            self.trajectories[k].append({"step": self.global_step, **row})
            if C is not None:
                loggers.loggers[k].histogram("controller/C", None, self.global_step, proto=C[k])
        if self.on_log is not None:
            self.on_log(self.global_step, [t[-1] for t in self.trajectories])

    def _sensors_ok(self, s: torch.Tensor, limit: float) -> bool:
        """Whether every sensor value is finite and within ±limit (NaN fails both comparisons)."""
        return self._xp.within(numpy_view(s) if self._xp is NUMPY else s, limit)

    def _diverged(self, s: torch.Tensor, s_next: torch.Tensor) -> WorldDivergedError:
        limit = self.cfg.max_abs_sensor
        k, *bad = (~(s_next.abs() <= limit)).nonzero()[0].tolist()[:-1]
        self.setup.world.state = s          # the last good state
        self.save()
        value = s_next[(k, *bad)]
        what = "a non-finite" if not bool(torch.isfinite(value).all()) else \
            f"a diverging (|s| > max_abs_sensor = {limit:g})"
        where = f"s[{bad[0]}]" if self.members == 1 else f"member {k}'s s[{bad[0]}]"
        return WorldDivergedError(
            f"the world returned {what} sensor value at step {self.global_step + 1}: {where} = {value.tolist()} "
            f"(the last good state is checkpointed in {checkpoint_path(self.run_dir)})", member=k)

    def _account(self, xi: torch.Tensor) -> None:
        """Add the step's mean squared prediction error to the sums behind ``model/prediction_error``."""
        if xi.shape[-2]:
            numpy = self._xp is NUMPY
            e = numpy_view(xi) if numpy else xi
            total = self._views.get(self.err_sum)[0] if numpy else self.err_sum
            total += (e * e).sum(-1).sum(-1) / e.shape[-2]   # the mean over B of Σ ξ²
            self.err_count += 1

    def _push(self, s: torch.Tensor) -> None:
        """Keep the new states for the phase portrait (world 0) and the spectrum (up to 8 worlds)."""
        x = numpy_view(s) if self._xp is NUMPY else s.detach()
        self._phase.push(x[:, 0])
        self._recent.push(x[:, :self._recent.buf.shape[2]])

    def _learn(self, s, a, s_next) -> torch.Tensor:
        """The model's update from the step's transitions; a body that ended its episode was reset (its copies'
        transition is no transition): one member's bodies learn without it."""
        done = getattr(self.setup.world, "done", None)
        if done is not None and done.any():
            if self.members > 1:
                k = int(done.any(-1).nonzero()[0, 0])
                raise RuntimeError(f"member {k}'s body ended its episode (terminated or truncated): a population "
                                   f"cannot leave one member's transition out of its batched model update; run it "
                                   f"alone")
            keep = torch.as_tensor(~done[0], device=s.device)
            if not bool(keep.any()):
                return s_next[:, :0]
            return self.setup.model.learn(s[:, keep], a[:, keep], s_next[:, keep])
        return self.setup.model.learn(s, a, s_next)

    def _rule_step(self, s, a, s_next) -> None:
        for k, v in self.setup.rule.step(s, a, s_next).items():
            self.guards[k] = self.guards[k] + v if k in self.guards else v.clone()

    def run(self, total_steps: int, loggers: RunLoggers) -> str:
        """Run until ``total_steps``; returns "done" or "interrupted" (after a checkpoint). ``loggers`` has one
        logger per member (a single :class:`train.tensorboard.RunLogger` stands for a population of one)."""
        from tqdm.auto import tqdm

        if isinstance(loggers, RunLogger):
            loggers = RunLoggers([loggers])
        su, cfg = self.setup, self.cfg
        if self.global_step == 0 and not self.trajectories[0]:
            su.world.reset()
            self._log(loggers)
        s = su.world.state
        bar = tqdm(total=total_steps, initial=self.global_step, disable=not self.progress, desc=self.run_dir.name,
                   dynamic_ncols=True, leave=False)
        t0 = last_save = time.perf_counter()
        start_step = self.global_step
        fault = _fault_plan()
        status = "done"
        try:
            while self.global_step < total_steps:
                if self.stop_requested or STOP.is_set():
                    status = "interrupted"
                    break
                with torch.no_grad():
                    a = su.controller(s) if self._next_action is None else self._next_action
                    s_next = su.world.step(a)
                if not self._sensors_ok(s_next, cfg.max_abs_sensor):
                    raise self._diverged(s, s_next)
                if self._act_first:   # a_{t+1} on s_{t+1}, with the C, h of before the rule learns from s_{t+1}
                    with torch.no_grad():
                        self._next_action = su.controller(s_next)
                learns = self.global_step >= cfg.warmup and (self.global_step - cfg.warmup) % cfg.update_every == 0
                if learns and self._rule_first:
                    self._rule_step(s, a, s_next)
                self._account(self._learn(s, a, s_next))
                self.pi_estimate.update(s_next)
                if learns and not self._rule_first:
                    self._rule_step(s, a, s_next)
                s = s_next
                self.global_step += 1
                self._push(s)
                if self.global_step % cfg.log_every == 0 or self.global_step == total_steps:
                    self._log(loggers)
                    bar.update(self.global_step - bar.n)
                due = self.global_step % cfg.checkpoint_every == 0 or self.global_step == 1 or \
                    time.perf_counter() - last_save > CHECKPOINT_SECONDS
                if due and self.global_step < total_steps:
                    loggers.flush()      # the logs up to the checkpoint are on disk before it is
                    self.save()
                    last_save = time.perf_counter()
                if fault is not None and self.global_step == fault[1] and _fault_armed():
                    loggers.flush()
                    os.kill(os.getpid(), fault[0])
        finally:
            self.loop_seconds += time.perf_counter() - t0
            self.steps_run += self.global_step - start_step
            bar.close()
        loggers.flush()
        self.save()
        return status
