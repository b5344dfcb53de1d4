"""``python -m benchmarks``: every measurement side by side in one run, a table of ratios, raw numbers as JSON.

Usage::

    python -m benchmarks                # the full run (a few minutes on two cores)
    python -m benchmarks --quick        # a short run (about a minute), smaller batches, fewer repeats
    python -m benchmarks --sections pi,loop --out /tmp/bench
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from . import candidates, growth, linalg, loops, population, tanh
from .timing import machine_facts, ratio

SECTIONS = ("pi", "loop", "tanh", "population", "growth", "candidates")
DEFAULT_OUT = Path(__file__).resolve().parent / "out"


@dataclass
class Plan:
    """Sizes and repeats of one run (``full``, ``quick`` or ``tiny``)."""

    name: str
    repeats: int
    min_time: float
    pi_sizes: dict[int, int]
    baseline_max: int
    other_threads_ns: list[int] | None
    stability_sizes: list[tuple[int, int]]
    kron_ns: list[int]
    kron_batches: list[int]
    loop_configs: list[tuple[int, int]]
    loop_steps: int
    loop_warmup: int
    loop_thread_configs: list[tuple[int, int]]
    tanh_chain: list[tuple[int, int]]
    tanh_swimmer: list[int]
    tanh_steps: int
    growth_ns: list[int]
    growth_batches: list[int]
    growth_max_work: float
    growth_loop_batches: list[int]
    cand_ns: list[int]
    cand_B: int
    pop_sizes: list[int] = field(default_factory=lambda: [1, 8, 64, 256])
    pop_steps: int = 100
    pop_warmup: int = 150
    pop_sparse: int | None = 64   # P of the extra rows with log_every = 100
    pop_bodies: list[int] = field(default_factory=lambda: [1, 8, 32])   # swimmer populations (mujoco extra)
    notes: list[str] = field(default_factory=list)


def make_plan(mode: str) -> Plan:
    if mode == "full":
        return Plan("full", repeats=5, min_time=0.05,
                    pi_sizes={2: 4096, 4: 4096, 8: 4096, 16: 1024, 32: 256}, baseline_max=1024,
                    other_threads_ns=[2, 8, 16],
                    stability_sizes=[(2, 1), (8, 1), (2, 4096), (4, 4096), (8, 4096), (16, 1024), (32, 256)],
                    kron_ns=[2, 3, 4, 6, 8], kron_batches=[1, 1024],
                    loop_configs=loops.loop_configs((2, 8), (1, 64, 4096)), loop_steps=120, loop_warmup=100,
                    loop_thread_configs=[(2, 1), (2, 4096), (8, 4096)],
                    tanh_chain=[(8, 1), (8, 64), (8, 4096)], tanh_swimmer=[1, 8], tanh_steps=200,
                    growth_ns=[2, 4, 8, 16, 32], growth_batches=[1, 16, 256, 4096], growth_max_work=5e7,
                    growth_loop_batches=[1, 64, 256, 1024, 4096], cand_ns=[2, 3, 4, 6], cand_B=4096)
    if mode == "quick":
        return Plan("quick", repeats=3, min_time=0.01,
                    pi_sizes={2: 4096, 4: 1024, 8: 1024, 16: 256, 32: 64}, baseline_max=256,
                    other_threads_ns=[2, 8],
                    stability_sizes=[(2, 1), (2, 4096), (8, 1024), (16, 256)],
                    kron_ns=[2, 4, 8], kron_batches=[1, 256],
                    loop_configs=loops.loop_configs((2, 8), (1, 64, 4096)), loop_steps=40, loop_warmup=100,
                    loop_thread_configs=[(2, 4096)],
                    tanh_chain=[(8, 1), (8, 4096)], tanh_swimmer=[1], tanh_steps=40,
                    growth_ns=[2, 8, 32], growth_batches=[1, 64, 1024], growth_max_work=5e6,
                    growth_loop_batches=[1, 64, 4096], cand_ns=[2, 4], cand_B=4096,
                    pop_sizes=[1, 8, 64], pop_steps=40, pop_warmup=120, pop_bodies=[1, 8],
                    notes=["quick: smaller batches than the issue's at n >= 4 (n = 16 at B = 256), fewer repeats; "
                           "run without --quick for the numbers the targets are meant for"])
    if mode == "tiny":
        return Plan("tiny", repeats=1, min_time=0.0,
                    pi_sizes={2: 8, 3: 4}, baseline_max=8, other_threads_ns=None, stability_sizes=[(2, 1), (3, 4)],
                    kron_ns=[2], kron_batches=[1, 4],
                    loop_configs=[(2, 1), (2, 4)], loop_steps=3, loop_warmup=3, loop_thread_configs=[(2, 4)],
                    tanh_chain=[(3, 2)], tanh_swimmer=[1], tanh_steps=3,
                    growth_ns=[2, 3], growth_batches=[1, 4], growth_max_work=1e9, growth_loop_batches=[1, 4],
                    cand_ns=[2], cand_B=8, pop_sizes=[1, 2], pop_steps=3, pop_warmup=3, pop_sparse=2, pop_bodies=[1, 2],
                    notes=["tiny: a smoke run; the sizes are far too small for the targets to mean anything"])
    raise ValueError(f"unknown mode {mode!r}")


# ---- running ---------------------------------------------------------------------------------------------


def _other_threads(headline: int) -> list[int]:
    nproc = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    others = sorted({1, min(2, nproc), nproc} - {headline})
    return others[:1]


def run_sections(plan: Plan, sections=SECTIONS, *, threads: int = 1, out: Path | None = None, seed: int = 0,
                 log=print) -> dict:
    """Run the chosen sections with ``plan``; returns the results dict (also what goes into results.json).

    Each measurement is guarded: one that raises is recorded under ``errors`` (and printed) and the run goes on.
    """
    t_start = time.perf_counter()
    res: dict = {"plan": asdict(plan), "threads": threads, "machine": machine_facts(), "sections": {}, "errors": {}}
    thread_list = [threads, *_other_threads(threads)]
    kw = {"repeats": plan.repeats, "min_time": plan.min_time}
    S = res["sections"]
    walls = res["section_seconds"] = {}
    ns_loop = sorted({n for n, _ in plan.loop_configs})

    def loop_threads():
        return {str(th): loops.linear_loop(plan.loop_thread_configs, steps=plan.loop_steps, warmup=plan.loop_warmup,
                                           repeats=plan.repeats, threads=th, variants=("loop", "bare"), seed=seed)
                for th in thread_list[1:]}

    def growth_loop():
        known = {(r["n"], r["B"]): r for r in S["loop"]["rows"]} if "loop" in S else {}
        return growth.loop_growth(ns_loop, plan.growth_loop_batches, steps=plan.loop_steps, warmup=plan.loop_warmup,
                                  repeats=plan.repeats, threads=threads, seed=seed, known=known)

    def figure():
        if out is None:
            return None
        out.mkdir(parents=True, exist_ok=True)
        res["figure"] = growth.figure(S.get("growth_pi"), S.get("growth_loop"), out / "growth.png")
        return {"path": res["figure"]}

    steps = {
        "pi": [
            ("pi", lambda: linalg.pi_vs_scipy(plan.pi_sizes, baseline_max=plan.baseline_max, threads=thread_list,
                                              other_threads_ns=plan.other_threads_ns, seed=seed, **kw)),
            ("stability", lambda: linalg.stability_check(plan.stability_sizes, seed=seed, **kw)),
            ("kronecker", lambda: linalg.doubling_vs_kronecker(plan.kron_ns, plan.kron_batches, seed=seed, **kw))],
        "loop": [
            ("loop", lambda: loops.linear_loop(plan.loop_configs, steps=plan.loop_steps, warmup=plan.loop_warmup,
                                               repeats=plan.repeats, threads=threads, seed=seed)),
            ("loop_threads", loop_threads),
            ("rule", lambda: loops.rule_breakdown(ns_loop, seed=seed, threads=threads, **kw)),
            ("rule_agreement", lambda: loops.rule_agreement(n=max(ns_loop), seed=seed))],
        "tanh": [
            ("tanh", lambda: tanh.tanh_section(plan.tanh_chain, plan.tanh_swimmer, steps=plan.tanh_steps,
                                               warmup=min(50, 5 * plan.tanh_steps), repeats=plan.repeats,
                                               threads=threads, seed=seed))],
        "population": [
            ("population", lambda: population.population_section(sizes=plan.pop_sizes, steps=plan.pop_steps,
                                                                 warmup=plan.pop_warmup, repeats=plan.repeats,
                                                                 sparse_log=plan.pop_sparse,
                                                                 body_sizes=plan.pop_bodies))],
        "growth": [
            ("growth_pi", lambda: growth.pi_growth(plan.growth_ns, plan.growth_batches, max_work=plan.growth_max_work,
                                                   threads=threads, seed=seed, **kw)),
            ("growth_loop", growth_loop),
            ("growth_figure", figure)],
        "candidates": [
            ("cand_batch_last", lambda: candidates.batch_last_doubling(plan.cand_ns, plan.cand_B, threads=threads,
                                                                       seed=seed, **kw)),
            ("cand_2x2", lambda: candidates.closed_form_2x2((1, plan.cand_B), threads=threads, seed=seed, **kw)),
            ("cand_tipi", lambda: candidates.tipi_matrix_free(8, (64, plan.cand_B), threads=threads, seed=seed,
                                                              **kw))],
    }
    titles = {"pi": "closed-form PI against the SciPy loop", "loop": "the linear training loop",
              "tanh": "the tanh loop with TiPI", "population": "populations against sequential single runs",
              "growth": "growth with n and B",
              "candidates": "prototypes of library fixes"}
    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        chosen = [sec for sec in SECTIONS if sec in sections]
        for i, sec in enumerate(chosen, 1):
            log(f"[{i}/{len(chosen)}] {titles[sec]} ...")
            t0 = time.perf_counter()
            for key, fn in steps[sec]:
                try:
                    value = fn()
                    if value is not None and key != "growth_figure":
                        S[key] = value
                except Exception as exc:  # noqa: BLE001 (recorded and printed; the other measurements go on)
                    res["errors"][key] = f"{type(exc).__name__}: {exc}"
                    log(f"    {key} FAILED: {res['errors'][key]}")
            walls[sec] = time.perf_counter() - t0
    finally:
        torch.set_num_threads(old_threads)
    res["targets"] = evaluate_targets(res)
    res["wall_time_s"] = time.perf_counter() - t_start
    return res


# ---- targets ---------------------------------------------------------------------------------------------


def _row(rows, **match):
    for r in rows:
        if all(r.get(k) == v for k, v in match.items()):
            return r
    return None


def evaluate_targets(res: dict) -> list[dict]:
    """The issue's targets against the measured ratios (at the headline thread count; the other beside it)."""
    S = res["sections"]
    out = []

    def add(name, value, target, op, other=None, note=""):
        if value is None or not math.isfinite(value):
            met = None
        else:
            met = value >= target if op == ">=" else value <= target
        out.append({"target": name, "value": value, "goal": f"{op} {target:g}", "met": met,
                    "value_other_threads": other, "note": note})

    if "pi" in S:
        rows = S["pi"]["rows"]
        other = [str(t) for t in S["pi"]["threads"][1:]]
        for n, goal in ((2, 100.0), (16, 20.0)):
            r = _row(rows, n=n)
            if r is None:
                continue
            o = ratio_other(r, other, "fwd")
            add(f"PI forward vs SciPy loop, n={n}, B={r['B']}", r["speedup_fwd"], goal, ">=", o,
                note=f"matmul-only ceiling of the doubling solve: {r['speedup_ceiling_fwd']:.3g}x")
        if rows:
            worst = max(rows, key=lambda r: r["bwd_over_fwd"])
            add(f"PI backward / forward, worst n (n={worst['n']})", worst["bwd_over_fwd"], 3.0, "<=",
                note="backward = (forward+backward) - forward")
    if "loop" in S:
        rows = S["loop"]["rows"]
        big = max(r["B"] for r in rows)
        other = S.get("loop_threads", {})
        for r in rows:
            if r["B"] != big:
                continue
            o_bare = o_np = None
            for th in other.values():
                r2 = _row(th["rows"], n=r["n"], B=r["B"])
                if r2:
                    o_bare = r2["loop_over_bare"]
                    o_np = ratio(r2["env_steps_per_s"]["loop"], r["env_steps_per_s"].get("numpy"))
            add(f"Loop env-steps/s / bare simulation, n={r['n']}, B={big}", r["loop_over_bare"], 0.25, ">=", o_bare)
            add(f"Loop env-steps/s / NumPy loop, n={r['n']}, B={big}", r["loop_over_numpy"], 10.0, ">=", o_np,
                note=f"ceiling (bare torch simulation / NumPy loop): {r['bare_over_numpy']:.3g}x")
    if "population" in S:
        for name in ("sweep", "tanh-chain"):
            r = _row(S["population"]["rows"], experiment=name, P=64, log_every=10)
            if r is not None:
                add(f"population of 64 vs 64 sequential single runs, {name}", r["speedup"], 20.0, ">=",
                    note="env-steps/s ratio, logging every 10 steps included (table 3b)")
    return out


def ratio_other(row, other_threads, key):
    for th in other_threads:
        t = row["torch"].get(th)
        if t:
            return row["scipy_fwd"] / t[key] if t[key] > 0 else None
    return None


# ---- printing --------------------------------------------------------------------------------------------


def _fmt(x, spec=".3g"):
    if x is None:
        return "-"
    if isinstance(x, float) and not math.isfinite(x):
        return "nan"
    return format(x, spec)


def _ms(x):
    return _fmt(None if x is None else 1e3 * x, ".3f")


def _us(x):
    return _fmt(None if x is None else 1e6 * x, ".1f")


def table(title: str, header: list[str], rows: list[list], notes: list[str] = ()) -> str:
    cells = [[str(c) for c in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(header)]
    line = "  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))
    out = [f"\n{title}", "-" * len(line), line, "-" * len(line)]
    out += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in cells]
    out += [f"  {n}" for n in notes]
    return "\n".join(out)


def report(res: dict) -> str:
    S = res["sections"]
    m = res["machine"]
    th = res["threads"]
    parts = [f"pitorch benchmarks ({res['plan']['name']} run): nproc={m['nproc']}, torch {m['torch']}, "
             f"numpy {m['numpy']}, scipy {m['scipy']}, python {m['python']}; torch threads for the headline: {th} "
             f"(torch's default here: {m['torch_threads']}); load average {m['load_average']}"]
    parts += [f"NOTE: {n}" for n in res["plan"]["notes"]]
    if "pi" in S:
        ths = S["pi"]["threads"]
        o = str(ths[1]) if len(ths) > 1 else None
        rows = []
        for r in S["pi"]["rows"]:
            ot = r["torch"].get(o) if o else None
            rows.append([r["n"], r["B"], _ms(r["scipy_fwd"]), _ms(r["torch_fwd"]), _fmt(r["speedup_fwd"], ".1f"),
                         _ms(r["scipy_fwd_bwd"]), _ms(r["torch_fwd_bwd"]), _fmt(r["speedup_fwd_bwd"], ".1f"),
                         _fmt(r["bwd_over_fwd"], ".2f"),
                         _ms(ot["fwd"]) if ot else "-", _fmt(r["scipy_fwd"] / ot["fwd"], ".1f") if ot else "-",
                         _fmt(r["speedup_ceiling_fwd"], ".1f"),
                         _fmt(r["max_abs_error_pi"], ".1e"), _fmt(r["max_rel_error_grad"], ".1e")])
        parts.append(table(
            f"1. closed-form PI, batch of B (ms per batch; torch at {ths[0]} thread(s), SciPy loop = 1 core)",
            ["n", "B", "scipy fwd", "torch fwd", "x", "scipy f+b", "torch f+b", "x", "bwd/fwd",
             f"fwd@{o}thr" if o else "-", "x@" + (o or "-"), "x max", "|dPI|", "|dgrad|/|g|"], rows,
            [f"SciPy: loop over scipy.linalg.solve_discrete_lyapunov + numpy slogdet (f+b: + adjoint solve), "
             f"timed on min(B, {res['plan']['baseline_max']}) problems and scaled to B",
             f"R = rho M / rho(M), M Gaussian (non-normal), rho ~ U{tuple(S['pi']['rho_range'])}; "
             f"D = 1 + W W^T / n; float64; tau = 1",
             "x max = SciPy fwd / (3 x doubling steps x one batched matmul R @ D): the speed-up if the forward "
             "cost nothing but the doubling's matmuls (steps: " + ", ".join(
                 f"n={r['n']}: {_fmt(r['doubling_steps'], '.0f')}" for r in S["pi"]["rows"]) + ")"]))
    if "stability" in S:
        rows = [[r["n"], r["B"], _ms(r["lyapunov"]), _ms(r["lyapunov_nocheck"]),
                 _fmt(100 * r["validation_share"], ".0f") + "%", _ms(r["spectral_radius"]),
                 _fmt(r["eig_over_solve"], ".2f")] for r in S["stability"]["rows"]]
        parts.append(table("1b. stability check and validation (ms per call; B = 1: one unbatched matrix)",
                           ["n", "B", "lyapunov", "check=False", "validation", "spectral_radius", "eig/solve"], rows,
                           ["doubling detects instability for free (non-convergence); eig/solve is what an "
                            "exact eigenvalue check would add on top of the solve"]))
    if "kronecker" in S:
        rows = []
        for r in S["kronecker"]["rows"]:
            pick = "kronecker" if r["kronecker_fwd_bwd"] < r["doubling_fwd_bwd"] else "doubling"
            rows.append([r["n"], r["B"], _ms(r["doubling_fwd"]), _ms(r["kronecker_fwd"]),
                         _fmt(r["kronecker_speedup_fwd"], ".2f"), _ms(r["doubling_fwd_bwd"]),
                         _ms(r["kronecker_fwd_bwd"]), _fmt(r["kronecker_speedup_fwd_bwd"], ".2f"), pick])
        parts.append(table("1c. method='doubling' vs method='kronecker' (predictive_information, ms per call)",
                           ["n", "B", "dbl fwd", "kron fwd", "kron x", "dbl f+b", "kron f+b", "kron x", "faster f+b"],
                           rows))
    if "pi" in S and len(S["pi"]["threads"]) > 1:
        t1, t2 = (str(t) for t in S["pi"]["threads"][:2])
        rows = [[r["n"], r["B"], _ms(r["torch"][t1]["fwd"]), _ms(r["torch"][t2]["fwd"]),
                 _fmt(r["torch"][t2]["fwd"] / r["torch"][t1]["fwd"], ".2f"), _ms(r["torch"][t1]["fwd_bwd"]),
                 _ms(r["torch"][t2]["fwd_bwd"]), _fmt(r["torch"][t2]["fwd_bwd"] / r["torch"][t1]["fwd_bwd"], ".2f")]
                for r in S["pi"]["rows"] if t2 in r["torch"]]
        parts.append(table(f"1d. torch threads: {t1} vs {t2} (PI, ms per batch; ratio > 1: {t1} thread(s) faster)",
                           ["n", "B", f"fwd@{t1}", f"fwd@{t2}", "ratio", f"f+b@{t1}", f"f+b@{t2}", "ratio"], rows))
    if "loop" in S:
        rows = []
        for r in S["loop"]["rows"]:
            e = r["env_steps_per_s"]
            rows.append([r["n"], r["B"], _fmt(e.get("loop")), _fmt(e.get("pieces")), _fmt(e.get("pieces_unchecked")),
                         _fmt(e.get("numpy")), _fmt(e.get("bare")), _fmt(100 * r["loop_over_bare"], ".2f") + "%",
                         _fmt(r["loop_over_numpy"], ".2f"), _fmt(r["bare_over_numpy"], ".2f"),
                         _fmt(r["unchecked_gain"], ".2f")])
        parts.append(table("2. linear training loop (env-steps/s = B x steps / s; the PI step on every step)",
                           ["n", "B", "Loop", "pieces", "unchecked", "NumPy", "bare", "Loop/bare", "Loop/NumPy",
                            "bare/NumPy", "unchecked/pieces"], rows,
                           ["Loop = train.loop.Loop on build_stationary; pieces = world, controller, model, rule only; "
                            "unchecked = pieces with world.check = model.check = False",
                            "NumPy = the same mathematics in NumPy/SciPy (adjoint gradient from two "
                            "solve_discrete_lyapunov calls); bare = s <- s R^T + randn in torch (state batch-last, "
                            "one addmm)",
                            "bare/NumPy bounds Loop/NumPy: a loop that cost nothing beyond the bare simulation",
                            *[f"restarted {len(v)}x: n={r['n']} B={r['B']} {k} ({v[0]})" for r in S["loop"]["rows"]
                              for k, v in r.get("errors", {}).items()]]))
        if S.get("loop_threads"):
            rows = []
            for th_o, block in S["loop_threads"].items():
                for r2 in block["rows"]:
                    r1 = _row(S["loop"]["rows"], n=r2["n"], B=r2["B"])
                    if r1 is None:
                        continue
                    e1, e2 = r1["env_steps_per_s"], r2["env_steps_per_s"]
                    rows.append([r2["n"], r2["B"], _fmt(e1["loop"]), _fmt(e2["loop"]),
                                 _fmt(ratio(e1["loop"], e2["loop"]), ".2f"),
                                 _fmt(e1["bare"]), _fmt(e2["bare"]), _fmt(ratio(e1["bare"], e2["bare"]), ".2f")])
                parts.append(table(f"2b. torch threads: {th} vs {th_o} (env-steps/s; ratio > 1: {th} faster)",
                                   ["n", "B", f"Loop@{th}", f"Loop@{th_o}", "ratio", f"bare@{th}", f"bare@{th_o}",
                                    "ratio"], rows))
        if "rule" in S:
            rows = [[r["n"], _us(r["torch_rule"]), _us(r["objective_fwd"]), _us(r["objective_fwd_bwd"]),
                     _us(r.get("objective_grad")), _us(r["optimizer_step"]), _us(r["guard"]),
                     _us(r["numpy_rule"]), _us(r["numpy_gradient"]), _fmt(r["torch_over_numpy"], ".2f")]
                    for r in S["rule"]["rows"]]
            ag = S.get("rule_agreement", {})
            parts.append(table("2c. one controller update (us; independent of B: one n x n problem)",
                               ["n", "GradientRule.step", "K fwd", "K fwd+bwd", "dK/dR (loop)", "Pullback step",
                                "guard", "NumPy rule", "NumPy grad", "torch/NumPy"], rows,
                               ["K fwd, K fwd+bwd: pi_objective and autograd (the loop's path for tau > 1); "
                                "dK/dR (loop): pi_objective_grad(value=False), GradientRule's path for tau = 1",
                                f"same step from the same state: max |dC_torch - dC_numpy| = "
                                f"{_fmt(ag.get('max_abs_diff'), '.1e')} (|dC| up to "
                                f"{_fmt(ag.get('max_abs_step'), '.1e')}, n = {ag.get('n')})"]))
    if "tanh" in S:
        rows = []
        for r in S["tanh"]["rows"]:
            b = r["breakdown"]
            rows.append([r["world"], r["n"], r["m"], r["B"], _ms(r["sec_per_step"]["world"]),
                         _ms(r["sec_per_step"]["loop"]), _fmt(r["overhead"], ".2f"), _us(b["controller"]),
                         _us(b["tipi"]), _us(b["world"]), _us(b["model"])])
        sw = S["tanh"]["swimmer"]
        note = ["overhead = loop step / world step alone (1 = control and learning free); breakdown in us per step"]
        if not sw["ran"]:
            note.append(f"MuJoCo Swimmer-v5 skipped: {sw['skipped_because']}")
        else:
            note.append("Swimmer-v5: gymnasium SyncVectorEnv, MuJoCo CPU physics (frame_skip 4)")
        parts.append(table("3. tanh loop with TiPI (ms per step)",
                           ["world", "n", "m", "B", "world", "loop", "overhead", "ctrl", "TiPI", "world", "model"],
                           rows, note))
    if "growth_pi" in S:
        g = S["growth_pi"]
        bs = [str(b) for b in g["batches"]]
        rows = []
        for n in g["ns"]:
            t = g["sec_per_call"][str(n)]
            f = g["fits"][str(n)]
            rows.append([n, *[_ms(t.get(b)) for b in bs], _us(f["t0"]), _us(f["per_item"]),
                         _fmt(f["crossover_B"], ".0f")])
        parts.append(table("4a. growth: predictive_information forward, ms per call",
                           ["n", *[f"B={b}" for b in bs], "t0 us", "us/problem", "B*"], rows,
                           [f"fit t = t0 + c B; B* = t0 / c (below it the per-call overhead dominates); slope of "
                            f"log c vs log n: {_fmt(g['per_item_slope_vs_n'], '.2f')} over all n, "
                            f"{_fmt(g['per_item_slope_vs_n_large'], '.2f')} over the largest three (3 = O(n^3))"]))
    if "growth_loop" in S:
        g = S["growth_loop"]
        bs = [str(b) for b in g["batches"]]
        rows = []
        for n in g["ns"]:
            t = g["sec_per_step"][str(n)]
            for v in ("loop", "bare"):
                f = g["fits"][str(n)][v]
                rows.append([n, v, *[_ms(t[b][v]) for b in bs], _us(f["t0"]), _fmt(1e9 * f["per_item"], ".1f"),
                             _fmt(f["crossover_B"], ".0f")])
        parts.append(table("4b. growth: linear loop, ms per step", ["n", "", *[f"B={b}" for b in bs], "t0 us",
                                                                   "ns/env", "B*"], rows,
                           [f"figure: {res.get('figure') or 'not written'}"]))
    if "cand_batch_last" in S:
        rows = [[f"batch-last doubling (n<={candidates.BATCH_LAST_MAX_N})", r["n"], r["B"], _ms(r["library_fwd"]),
                 _ms(r["prototype_fwd"]), _fmt(r["gain_fwd"], ".2f"), _ms(r["library_fwd_bwd"]),
                 _ms(r["prototype_fwd_bwd"]), _fmt(r["gain_fwd_bwd"], ".2f"), _fmt(r["max_abs_diff_pi"], ".1e")]
                for r in S["cand_batch_last"]["rows"]]
        notes = []
        for c in S["cand_2x2"]["rows"]:
            rows.append(["closed form n=2 (+ stability check)", 2, c["B"], _ms(c["library_fwd"]),
                         _ms(c["prototype_fwd"]), _fmt(c["gain_fwd"], ".2f"), _ms(c["library_fwd_bwd"]),
                         _ms(c["prototype_fwd_bwd"]), _fmt(c["gain_fwd_bwd"], ".2f"),
                         _fmt(c["max_abs_diff_pi"], ".1e")])
            r2 = _row(S.get("pi", {}).get("rows", []), n=2, B=c["B"])
            if r2:
                notes.append(f"n = 2, B = {c['B']}: SciPy loop / closed form = "
                             f"{_fmt(r2['scipy_fwd'] / c['prototype_fwd'], '.0f')}x (forward), "
                             f"{_fmt(r2['scipy_fwd_bwd'] / c['prototype_fwd_bwd'], '.0f')}x (f+b)")
        for r in S["cand_tipi"]["rows"]:
            line = (f"TiPI steps 2+4 matrix-free (n = {r['n']}, B = {r['B']}, tau = {r['tau']}): "
                    f"{_us(r['formed'])} -> {_us(r['matrix_free'])} us ({_fmt(r['gain'], '.1f')}x, "
                    f"max diff {_fmt(r['max_abs_diff'], '.0e')})")
            line += " (the library's tipi_update applies L this way: section 3 already includes the gain)"
            notes.append(line)
        notes.append("all three were adopted; lib = the library as it is now, so lib and new agree where the "
                     "library took the prototype over; the n = 2 prototype skips the validation of D and takes "
                     "the PI as a difference of log-determinants (hence its |dPI|)")
        parts.append(table("5. prototypes of library fixes (ms per call; library vs prototype, same run)",
                           ["prototype", "n", "B", "lib fwd", "new fwd", "x", "lib f+b", "new f+b", "x", "|dPI|"],
                           rows, notes))
    if "population" in S:
        rows = [[r["experiment"], r["P"], r["batch"], r["log_every"], _ms(r["single_s_per_step"]),
                 _ms(r["population_s_per_step"]),
                 _fmt(r["speedup"], ".1f"), _fmt(r["population_env_steps_per_s"], ".3g")]
                for r in S["population"]["rows"]]
        parts.append(table("3b. populations: P members as one batched program vs P sequential single runs "
                           "(ms per loop step)",
                           ["experiment", "P", "B", "log_every", "single", "population", "x", "env-steps/s"], rows,
                           [S["population"]["note"]]))
    if res.get("targets"):
        rows = []
        for t in res["targets"]:
            met = "n/a" if t["met"] is None else ("met" if t["met"] else "NOT MET")
            if res["plan"]["name"] == "tiny":
                met = f"({met}: tiny run)"
            v = t["value"]
            o = t["value_other_threads"]
            rows.append([t["target"], _fmt(v, ".3g"), t["goal"], met, _fmt(o, ".3g") if o is not None else "-"])
        others = _other_threads(res["threads"])
        notes = [f"{t['target']}: {t['note']}" for t in res["targets"] if t.get("note")]
        parts.append(table("TARGETS (issues 7 and 14)", ["measure", f"value@{res['threads']}thr", "target", "",
                                                 f"value@{others[0] if others else '-'}thr"], rows, notes))
    for key, err in res.get("errors", {}).items():
        parts.append(f"\nERROR in {key}: {err}")
    walls = ", ".join(f"{k} {v:.0f} s" for k, v in res.get("section_seconds", {}).items())
    parts.append(f"\nwall time {res['wall_time_s']:.1f} s ({walls})")
    return "\n".join(parts)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks",
        description="pitorch benchmarks: the closed-form PI against a SciPy loop, the linear training loop against "
                    "the bare simulation and a NumPy loop, the tanh loop with TiPI, growth with n and B, and "
                    "prototypes of library fixes. Prints a table of ratios (measured in the same run, interleaved) "
                    "and writes the raw numbers to OUT/results.json and a figure to OUT/growth.png.")
    p.add_argument("--quick", action="store_true", help="a short run (about a minute): smaller batches, fewer repeats")
    p.add_argument("--tiny", action="store_true", help="a smoke run of every section at toy sizes (seconds; for tests)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    p.add_argument("--sections", default=",".join(SECTIONS),
                   help=f"comma-separated subset of {', '.join(SECTIONS)} (default: all)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads for the headline numbers (default 1; the other count is timed beside it)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random problems and worlds")
    p.add_argument("--no-write", action="store_true", help="print only; write no files")
    args = p.parse_args(argv)
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    bad = [s for s in sections if s not in SECTIONS]
    if bad or not sections:
        p.error(f"--sections must be a comma-separated subset of {', '.join(SECTIONS)}, got {args.sections!r}")
    if args.threads < 1:
        p.error(f"--threads must be >= 1, got {args.threads}")
    mode = "tiny" if args.tiny else ("quick" if args.quick else "full")
    out = None if args.no_write else args.out
    res = run_sections(make_plan(mode), sections, threads=args.threads, out=out, seed=args.seed,
                       log=lambda s: print(s, file=sys.stderr, flush=True))
    text = report(res)
    print(text)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(_jsonable(res), indent=1, default=str))
        (out / "report.txt").write_text(text + "\n")
        print(f"raw numbers: {out / 'results.json'}")
    return 1 if res["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
