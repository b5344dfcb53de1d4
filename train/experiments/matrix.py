"""The full-matrix linear experiments: the naive beside the consistent rule (Eq. 36-44), the Hebbian rule (Eq. 52,
53), the stationary point (Eq. 39, 40)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch

from pitorch.models import (
    LinearController,
    LinearWorld,
)
from pitorch.train.config import BaseConfig, doc
from pitorch.train.experiments.common import (
    Claim,
    actuator_D2,
    config_dtype,
    linear_model,
    phase_portrait_only,
    rule_options,
)
from pitorch.train.rule_specs import GradientRule, HebbianRule
from pitorch.train.setup import Setup

V_NON_NORMAL = [[1.0, 0.5, 0.0], [0.0, 1.2, 0.3], [0.2, 0.0, 0.8]]


# ---- consistency ------------------------------------------------------------------------------------------

@dataclass
class ConsistencyConfig(BaseConfig):
    """Non-normal V = [[1, .5, 0], [0, 1.2, .3], [.2, 0, .8]], T = 0, isotropic noise, normal R0: the naive
    rule (SGD, Eq. 38) beside the pull-back rule (Eq. 44)."""

    steps: int = doc(1500, "total loop steps", lambda x: x > 0)
    r0: float = doc(0.5, "R0 = r0 * (a rotation by 0.4 rad in the (1,2)-plane, 0.6 on the third axis)",
                    lambda x: 0 < x < 1)
    lr: float = doc(0.01, "learning rate of both rules", lambda x: x > 0)
    damping: float = doc(0.1, "damping lambda of K = I - lambda tr Sigma", lambda x: x >= 0)
    actuator_noise: float = doc(0.0, "actuator noise variance (0 keeps D isotropic)", lambda x: x >= 0)
    variants: tuple[str, ...] = doc(("naive", "pullback"), "variants to run: naive (SGD, Eq. 38), pullback (Eq. 44)",
                                    choices=("naive", "pullback"))
    MEMBER_FIELDS: ClassVar[tuple[str, ...]] = ("r0", "lr", "damping")



def _R0(r0, dtype):
    c, s = math.cos(0.4), math.sin(0.4)
    return r0 * torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 0.6]], dtype=dtype)


def _non_normal_loop(cfg, g):
    """The world T = 0 with the non-normal V, the linear controller with R0 = V C0 normal, the model learning V̂."""
    dtype = config_dtype(cfg)
    V = torch.tensor(V_NON_NORMAL, dtype=dtype)
    world = LinearWorld(torch.zeros(3, 3, dtype=dtype), V, torch.eye(3, dtype=dtype), batch=cfg.batch,
                        generator=g)
    controller = LinearController(torch.linalg.solve(V, _R0(cfg.r0, dtype)), D2=actuator_D2(cfg, 3), generator=g)
    return world, controller, linear_model(cfg, 3, 3, learn_world=False)


def build_consistency(cfg, variant, g):
    world, controller, model = _non_normal_loop(cfg, g)
    rule = GradientRule([{"params": [controller.C], "lr": cfg.lr}], pullback=variant["rule"] == "pullback",
                        damping=cfg.damping, **rule_options(cfg))
    return Setup(world, controller, model, rule, g,
                 figures=phase_portrait_only)


def claims_consistency(cfg, results):
    out = []
    for name, res in results.items():
        nrm = res["controller/max_normality"]
        if name == "pullback":
            out.append(Claim("the pull-back (consistent) rule keeps R normal along the path",
                             f"max ||[R, R^T]||_F = {nrm:.2e} (with a learned V-hat), PI = {res['info/pi_true']:.4f}",
                             nrm < 0.05, nrm, "max ||[R, R^T]||_F"))
        else:
            out.append(Claim("the naive rule leaves the set of normal matrices",
                             f"max ||[R, R^T]||_F = {nrm:.2e}, PI = {res['info/pi_true']:.4f}", nrm > 0.05, nrm,
                             "max ||[R, R^T]||_F"))
    return out


# ---- hebbian ----------------------------------------------------------------------------------------------

@dataclass
class HebbianConfig(BaseConfig):
    """The local rule (Eq. 52, 53) with backprojection through the learned V-hat, damped (pair estimate of
    Sigma^2), driving a loop with the non-normal V; fixed point R R^T = 1 - lambda D."""

    steps: int = doc(2000, "total loop steps", lambda x: x > 0)
    batch: int = doc(256, "parallel worlds: the batch is the paper's window N", lambda x: x > 0)
    r0: float = doc(0.3, "initial R0 = r0 * a normal matrix", lambda x: 0 < x < 1)
    lr: float = doc(0.01, "learning rate epsilon", lambda x: x > 0)
    damping: float = doc(0.5, "damping lambda of the Hebbian rule: fixed point Sigma = 1/lambda", lambda x: x >= 0)
    actuator_noise: float = doc(0.0, "actuator noise variance", lambda x: x >= 0)
    MEMBER_FIELDS: ClassVar[tuple[str, ...]] = ("r0", "lr", "damping")


def build_hebbian(cfg, variant, g):
    world, controller, model = _non_normal_loop(cfg, g)
    # the loop has checked the sensor batch it passes (check_finite=False: no second synchronisation)
    rule = HebbianRule([{"params": [controller.C], "lr": cfg.lr}], world=True, damping=cfg.damping,
                       **rule_options(cfg))

    def extra(loop):
        R = world.closed_loop(controller.C.detach())
        D = world.noise_covariance(controller.D2)
        target = torch.eye(3, dtype=D.dtype, device=D.device) - cfg.damping * D
        return {"controller/fixed_point_error": torch.linalg.matrix_norm(R @ R.mT - target).item()}

    return Setup(world, controller, model, rule, g, extra_scalars=extra,
                 figures=phase_portrait_only)


def claims_hebbian(cfg, results):
    res = results[""]
    err = res["controller/fixed_point_error"]
    n = 3
    pi_fixed = -n / 2 * math.log(cfg.damping) if cfg.damping > 0 else float("inf")  # ½ln|Σ| − ½ln|D|, Σ = 1/λ, D = 1
    return [
        Claim("the local Hebbian rule (no inverse of 1 - R R^T) climbs the PI like the consistent rule; with "
              "damping lambda it settles at R R^T = 1 - lambda D (Sigma = 1/lambda)",
              f"||R R^T - (1 - lambda D)||_F = {err:.3f}; PI = {res['info/pi_true']:.4f} "
              f"(fixed point: -(n/2) ln lambda = {pi_fixed:.4f})",
              err < 0.1, err, "||R R^T - (1 - lambda D)||_F"),
    ]


# ---- stationary -------------------------------------------------------------------------------------------

@dataclass
class StationaryConfig(BaseConfig):
    """The damped consistent rule on the full matrix C (Eq. 44): R R^T -> gamma 1 (Eq. 39, 45)."""

    steps: int = doc(1500, "total loop steps", lambda x: x > 0)
    n: int = doc(3, "number of sensors = motors", lambda x: x >= 1)
    lr: float = doc(0.02, "learning rate epsilon", lambda x: x > 0)
    damping: float = doc(0.1, "damping lambda of K = I - lambda tr Sigma; gamma = 1 - 2 lambda sigma2",
                         lambda x: x >= 0)
    sigma2: float = doc(1.0, "isotropic world noise", lambda x: x > 0)
    r0: float = doc(0.3, "initial R0 = r0 1", lambda x: 0 < x < 1)
    MEMBER_FIELDS: ClassVar[tuple[str, ...]] = ("r0", "lr", "damping", "sigma2")
    actuator_noise: float = doc(0.0, "actuator noise variance (0 keeps D isotropic)", lambda x: x >= 0)


def build_stationary(cfg, variant, g):
    dtype = config_dtype(cfg)
    n = cfg.n
    V = torch.eye(n, dtype=dtype) + 0.3 * torch.triu(torch.ones(n, n, dtype=dtype), 1)
    world = LinearWorld(torch.zeros(n, n, dtype=dtype), V, cfg.sigma2 * torch.eye(n, dtype=dtype),
                        batch=cfg.batch, generator=g)
    controller = LinearController(torch.linalg.solve(V, cfg.r0 * torch.eye(n, dtype=dtype)), D2=actuator_D2(cfg, n),
                                  generator=g)
    model = linear_model(cfg, n, n, learn_world=False)
    rule = GradientRule([{"params": [controller.C], "lr": cfg.lr}], pullback=True, damping=cfg.damping,
                        **rule_options(cfg))

    def extra(loop):
        R = world.closed_loop(controller.C.detach())
        gamma = 1 - 2 * cfg.damping * cfg.sigma2
        target = gamma * torch.eye(n, dtype=dtype, device=R.device)
        return {"controller/fixed_point_error": torch.linalg.matrix_norm(R @ R.mT - target).item()}

    return Setup(world, controller, model, rule, g, extra_scalars=extra,
                 figures=phase_portrait_only)


def claims_stationary(cfg, results):
    res = results[""]
    gamma = 1 - 2 * cfg.damping * cfg.sigma2
    err = res["controller/fixed_point_error"]
    out = [Claim(f"the damped rule converges to R R^T = gamma 1 (Eq. 39), gamma = 1 - 2 lambda sigma2 = {gamma:.3f}",
                 f"||R R^T - gamma 1||_F = {err:.2e}", err < 0.05, err, "||R R^T - gamma 1||_F")]
    if 0 < gamma < 1:
        exact = cfg.n / 2 * math.log(1 / (1 - gamma))
        paper = 0.5 * math.log(1 / (1 - gamma))
        out.append(Claim(f"PI at the fixed point = 1/2 ln(eps/lambda) = {paper:.4f} (Eq. 40, as printed); "
                         f"correct for n sensors: (n/2) ln(eps/lambda) = {exact:.4f}",
                         f"PI = {res['info/pi_true']:.4f} (n = {cfg.n})",
                         abs(res["info/pi_true"] - exact) < 0.05, res["info/pi_true"], "PI"))
    return out


