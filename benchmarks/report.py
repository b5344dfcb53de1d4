"""The report of ``python -m benchmarks``: the tables of ratios and the targets, from the results dict."""

from __future__ import annotations

import math
import os

from . import candidates
from .timing import ratio

__all__ = ["report", "table", "other_threads", "find_row"]


def find_row(rows, **match):
    """The first row whose values match ``match``, or None."""
    for r in rows:
        if all(r.get(k) == v for k, v in match.items()):
            return r
    return None


def other_threads(headline: int) -> list[int]:
    nproc = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    others = sorted({1, min(2, nproc), nproc} - {headline})
    return others[:1]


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
                    r1 = find_row(S["loop"]["rows"], n=r2["n"], B=r2["B"])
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
                               ["n", "rule step", "K fwd", "K fwd+bwd", "dK/dR (loop)", "Pullback step",
                                "guard", "NumPy rule", "NumPy grad", "torch/NumPy"], rows,
                               ["K fwd, K fwd+bwd: pi_objective and autograd (the loop's path for tau > 1); "
                                "dK/dR (loop): pi_objective_grad(value=False), the gradient rule's path past n = 4",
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
    if "body" in S:
        b = S["body"]
        if not b.get("ran"):
            parts.append(f"3c. one body: skipped ({b.get('skipped_because')})")
        else:
            us, rate = b["s_per_step"], b["env_steps_per_s"]
            rows = [["bare Swimmer-v5 step", _us(us["bare"]), _fmt(rate["bare"], ".4g"), "1"],
                    ["plain NumPy TiPI loop", _us(us["numpy"]), _fmt(rate["numpy"], ".4g"),
                     _fmt(b["numpy_over_bare"], ".3f")],
                    [f"pitorch swimmer ({','.join(b['variants'])})", _us(us["pitorch"]), _fmt(rate["pitorch"], ".4g"),
                     _fmt(b["pitorch_over_bare"], ".3f")]]
            rows += [[f"  variant {v} alone", "", "", _fmt(r, ".3f")] for v, r in b["variant_over_bare"].items()]
            c = b["controller_step"]
            parts.append(table("3c. one body: env-steps/s against the bare simulator (us per step)",
                               ["loop", "us/step", "env-steps/s", "/ bare"], rows,
                               [b["note"], f"controller step alone (one robot, n = m = 2): TiPI.step "
                                           f"{_us(c['s_per_step']['pitorch'])} us, plain NumPy "
                                           f"{_us(c['s_per_step']['numpy'])} us, ratio "
                                           f"{_fmt(c['pitorch_over_numpy'], '.2f')}"]))
    if "bodies" in S:
        b = S["bodies"]
        if not b.get("ran"):
            parts.append(f"3d. bodies: skipped ({b.get('skipped_because')})")
        else:
            rows = [[r["env_id"], r["P"], r["physics_threads"], _fmt(r["env_steps_per_s"], ".4g"),
                     _fmt(r["us_per_body_step"], ".1f"), _fmt(r["floor_us_per_body_step"], ".1f"),
                     _fmt(r["over_floor"], ".2f"), _fmt(r.get("over_bare_gymnasium"), ".2f")] for r in b["rows"]]
            notes = [b["note"]]
            for ph in b["physics"]:
                notes.append(f"raw physics of {ph['bodies']} {ph['env_id']} bodies, us per body-step: " + ", ".join(
                    f"{k} {_fmt(v, '.1f')}" for k, v in ph["us_per_body_step"].items()))
            parts.append(table("3d. bodies: TiPI populations against the raw physics of the same bodies",
                               ["body", "P", "threads", "env-steps/s", "us/body-step", "floor us", "/ floor",
                                "/ bare gym"], rows, notes))
    if "population" in S:
        rows = [[r["experiment"], r["P"], r["batch"], r["log_every"], _ms(r["single_s_per_step"]),
                 _ms(r["population_s_per_step"]),
                 _fmt(r["speedup"], ".1f"), _fmt(r["population_env_steps_per_s"], ".3g")]
                for r in S["population"]["rows"]]
        parts.append(table("3b. populations: P members as one batched program vs P sequential single runs "
                           "(ms per loop step)",
                           ["experiment", "P", "B", "log_every", "single", "population", "x", "env-steps/s"], rows,
                           [S["population"]["note"]]))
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
            r2 = find_row(S.get("pi", {}).get("rows", []), n=2, B=c["B"])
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
    if res.get("targets"):
        rows = []
        for t in res["targets"]:
            met = "n/a" if t["met"] is None else ("met" if t["met"] else "NOT MET")
            if res["plan"]["name"] == "tiny":
                met = f"({met}: tiny run)"
            v = t["value"]
            o = t["value_other_threads"]
            rows.append([t["target"], _fmt(v, ".3g"), t["goal"], met, _fmt(o, ".3g") if o is not None else "-"])
        others = other_threads(res["threads"])
        notes = [f"{t['target']}: {t['note']}" for t in res["targets"] if t.get("note")]
        parts.append(table("TARGETS (issues 7 and 14)", ["measure", f"value@{res['threads']}thr", "target", "",
                                                 f"value@{others[0] if others else '-'}thr"], rows, notes))
    for key, err in res.get("errors", {}).items():
        parts.append(f"\nERROR in {key}: {err}")
    walls = ", ".join(f"{k} {v:.0f} s" for k, v in res.get("section_seconds", {}).items())
    parts.append(f"\nwall time {res['wall_time_s']:.1f} s ({walls})")
    return "\n".join(parts)
