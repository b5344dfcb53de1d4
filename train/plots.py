"""Every figure of ``python -m train``, and matplotlib configured once for them (off-screen, the Agg backend)."""

from __future__ import annotations

import math

import numpy as np
import torch

import pitorch

__all__ = ["pyplot", "phase_portrait", "landscape_trajectory", "landscape_curves", "paths", "cells"]

_PLT = None


def pyplot():
    """``matplotlib.pyplot`` with the Agg backend (no display needed), configured on the first call."""
    global _PLT
    if _PLT is None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        plt.rcParams.update({"figure.dpi": 100, "axes.grid": False, "font.size": 9})
        _PLT = plt
    return _PLT


def phase_portrait(loop):
    """The first world's sensors over the last steps of the run: (s_0, s_1), or s_0 against time for n = 1."""
    plt = pyplot()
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


def landscape_trajectory(loop, world_T, c_of, title: str, mark: float | None = None):
    """PI(φ) of the true loop at the controller's current c, with the logged learning trajectory on it."""
    plt = pyplot()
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


def landscape_curves(phis, curves: dict, maxima: dict, title: str):
    """PI(φ) for each τ with its maxima marked (global: dots, local: crosses), Fig. 2."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for tau, pi in curves.items():
        ax.plot(phis.numpy(), pi.numpy(), label=f"tau = {tau}")
        for p, v, kind in maxima[tau]:
            ax.plot(p, v, "o" if kind == "global" else "x", color="k", ms=4)
    ax.set_xlabel("phi (rad)")
    ax.set_ylabel("I(S_t+tau; S_t) (nats)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    return fig


def paths(world, title: str):
    """Top view of the bodies' root x-y paths since the start (start: circle, end: cross)."""
    plt = pyplot()
    path = world.path()
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    for b in range(path.shape[1]):
        ax.plot(path[:, b, 0], path[:, b, 1], lw=0.8)
        ax.plot(path[0, b, 0], path[0, b, 1], "o", color="k", ms=3)
        ax.plot(path[-1, b, 0], path[-1, b, 1], "x", color="k", ms=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def effector_path(world, title: str):
    """The effector site's path (body 0) over the run in the two world axes along which it moved most, coloured by
    time: the states behind ``world/effector_coverage``."""
    plt = pyplot()
    p = world.effector_positions()[:, 0]
    axes = np.argsort(p.std(0))[::-1][:2] if len(p) > 1 else np.array([0, 2])
    axes.sort()
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    points = ax.scatter(p[:, axes[0]], p[:, axes[1]], c=np.arange(len(p)), s=2, cmap="viridis")
    fig.colorbar(points, ax=ax, label="step")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{'xyz'[axes[0]]} (m)")
    ax.set_ylabel(f"{'xyz'[axes[1]]} (m)")
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    return fig


def cells(world, title: str):
    """The 1 m cells behind ``world/coverage``: every cell a body's root visited, one colour per body; x against y
    for a body that travels in the plane, one row of x cells per body for a planar runner."""
    plt = pyplot()
    planar = len(world.root.ground) == 1
    visited = world.visited_cells()
    fig, ax = plt.subplots(figsize=(6.0, 1.4 + 0.35 * len(visited)) if planar else (4.5, 4.5))
    for b, cells_b in enumerate(visited):
        if not len(cells_b):
            continue
        x = cells_b[:, 0] + 0.5
        y = np.full(len(x), float(b)) if planar else cells_b[:, 1] + 0.5
        ax.scatter(x, y, marker="s", s=30, alpha=0.6, label=f"body {b}: {len(cells_b)} cells")
    ax.set_xlabel("x cell (m)")
    if planar:
        ax.set_yticks(range(len(visited)))
        ax.set_ylabel("body")
        ax.set_ylim(-0.7, len(visited) - 0.3)
    else:
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_ylabel("y cell (m)")
    if world.batch <= 8:
        ax.legend(fontsize=7, loc="best")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig
