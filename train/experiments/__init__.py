"""The named experiments of ``python -m train``: each reproduces a claim of the paper.

An :class:`Experiment` has a config dataclass, a ``build(cfg, variant, generator)`` that returns the
:class:`train.setup.Setup` of one run, its variants (run side by side in sub-directories, so TensorBoard
overlays them), and a ``claims(cfg, results)`` that sets the paper's claim beside the measured value.

One module per family: ``rotation`` (sweep, resonance), ``matrix`` (consistency, hebbian, stationary),
``landscape``, ``tanh`` (tanh-chain), ``bodies`` (MuJoCo bodies) and ``muscles`` (MyoSuite's muscle bodies, the
overactuated arm); ``common`` holds what they share.
"""

from __future__ import annotations

from pitorch.train.experiments.bodies import (
    AntConfig,
    HalfCheetahConfig,
    HopperConfig,
    HumanoidConfig,
    SwimmerConfig,
    body_variants,
    build_body,
    claims_body,
    floor_report,
    preflight_body,
)
from pitorch.train.experiments.common import Claim, Experiment, choose_variants
from pitorch.train.experiments.landscape import LandscapeConfig, claims_landscape, run_landscape
from pitorch.train.experiments.matrix import (
    ConsistencyConfig,
    HebbianConfig,
    StationaryConfig,
    build_consistency,
    build_hebbian,
    build_stationary,
    claims_consistency,
    claims_hebbian,
    claims_stationary,
)
from pitorch.train.experiments.muscles import MyoArmConfig, MyoHandConfig, MyoLegConfig, OveractuatedConfig
from pitorch.train.experiments.rotation import (
    ResonanceConfig,
    SweepConfig,
    build_resonance,
    build_sweep,
    claims_resonance,
    claims_sweep,
    rotation_variants,
)
from pitorch.train.experiments.tanh import ChainConfig, build_chain, claims_chain, tanh_variants

__all__ = ["Experiment", "EXPERIMENTS", "Claim"]


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e for e in [
        Experiment("sweep", "frequency sweep: random world, anisotropic noise, phi -> pi/2 (period 4)",
                   SweepConfig, build_sweep, claims_sweep, rotation_variants),
        Experiment("resonance", "oscillator world T = w U(omega): phi locks onto omega; with c learned, "
                   "incomplete resonance", ResonanceConfig, build_resonance, claims_resonance, rotation_variants),
        Experiment("consistency", "non-normal V: the naive rule beside the pull-back rule (normality, PI)",
                   ConsistencyConfig, build_consistency, claims_consistency,
                   lambda cfg: choose_variants(cfg, ("naive", "pullback"))),
        Experiment("hebbian", "the local Hebbian rule (Eq. 52, 53) with backprojection driving the loop",
                   HebbianConfig, build_hebbian, claims_hebbian),
        Experiment("landscape", "the PI over tau steps as a function of phi (Fig. 2), maxima printed",
                   LandscapeConfig, None, claims_landscape, run=run_landscape),
        Experiment("stationary", "the damped full-matrix rule converging to R R^T = gamma 1 (Eq. 39, 40)",
                   StationaryConfig, build_stationary, claims_stationary),
        Experiment("tanh-chain", "tanh controller + learned model + TiPI on the ChainWorld ring (vs linearized "
                   "PI rule, initial and random controllers)", ChainConfig, build_chain, claims_chain, tanh_variants),
        *(Experiment(name, f"TiPI, DEP and Sox organize MuJoCo {body} from its joint angles, no reward, against "
                     f"random actions (needs the mujoco extra)", config, build_body, claims_body, body_variants,
                     requires=(("gymnasium", "mujoco"), ("mujoco", "mujoco")), preflight=preflight_body,
                     summarize=floor_report)
          for name, body, config in (("swimmer", "Swimmer-v5", SwimmerConfig),
                                     ("halfcheetah", "HalfCheetah-v5", HalfCheetahConfig),
                                     ("hopper", "Hopper-v5 (no termination)", HopperConfig),
                                     ("ant", "Ant-v5 (no termination)", AntConfig),
                                     ("humanoid", "Humanoid-v5 (no termination)", HumanoidConfig))),
        *(Experiment(name, f"DEP, TiPI and Sox on MyoSuite's {body}, sensing muscle lengths, no reward: joint spread "
                     f"and effector coverage against random excitations (needs the myo extra)", config, build_body,
                     claims_body, body_variants,
                     requires=(("gymnasium", "myo"), ("mujoco", "myo"), ("myosuite", "myo"), ("pink", "myo")),
                     preflight=preflight_body, summarize=floor_report)
          for name, body, config in (("myoarm", "arm (50 muscles, myoArmReachRandom-v0)", MyoArmConfig),
                                     ("myoleg", "legs (80 muscles, myoLegWalk-v0)", MyoLegConfig),
                                     ("myohand", "hand (39 muscles, myoHandReachRandom-v0)", MyoHandConfig))),
        Experiment("overactuated", "DEP-RL's overactuated arm: k torque actuators of gear 1/k per joint; DEP's "
                   "correlated drive against i.i.d. noise, whose torque falls as 1/sqrt(k) (needs the mujoco extra)",
                   OveractuatedConfig, build_body, claims_body, body_variants,
                   requires=(("gymnasium", "mujoco"), ("mujoco", "mujoco"), ("pink", "mujoco")),
                   preflight=preflight_body, summarize=floor_report),
    ]
}
