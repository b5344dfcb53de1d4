"""MuJoCo bodies through gymnasium: TiPI and DEP organize a body's behaviour with no reward (docs/design.md, "Bodies").

Sensors are the actuated joints' angles scaled by their ranges, with coloured noise (:class:`models.GymWorld`);
the controller, the forward model and the running estimates persist over the whole run, and no body is reset by
a time limit. Behaviour is measured without a preferred direction: ``world/speed`` (|Δx| per simulated second
over the last fifth of the run), ``world/joint_amplitude``; the run ends with a top view of the paths and a
clip of the final behaviour in TensorBoard.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from models import DEPController, GymWorld
from pitorch.optim import DEP

from .. import plots
from ..config import ConfigError, doc
from ..rule_specs import DEPRule
from ..setup import Setup
from .common import Claim, actuator_D2, as_number, choose_variants, config_dtype
from .tanh import TanhConfig, tanh_claims, tanh_model, tanh_setup

__all__ = ["BodyConfig", "SwimmerConfig", "HalfCheetahConfig", "build_body", "claims_body", "preflight_body",
           "SPEED_TARGET"]

SPEED_TARGET = 0.05
"""m/s: the speed at which a body is said to locomote (the claims of the body experiments)."""

BODY_VARIANTS = ("tipi", "dep", "linearized", "initial", "random")


@dataclass
class BodyConfig(TanhConfig):
    """A tanh controller on a gymnasium MuJoCo body with hinge actuators, sensing its joint angles (scaled by the
    joint ranges) with coloured noise; TiPI or DEP organize it, beside fixed baselines."""

    env_id: str = doc("Swimmer-v5", "gymnasium id of a MuJoCo body with hinge actuators (Swimmer-v5, HalfCheetah-v5, "
                                    "Ant-v5, Hopper-v5, ...)")
    steps: int = doc(15000, "total loop steps (each one control step of the body; Swimmer: 0.04 s)", lambda x: x > 0)
    batch: int = doc(1, "bodies sharing one controller and one forward model", lambda x: x > 0)
    warmup: int = doc(20, "steps of model learning before the controller learns", lambda x: x >= 0)
    log_every: int = doc(100, "log scalars every k steps", lambda x: x > 0)
    histogram_every: int = doc(1000, "log histograms of C every k steps", lambda x: x > 0)
    checkpoint_every: int = doc(2000, "write a checkpoint every k steps (and at the end)", lambda x: x > 0)
    sensor_noise: float = doc(0.1, "strength of the coloured sensor noise (LpzRobots' ColorUniformNoise)",
                              lambda x: x >= 0)
    noise_color: float = doc(0.1, "rate r of the coloured sensor noise, n <- n + sqrt(r) U(-1, 1) - r n (1: white)",
                             lambda x: 0 < x <= 1)
    velocities: bool = doc(False, "add the scaled joint velocities to the sensors")
    velocity_scale: float = doc(0.1, "seconds: a joint velocity enters as qvel * velocity_scale / half range",
                                lambda x: x > 0)
    actuator_noise: float = doc(0.0, "actuator noise variance (the sensor noise already excites the body)",
                                lambda x: x >= 0)
    lr: float = doc(0.3, "TiPI's epsilon_C (enters as epsilon_C / (100 (tau - 1))); LpzRobots' default is 0.1, "
                         "which organizes the swimmer too, but later (>= 20000 steps)", lambda x: x >= 0)
    model_sgd: bool = doc(True, "learn the forward model with TiPI's SGD (A += eps xi a^T, LpzRobots' PiMax) "
                                "instead of RLS")
    learn_world: bool = doc(False, "learn S too; false (PiMax's model): S stays at model_s0 * 1, so that the "
                                   "body's own integration of torques is left to the linear response A")
    model_s0: float = doc(0.05, "initial (or, without learn_world, fixed) S = model_s0 * 1")
    dep_kappa: float = doc(1.0, "DEP's kappa: the norm of the controller's pre-activation (~1 for the torques of "
                                "light joints; depRL's 100 is for muscles)", lambda x: x > 0)
    dep_tau: int = doc(20, "DEP's window of lags (>= 3)", lambda x: x >= 3)
    dep_time_dist: int = doc(8, "DEP's theta: the delay between the correlated sensor velocities", lambda x: x >= 1)
    dep_bias_rate: float = doc(2e-5, "DEP's bias rate", lambda x: x >= 0)
    clip_steps: int = doc(150, "steps of the final behaviour rendered into TensorBoard (world/clip; 0: none)",
                          lambda x: x >= 0)
    variants: tuple[str, ...] = doc(("tipi", "dep", "initial", "random"),
                                    "variants to run: tipi, dep (differential extrinsic plasticity), linearized (the "
                                    "generic linearized-PI rule), initial (C0 fixed), random (a fixed random C)",
                                    choices=BODY_VARIANTS)

    MEMBER_FIELDS: ClassVar[tuple[str, ...]] = TanhConfig.MEMBER_FIELDS + ("sensor_noise", "noise_color")

    def validate(self):
        names = self.variants
        if "dep" in names and self.lr_schedule != "constant":
            raise ConfigError(f"lr_schedule = {self.lr_schedule!r} cannot apply to the dep variant: DEP has no "
                              f"learning rate (it recomputes C from its window every step); drop dep from "
                              f"variants or use lr_schedule=constant")
        if "dep" in names and self.update_every != 1:
            raise ConfigError(f"update_every = {self.update_every} does not fit the dep variant: its window holds "
                              f"consecutive steps; use update_every=1")


@dataclass
class SwimmerConfig(BodyConfig):
    """Swimmer-v5: three segments in a viscous fluid, two torque-driven hinge joints."""


@dataclass
class HalfCheetahConfig(BodyConfig):
    """HalfCheetah-v5: a planar runner with six torque-driven hinge joints."""

    env_id: str = doc("HalfCheetah-v5", "gymnasium id of a MuJoCo body with hinge actuators")


def preflight_body(cfg) -> None:
    """Make the body once (one copy, closed again), so that an unknown env_id or a body without hinge actuators
    or joint ranges is a ConfigError (exit status 2) before a run directory exists."""
    try:
        GymWorld(cfg.env_id, batch=1, seed=cfg.seed, velocities=cfg.velocities).close()
    except ValueError as exc:
        raise ConfigError(f"env_id = {cfg.env_id!r} cannot be used: {exc}") from None


def body_variants(cfg):
    return choose_variants(cfg, BODY_VARIANTS)


def _make_world(cfg, g) -> GymWorld:
    return GymWorld(cfg.env_id, batch=cfg.batch, seed=cfg.seed, velocities=cfg.velocities,
                    velocity_scale=cfg.velocity_scale, noise=cfg.sensor_noise, noise_rate=cfg.noise_color, generator=g)


def _window(cfg) -> int:
    """The last fifth of the run, in steps: the window of world/speed and world/joint_amplitude."""
    return max(cfg.steps // 5, 1)


def build_body(cfg, variant, g):
    world = _make_world(cfg, g)
    n, m = world.n_sensors, world.n_motors
    if variant["rule"] == "dep":
        controller = DEPController(torch.zeros(m, n, dtype=config_dtype(cfg)), kappa=cfg.dep_kappa,
                                   D2=actuator_D2(cfg, m), generator=g)
        model = tanh_model(cfg, n, m)
        # the loop has checked the sensors it passes (check_finite=False: no second synchronisation)
        rule = DEPRule(DEP([controller.C, controller.h], kappa=cfg.dep_kappa, tau=cfg.dep_tau, check_finite=False,
                           time_dist=cfg.dep_time_dist, bias_rate=cfg.dep_bias_rate))
    else:
        controller, model, rule = tanh_setup(cfg, variant, g, world, n, m)
    window = _window(cfg)

    def extra(loop):
        return {"world/speed": world.speed(window), "world/joint_amplitude": world.joint_amplitude(window)}

    def figures(loop):
        out = {"figures/phase_portrait": plots.phase_portrait(loop),
               "figures/paths": plots.paths(world, f"{cfg.env_id}, {variant['rule']}: root paths over "
                                                    f"{world.steps_taken} steps")}
        if cfg.clip_steps > 0:
            from models.bodies.render import RenderError, clip_from_world

            try:
                out["world/clip"] = clip_from_world(world, controller, cfg.clip_steps)
            except RenderError as exc:
                import sys

                print(f"python -m train: no clip in TensorBoard: {exc}", file=sys.stderr)
        return out

    return Setup(world, controller, model, rule, g, extra_scalars=extra, figures=figures)


def claims_body(cfg, results):
    out = []
    speeds = {v: as_number(r.get("world/speed")) for v, r in results.items()}
    window_s = _window(cfg)
    for rule, name in (("tipi", "TiPI"), ("dep", "DEP")):
        if rule not in results:
            continue
        missing = [v for v in ("initial", "random") if v not in results]
        v = speeds[rule]
        measured = ", ".join(f"{k} {x:.4f}" for k, x in speeds.items()) + \
            f" m/s (|dx| over the last {window_s} steps)" + (f"; not run: {', '.join(missing)}" if missing else "")
        holds = None if missing else (v >= SPEED_TARGET and all(v > speeds[b] for b in ("initial", "random")))
        out.append(Claim(f"{name} makes {cfg.env_id} locomote with no reward: world/speed >= {SPEED_TARGET} m/s, "
                         f"above the initial and the random controller", measured, holds, v, f"{rule} world/speed"))
    return out + tanh_claims(cfg, results, distance=True)

