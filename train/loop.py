"""The one training loop: act, step the worlds, learn the forward model, take the controller's PI step, log.

Only the pieces differ between experiments: a world (``reset``, ``step``; optionally the true ``T``, ``V``,
``D1`` for diagnostics), a controller module, a forward model (``learn``, ``V``, ``T``, ``D``) and a rule
(:mod:`train.rules`) that updates the controller from the model. The rule never sees the world's true
matrices; those feed only the ``info/pi_true`` and ``model/*_error`` logs (:mod:`train.diagnostics`).
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from pitorch.estimators import OnlineGaussianPI
from pitorch.small import Views, fits, numpy_view

from .checkpoint import checkpoint_path, load, save_atomic
from .diagnostics import PHASE_STEPS, SPECTRUM_DTYPE, SPECTRUM_STEPS, Ring, diagnostics, dominant_frequency
from .rules import Rule
from .tensorboard import RunLogger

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

__all__ = ["STOP", "FAULT_ENV", "Setup", "Loop", "World", "ForwardModel", "WorldDivergedError"]


class WorldDivergedError(RuntimeError):
    """The world returned NaN, inf or a sensor value beyond ``max_abs_sensor``: the run stops after
    checkpointing the last good state. ``member`` is the index of the member whose world diverged in a
    population (None for a single run)."""

    def __init__(self, message: str, member: int | None = None):
        super().__init__(message)
        self.member = member



class World(Protocol):
    """What the loop needs of a world: a batch of B bodies or linear worlds."""

    batch: int
    state: torch.Tensor

    def reset(self) -> torch.Tensor: ...

    def step(self, a: torch.Tensor) -> torch.Tensor: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


class ForwardModel(Protocol):
    """What the loop needs of a forward model (:class:`models.LinearForwardModel`)."""

    n_sensors: int
    D: torch.Tensor

    def learn(self, s: torch.Tensor, a: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor: ...

    def closed_loop(self, C: torch.Tensor) -> torch.Tensor: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


@dataclass
class Setup:
    """The pieces of one run. ``extra_scalars(loop)`` may add experiment-specific scalars at log steps;
    ``figures(loop)`` may return {tag: matplotlib figure} at the end."""

    world: World
    controller: torch.nn.Module
    model: ForwardModel
    rule: Rule
    generator: torch.Generator
    extra_scalars: Callable[[Loop], dict[str, float]] | None = None
    figures: Callable[[Loop], dict] | None = None
    info: dict = field(default_factory=dict)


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
        self.global_step = 0
        n = setup.model.n_sensors
        dtype = setup.model.D.dtype
        device = setup.model.D.device
        # a population's stacked set-up (train.population) keeps each of these per member: a leading P
        self.members = getattr(setup.controller, "members", None)
        lead = () if self.members is None else (self.members,)
        self.pi_estimate = OnlineGaussianPI(n, tau=1, decay=cfg.pi_decay, dtype=dtype, device=device,
                                            members=self.members)
        self._phase = Ring(PHASE_STEPS, (*lead, n), dtype, device)
        # the spectrum's window is kept in the spectrum's own precision (SPECTRUM_DTYPE): a float64 window was
        # converted as a whole at every log step (a population of 64 tanh chains: 786k values each time)
        recent_dtype = SPECTRUM_DTYPE if dtype == torch.float64 else dtype
        self._recent = Ring(SPECTRUM_STEPS, (*lead, min(setup.world.batch, 8), n), recent_dtype, device)
        self.trajectory: list[dict[str, float]] = []
        self.guards: dict[str, int] = {}
        self.err_sum = torch.zeros(lead, dtype=dtype, device=device)
        self._views = Views()        # NumPy view of err_sum (small runs)
        self.err_count = 0
        self.stop_requested = False
        self.loop_seconds = 0.0
        self.steps_run = 0

    # -- checkpoints ------------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        su = self.setup
        return {
            "step": self.global_step,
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
        self.global_step = int(state["step"])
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
        last SPECTRUM_STEPS steps (:func:`train.diagnostics.dominant_frequency`)."""
        return dominant_frequency(self.recent)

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
        logger.scalars(self.global_step, values)
        self.trajectory.append({"step": self.global_step, **{k: v for k, v in values.items()
                                                      if isinstance(v, float) and math.isfinite(v)}})
        if self.global_step % self.cfg.histogram_every == 0:
            logger.histogram("controller/C", su.controller.C.detach().cpu(), self.global_step)

    def _small(self, s: torch.Tensor) -> bool:
        """One learner's small batch on the CPU (:mod:`pitorch.small`): the per-step bookkeeping in NumPy. Known
        after the first call (a run's shapes, dtype and device do not change)."""
        small = self.__dict__.get("_small_run")
        if small is None:
            small = self._small_run = self.members is None and s.ndim == 2 and fits(s, s.shape[0], s.shape[1])
        return small

    def _sensors_ok(self, s: torch.Tensor, limit: float) -> bool:
        """Whether every sensor value is finite and within ±limit (NaN fails both comparisons)."""
        if self._small(s):
            return bool(np.abs(numpy_view(s)).max() <= limit)
        lo, hi = torch.aminmax(s.mT if s.mT.is_contiguous() else s)
        return bool((lo >= -limit) & (hi <= limit))

    def _account(self, xi: torch.Tensor) -> None:
        """Add the step's mean squared prediction error to the sums behind ``model/prediction_error``."""
        if xi.shape[0]:
            if self._small(xi):
                e = numpy_view(xi)
                self._views.get(self.err_sum)[0][...] += np.add.reduce(e * e, -1).mean()
            else:
                self.err_sum += (xi * xi).sum(-1).mean()
            self.err_count += 1

    def _push(self, s: torch.Tensor) -> None:
        """Keep the new states for the phase portrait (world 0) and the spectrum (up to 8 worlds)."""
        if self._small(s):
            x = numpy_view(s)
            self._phase.push_array(x[0])
            self._recent.push_array(x[:self._recent.buf.shape[1]])
            return
        self._phase.push(s[0].detach())
        self._recent.push(s[:self._recent.buf.shape[1]].detach())

    def run(self, total_steps: int, logger: RunLogger) -> str:
        """Run until ``total_steps``; returns "done" or "interrupted" (after a checkpoint)."""
        from tqdm.auto import tqdm

        su, cfg = self.setup, self.cfg
        if self.global_step == 0 and not self.trajectory:
            su.world.reset()
            self._log(logger)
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
                    a = su.controller(s)
                    s_next = su.world.step(a)
                if not self._sensors_ok(s_next, cfg.max_abs_sensor):
                    bad = tuple((~(s_next.abs() <= cfg.max_abs_sensor)).nonzero()[0].tolist()[:-1])
                    su.world.state = s          # the last good state
                    self.save()
                    what = "a non-finite" if not bool(torch.isfinite(s_next[bad]).all()) else \
                        f"a diverging (|s| > max_abs_sensor = {cfg.max_abs_sensor:g})"
                    where = f"s[{bad[0]}]" if len(bad) == 1 else f"member {bad[0]}'s s[{bad[1]}]"
                    raise WorldDivergedError(
                        f"the world returned {what} sensor value at step {self.global_step + 1}: "
                        f"{where} = {s_next[bad].tolist()} (the last good state is checkpointed in "
                        f"{checkpoint_path(self.run_dir)})", member=bad[0] if len(bad) == 2 else None)
                done = getattr(su.world, "done", None)
                if done is not None and done.any():   # reset copies: no transition to learn from
                    keep = torch.as_tensor(~done, device=s.device)
                    xi = su.model.learn(s[keep], a[keep], s_next[keep]) if bool(keep.any()) else s_next[:0]
                else:
                    xi = su.model.learn(s, a, s_next)
                self._account(xi)
                self.pi_estimate.update(s_next)
                if self.global_step >= cfg.warmup and (self.global_step - cfg.warmup) % cfg.update_every == 0:
                    for k, v in su.rule.step(s, a, s_next).items():
                        self.guards[k] = self.guards.get(k, 0) + v
                s = s_next
                self.global_step += 1
                self._push(s)
                if self.global_step % cfg.log_every == 0 or self.global_step == total_steps:
                    self._log(logger)
                    bar.update(self.global_step - bar.n)
                due = self.global_step % cfg.checkpoint_every == 0 or self.global_step == 1 or \
                    time.perf_counter() - last_save > CHECKPOINT_SECONDS
                if due and self.global_step < total_steps:
                    logger.flush()      # the logs up to the checkpoint are on disk before it is
                    self.save()
                    last_save = time.perf_counter()
                if fault is not None and self.global_step == fault[1] and _fault_armed():
                    logger.flush()
                    os.kill(os.getpid(), fault[0])
        finally:
            self.loop_seconds += time.perf_counter() - t0
            self.steps_run += self.global_step - start_step
            bar.close()
        logger.flush()
        self.save()
        return status
