"""Muscles and overactuation: where DEP's correlated drive moves a body that random excitation hardly moves
(DEP-RL, Schumacher, Häufle, Büchler, Schmitt, Martius, ICLR 2023; docs/muscles.md).

* ``myoarm``, ``myoleg``, ``myohand``: MyoSuite's musculoskeletal arm (50 muscles), legs (80) and hand (39),
  sensed through their muscles' lengths, normalized by their running range as depRL does
  (:mod:`models.bodies.muscles`), driven through MyoSuite's own step (its action mapping onto the muscles'
  excitations, MuJoCo's activation dynamics); DEP's inverse model is M = −1, no reward, no reset.
* ``overactuated``: a planar two-joint arm whose every joint is driven by k identical torque actuators of gear
  1/k (:mod:`models.bodies.arm`): i.i.d. noise on k actuators sums to a torque whose spread falls as 1/√k.

Measures: ``world/joint_spread`` (over the last fifth of the run, each driven joint's standard deviation as a
fraction of its range, mean over the joints) and ``world/effector_coverage`` (the distinct 2 cm cells the hand
or the foot visited over the run), each judged against the best of the floors uniform, colored, pink and a fixed
random C, run with the same sensors and actuation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from pitorch.models.bodies.muscles import DEFAULT_EFFECTORS
from pitorch.train.config import doc
from pitorch.train.experiments.bodies import BodyConfig

__all__ = ["ManyActuatorsConfig", "MuscleConfig", "MyoArmConfig", "MyoLegConfig", "MyoHandConfig",
           "OveractuatedConfig", "MUSCLE_VARIANTS"]

MUSCLE_VARIANTS = ("dep", "tipi", "sox", "uniform", "colored", "pink", "random")
"""The variants the muscle and overactuated experiments run by default: the three rules and the four floors."""


@dataclass
class ManyActuatorsConfig(BodyConfig):
    """What the muscle and overactuated bodies share: tens to hundreds of actuators, the four floors, the joint
    spread measured and claimed."""

    clip_steps: int = doc(0, "steps of the final behaviour rendered into TensorBoard (world/clip; 0: none)",
                          lambda x: x >= 0)
    model_sgd: bool = doc(False, "learn the forward model with plain SGD (A += eps xi a^T); false (default here): "
                                 "the estimator field's; plain SGD diverges once |a|^2 eps > 2, which tens of motors "
                                 "reach")
    estimator: str = doc("lpz", "forward-model estimator: lpz (LpzRobots' clipped and damped SGD step, the default "
                                "here: stable for hundreds of motors), rls or sgd", choices=("rls", "sgd", "lpz"))
    variants: tuple[str, ...] = doc(MUSCLE_VARIANTS, BodyConfig.__dataclass_fields__["variants"].metadata["help"],
                                    choices=BodyConfig.__dataclass_fields__["variants"].metadata["choices"])

    FLOORS: ClassVar[tuple[str, ...]] = ("uniform", "colored", "pink", "random")
    SPREAD: ClassVar[bool] = True
    TARGETS: ClassVar[tuple[str, ...]] = ("world/joint_spread",)


@dataclass
class MuscleConfig(ManyActuatorsConfig):
    """A MyoSuite muscle body sensed through its muscles' lengths; DEP (M = −1), TiPI and Sox against the floors."""

    env_id: str = doc("myoArmReachRandom-v0", "MyoSuite id of a muscle body (needs the myo extra)")
    effector: str = doc(DEFAULT_EFFECTORS["myoArmReachRandom-v0"],
                        "the MuJoCo site whose 2 cm cells world/effector_coverage counts")
    steps: int = doc(4000, "total loop steps (each one control step of the body)", lambda x: x > 0)
    sensor_noise: float = doc(0.01, "strength of the coloured sensor noise (depRL adds none; without it DEP, which "
                                    "starts from C = 0, runs the same motion in every seed, since MyoSuite's seed "
                                    "moves only the reach target)", lambda x: x >= 0)
    dep_inverse: float = doc(-1.0, "DEP's inverse model M = dep_inverse x 1: -1 for muscle lengths (an excited "
                                   "muscle shortens; depRL's default)", lambda x: x in (-1.0, 1.0))
    dep_kappa: float = doc(100.0, "DEP's kappa: the norm of the controller's pre-activation (depRL's 100 for "
                                  "muscles)", lambda x: x > 0)
    dep_time_dist: int = doc(5, "DEP's theta: the delay between the correlated sensor velocities (depRL's 5)",
                             lambda x: x >= 1)


@dataclass
class MyoArmConfig(MuscleConfig):
    """myoArmReachRandom-v0: MyoSuite's arm and hand with 50 muscles, its index fingertip the effector."""

    dep_time_dist: int = doc(60, "DEP's theta (depRL's 60 for its reaching arm; chosen among 8 settings of kappa, tau "
                                 "and theta on tuning seeds 11-13: with theta = 5 one of them moved its joints only "
                                 "0.09 of their range, docs/muscles.md)", lambda x: x >= 1)


@dataclass
class MyoLegConfig(MuscleConfig):
    """myoLegWalk-v0: MyoSuite's two legs and torso with 80 muscles (it falls and lies: no reset), its right toe
    the effector."""

    env_id: str = doc("myoLegWalk-v0", "MyoSuite id of a muscle body (needs the myo extra)")
    effector: str = doc(DEFAULT_EFFECTORS["myoLegWalk-v0"],
                        "the MuJoCo site whose 2 cm cells world/effector_coverage counts")


@dataclass
class MyoHandConfig(MuscleConfig):
    """myoHandReachRandom-v0: MyoSuite's hand and forearm with 39 muscles, its index fingertip the effector."""

    env_id: str = doc("myoHandReachRandom-v0", "MyoSuite id of a muscle body (needs the myo extra)")
    effector: str = doc(DEFAULT_EFFECTORS["myoHandReachRandom-v0"],
                        "the MuJoCo site whose 2 cm cells world/effector_coverage counts")


@dataclass
class OveractuatedConfig(ManyActuatorsConfig):
    """DEP-RL's overactuated arm: two hinge joints, each driven by k torque actuators of gear 1/k, sensed through
    its two joint angles; DEP's inverse model is the actuator-joint incidence (every actuator of a joint reads
    that joint)."""

    env_id: str = doc("pitorch/OveractuatedArm-v0", "the overactuated arm (models.bodies.arm)")
    actuators_per_joint: int = doc(100, "k: identical actuators of gear 1/k on each joint", lambda x: x >= 1)
    dep_kappa: float = doc(100.0, "DEP's kappa (depRL's 100): the norm of the pre-activation over all 2k "
                                  "motors, so that each motor's share falls as kappa / sqrt(2k); kappa = 1 leaves "
                                  "DEP's drive falling as 1 / sqrt(k) like the noise's (docs/muscles.md)",
                           lambda x: x > 0)
    arm_mass: float = doc(0.5, "kg: the mass of each of the two links", lambda x: x > 0)
    arm_damping: float = doc(0.05, "N m s / rad: the damping of each joint", lambda x: x >= 0)
    arm_gravity: float = doc(0.0, "m/s^2: gravity along -z in the arm's vertical plane (0: none)", lambda x: x >= 0)
    arm_gear: float = doc(1.0, "N m: the torque of all k actuators of a joint at control 1", lambda x: x > 0)
    effector: str = doc(DEFAULT_EFFECTORS["pitorch/OveractuatedArm-v0"],
                        "the MuJoCo site whose 2 cm cells world/effector_coverage counts")
    steps: int = doc(5000, "total loop steps (each 0.01 s of the arm)", lambda x: x > 0)
    target_effector: float = doc(2.0, "claim: a rule's world/effector_coverage is at least this many times the "
                                      "floor's", lambda x: x > 0)

    TARGETS: ClassVar[tuple[str, ...]] = ("world/effector_coverage", "world/joint_spread")
    FLOOR_FIELDS: ClassVar[tuple[str, ...]] = BodyConfig.FLOOR_FIELDS + (
        "actuators_per_joint", "arm_mass", "arm_damping", "arm_gravity", "arm_gear")

    def env_kwargs(self) -> dict:
        return {"actuators_per_joint": self.actuators_per_joint, "mass": self.arm_mass, "damping": self.arm_damping,
                "gravity": self.arm_gravity, "gear": self.arm_gear}
