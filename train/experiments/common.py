"""What every experiment family shares: claims, the Experiment record, configs' helpers, the phase portrait."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from models import (
    LinearForwardModel,
)

from ..config import ConfigError


@dataclass
class Claim:
    """A claim beside its measurement. ``holds`` is None where the comparison it needs was not run (for
    example a variant left out with ``--set variants=...``): printed ``[not measured]``, never ``[ok]``. ``value``
    and ``quantity`` name the one number the claim is judged by, so that a population can report its mean,
    standard deviation, min and max over the members."""

    claim: str
    measured: str
    holds: bool | None
    value: float | None = None   # the measured number behind the claim, aggregated over a population's members
    quantity: str = ""           # what ``value`` is, e.g. "|phi - pi/2|"

    @property
    def status(self) -> str:
        return "not measured" if self.holds is None else ("ok" if self.holds else "NOT MET")

    def line(self) -> str:
        return f"  [{self.status}] paper: {self.claim}\n        measured: {self.measured}"


@dataclass
class Experiment:
    name: str
    summary: str
    config: type
    build: Callable | None
    claims: Callable
    variants: Callable = field(default=lambda cfg: [("", {})])
    run: Callable | None = None   # a custom runner (no loop), e.g. the landscape
    requires: tuple = ()          # (module, pip extra) pairs checked before a run starts
    preflight: Callable | None = None   # preflight(cfg): raise ConfigError before any run directory exists

    def check_requirements(self) -> None:
        import importlib

        for module, extra in self.requires:
            try:
                importlib.import_module(module)
            except ImportError:
                raise ConfigError(f"experiment {self.name!r} needs the Python module {module!r}, which is not "
                                  f"installed: install the optional extra with "
                                  f"pip install 'pitorch[{extra}]'") from None


def _dtype(cfg) -> torch.dtype:
    return {"float64": torch.float64, "float32": torch.float32}[cfg.dtype]


def _model(cfg, n: int, m: int, *, learn_world: bool = True, device=None) -> LinearForwardModel:
    return LinearForwardModel(n, m, estimator=cfg.estimator, forgetting=cfg.forgetting, lr=cfg.model_lr,
                              noise_rate=cfg.noise_rate, learn_world=learn_world, dtype=_dtype(cfg), device=device)


def lr_schedule(cfg, optimizer):
    """The controller's learning-rate schedule (``cfg.lr_schedule``), or None for a constant rate.

    The cosine runs from lr to ``lr_final`` · lr over the *loop steps* after the warm-up,
    ``schedule_steps`` (or ``steps``) − ``warmup`` of them. The scheduler is stepped once per controller
    update, i.e. every ``update_every`` loop steps, so its k-th step stands for loop step k · update_every:
    after the last update of the run the rate is exactly ``lr_final`` · lr, whatever ``update_every``."""
    if cfg.lr_schedule != "cosine":
        return None
    total = max((cfg.schedule_steps or cfg.steps) - cfg.warmup, 1)
    final, every = cfg.lr_final, cfg.update_every

    def factor(updates: int) -> float:
        t = min(updates * every, total)
        return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * t / total))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _rule_options(cfg, optimizer) -> dict:
    """The guard settings and the learning-rate schedule of a config, as keyword arguments of a guarded rule."""
    return {"max_delta": cfg.max_delta, "scheduler": lr_schedule(cfg, optimizer)}


def _D2(cfg, m: int):
    return cfg.actuator_noise * torch.eye(m, dtype=_dtype(cfg)) if cfg.actuator_noise > 0 else None




def _phase_only(loop):
    from .. import plots

    return {"figures/phase_portrait": plots.phase_portrait(loop)}



def _choose(cfg, allowed):
    names = list(cfg.variants)
    if not names or any(v not in allowed for v in names):
        raise ConfigError(f"variants must be a comma-separated subset of {', '.join(allowed)}, got "
                          f"{','.join(names)!r}")
    return [(v, {"rule": v}) for v in names]




def _num(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


