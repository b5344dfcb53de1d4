"""The PI over tau steps as a function of phi (Fig. 2): no learning, the maxima printed."""

from __future__ import annotations

from dataclasses import dataclass

from pitorch.oscillator import landscape_maxima
from pitorch.train import plots
from pitorch.train.config import BaseConfig, doc
from pitorch.train.experiments.common import Claim

# ---- landscape --------------------------------------------------------------------------------------------

@dataclass
class LandscapeConfig(BaseConfig):
    """The PI over tau steps as a function of phi (Fig. 2): random world, C = c U(phi), no learning."""

    steps: int = doc(1, "unused (no learning); kept for a uniform CLI", lambda x: x > 0)
    c: float = doc(0.9, "gain c", lambda x: 0 < x < 1)
    m: float = doc(0.8, "noise anisotropy", lambda x: -1 < x < 1)
    taus: tuple[int, ...] = doc((1, 2, 3, 4), "time lags tau (each >= 1)", lambda x: min(x) >= 1)
    points: int = doc(3601, "grid points on [0, pi]", lambda x: x >= 11)


def _taus(cfg):
    return list(cfg.taus)


def run_landscape(cfg, run_dir, logger):
    taus = _taus(cfg)
    phis, curves, maxima = landscape_maxima(cfg.c, cfg.m, taus, cfg.points)
    logger.figure("figures/landscape", plots.landscape_curves(phis, curves, maxima,
                                                              f"Fig. 2: random world, c = {cfg.c}, m = {cfg.m}"), 0)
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


