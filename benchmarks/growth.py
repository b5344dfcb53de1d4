r"""Section 4: how the time per call grows with n and B: the O(B n³) of the linear algebra, or per-call overhead?

For each n the time per call t(B) is fitted by t = t₀ + c · B (least squares, weights 1/t so that the small
and the large batches count alike): t₀ is the per-call overhead (Python, dispatch, host synchronisation), c the
cost per problem (or per world). B* = t₀ / c is the batch size at which the two are equal: below it the
overhead dominates. Across n, the slope of log c against log n says how the per-problem cost grows (3 for
O(n³) linear algebra at full efficiency; less where small matrices run far below peak speed).
"""

from __future__ import annotations

import math

import numpy as np
import torch

import pitorch

from .linalg import random_problems
from .loops import linear_loop
from .timing import interleaved, num_threads

__all__ = ["fit_overhead", "pi_growth", "loop_growth", "figure"]


def fit_overhead(batches: list[int], times: list[float]) -> dict:
    """t = t0 + c B by weighted least squares (weights 1/t); returns t0, c, B* = t0 / c (NaN where undefined)."""
    B = np.asarray(batches, dtype=float)
    t = np.asarray(times, dtype=float)
    ok = np.isfinite(t) & (t > 0)
    if ok.sum() < 2:
        return {"t0": float("nan"), "per_item": float("nan"), "crossover_B": float("nan")}
    B, t = B[ok], t[ok]
    w = 1.0 / t
    X = np.stack([np.ones_like(B), B], 1) * w[:, None]
    (t0, c), *_ = np.linalg.lstsq(X, t * w, rcond=None)
    t0, c = max(float(t0), 0.0), float(c)
    return {"t0": t0, "per_item": c, "crossover_B": t0 / c if c > 0 else float("nan")}


def _slope(xs, ys) -> float:
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys, strict=True) if y > 0 and math.isfinite(y)]
    if len(pts) < 2:
        return float("nan")
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def pi_growth(ns: list[int], batches: list[int], *, max_work: float = 2e8, repeats: int = 5,
              min_time: float = 0.02, threads: int | None = None, seed: int = 0) -> dict:
    """Forward time of ``predictive_information`` on the (n, B) grid (skipping B · n³ > ``max_work``)."""
    table: dict[str, dict[str, float]] = {}
    fits = {}
    with num_threads(threads):
        for n in ns:
            fns = {}
            for B in batches:
                if B * n**3 > max_work:
                    continue
                R, D = random_problems(n, B, seed + n)
                fns[str(B)] = lambda R=R, D=D: pitorch.predictive_information(R, D)
            res = interleaved(fns, repeats=repeats, min_time=min_time)
            table[str(n)] = {B: v.median for B, v in res.items()}
            fits[str(n)] = fit_overhead([int(b) for b in res], [v.median for v in res.values()])
    per_item = [fits[str(n)]["per_item"] for n in ns]
    return {"ns": ns, "batches": batches, "sec_per_call": table, "fits": fits,
            "per_item_slope_vs_n": _slope(ns, per_item),
            "per_item_slope_vs_n_large": _slope(ns[-3:], per_item[-3:]) if len(ns) >= 3 else float("nan")}


def loop_growth(ns: list[int], batches: list[int], *, steps: int = 100, warmup: int = 50, repeats: int = 3,
                threads: int | None = None, seed: int = 0, known: dict | None = None) -> dict:
    """Seconds per step of train.loop.Loop and of the bare simulation against B (reusing ``known`` rows)."""
    known = known or {}
    table: dict[str, dict[str, dict[str, float]]] = {}
    for n in ns:
        table[str(n)] = {}
        todo = [B for B in batches if (n, B) not in known]
        got = {(r["n"], r["B"]): r for r in linear_loop([(n, B) for B in todo], steps=steps, warmup=warmup,
                                                        repeats=repeats, threads=threads,
                                                        variants=("loop", "bare"), seed=seed)["rows"]}
        got.update({k: v for k, v in known.items() if k[0] == n})
        for B in batches:
            sps = got[(n, B)]["sec_per_step"]
            table[str(n)][str(B)] = {"loop": sps["loop"], "bare": sps["bare"]}
    fits = {n: {v: fit_overhead([int(B) for B in rows], [r[v] for r in rows.values()]) for v in ("loop", "bare")}
            for n, rows in table.items()}
    return {"ns": ns, "batches": batches, "sec_per_step": table, "fits": fits}


def figure(pi: dict | None, loop: dict | None, path) -> str | None:
    """Log-log plots of the two growth tables, written to ``path`` (PNG); returns the path or None."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [p for p in (pi, loop) if p]
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4.2), squeeze=False)
    k = 0
    if pi:
        ax = axes[0, k]
        k += 1
        for n, row in pi["sec_per_call"].items():
            B = [int(b) for b in row]
            ax.plot(B, [1e3 * t for t in row.values()], "o-", label=f"n = {n}")
        ref = np.array([1, max(pi["batches"])], dtype=float)
        ax.plot(ref, 1e3 * min(min(r.values()) for r in pi["sec_per_call"].values()) * ref, "k:", lw=0.8,
                label="∝ B")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("batch B")
        ax.set_ylabel("ms per call")
        ax.set_title("predictive_information forward")
        ax.legend(fontsize=7)
    if loop:
        ax = axes[0, k]
        for i, (n, row) in enumerate(loop["sec_per_step"].items()):
            B = [int(b) for b in row]
            color = f"C{i}"
            ax.plot(B, [1e3 * r["loop"] for r in row.values()], "o-", color=color, label=f"Loop, n = {n}")
            ax.plot(B, [1e3 * r["bare"] for r in row.values()], "s--", color=color, label=f"bare sim, n = {n}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("batch B")
        ax.set_ylabel("ms per step")
        ax.set_title("linear training loop (train.loop.Loop)")
        ax.legend(fontsize=7)
    fig.suptitle(f"pitorch growth (torch {torch.__version__}, {torch.get_num_threads()} threads)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)
