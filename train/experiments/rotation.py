"""The rotation-controller experiments: C = c U(phi) (Eq. 27) in the random world (the frequency sweep, Eq. 29) and in
the oscillator world (resonance, Eq. 32-34)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch

from pitorch.models import (
    LinearWorld,
    RotationController,
)
from pitorch.train import plots
from pitorch.train.config import BaseConfig, ConfigError, doc
from pitorch.train.experiments.common import (
    Claim,
    actuator_D2,
    choose_variants,
    config_dtype,
    linear_model,
    rule_options,
)
from pitorch.train.rule_specs import GradientRule
from pitorch.train.setup import Setup

# ---- sweep -----------------------------------------------------------------------------------------------

@dataclass
class RotationConfig(BaseConfig):
    """Fields shared by the rotation-controller experiments: C = c U(phi) (Eq. 27) learning phi (and c)."""

    c: float = doc(0.5, "initial gain c of C = c U(phi)", lambda x: 0 < x < 1)
    phi0: float = doc(0.05, "initial rotation angle phi (radians)")
    sigma2: float = doc(1.0, "world noise level", lambda x: x > 0)
    m: float = doc(0.0, "noise anisotropy, D1 = sigma2 diag(1 - m, 1 + m)", lambda x: -1 < x < 1)
    lr: float = doc(1.0, "learning rate of the gradient ascent on phi", lambda x: x > 0)
    lr_c: float = doc(0.02, "learning rate of c in the variant that learns c", lambda x: x > 0)
    damping: float = doc(0.1, "damping lambda of K = I - lambda tr Sigma in the variant that learns c",
                         lambda x: x >= 0)
    variants: tuple[str, ...] = doc(("phi", "phi+c"), "variants to run: phi (only phi learned), phi+c",
                                    choices=("phi", "phi+c"))
    MEMBER_FIELDS: ClassVar[tuple[str, ...]] = ("c", "phi0", "sigma2", "m", "lr", "lr_c", "damping")


@dataclass
class SweepConfig(RotationConfig):
    """Random world T = 0, V = 1, anisotropic noise; rotation controller C = c U(φ) learning φ (Eq. 27-29)."""

    m: float = doc(0.8, "noise anisotropy, D1 = sigma2 diag(1 - m, 1 + m)", lambda x: -1 < x < 1)
    actuator_noise: float = doc(0.2, "actuator noise variance (makes V and T identifiable)", lambda x: x >= 0)


def rotation_variants(cfg):
    return [(v, {"learn_c": v == "phi+c"}) for v, _ in choose_variants(cfg, ("phi", "phi+c"))]


def _build_rotation(cfg, variant, g, world, title: str, mark: float) -> Setup:
    """The rotation-controller set-up shared by sweep and resonance: C = c U(φ) learning φ (and c), SGD on the
    model's PI, the landscape figure with the learning trajectory."""
    dtype = config_dtype(cfg)
    learn_c = variant["learn_c"]
    controller = RotationController(torch.tensor(cfg.c, dtype=dtype), torch.tensor(cfg.phi0, dtype=dtype),
                                    learn_c=learn_c, learn_phi=True, D2=actuator_D2(cfg, 2), generator=g)
    model = linear_model(cfg, 2, 2)
    groups = [{"params": [controller.phi], "lr": cfg.lr}]
    if learn_c:
        groups.append({"params": [controller.c], "lr": cfg.lr_c})
    rule = GradientRule(groups, damping=cfg.damping if learn_c else 0.0, **rule_options(cfg))

    def figures(loop):
        return {"figures/landscape": plots.landscape_trajectory(loop, world.T, lambda: controller.c.item(), title,
                                                                mark),
                "figures/phase_portrait": plots.phase_portrait(loop)}

    return Setup(world, controller, model, rule, g, figures=figures)



def build_sweep(cfg, variant, g):
    world = LinearWorld.random(2, m=cfg.m, sigma2=cfg.sigma2, batch=cfg.batch, generator=g).to(config_dtype(cfg))
    return _build_rotation(cfg, variant, g, world, "frequency sweep (random world)", math.pi / 2)


def claims_sweep(cfg, results):
    out = []
    for name, res in results.items():
        phi = res["controller/angle"]
        if name == "phi":
            out.append(Claim("only phi learned, the anisotropic noise sweeps phi up to pi/2 = 1.5708 (period 4)",
                             f"phi = {phi:.4f} after {cfg.steps} steps (|phi - pi/2| = {abs(phi - math.pi / 2):.4f})",
                             abs(phi - math.pi / 2) < 0.1, abs(phi - math.pi / 2), "|phi - pi/2|"))
        else:
            c = res["controller/c"]
            out.append(Claim("phi and c learned (damped): phi still sweeps towards pi/2 while c grows",
                             f"phi = {phi:.4f}, c = {c:.4f} (c0 = {cfg.c})",
                             abs(phi - math.pi / 2) < 0.1 and c > cfg.c, abs(phi - math.pi / 2), "|phi - pi/2|"))
    return out


# ---- resonance -------------------------------------------------------------------------------------------

@dataclass
class ResonanceConfig(RotationConfig):
    """Oscillator world T = w U(omega), V = 1, isotropic noise; C = c U(phi) learns phi (Eq. 32-34)."""

    w: float = doc(0.5, "damping w of the world's own oscillation", lambda x: 0 < x < 1)
    omega: float = doc(1.2, "the world's angle per step omega (radians)", lambda x: 0 <= x <= math.pi)
    c: float = doc(0.4, "initial gain c (c + w < 1)", lambda x: 0 < x < 1)
    m: float = doc(0.0, "noise anisotropy (0: isotropic, as in the paper's resonance section)",
                   lambda x: -1 < x < 1)
    lr: float = doc(0.5, "learning rate of phi", lambda x: x > 0)
    damping: float = doc(0.05, "damping lambda of K = I - lambda tr Sigma in the variant that learns c",
                         lambda x: x >= 0)
    MEMBER_FIELDS: ClassVar[tuple[str, ...]] = RotationConfig.MEMBER_FIELDS + ("w", "omega")

    def validate(self):
        if self.c + self.w >= 1:
            raise ConfigError(f"c + w must be < 1 so that the loop starts stable (Eq. 34), got c = {self.c}, "
                              f"w = {self.w}")


def build_resonance(cfg, variant, g):
    world = LinearWorld.oscillator(cfg.w, cfg.omega, m=cfg.m, sigma2=cfg.sigma2, batch=cfg.batch, generator=g)
    return _build_rotation(cfg, variant, g, world.to(config_dtype(cfg)), "resonance (oscillator world)", cfg.omega)


def claims_resonance(cfg, results):
    out = []
    for name, res in results.items():
        phi = res["controller/angle"]
        if name == "phi":
            out.append(Claim(f"only phi learned: phi locks onto the world's omega = {cfg.omega:.4f} (resonance)",
                             f"phi = {phi:.4f} (|phi - omega| = {abs(phi - cfg.omega):.4f})",
                             abs(phi - cfg.omega) < 0.1, abs(phi - cfg.omega), "|phi - omega|"))
        else:
            c = res["controller/c"]
            out.append(Claim("c learned too: the resonance is incomplete, phi stops short of omega as c grows",
                             f"phi = {phi:.4f} vs omega = {cfg.omega:.4f}, c = {c:.4f} (c0 = {cfg.c})",
                             phi < cfg.omega - 0.05 and c > cfg.c, cfg.omega - phi, "omega - phi"))
    return out


