"""What every experiment family shares: claims, the Experiment record, configs' helpers, the phase portrait."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from pitorch.models import (
    LinearForwardModel,
)
from pitorch.train.config import ConfigError
from pitorch.train.schedule import cosine_factor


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
    summarize: Callable | None = None   # summarize(cfg, results) -> dict: more keys of summary.json (a body's floor)

    def check_requirements(self) -> None:
        import importlib

        for module, extra in self.requires:
            try:
                importlib.import_module(module)
            except ImportError:
                raise ConfigError(f"experiment {self.name!r} needs the Python module {module!r}, which is not "
                                  f"installed: install the optional extra with "
                                  f"pip install 'pitorch[{extra}]'") from None


def config_dtype(cfg) -> torch.dtype:
    return {"float64": torch.float64, "float32": torch.float32}[cfg.dtype]


def linear_model(cfg, n: int, m: int, *, learn_world: bool = True, device=None) -> LinearForwardModel:
    """The linear experiments' forward model of a config (its estimator, forgetting, rates, dtype)."""
    return LinearForwardModel(n, m, estimator=cfg.estimator, forgetting=cfg.forgetting, lr=cfg.model_lr,
                              noise_rate=cfg.noise_rate, learn_world=learn_world, dtype=config_dtype(cfg),
                              device=device)


def rule_options(cfg) -> dict:
    """The guard settings and the learning-rate schedule of a config, as keyword arguments of a guarded rule
    record (:mod:`train.rule_specs`)."""
    return {"max_delta": cfg.max_delta, "schedule": cosine_factor(cfg)}


def actuator_D2(cfg, m: int):
    return cfg.actuator_noise * torch.eye(m, dtype=config_dtype(cfg)) if cfg.actuator_noise > 0 else None




def phase_portrait_only(loop):
    from pitorch.train import plots

    return {"figures/phase_portrait": plots.phase_portrait(loop)}



def choose_variants(cfg, allowed):
    names = list(cfg.variants)
    if not names or any(v not in allowed for v in names):
        raise ConfigError(f"variants must be a comma-separated subset of {', '.join(allowed)}, got "
                          f"{','.join(names)!r}")
    return [(v, {"rule": v}) for v in names]




def as_number(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


