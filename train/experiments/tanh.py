"""Tanh controllers in cheap worlds: TiPI beside the linearized-PI rule and fixed baselines (Martius, Der, Ay 2013)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch

from pitorch.models import (
    ChainWorld,
    LinearForwardModel,
    TanhController,
)
from pitorch.train.config import BaseConfig, doc
from pitorch.train.experiments.common import (
    Claim,
    actuator_D2,
    as_number,
    choose_variants,
    config_dtype,
    phase_portrait_only,
)
from pitorch.train.rule_specs import RULE_ORDERS, FixedRule, LinearizedPIRule, SoxRule, TiPIRule
from pitorch.train.schedule import cosine_factor
from pitorch.train.setup import Setup

# ---- nonlinear loops: tanh controllers, TiPI ---------------------------------------------------------------

TANH_VARIANTS = ("tipi", "sox", "linearized", "initial", "random")

@dataclass
class TanhConfig(BaseConfig):
    """Shared fields of the tanh experiments: TanhController a = tanh(C s + h), LinearForwardModel, TiPI."""

    steps: int = doc(3000, "total loop steps", lambda x: x > 0)
    batch: int = doc(16, "parallel worlds (robots) sharing one controller", lambda x: x > 0)
    warmup: int = doc(20, "steps of model learning before the controller learns", lambda x: x >= 0)
    c0: float = doc(1.0, "initial controller C0 = c0 * 1 (h0 = 0)")
    random_gain: float = doc(1.0, "the random baseline's C has i.i.d. N(0, (gain^2) / n) entries", lambda x: x > 0)
    lr: float = doc(0.1, "TiPI's epsilon_C (enters as epsilon_C / (100 (tau - 1)))", lambda x: x >= 0)
    tau: int = doc(2, "TiPI's window tau >= 2", lambda x: x >= 2)
    metric: bool = doc(True, "TiPI's 1/g'^2 metric")
    tipi_order: str = doc("lpzrobots", "the order of TiPI, the model and the next action in a step: lpzrobots "
                                       "(pimax.cpp: the controller acts on s_{t+1}, TiPI steps with s_{t+1} and the "
                                       "model's xi and A of before it learns the transition; then the model learns); "
                                       "rule_first (TiPI with s_t, then the model learns s_t -> s_{t+1}; the model has "
                                       "learned the transition ending at s_t one step earlier); model_first (the "
                                       "model learns, then TiPI with s_t)", choices=RULE_ORDERS)
    sox_order: str = doc("lpzrobots", "the order of Sox, the model and the next action in a step: lpzrobots "
                                      "(sox.cpp: the controller acts on s_{t+1} first, then Sox learns from "
                                      "(s_t, a_t, s_{t+1}) with the model of before, then the model learns); "
                                      "rule_first (Sox, the model, then the next action); model_first",
                         choices=RULE_ORDERS)
    tipi_recompute_g: bool = doc(True, "TiPI takes g' of lag 1 from C s_{t-1} + h with the current C, h (pimax.cpp); "
                                       "false: from the pre-activation the action was emitted at")
    sox_lr: float = doc(0.1, "Sox's epsilon_C (LpzRobots' epsC)", lambda x: x >= 0)
    sox_model_lr: float = doc(0.1, "Sox's epsilon_A, the rate of its forward model (LpzRobots' model step, "
                                   "estimator lpz)", lambda x: x > 0)
    sox_log_error: bool = doc(False, "Sox descends the logarithmic time-loop error ln E (steps weighted "
                                     "0.1 / (E + 0.001)) instead of E")
    sox_extended: bool = doc(True, "Sox's extended model: S learned (and the cause-aware action, c_a = 0.01), as "
                                   "in LpzRobots' Sox; false: S fixed at model_s0 * 1")
    lin_lr: float = doc(0.001, "learning rate of the linearized time-local PI rule (PullbackGradient; its steps "
                               "are clipped like TiPI's)", lambda x: x > 0)
    model_sgd: bool = doc(False, "learn the forward model with TiPI's SGD (A += eps xi a^T) instead of RLS")
    learn_world: bool = doc(True, "learn S, the model's part for the sensors' own dynamics; false: S stays at "
                                  "model_s0 * 1, as in LpzRobots' PiMax")
    model_s0: float = doc(0.0, "initial (or, without learn_world, fixed) S = model_s0 * 1")
    lr_schedule: str = doc("constant", "controller learning-rate schedule", choices=("constant", "cosine"))
    max_delta: float = doc(1.0, "guard: largest accepted change of the linearized model loop per step",
                           lambda x: x > 0)
    forgetting: float = doc(0.99, "RLS forgetting factor (a short memory: the loop changes as it organizes)",
                            lambda x: 0 < x <= 1)
    actuator_noise: float = doc(0.0, "actuator noise variance", lambda x: x >= 0)
    variants: tuple[str, ...] = doc(("tipi", "sox", "linearized", "initial", "random"),
                                    "variants to run: tipi, sox (homeokinesis), linearized (the generic "
                                    "alternative), initial (C0 fixed), random (a fixed random C)",
                                    choices=TANH_VARIANTS)
    MEMBER_FIELDS: ClassVar[tuple[str, ...]] = ("c0", "random_gain", "lr", "sox_lr", "lin_lr", "model_s0")


@dataclass
class ChainConfig(TanhConfig):
    """TanhController + LinearForwardModel + TiPI on the ChainWorld ring (sensors x_i <- k x_i + (1 - k) a_i +
    q x_{i+1} + noise)."""

    n: int = doc(6, "ring size (sensors = motors)", lambda x: x >= 2)
    inertia: float = doc(0.5, "k, the inertia of each sensor", lambda x: 0 <= x < 1)
    coupling: float = doc(-0.3, "q, the pull of the neighbour (negative: the alternating mode is slowest)")
    noise: float = doc(0.05, "standard deviation of each sensor's noise", lambda x: x > 0)
    MEMBER_FIELDS: ClassVar[tuple[str, ...]] = TanhConfig.MEMBER_FIELDS + ("inertia", "coupling", "noise")




def tanh_variants(cfg):
    return choose_variants(cfg, TANH_VARIANTS)


def tanh_model(cfg, n: int, m: int) -> LinearForwardModel:
    """The forward model of the tanh experiments: RLS, or TiPI's SGD with ``model_sgd``; S learned or fixed at
    ``model_s0`` · 1 (``learn_world``)."""
    dtype = config_dtype(cfg)
    return LinearForwardModel(n, m, estimator="sgd" if cfg.model_sgd else cfg.estimator, forgetting=cfg.forgetting,
                              learn_world=cfg.learn_world, S0=cfg.model_s0 * torch.eye(n, dtype=dtype),
                              lr=cfg.model_lr, noise_rate=cfg.noise_rate, dtype=dtype)


def sox_model(cfg, n: int, m: int) -> LinearForwardModel:
    """Sox's forward model: LpzRobots' clipped step (estimator ``"lpz"``, rate ``sox_model_lr``), S learned with
    the cause-aware action in the extended model (``sox_extended``), else fixed at ``model_s0`` · 1."""
    dtype = config_dtype(cfg)
    return LinearForwardModel(n, m, estimator="lpz", learn_world=cfg.sox_extended,
                              S0=cfg.model_s0 * torch.eye(n, dtype=dtype), lr=cfg.sox_model_lr,
                              cause_aware=0.01 if cfg.sox_extended else 0.0, noise_rate=cfg.noise_rate, dtype=dtype)


def tanh_setup(cfg, variant, g, world, n, m, identity: torch.Tensor | None = None):
    """The controller, the model and the rule record of a tanh variant; C starts at c0 · ``identity`` (m, n)
    (default the identity: motor i reads sensor i; an overactuated body passes its actuator-joint incidence)."""
    dtype = config_dtype(cfg)
    if variant["rule"] == "random":
        gen = torch.Generator().manual_seed(cfg.seed + 1000)
        C0 = cfg.random_gain / math.sqrt(n) * torch.randn(m, n, dtype=dtype, generator=gen)
    else:
        C0 = cfg.c0 * (torch.eye(m, n, dtype=dtype) if identity is None else identity.to(dtype))
    controller = TanhController(C0, D2=actuator_D2(cfg, m), generator=g)
    model = sox_model(cfg, n, m) if variant["rule"] == "sox" else tanh_model(cfg, n, m)
    if variant["rule"] == "sox":
        # Sox's own finiteness test stays on: the loop tests the sensors, not the model's A, S, b
        rule = SoxRule([controller.C, controller.h], lr=cfg.sox_lr,
                       settings={"log_error": cfg.sox_log_error}, schedule=cosine_factor(cfg),
                       order=cfg.sox_order)
    elif variant["rule"] == "tipi":
        rule = TiPIRule([controller.C, controller.h], lr=cfg.lr,
                        settings={"tau": cfg.tau, "metric": cfg.metric, "recompute_g": cfg.tipi_recompute_g},
                        schedule=cosine_factor(cfg), order=cfg.tipi_order)
    elif variant["rule"] == "linearized":
        rule = LinearizedPIRule([controller.C, controller.h], lr=cfg.lin_lr, regularization=1e-3, tau=cfg.tau,
                                schedule=cosine_factor(cfg))
    else:
        rule = FixedRule()
    return controller, model, rule


def build_chain(cfg, variant, g):
    world = ChainWorld(cfg.n, batch=cfg.batch, generator=g, inertia=cfg.inertia, coupling=cfg.coupling,
                       noise=cfg.noise)
    controller, model, rule = tanh_setup(cfg, variant, g, world, cfg.n, cfg.n)
    return Setup(world, controller, model, rule, g,
                 figures=phase_portrait_only)



def tanh_claims(cfg, results, distance: bool):
    out = []
    results = {v: {k: as_number(x) for k, x in r.items()} for v, r in results.items()}
    keys = ["info/pi_estimate", "sensors/dominant_frequency"] + (["world/distance"] if distance else [])
    table = {v: {k: results[v].get(k) for k in keys} for v in results}
    fmt = "; ".join(f"{v}: " + ", ".join(f"{k.split('/')[-1]} = {x:.4g}" if x is not None else f"{k}: -"
                                          for k, x in vals.items()) for v, vals in table.items())
    if "tipi" in results:
        tipi = results["tipi"].get("info/pi_estimate", float("nan"))
        others = {v: results[v].get("info/pi_estimate", float("nan")) for v in ("initial", "random") if v in results}
        missing = [v for v in ("initial", "random") if v not in results]
        out.append(Claim("TiPI raises the predictive information of the sensor stream above that of the initial "
                         "and of a fixed random controller (Martius, Der, Ay 2013)",
                         fmt + (f" (not run: {', '.join(missing)})" if missing else ""),
                         None if missing else all(tipi > x for x in others.values()), tipi,
                         "tipi pi_estimate"))
    if "sox" in results:
        sox = results["sox"].get("info/pi_estimate", float("nan"))
        initial = results.get("initial", {}).get("info/pi_estimate")
        out.append(Claim("homeokinesis (Sox, Der & Martius 2012) organizes the loop as well: descending the "
                         "time-loop error raises the PI above the initial controller's",
                         f"pi_estimate: sox {sox:.4g}" + (f", initial {initial:.4g}" if initial is not None
                                                          else " (initial not run)"),
                         None if initial is None else sox > initial, sox, "sox pi_estimate"))
    if "linearized" in results:
        lin = results["linearized"].get("info/pi_estimate", float("nan"))
        tipi = results.get("tipi", {}).get("info/pi_estimate")
        vs_tipi = f" vs tipi {tipi:.4g}" if tipi is not None else ""
        initial = results.get("initial", {}).get("info/pi_estimate")
        out.append(Claim("the generic linearized-PI rule organizes the loop too: its PI is above the initial "
                         "controller's", f"pi_estimate: linearized {lin:.4g}{vs_tipi}"
                         + (f", initial {initial:.4g}" if initial is not None else " (initial not run)"),
                         None if initial is None else lin > initial, lin, "linearized pi_estimate"))
    return out


def claims_chain(cfg, results):
    return tanh_claims(cfg, results, distance=False)


