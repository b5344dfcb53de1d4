"""MuJoCo bodies through gymnasium: TiPI, DEP and Sox organize a body's behaviour with no reward, judged against
the field's floor, random actions (docs/bodies.md, "How a body is sensed" and "Floors").

Sensors are the actuated joints' angles scaled by their ranges, with coloured noise (:class:`models.GymWorld`);
the controller, the forward model and the running estimates persist over the whole run, and no body is reset by
a time limit. Behaviour is measured without a preferred direction: ``world/speed`` (|Δx| per simulated second
over the last fifth of the run), ``world/coverage`` (METRA's distinct 1 m cells of the root over the run; x alone
for a planar runner), ``world/upright`` (the fraction of steps on its feet, for a body that can tilt) and
``world/joint_amplitude``. The floor of each measure is the best of the random baselines that ran: ``uniform``
(i.i.d. uniform actions), ``colored`` (coloured random actions), ``pink`` (pink noise; run by default on the
muscle and overactuated bodies) and ``random`` (a fixed random C); a rule's claims compare it with that floor.
The run ends with a top view of the paths, the visited cells (or the effector's path) and a clip of the final
behaviour in TensorBoard.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import ClassVar

import torch

from pitorch.models import DEPController, GymWorld
from pitorch.models.bodies.sensing import dep_inverse_model
from pitorch.models.bodies.servo import ACTUATIONS, SERVO_KP, SERVO_KV
from pitorch.models.random_actions import RandomActions
from pitorch.train import plots
from pitorch.train.config import ConfigError, doc
from pitorch.train.experiments.common import actuator_D2, choose_variants, config_dtype
from pitorch.train.experiments.floors import (
    BODY_VARIANTS,
    FLOORS,
    MEASURES,
    RULES,
    claim_lines,
    floor_report,
    seed_success,
)
from pitorch.train.experiments.tanh import TanhConfig, tanh_claims, tanh_model, tanh_setup
from pitorch.train.rule_specs import DEPRule, FixedRule
from pitorch.train.setup import Setup

__all__ = ["BodyConfig", "SwimmerConfig", "HalfCheetahConfig", "HopperConfig", "AntConfig", "HumanoidConfig",
           "build_body",
           "claims_body", "floor_report", "preflight_body", "seed_success", "BODY_VARIANTS", "FLOORS", "RULES",
           "MEASURES"]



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
    orientation: bool = doc(False, "add the torso's tilt to the sensors: the root body's up-axis (x, z for a planar "
                                   "body; x, y, z for a free one); bodies whose root tilts")
    velocity_scale: float = doc(0.1, "seconds: a joint velocity enters as qvel * velocity_scale / half range",
                                lambda x: x > 0)
    actuator_noise: float = doc(0.0, "actuator noise variance (the sensor noise already excites the body)",
                                lambda x: x >= 0)
    lr: float = doc(0.3, "TiPI's epsilon_C (enters as epsilon_C / (100 (tau - 1))); LpzRobots' default is 0.1, "
                         "which organizes the swimmer too, but later (>= 20000 steps)", lambda x: x >= 0)
    model_sgd: bool = doc(True, "learn the forward model with plain SGD (A += eps xi a^T); false: the "
                                "estimator field's (lpz is LpzRobots' PiMax step, clipped and damped)")
    learn_world: bool = doc(False, "learn S too; false (PiMax's model): S stays at model_s0 * 1, so that the "
                                   "body's own integration of torques is left to the linear response A")
    model_s0: float = doc(0.05, "initial (or, without learn_world, fixed) S = model_s0 * 1")
    dep_kappa: float = doc(1.0, "DEP's kappa: the norm of the controller's pre-activation (~1 for the torques of "
                                "light joints; depRL's 100 is for muscles)", lambda x: x > 0)
    dep_tau: int = doc(20, "DEP's window of lags (>= 3)", lambda x: x >= 3)
    dep_time_dist: int = doc(8, "DEP's theta: the delay between the correlated sensor velocities", lambda x: x >= 1)
    dep_bias_rate: float = doc(2e-5, "DEP's bias rate", lambda x: x >= 0)
    actuation: str = doc("torque", "the motors: torque (the body's own) or servo (LpzRobots' motors: a PD position "
                                   "servo on each joint, limited to the motor's torque range; a motor value is a "
                                   "target angle across the joint's range)", choices=ACTUATIONS)
    servo_kp: float = doc(SERVO_KP, "servo actuation: the torque at an angle error of the joint's half range, as a "
                                    "multiple of the motor's largest torque", lambda x: x > 0)
    servo_kv: float = doc(SERVO_KV, "servo actuation: the damping time, seconds (k_v = servo_kv * k_p)",
                          lambda x: x >= 0)
    physics_threads: int = doc(0, "threads that step the bodies' physics (MuJoCo's mj_step on a thread pool; 0: one "
                                  "per 32 bodies of the run, at most the CPUs; the numbers do not depend on it)",
                               lambda x: x >= 0)
    clip_steps: int = doc(150, "steps of the final behaviour rendered into TensorBoard (world/clip; 0: none)",
                          lambda x: x >= 0)
    sox_log_error: bool = doc(True, "Sox descends the logarithmic time-loop error ln E (steps weighted "
                                    "0.1 / (E + 0.001)): with the plain error the joints of torque bodies freeze "
                                    "at their limits")
    effector: str = doc("", "a MuJoCo site (a hand, a foot) whose visited 2 cm cells world/effector_coverage "
                            "counts ('': none)")
    dep_inverse: float = doc(1.0, "DEP's inverse model M = dep_inverse x the actuator-joint incidence (+1 for joint "
                                  "angles: a motor moves its own joint the same way; -1 for muscle lengths: an "
                                  "excited muscle shortens)", lambda x: x in (-1.0, 1.0))
    floor_color: float = doc(0.1, "rate r of the colored floor's random actions (LpzRobots' ColorUniformNoise; "
                                  "1: white)", lambda x: 0 < x <= 1)
    target_speed: float = doc(2.0, "claim: a rule's world/speed is at least this many times the floor's",
                              lambda x: x > 0)
    target_coverage: float = doc(1.0, "claim: a rule's world/coverage is at least this many times the floor's",
                                 lambda x: x > 0)
    target_upright: float = doc(0.8, "claim: a rule's world/upright is at least this (bodies that can tilt)",
                                lambda x: 0 <= x <= 1)
    target_spread: float = doc(2.0, "claim: a rule's world/joint_spread is at least this many times the floor's "
                                    "(experiments that claim it)", lambda x: x > 0)
    target_effector: float = doc(1.0, "claim: a rule's world/effector_coverage is at least this many times the "
                                      "floor's (bodies with an effector)", lambda x: x > 0)
    variants: tuple[str, ...] = doc(("tipi", "dep", "sox", "initial", "uniform", "colored", "random"),
                                    "variants to run: tipi, dep (differential extrinsic plasticity), sox "
                                    "(homeokinesis), linearized (the generic linearized-PI rule), initial (C0 "
                                    "fixed), and the floors: uniform (i.i.d. uniform random actions), colored "
                                    "(coloured random actions), pink (pink noise), random (a fixed random C)",
                                    choices=BODY_VARIANTS)

    MEMBER_FIELDS: ClassVar[tuple[str, ...]] = TanhConfig.MEMBER_FIELDS + ("sensor_noise", "noise_color",
                                                                           "floor_color")
    FLOORS: ClassVar[tuple[str, ...]] = ("uniform", "colored", "random")
    """The floors this experiment runs by default: its claims say which of them did not run."""
    SPREAD: ClassVar[bool] = False
    """Whether the experiment logs and claims world/joint_spread."""
    TARGETS: ClassVar[tuple[str, ...]] = ("world/speed", "world/upright")
    """The measures in which a rule must clear its target in a seed for the seed to count as a success
    (:func:`seed_success`; the first is the main measure, whose ratio to the floor breaks ties in a study).
    upright counts only for a body that can tilt."""
    FLOOR_FIELDS: ClassVar[tuple[str, ...]] = (
        "env_id", "batch", "steps", "dtype", "velocities", "orientation", "velocity_scale", "sensor_noise",
        "noise_color", "actuation", "servo_kp", "servo_kv", "effector", "actuator_noise", "floor_color",
        "random_gain", "physics_threads", "device")
    """The fields besides the seed that the floors (random actions and a fixed random C) read: a study runs the
    floors once for each distinct value of these, not once per setting of the rules' knobs."""

    def env_kwargs(self) -> dict:
        """Keywords of the body's environment (a body with parameters of its own adds them)."""
        return {}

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
    """Swimmer-v5: three segments in a viscous fluid, two hinge joints, driven by LpzRobots' position servos by
    default (chosen by the study of docs/defaults.md: DEP swims there in 7 of 8 evaluation seeds)."""

    actuation: str = doc("servo", "the motors: servo (default here: PD position servos, a motor value is a target "
                                  "angle; DEP swims at >= 3 x the floor in 7 of 8 evaluation seeds on them, in 0 of 8 "
                                  "on torques) or torque (the body's own motors, where TiPI swims in 4 of 8 and on "
                                  "servos in none)", choices=ACTUATIONS)
    dep_kappa: float = doc(2.0, "DEP's kappa (chosen by the study on tuning seeds 1-8 among 0.5, 1, 2 with theta "
                                "4, 8, 16: docs/defaults.md)", lambda x: x > 0)
    target_speed: float = doc(3.0, "claim: a rule's world/speed is at least this many times the floor's",
                              lambda x: x > 0)

    TARGETS: ClassVar[tuple[str, ...]] = ("world/speed",)


@dataclass
class HalfCheetahConfig(BodyConfig):
    """HalfCheetah-v5: a planar runner with six hinge joints, driven by soft position servos by default (chosen by
    the studies of docs/defaults.md: DEP runs there on its feet at >= 2 x the floor in 7 of 8 evaluation seeds)."""

    env_id: str = doc("HalfCheetah-v5", "gymnasium id of a MuJoCo body with hinge actuators")
    actuation: str = doc("servo", "the motors: servo (default here: DEP runs upright at >= 2 x the floor in 7 of 8 "
                                  "evaluation seeds on them, in 3 of 8 on torques) or torque (the body's own motors)",
                         choices=ACTUATIONS)
    dep_kappa: float = doc(2.0, "DEP's kappa (chosen by the studies on tuning seeds 1-8 among 0.5, 1, 1.5, 2, 2.5, "
                                "3 on servos: docs/defaults.md)", lambda x: x > 0)
    servo_kp: float = doc(2.0, "servo actuation: the torque at an angle error of the joint's half range, as a "
                               "multiple of the motor's largest torque (2 here, softer than the other bodies' 4: "
                               "chosen by the study on tuning seeds 1-8 among 2, 4, 8; with it DEP clears its target "
                               "in 7 of 8 evaluation seeds, 6 of 8 at 4)", lambda x: x > 0)
    velocities: bool = doc(True, "add the scaled joint velocities to the sensors (with them DEP runs the cheetah "
                                 "upright at 0.13-0.30 m/s in each of 8 seeds; docs/bodies.md)")
    target_upright: float = doc(0.9, "claim: a rule's world/upright is at least this (on its feet, not on its "
                                     "back)", lambda x: 0 <= x <= 1)


@dataclass
class HopperConfig(BodyConfig):
    """Hopper-v5 without its health termination: a planar one-legged hopper with three hinges, driven by position
    servos and sensing its torso's tilt by default (chosen by the studies of docs/defaults.md; no setting studied
    meets the hopper's target)."""

    env_id: str = doc("Hopper-v5", "gymnasium id of a MuJoCo body with hinge actuators")
    target_speed: float = doc(3.0, "claim: a rule's world/speed is at least this many times the floor's",
                              lambda x: x > 0)
    actuation: str = doc("servo", "the motors: servo (default here, chosen by the studies: DEP on servos sensing the "
                                  "tilt is the one setting of any rule that cleared the target in a tuning seed, 1 of "
                                  "8, and in an evaluation seed, 1 of 8, against 0 of 8 on torques) or torque (the "
                                  "body's own motors; docs/defaults.md measures both)", choices=ACTUATIONS)
    orientation: bool = doc(True, "add the torso's tilt to the sensors: the root body's up-axis (x, z; default here, "
                                  "chosen with DEP's kappa by the study on tuning seeds 1-8)")
    dep_kappa: float = doc(0.6, "DEP's kappa (chosen by the studies on tuning seeds 1-8 among 0.5, 0.6, 0.75, 1, 2 on "
                                "servos and 0.5, 1, 2 on torques: larger kappas hop faster and fall)",
                           lambda x: x > 0)
    sox_lr: float = doc(1.0, "Sox's epsilon_C (chosen by its study on tuning seeds 1-8 among 0.1 and 1 on servos "
                             "and torques)", lambda x: x >= 0)


@dataclass
class WalkerConfig(BodyConfig):
    """A body with a free torso, judged by the ground it covers (its speed along x says little of a walk that
    turns)."""

    target_coverage: float = doc(2.0, "claim: a rule's world/coverage is at least this many times the floor's",
                                 lambda x: x > 0)

    TARGETS: ClassVar[tuple[str, ...]] = ("world/coverage",)


@dataclass
class AntConfig(WalkerConfig):
    """Ant-v5 without its health termination: a quadruped with eight torque-driven hinges and a free torso; DEP's
    small kappa, TiPI's and Sox's rates chosen by the studies of docs/defaults.md (on the torques, which beat every
    servo setting studied)."""

    env_id: str = doc("Ant-v5", "gymnasium id of a MuJoCo body with hinge actuators")
    dep_kappa: float = doc(0.45, "DEP's kappa (chosen by the studies on tuning seeds 1-8 among 0.25, 0.3, 0.35, "
                                 "0.4, 0.45, 0.5, 1, 2 on torques; 0.5-5 on servos): the norm of the "
                                 "pre-activation over all 8 motors", lambda x: x > 0)
    lr: float = doc(1.0, "TiPI's epsilon_C (enters as epsilon_C / (100 (tau - 1)); chosen by its study on tuning "
                         "seeds 1-8 among 0.1, 0.3, 1 on torques)", lambda x: x >= 0)
    sox_lr: float = doc(1.0, "Sox's epsilon_C (chosen by its study on tuning seeds 1-8 among 0.1 and 1 on torques "
                             "and servos)", lambda x: x >= 0)


@dataclass
class HumanoidConfig(WalkerConfig):
    """Humanoid-v5 without its health termination: a biped with seventeen torque-driven hinges and a free torso;
    DEP's large kappa and TiPI's rate chosen by the studies of docs/defaults.md (DEP covers >= 2 x the floor's
    ground in 8 of 8 evaluation seeds on the torques, 7 of 8 on stiff servos, where TiPI does in 6 of 8)."""

    env_id: str = doc("Humanoid-v5", "gymnasium id of a MuJoCo body with hinge actuators")
    actuation: str = doc("torque", "the motors: torque (the body's own; default here, chosen by the studies: DEP at "
                                   "kappa 10 clears the target in 8 of 8 tuning seeds on them, median ratio 4.4, "
                                   "against 8 of 8 and 2.7 on stiff servos) or servo (where TiPI organizes it: 6 of "
                                   "8 evaluation seeds, 0 of 8 on torques; docs/defaults.md measures both)",
                         choices=ACTUATIONS)
    servo_kp: float = doc(8.0, "servo actuation: the torque at an angle error of the joint's half range, as a "
                               "multiple of the motor's largest torque (8 here, stiffer than the swimmer's, the "
                               "hopper's and the ant's 4: chosen with DEP's kappa by the study on tuning seeds 1-8 "
                               "among 2, 4, 8)",
                          lambda x: x > 0)
    dep_kappa: float = doc(10.0, "DEP's kappa (chosen by the studies on tuning seeds 1-8 among 1, 2, 4, 6, 8, 10, 12 "
                                 "on servos and 6, 10, 14 on torques: docs/defaults.md); the norm of the "
                                 "pre-activation over all 17 motors, so about 2.4 per motor", lambda x: x > 0)
    lr: float = doc(3.0, "TiPI's epsilon_C (enters as epsilon_C / (100 (tau - 1)); chosen by the studies on tuning "
                         "seeds 1-8 among 0.1, 0.3, 1, 3, 10 on servos: docs/defaults.md)", lambda x: x >= 0)


def preflight_body(cfg) -> None:
    """Make the body once (one copy, closed again), so that an unknown env_id, a body without hinge actuators
    or joint ranges, or a sensor set it cannot have is a ConfigError (exit status 2) before a run directory
    exists; once per distinct body and sensor set (a population's members are checked one by one)."""
    message = _body_problem(cfg.env_id, cfg.velocities, cfg.orientation, cfg.effector,
                            tuple(sorted(cfg.env_kwargs().items())), cfg.actuation)
    if message:
        raise ConfigError(message)


@functools.lru_cache(maxsize=64)
def _body_problem(env_id: str, velocities: bool, orientation: bool, effector: str = "", kwargs: tuple = (),
                  actuation: str = "torque") -> str:
    try:
        GymWorld(env_id, batch=1, velocities=velocities, orientation=orientation, effector=effector or None,
                 env_kwargs=dict(kwargs), actuation=actuation).close()
    except ValueError as exc:
        given = [k for k, on in (("orientation = true", orientation),
                                 (f"actuation = {actuation!r}", actuation != "torque")) if on]
        with_ = f" with {' and '.join(given)}" if given else ""
        return f"env_id = {env_id!r}{with_} cannot be used: {exc}"
    return ""


def body_variants(cfg):
    return choose_variants(cfg, BODY_VARIANTS)


def _make_world(cfg, g) -> GymWorld:
    return GymWorld(cfg.env_id, batch=cfg.batch, seed=cfg.seed, velocities=cfg.velocities, orientation=cfg.orientation,
                    velocity_scale=cfg.velocity_scale, noise=cfg.sensor_noise, noise_rate=cfg.noise_color, generator=g,
                    physics_threads=cfg.physics_threads, effector=cfg.effector or None, env_kwargs=cfg.env_kwargs(),
                    actuation=cfg.actuation, servo_kp=cfg.servo_kp, servo_kv=cfg.servo_kv)


def _window(cfg) -> int:
    """The last fifth of the run, in steps: the window of world/speed and world/joint_amplitude."""
    return max(cfg.steps // 5, 1)


def build_body(cfg, variant, g):
    world = _make_world(cfg, g)
    n, m = world.n_sensors, world.n_motors
    rule_name = variant["rule"]
    clip_controller = None
    M = dep_inverse_model(world.joints, n, m, cfg.dep_inverse).to(config_dtype(cfg))   # DEP's M; C0's pattern
    if rule_name == "dep":
        controller = DEPController(torch.zeros(m, n, dtype=config_dtype(cfg)), kappa=cfg.dep_kappa,
                                   D2=actuator_D2(cfg, m), generator=g)
        model = tanh_model(cfg, n, m)
        # the loop has checked the sensors it passes (check_finite=False: no second synchronisation)
        rule = DEPRule([controller.C, controller.h],
                       settings={"kappa": cfg.dep_kappa, "tau": cfg.dep_tau, "check_finite": False,
                                 "time_dist": cfg.dep_time_dist, "bias_rate": cfg.dep_bias_rate, "inverse_model": M})
    elif rule_name in ("uniform", "colored", "pink"):
        def random_actions(batch, generator):
            return RandomActions(n, m, batch, process=rule_name, rate=cfg.floor_color, generator=generator,
                                 dtype=config_dtype(cfg))

        controller, model, rule = random_actions(cfg.batch, g), tanh_model(cfg, n, m), FixedRule()
        # the clip drives one copy of body 0 with its own draws (the run's generator is left alone)
        clip_controller = random_actions(1, torch.Generator().manual_seed(cfg.seed + 11))
    else:
        controller, model, rule = tanh_setup(cfg, variant, g, world, n, m, identity=M.abs())
    window = _window(cfg)

    def extra(loop):
        out = {"world/joint_amplitude": world.joint_amplitude(window)}
        if world.root.ground:                         # a body that travels (not a fixed base: the arms)
            out["world/speed"] = world.speed(window)
        if cfg.SPREAD:
            out["world/joint_spread"] = world.joint_spread(window)
        if world.effector is not None:
            out["world/effector_coverage"] = world.effector_coverage()
        if world.root.ground:
            out["world/coverage"] = world.coverage()
        if world.root.tilts:
            out["world/upright"] = world.upright()
        return out

    def figures(loop):
        title = f"{cfg.env_id}, {rule_name}"
        out = {"figures/phase_portrait": plots.phase_portrait(loop)}
        if world.root.ground:                         # a root that travels (a fixed base has no path)
            out["figures/paths"] = plots.paths(world, f"{title}: root paths over {world.steps_taken} steps")
            out["figures/cells"] = plots.cells(world, f"{title}: {world.coverage():g} cells of 1 m visited")
        if world.effector is not None:
            out["figures/effector"] = plots.effector_path(
                world, f"{title}: the {world.effector} site, {world.effector_coverage():g} cells of 2 cm")
        if cfg.clip_steps > 0:
            from pitorch.models.bodies.render import RenderError, clip_from_world

            try:
                out["world/clip"] = clip_from_world(world, clip_controller or controller, cfg.clip_steps)
            except RenderError as exc:
                import sys

                print(f"python -m train: no clip in TensorBoard: {exc}", file=sys.stderr)
        return out

    return Setup(world, controller, model, rule, g, extra_scalars=extra, figures=figures)


def claims_body(cfg, results):
    report = floor_report(cfg, results)
    out = []
    for rule in RULES:
        if rule in results:
            out.extend(claim_lines(cfg, results, rule, report))
    return out + tanh_claims(cfg, results, distance=True)
