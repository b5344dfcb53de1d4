"""``python -m benchmarks``: every measurement side by side in one run, a table of ratios, raw numbers as JSON.

Usage::

    python -m benchmarks                # the full run (a few minutes on two cores)
    python -m benchmarks --quick        # a short run (about a minute), smaller batches, fewer repeats
    python -m benchmarks --sections pi,loop --out /tmp/bench
    python -m benchmarks --baseline 316b982   # python -m train runs here and in a worktree of 316b982, alternating
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from . import baseline, bodies, body, candidates, growth, linalg, loops, population, rule_timing, tanh
from .report import find_row, other_threads, report
from .timing import machine_facts, ratio

SECTIONS = ("pi", "loop", "tanh", "body", "bodies", "population", "growth", "candidates")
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
    body_steps: int = 15000        # the swimmer's default budget (table 3c)
    body_repeats: int = 3
    bodies_plan: tuple = (("Swimmer-v5", (1, 8, 64, 256)), ("HalfCheetah-v5", (64,)))   # table 3d
    bodies_steps: int = 200
    bodies_warmup: int = 100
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
                    pop_sizes=[1, 8, 64], pop_steps=40, pop_warmup=120, pop_bodies=[1, 8], body_steps=3000,
                    body_repeats=2, bodies_plan=(("Swimmer-v5", (1, 8, 64)),), bodies_steps=100, bodies_warmup=50,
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
                    body_steps=30, body_repeats=1, bodies_plan=(("Swimmer-v5", (1, 2)),), bodies_steps=3,
                    bodies_warmup=3,
                    notes=["tiny: a smoke run; the sizes are far too small for the targets to mean anything"])
    raise ValueError(f"unknown mode {mode!r}")


# ---- running ---------------------------------------------------------------------------------------------


def run_sections(plan: Plan, sections=SECTIONS, *, threads: int = 1, out: Path | None = None, seed: int = 0,
                 log=print) -> dict:
    """Run the chosen sections with ``plan``; returns the results dict (also what goes into results.json).

    Each measurement is guarded: one that raises is recorded under ``errors`` (and printed) and the run goes on.
    """
    t_start = time.perf_counter()
    res: dict = {"plan": asdict(plan), "threads": threads, "machine": machine_facts(), "sections": {}, "errors": {}}
    thread_list = [threads, *other_threads(threads)]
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

    def bodies_figure():
        if out is None or not S.get("bodies", {}).get("ran"):
            return None
        out.mkdir(parents=True, exist_ok=True)
        bodies.bodies_figure(S["bodies"], out / "bodies.png")
        res["bodies_figure"] = str(out / "bodies.png")
        return None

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
            ("rule", lambda: rule_timing.rule_breakdown(ns_loop, seed=seed, threads=threads, **kw)),
            ("rule_agreement", lambda: rule_timing.rule_agreement(n=max(ns_loop), seed=seed))],
        "tanh": [
            ("tanh", lambda: tanh.tanh_section(plan.tanh_chain, plan.tanh_swimmer, steps=plan.tanh_steps,
                                               warmup=min(50, 5 * plan.tanh_steps), repeats=plan.repeats,
                                               threads=threads, seed=seed))],
        "body": [
            ("body", lambda: body.body_section(steps=plan.body_steps, repeats=plan.body_repeats, seed=seed))],
        "bodies": [
            ("bodies", lambda: bodies.bodies_section(plan.bodies_plan, steps=plan.bodies_steps,
                                                     warmup=plan.bodies_warmup, repeats=plan.repeats, seed=seed)),
            ("bodies_figure", bodies_figure)],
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
              "tanh": "the tanh loop with TiPI", "body": "one body against its bare simulator",
              "bodies": "populations of bodies against their raw physics",
              "population": "populations against sequential single runs",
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
                    if value is not None and key not in ("growth_figure", "bodies_figure"):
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
            r = find_row(rows, n=n)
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
                r2 = find_row(th["rows"], n=r["n"], B=r["B"])
                if r2:
                    o_bare = r2["loop_over_bare"]
                    o_np = ratio(r2["env_steps_per_s"]["loop"], r["env_steps_per_s"].get("numpy"))
            add(f"Loop env-steps/s / bare simulation, n={r['n']}, B={big}", r["loop_over_bare"], 0.25, ">=", o_bare)
            add(f"Loop env-steps/s / NumPy loop, n={r['n']}, B={big}", r["loop_over_numpy"], 10.0, ">=", o_np,
                note=f"ceiling (bare torch simulation / NumPy loop): {r['bare_over_numpy']:.3g}x")
    if S.get("body", {}).get("ran"):
        b = S["body"]
        add("TiPI.step / plain NumPy TiPI step, one robot, n = m = 2", b["controller_step"]["pitorch_over_numpy"], 1.0,
            "<=", note="the controller's own step (table 3c)")
    if S.get("bodies", {}).get("ran"):
        rows = S["bodies"]["rows"]

        def row(P, th, env_id="Swimmer-v5"):
            return find_row(rows, env_id=env_id, P=P, physics_threads=th)

        r = row(64, 1)
        if r is not None:
            add("64 swimmers (TiPI population) / the one-thread raw physics floor, physics_threads=1",
                r["over_floor"], 0.5, ">=", note="table 3d")
        r1, r2 = row(64, 1), row(64, 2)
        if r1 is not None and r2 is not None:
            add("64 swimmers: env-steps/s with 2 physics threads / with 1", ratio(r2["env_steps_per_s"],
                                                                            r1["env_steps_per_s"]), 1.0, ">=",
                note="table 3d")
        r64, r256 = row(64, 1), row(256, 1)
        if r64 is not None and r256 is not None:
            add("256 swimmers: us per body-step / that of 64", ratio(r256["us_per_body_step"],
                                                                     r64["us_per_body_step"]), 1.0, "<=",
                note="table 3d, physics_threads=1")
        r = row(1, 1)
        if r is not None and r.get("over_bare_gymnasium") is not None:
            add("one swimmer (P = 1) env-steps/s / bare gymnasium Swimmer-v5 step rate", r["over_bare_gymnasium"],
                0.15, ">=", note="table 3d; the loop with logging, TiPI, the model")
    if "population" in S:
        for name in ("sweep", "tanh-chain"):
            r = find_row(S["population"]["rows"], experiment=name, P=64, log_every=10)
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
    p.add_argument("--sections", default=None,
                   help=f"comma-separated subset of {', '.join(SECTIONS)} (default: all; with --baseline alone: none)")
    p.add_argument("--baseline", metavar="REF", default=None,
                   help="also run python -m train's end-to-end runs (the sweep at B = 4096, one TiPI swimmer, "
                        "tanh-chain) in this checkout and in a git worktree of REF, alternating, and print their "
                        "env-steps/s ratios; a run below 0.95x of REF's is named a regression (exit 1)")
    p.add_argument("--baseline-repeats", type=int, default=3, metavar="N",
                   help="alternating runs per side and run with --baseline (default 3)")
    p.add_argument("--baseline-instructions", action="store_true",
                   help="with --baseline, also count each side's machine instructions per loop step under valgrind's "
                        "callgrind (deterministic, unlike the timings; about 50x slower: some eight minutes for the "
                        "three runs)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads for the headline numbers (default 1; the other count is timed beside it)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random problems and worlds")
    p.add_argument("--no-write", action="store_true", help="print only; write no files")
    args = p.parse_args(argv)
    given = args.sections if args.sections is not None else ("" if args.baseline else ",".join(SECTIONS))
    sections = [s.strip() for s in given.split(",") if s.strip()]
    bad = [s for s in sections if s not in SECTIONS]
    if bad or (not sections and not args.baseline):
        p.error(f"--sections must be a comma-separated subset of {', '.join(SECTIONS)}, got {args.sections!r}")
    if args.threads < 1:
        p.error(f"--threads must be >= 1, got {args.threads}")
    if args.baseline_repeats < 1:
        p.error(f"--baseline-repeats must be >= 1, got {args.baseline_repeats}")
    if args.baseline_instructions and args.baseline is None:
        p.error("--baseline-instructions needs --baseline REF")
    if args.baseline_instructions and not baseline.can_count_instructions():
        p.error("--baseline-instructions needs valgrind (callgrind and callgrind_control) on the PATH")
    if args.baseline is not None:
        try:
            baseline.resolve(args.baseline)
        except baseline.BaselineError:
            p.error(f"--baseline must name a commit of this repository, got {args.baseline!r}")
    mode = "tiny" if args.tiny else ("quick" if args.quick else "full")
    out = None if args.no_write else args.out
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    failed = False
    if sections:
        res = run_sections(make_plan(mode), sections, threads=args.threads, out=out, seed=args.seed, log=log)
        text = report(res)
        print(text)
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            (out / "results.json").write_text(json.dumps(_jsonable(res), indent=1, default=str))
            (out / "report.txt").write_text(text + "\n")
            print(f"raw numbers: {out / 'results.json'}")
        failed = bool(res["errors"])
    if args.baseline is not None:
        log(f"baseline: python -m train here and in a worktree of {args.baseline}, alternating ...")
        try:
            cmp = baseline.compare(args.baseline, repeats=args.baseline_repeats, quick=mode != "full", progress=log,
                                   instructions=args.baseline_instructions)
        except baseline.BaselineError as exc:
            print(f"baseline: {exc}", file=sys.stderr)
            return 1
        text = baseline.table(cmp)
        print(text)
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            (out / "baseline.json").write_text(json.dumps(cmp, indent=1))
            (out / "baseline.txt").write_text(text + "\n")
        failed = failed or any(r["regression"] for r in cmp["rows"])
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
