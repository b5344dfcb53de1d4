"""The named experiments of ``python -m train``: each reproduces a claim of the paper.

An :class:`Experiment` has a config dataclass, a ``build(cfg, variant, generator)`` that returns the
:class:`train.loop.Setup` of one run, its variants (run side by side in sub-directories, so TensorBoard
overlays them), and a ``claims(cfg, results)`` that sets the paper's claim beside the measured value.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

import pitorch
from models import (
    ChainWorld,
    GymWorld,
    LinearController,
    LinearForwardModel,
    LinearWorld,
    RotationController,
    TanhController,
)
from pitorch import oscillator as osc
from pitorch.optim import HebbianPI, PullbackGradient, TiPI

from .config import BaseConfig, ConfigError, doc
from .loop import GradientRule, HebbianRule, LinearizedPIRule, Setup, TiPIRule

__all__ = ["Experiment", "EXPERIMENTS", "Claim"]

V_NON_NORMAL = [[1.0, 0.5, 0.0], [0.0, 1.2, 0.3], [0.2, 0.0, 0.8]]


@dataclass
class Claim:
    """A claim beside its measurement. ``holds`` is None where the comparison it needs was not run (for
    example a variant left out with ``--set variants=...``): printed ``[not measured]``, never ``[ok]``."""

    claim: str
    measured: str
    holds: bool | None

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


def _landscape_figure(loop, world_T, c_of, title: str, mark: float | None = None):
    """PI(φ) of the true loop at the controller's current c, with the logged learning trajectory on it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    su = loop.setup
    dtype = su.model.D.dtype
    phis = torch.linspace(0, math.pi, 361, dtype=dtype)
    D = su.world.noise_covariance(su.controller.D2)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    c_now = c_of()
    R = world_T + c_now * pitorch.rotation(phis)
    ok = pitorch.spectral_radius(R) < 0.999
    pi = torch.full_like(phis, float("nan"))
    if bool(ok.any()):
        pi[ok] = pitorch.predictive_information(R[ok], D)
    ax.plot(phis.numpy(), pi.numpy(), color="0.3", label=f"PI(φ) of the true loop at c = {c_now:.3f}")
    traj = [(p["controller/angle"], p["info/pi_true"]) for p in loop.trajectory
            if "controller/angle" in p and "info/pi_true" in p]
    if traj:
        x, y = zip(*traj, strict=True)
        ax.plot(x, y, ".-", color="tab:red", ms=3, lw=0.8, label="learning trajectory (φ, PI)")
        ax.plot(x[-1], y[-1], "o", color="tab:red")
    if mark is not None:
        ax.axvline(mark, ls="--", color="tab:blue", lw=0.8)
    ax.set_xlabel("φ (rad)")
    ax.set_ylabel("I(S_t+1; S_t) (nats)")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def phase_portrait(loop):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = loop.phase.cpu().numpy()
    fig, ax = plt.subplots(figsize=(4, 4))
    if x.shape[1] >= 2:
        ax.plot(x[:, 0], x[:, 1], lw=0.5)
        ax.set_xlabel("s_0")
        ax.set_ylabel("s_1")
    else:
        ax.plot(x[:, 0], lw=0.5)
        ax.set_xlabel("t")
        ax.set_ylabel("s_0")
    ax.set_title(f"sensors of world 0, last {len(x)} steps")
    fig.tight_layout()
    return fig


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
    variants: str = doc("phi,phi+c", "comma-separated variants to run: phi (only phi learned), phi+c")


@dataclass
class SweepConfig(RotationConfig):
    """Random world T = 0, V = 1, anisotropic noise; rotation controller C = c U(φ) learning φ (Eq. 27-29)."""

    m: float = doc(0.8, "noise anisotropy, D1 = sigma2 diag(1 - m, 1 + m)", lambda x: -1 < x < 1)
    actuator_noise: float = doc(0.2, "actuator noise variance (makes V and T identifiable)", lambda x: x >= 0)


def _rotation_variants(cfg):
    return [(v, {"learn_c": v == "phi+c"}) for v, _ in _choose(cfg, ("phi", "phi+c"))]


def _build_rotation(cfg, variant, g, world, title: str, mark: float) -> Setup:
    """The rotation-controller set-up shared by sweep and resonance: C = c U(φ) learning φ (and c), SGD on the
    model's PI, the landscape figure with the learning trajectory."""
    dtype = _dtype(cfg)
    learn_c = variant["learn_c"]
    controller = RotationController(torch.tensor(cfg.c, dtype=dtype), torch.tensor(cfg.phi0, dtype=dtype),
                                    learn_c=learn_c, learn_phi=True, D2=_D2(cfg, 2), generator=g)
    model = _model(cfg, 2, 2)
    groups = [{"params": [controller.phi], "lr": cfg.lr}]
    if learn_c:
        groups.append({"params": [controller.c], "lr": cfg.lr_c})
    opt = torch.optim.SGD(groups, lr=cfg.lr)
    rule = GradientRule(opt, controller, model, damping=cfg.damping if learn_c else 0.0, **_rule_options(cfg, opt))

    def figures(loop):
        return {"figures/landscape": _landscape_figure(loop, world.T, lambda: controller.c.item(), title, mark),
                "figures/phase_portrait": phase_portrait(loop)}

    return Setup(world, controller, model, rule, g, figures=figures)


def _phase_only(loop):
    return {"figures/phase_portrait": phase_portrait(loop)}


def build_sweep(cfg, variant, g):
    world = LinearWorld.random(2, m=cfg.m, sigma2=cfg.sigma2, batch=cfg.batch, generator=g).to(_dtype(cfg))
    return _build_rotation(cfg, variant, g, world, "frequency sweep (random world)", math.pi / 2)


def claims_sweep(cfg, results):
    out = []
    for name, res in results.items():
        phi = res["controller/angle"]
        if name == "phi":
            out.append(Claim("only phi learned, the anisotropic noise sweeps phi up to pi/2 = 1.5708 (period 4)",
                             f"phi = {phi:.4f} after {cfg.steps} steps (|phi - pi/2| = {abs(phi - math.pi / 2):.4f})",
                             abs(phi - math.pi / 2) < 0.1))
        else:
            c = res["controller/c"]
            out.append(Claim("phi and c learned (damped): phi still sweeps towards pi/2 while c grows",
                             f"phi = {phi:.4f}, c = {c:.4f} (c0 = {cfg.c})",
                             abs(phi - math.pi / 2) < 0.1 and c > cfg.c))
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

    def validate(self):
        if self.c + self.w >= 1:
            raise ConfigError(f"c + w must be < 1 so that the loop starts stable (Eq. 34), got c = {self.c}, "
                              f"w = {self.w}")


def build_resonance(cfg, variant, g):
    world = LinearWorld.oscillator(cfg.w, cfg.omega, m=cfg.m, sigma2=cfg.sigma2, batch=cfg.batch, generator=g)
    return _build_rotation(cfg, variant, g, world.to(_dtype(cfg)), "resonance (oscillator world)", cfg.omega)


def claims_resonance(cfg, results):
    out = []
    for name, res in results.items():
        phi = res["controller/angle"]
        if name == "phi":
            out.append(Claim(f"only phi learned: phi locks onto the world's omega = {cfg.omega:.4f} (resonance)",
                             f"phi = {phi:.4f} (|phi - omega| = {abs(phi - cfg.omega):.4f})",
                             abs(phi - cfg.omega) < 0.1))
        else:
            c = res["controller/c"]
            out.append(Claim("c learned too: the resonance is incomplete, phi stops short of omega as c grows",
                             f"phi = {phi:.4f} vs omega = {cfg.omega:.4f}, c = {c:.4f} (c0 = {cfg.c})",
                             phi < cfg.omega - 0.05 and c > cfg.c))
    return out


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
    variants: str = doc("naive,pullback", "comma-separated subset of naive, pullback")


def _choose(cfg, allowed):
    names = [v.strip() for v in cfg.variants.split(",") if v.strip()]
    if not names or any(v not in allowed for v in names):
        raise ConfigError(f"variants must be a comma-separated subset of {', '.join(allowed)}, got {cfg.variants!r}")
    return [(v, {"rule": v}) for v in names]


def _R0(r0, dtype):
    c, s = math.cos(0.4), math.sin(0.4)
    return r0 * torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 0.6]], dtype=dtype)


def build_consistency(cfg, variant, g):
    dtype = _dtype(cfg)
    V = torch.tensor(V_NON_NORMAL, dtype=dtype)
    world = LinearWorld(torch.zeros(3, 3, dtype=dtype), V, torch.eye(3, dtype=dtype), batch=cfg.batch,
                        generator=g)
    controller = LinearController(torch.linalg.solve(V, _R0(cfg.r0, dtype)), D2=_D2(cfg, 3), generator=g)
    model = _model(cfg, 3, 3, learn_world=False)
    if variant["rule"] == "pullback":
        opt = PullbackGradient([controller.C], lr=cfg.lr, response=lambda: model.V)
    else:
        opt = torch.optim.SGD([controller.C], lr=cfg.lr)
    rule = GradientRule(opt, controller, model, damping=cfg.damping, **_rule_options(cfg, opt))
    return Setup(world, controller, model, rule, g,
                 figures=_phase_only)


def claims_consistency(cfg, results):
    out = []
    for name, res in results.items():
        nrm = res["controller/max_normality"]
        if name == "pullback":
            out.append(Claim("the pull-back (consistent) rule keeps R normal along the path",
                             f"max ||[R, R^T]||_F = {nrm:.2e} (with a learned V-hat), PI = {res['info/pi_true']:.4f}",
                             nrm < 0.05))
        else:
            out.append(Claim("the naive rule leaves the set of normal matrices",
                             f"max ||[R, R^T]||_F = {nrm:.2e}, PI = {res['info/pi_true']:.4f}", nrm > 0.05))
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


def build_hebbian(cfg, variant, g):
    dtype = _dtype(cfg)
    V = torch.tensor(V_NON_NORMAL, dtype=dtype)
    world = LinearWorld(torch.zeros(3, 3, dtype=dtype), V, torch.eye(3, dtype=dtype), batch=cfg.batch,
                        generator=g)
    controller = LinearController(torch.linalg.solve(V, _R0(cfg.r0, dtype)), D2=_D2(cfg, 3), generator=g)
    model = _model(cfg, 3, 3, learn_world=False)
    opt = HebbianPI([controller.C], lr=cfg.lr, response=lambda: model.V, world=lambda: model.T,
                    damping=cfg.damping)
    rule = HebbianRule(opt, controller, model, **_rule_options(cfg, opt))

    def extra(loop):
        R = world.closed_loop(controller.C.detach())
        D = world.noise_covariance(controller.D2)
        target = torch.eye(3, dtype=dtype, device=D.device) - cfg.damping * D
        return {"controller/fixed_point_error": torch.linalg.matrix_norm(R @ R.mT - target).item()}

    return Setup(world, controller, model, rule, g, extra_scalars=extra,
                 figures=_phase_only)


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
              err < 0.1),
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
    actuator_noise: float = doc(0.0, "actuator noise variance (0 keeps D isotropic)", lambda x: x >= 0)


def build_stationary(cfg, variant, g):
    dtype = _dtype(cfg)
    n = cfg.n
    V = torch.eye(n, dtype=dtype) + 0.3 * torch.triu(torch.ones(n, n, dtype=dtype), 1)
    world = LinearWorld(torch.zeros(n, n, dtype=dtype), V, cfg.sigma2 * torch.eye(n, dtype=dtype),
                        batch=cfg.batch, generator=g)
    controller = LinearController(torch.linalg.solve(V, cfg.r0 * torch.eye(n, dtype=dtype)), D2=_D2(cfg, n),
                                  generator=g)
    model = _model(cfg, n, n, learn_world=False)
    opt = PullbackGradient([controller.C], lr=cfg.lr, response=lambda: model.V)
    rule = GradientRule(opt, controller, model, damping=cfg.damping, **_rule_options(cfg, opt))

    def extra(loop):
        R = world.closed_loop(controller.C.detach())
        gamma = 1 - 2 * cfg.damping * cfg.sigma2
        target = gamma * torch.eye(n, dtype=dtype, device=R.device)
        return {"controller/fixed_point_error": torch.linalg.matrix_norm(R @ R.mT - target).item()}

    return Setup(world, controller, model, rule, g, extra_scalars=extra,
                 figures=_phase_only)


def claims_stationary(cfg, results):
    res = results[""]
    gamma = 1 - 2 * cfg.damping * cfg.sigma2
    err = res["controller/fixed_point_error"]
    out = [Claim(f"the damped rule converges to R R^T = gamma 1 (Eq. 39), gamma = 1 - 2 lambda sigma2 = {gamma:.3f}",
                 f"||R R^T - gamma 1||_F = {err:.2e}", err < 0.05)]
    if 0 < gamma < 1:
        exact = cfg.n / 2 * math.log(1 / (1 - gamma))
        paper = 0.5 * math.log(1 / (1 - gamma))
        out.append(Claim(f"PI at the fixed point = 1/2 ln(eps/lambda) = {paper:.4f} (Eq. 40, as printed); "
                         f"correct for n sensors: (n/2) ln(eps/lambda) = {exact:.4f}",
                         f"PI = {res['info/pi_true']:.4f} (n = {cfg.n})",
                         abs(res["info/pi_true"] - exact) < 0.05))
    return out


# ---- landscape --------------------------------------------------------------------------------------------

@dataclass
class LandscapeConfig(BaseConfig):
    """The PI over tau steps as a function of phi (Fig. 2): random world, C = c U(phi), no learning."""

    steps: int = doc(1, "unused (no learning); kept for a uniform CLI", lambda x: x > 0)
    c: float = doc(0.9, "gain c", lambda x: 0 < x < 1)
    m: float = doc(0.8, "noise anisotropy", lambda x: -1 < x < 1)
    taus: str = doc("1,2,3,4", "comma-separated time lags tau")
    points: int = doc(3601, "grid points on [0, pi]", lambda x: x >= 11)


def _taus(cfg):
    try:
        taus = [int(t) for t in cfg.taus.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(f"taus must be comma-separated integers >= 1, got {cfg.taus!r}") from None
    if not taus or min(taus) < 1:
        raise ConfigError(f"taus must be comma-separated integers >= 1, got {cfg.taus!r}")
    return taus


def landscape_maxima(c: float, m: float, taus: list[int], points: int):
    phis = torch.linspace(0, math.pi, points, dtype=torch.float64)
    R = c * pitorch.rotation(phis)
    D = osc.anisotropic_noise(m)
    curves, maxima = {}, {}
    for tau in taus:
        pi = pitorch.predictive_information(R, D, tau=tau)
        x = pi.tolist()
        peaks = [i for i in range(1, len(x) - 1) if x[i] > x[i - 1] and x[i] >= x[i + 1]]
        top = max(x[i] for i in peaks)
        maxima[tau] = [(phis[i].item(), x[i], "global" if x[i] > top - 1e-9 else "local") for i in peaks]
        curves[tau] = pi
    return phis, curves, maxima


def run_landscape(cfg, run_dir, logger):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    taus = _taus(cfg)
    phis, curves, maxima = landscape_maxima(cfg.c, cfg.m, taus, cfg.points)
    fig, ax = plt.subplots(figsize=(6, 4))
    for tau in taus:
        ax.plot(phis.numpy(), curves[tau].numpy(), label=f"tau = {tau}")
        for p, v, kind in maxima[tau]:
            ax.plot(p, v, "o" if kind == "global" else "x", color="k", ms=4)
    ax.set_xlabel("phi (rad)")
    ax.set_ylabel("I(S_t+tau; S_t) (nats)")
    ax.set_title(f"Fig. 2: random world, c = {cfg.c}, m = {cfg.m}")
    ax.legend()
    fig.tight_layout()
    logger.figure("figures/landscape", fig, 0)
    values = {}
    for tau in taus:
        g = [p for p, _, k in maxima[tau] if k == "global"]
        values[f"landscape/tau{tau}_n_global"] = len(g)
        values[f"landscape/tau{tau}_n_local"] = len(maxima[tau]) - len(g)
        values[f"landscape/tau{tau}_phi_max"] = min(g)
        values[f"landscape/tau{tau}_pi_max"] = max(v for _, v, _ in maxima[tau])
    logger.scalars(0, values)
    text = "\n".join(f"tau = {tau}: " + ", ".join(f"{k} max at phi = {p:.4f} (PI {v:.4f})" for p, v, k in maxima[tau])
                     for tau in taus)
    logger.text("landscape/maxima", text)
    print(text)
    return values


def claims_landscape(cfg, results):
    res = results[""]
    expect = {1: (1, 0), 2: (2, 0), 3: (2, 1), 4: (2, 2)}
    out = []
    for tau in _taus(cfg):
        got = (int(res[f"landscape/tau{tau}_n_global"]), int(res[f"landscape/tau{tau}_n_local"]))
        if tau in expect and cfg.c == 0.9 and cfg.m == 0.8:
            e = expect[tau]
            out.append(Claim(f"tau = {tau}: {e[0]} global and {e[1]} local maxima on [0, pi] (Fig. 2)",
                             f"{got[0]} global, {got[1]} local; lowest global max at phi = "
                             f"{res[f'landscape/tau{tau}_phi_max']:.4f}", got == e))
    return out


# ---- nonlinear loops: tanh controllers, TiPI ---------------------------------------------------------------

class _FixedRule:
    """No learning: the baselines (the initial controller, a fixed random controller)."""

    def step(self, s, a, s_next):
        return {}

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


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
    lin_lr: float = doc(0.001, "learning rate of the linearized time-local PI rule (PullbackGradient; its steps "
                               "are clipped like TiPI's)", lambda x: x > 0)
    model_sgd: bool = doc(False, "learn the forward model with TiPI's SGD (A += eps xi a^T) instead of RLS")
    lr_schedule: str = doc("constant", "controller learning-rate schedule", choices=("constant", "cosine"))
    max_delta: float = doc(1.0, "guard: largest accepted change of the linearized model loop per step",
                           lambda x: x > 0)
    forgetting: float = doc(0.99, "RLS forgetting factor (a short memory: the loop changes as it organizes)",
                            lambda x: 0 < x <= 1)
    actuator_noise: float = doc(0.0, "actuator noise variance", lambda x: x >= 0)
    variants: str = doc("tipi,linearized,initial,random",
                        "comma-separated subset of tipi, linearized (the generic alternative), initial "
                        "(C0 fixed), random (a fixed random C)")


@dataclass
class ChainConfig(TanhConfig):
    """TanhController + LinearForwardModel + TiPI on the ChainWorld ring (sensors x_i <- k x_i + (1 - k) a_i +
    q x_{i+1} + noise)."""

    n: int = doc(6, "ring size (sensors = motors)", lambda x: x >= 2)
    inertia: float = doc(0.5, "k, the inertia of each sensor", lambda x: 0 <= x < 1)
    coupling: float = doc(-0.3, "q, the pull of the neighbour (negative: the alternating mode is slowest)")
    noise: float = doc(0.05, "standard deviation of each sensor's noise", lambda x: x > 0)


@dataclass
class SwimmerConfig(TanhConfig):
    """TanhController + LinearForwardModel + TiPI on MuJoCo Swimmer-v5 (gymnasium vector envs), sensors the
    two joint angles (optionally with their velocities)."""

    steps: int = doc(3000, "total loop steps (each a Swimmer step of 4 MuJoCo frames)", lambda x: x > 0)
    batch: int = doc(4, "parallel Swimmer environments", lambda x: x > 0)
    dtype: str = doc("float64", "float64 or float32", choices=("float64", "float32"))
    velocities: bool = doc(False, "add the two joint velocities to the sensors")
    max_episode_steps: int = doc(100000, "episode length before gymnasium resets a Swimmer", lambda x: x > 0)
    c0: float = doc(1.0, "initial controller C0 = c0 * 1 (h0 = 0)")
    lr: float = doc(1.0, "TiPI's epsilon_C (enters as epsilon_C / (100 (tau - 1)))", lambda x: x >= 0)
    actuator_noise: float = doc(0.05, "actuator noise variance: MuJoCo has no sensor noise, and without any "
                                      "noise a saturated posture carries no information to climb",
                                lambda x: x >= 0)


def _tanh_variants(cfg):
    return _choose(cfg, ("tipi", "linearized", "initial", "random"))


def _tanh_setup(cfg, variant, g, world, n, m):
    dtype = _dtype(cfg)
    if variant["rule"] == "random":
        gen = torch.Generator().manual_seed(cfg.seed + 1000)
        C0 = cfg.random_gain / math.sqrt(n) * torch.randn(m, n, dtype=dtype, generator=gen)
    else:
        C0 = cfg.c0 * torch.eye(m, n, dtype=dtype)
    controller = TanhController(C0, D2=_D2(cfg, m), generator=g)
    model = LinearForwardModel(n, m, estimator="sgd" if cfg.model_sgd else cfg.estimator, forgetting=cfg.forgetting,
                               lr=cfg.model_lr, noise_rate=cfg.noise_rate, dtype=dtype)
    if variant["rule"] == "tipi":
        opt = TiPI([controller.C, controller.h], lr=cfg.lr, model=model, tau=cfg.tau, metric=cfg.metric)
        rule = TiPIRule(opt, scheduler=lr_schedule(cfg, opt))
    elif variant["rule"] == "linearized":
        opt = PullbackGradient([controller.C, controller.h], lr=cfg.lin_lr,
                               response=lambda: model.A * _mean_gprime(controller, world.state).unsqueeze(0),
                               regularization=1e-3)
        rule = LinearizedPIRule(opt, controller, model, tau=cfg.tau, **_rule_options(cfg, opt))
    else:
        rule = _FixedRule()
    return controller, model, rule


def _mean_gprime(controller, s):
    with torch.no_grad():
        return controller.derivative(s.to(controller.C.dtype)).mean(0)


def build_chain(cfg, variant, g):
    world = ChainWorld(cfg.n, batch=cfg.batch, generator=g, inertia=cfg.inertia, coupling=cfg.coupling,
                       noise=cfg.noise)
    controller, model, rule = _tanh_setup(cfg, variant, g, world, cfg.n, cfg.n)
    return Setup(world, controller, model, rule, g,
                 figures=_phase_only)


def build_swimmer(cfg, variant, g):
    world = GymWorld("Swimmer-v5", batch=cfg.batch, seed=cfg.seed, velocities=cfg.velocities,
                     env_kwargs={"max_episode_steps": cfg.max_episode_steps})
    controller, model, rule = _tanh_setup(cfg, variant, g, world, world.n_sensors, world.n_motors)
    return Setup(world, controller, model, rule, g,
                 figures=_phase_only)


def _num(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def _tanh_claims(cfg, results, distance: bool):
    out = []
    results = {v: {k: _num(x) for k, x in r.items()} for v, r in results.items()}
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
                         None if missing else all(tipi > x for x in others.values())))
    if "linearized" in results:
        lin = results["linearized"].get("info/pi_estimate", float("nan"))
        tipi = results.get("tipi", {}).get("info/pi_estimate")
        vs_tipi = f" vs tipi {tipi:.4g}" if tipi is not None else ""
        initial = results.get("initial", {}).get("info/pi_estimate")
        out.append(Claim("the generic linearized-PI rule organizes the loop too: its PI is above the initial "
                         "controller's", f"pi_estimate: linearized {lin:.4g}{vs_tipi}"
                         + (f", initial {initial:.4g}" if initial is not None else " (initial not run)"),
                         None if initial is None else lin > initial))
    return out


def claims_chain(cfg, results):
    return _tanh_claims(cfg, results, distance=False)


def claims_swimmer(cfg, results):
    return _tanh_claims(cfg, results, distance=True)


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e for e in [
        Experiment("sweep", "frequency sweep: random world, anisotropic noise, phi -> pi/2 (period 4)",
                   SweepConfig, build_sweep, claims_sweep, _rotation_variants),
        Experiment("resonance", "oscillator world T = w U(omega): phi locks onto omega; with c learned, "
                   "incomplete resonance", ResonanceConfig, build_resonance, claims_resonance, _rotation_variants),
        Experiment("consistency", "non-normal V: the naive rule beside the pull-back rule (normality, PI)",
                   ConsistencyConfig, build_consistency, claims_consistency,
                   lambda cfg: _choose(cfg, ("naive", "pullback"))),
        Experiment("hebbian", "the local Hebbian rule (Eq. 52, 53) with backprojection driving the loop",
                   HebbianConfig, build_hebbian, claims_hebbian),
        Experiment("landscape", "the PI over tau steps as a function of phi (Fig. 2), maxima printed",
                   LandscapeConfig, None, claims_landscape, run=run_landscape),
        Experiment("stationary", "the damped full-matrix rule converging to R R^T = gamma 1 (Eq. 39, 40)",
                   StationaryConfig, build_stationary, claims_stationary),
        Experiment("tanh-chain", "tanh controller + learned model + TiPI on the ChainWorld ring (vs linearized "
                   "PI rule, initial and random controllers)", ChainConfig, build_chain, claims_chain, _tanh_variants),
        Experiment("swimmer", "tanh controller + learned model + TiPI on MuJoCo Swimmer-v5 (needs the mujoco "
                   "extra)", SwimmerConfig, build_swimmer, claims_swimmer, _tanh_variants,
                   requires=(("gymnasium", "mujoco"), ("mujoco", "mujoco"))),
    ]
}
