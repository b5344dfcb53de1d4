"""``python -m train.defaults``: choose a body's settings for one rule by a study on tuning seeds, and evaluate the
choice on seeds the study never saw.

A study is two populations of the project's own (``--engine local``, or Ray Tune trials with ``--engine ray``):

1. the floors (uniform, coloured and pink random actions and a fixed random C) on the tuning seeds, once for each
   distinct value of the fields they read (``FLOOR_FIELDS`` of the experiment's config: the sensors, the
   actuation, the sensor noise; not the rules' knobs);
2. the rule at every point of ``--grid`` on the tuning seeds.

A seed is a success where the rule clears its targets against the best floor of that seed, with the same sensors and
actuation (:func:`train.experiments.floors.seed_success`: the main measure's ratio to the floor at least the target,
and upright where the body can tilt). Each grid point is scored by its success rate over the tuning seeds, ties
broken by the median ratio of the main measure to its floor. The best point, and the experiment's defaults beside
it, are then run with the floors on the evaluation seeds. The report gives each one's success k/n with its 95 %
Wilson interval (``scipy.stats.binomtest``) and the mean ± sd of the main measure and its ratio, and writes
``defaults.json`` and ``defaults.md`` into the study's directory. Every member's events are in TensorBoard under the
study's directory (its HPARAMS tab lists the grid points).

Example::

    python -m train.defaults --experiment swimmer --rule tipi --grid lr=0.1,0.3,1 --grid tau=2,3
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import resource
import statistics
import sys
import time
from pathlib import Path

from pitorch.train.config import ConfigError, apply_overrides, parse_set
from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.experiments.floors import FLOORS, RULES, seed_success
from pitorch.train.runner import make_run_dir, run_population
from pitorch.train.scalars import variant_scalars

__all__ = ["StudyError", "check_study", "main", "run_defaults_study", "score", "wilson"]

STUDY_SETS = {"clip_steps": 0}
"""What a study changes in the experiment's defaults unless ``--set`` gives it: no clips are rendered (a clip costs
seconds of software rendering per member and variant)."""
TUNING_SEEDS = "1:8"
EVALUATION_SEEDS = "101:108"


def wilson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a success rate k/n (SciPy's ``binomtest(...).proportion_ci``)."""
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def _cpu_seconds() -> float:
    """CPU seconds of this process and of its finished children (Ray's workers, the render processes)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


class StudyError(RuntimeError):
    """A population of the study did not end (interrupted), or a floor member failed: named in the message."""


def _variant_results(member: dict, variants) -> dict:
    """A population summary's member scalars as ``{variant: {tag: value}}``, for ``variants`` only."""
    return {v: r for v, r in variant_scalars(member["scalars"]).items() if v in variants}


def _floor_key(cfg) -> tuple:
    """What the floors of ``cfg`` depend on besides the seed (the floors of each seed are matched by seed)."""
    return tuple((f, repr(getattr(cfg, f))) for f in type(cfg).FLOOR_FIELDS)


def score(cfg, rows: list[dict], rule: str) -> dict:
    """The success rate of one setting over its seeds: ``rows`` holds each seed's ``{variant: scalars}`` with the
    rule and the floors; returns k, n, the Wilson interval, the median and each seed's ratio and main value."""
    per_seed = [seed_success(cfg, r, rule) if rule in r else
                {"success": False, "ratio": None, "value": None, "failed": ["the run failed (diverged)"]}
                for r in rows]
    k, n = sum(s["success"] for s in per_seed), len(per_seed)
    ratios = [s["ratio"] for s in per_seed if s["ratio"] is not None and math.isfinite(s["ratio"])]
    values = [s["value"] for s in per_seed if s["value"] is not None]
    low, high = wilson(k, n) if n else (0.0, 1.0)
    return {"k": k, "n": n, "wilson95": [low, high], "median_ratio": statistics.median(ratios) if ratios else None,
            "ratio_mean": statistics.fmean(ratios) if ratios else None,
            "ratio_sd": statistics.stdev(ratios) if len(ratios) > 1 else 0.0,
            "value_mean": statistics.fmean(values) if values else None,
            "value_sd": statistics.stdev(values) if len(values) > 1 else 0.0,
            "per_seed": per_seed}


def _population(exp, cfg, seeds, grid, run_dir: Path, engine: str, progress: bool):
    """Run the members of ``seeds`` × ``grid`` of ``cfg`` and return them with the population's summary."""
    from pitorch.train.members import make_members

    members = make_members(cfg, seeds=seeds, grid=grid)
    if exp.preflight is not None:
        for m in members:
            exp.preflight(m.cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "report.txt", "w") as log, contextlib.redirect_stdout(log):   # its claims, per population
        if engine == "ray":
            from pitorch.train.study import require_ray, run_study

            require_ray()
            summary = run_study(exp, members, run_dir, shard_size=len(seeds), verbose=0)
        else:
            summary = run_population(exp, members, run_dir, progress=progress)
    if summary["status"] != "done":
        raise StudyError(f"the population in {run_dir} ended {summary['status']!r}, not done")
    return members, summary["members"]


def check_study(experiment: str, rule: str, grid: dict, sets: dict | None, seeds: list[int]):
    """The experiment and its base config, or a ConfigError naming what cannot be studied: not a body experiment,
    an unknown rule, a bad value of ``--set`` or of a grid point (checked for every member before anything runs)."""
    from pitorch.train.members import make_members

    if experiment not in EXPERIMENTS:
        raise ConfigError(f"unknown experiment {experiment!r}; valid experiments: {', '.join(EXPERIMENTS)}")
    exp = EXPERIMENTS[experiment]
    if exp.build is None or not hasattr(exp.config, "TARGETS"):
        raise ConfigError(f"experiment {experiment!r} is not a body experiment: its settings have no targets")
    if rule not in RULES:
        raise ConfigError(f"--rule must be one of {', '.join(RULES)}, got {rule!r}")
    for key in ("variants", "seed"):
        if key in grid or key in (sets or {}):
            raise ConfigError(f"{key} is chosen by the study itself; leave it out of --grid and --set")
    base = apply_overrides(exp.config(), STUDY_SETS | (sets or {}))
    make_members(apply_overrides(base, {"variants": rule}), seeds=seeds, grid=grid)
    return exp, base


def run_defaults_study(experiment: str, rule: str, grid: dict[str, list[str]], *, sets: dict | None = None,
                       tuning: list[int], evaluation: list[int], run_dir: Path, engine: str = "local",
                       progress: bool = True) -> dict:
    """The study of the module docstring; returns the report that ``defaults.json`` holds."""
    exp, base = check_study(experiment, rule, grid, sets, tuning)
    floors = tuple(FLOORS)
    t0, c0 = time.perf_counter(), _cpu_seconds()

    def floor_rows(cfgs, seeds, where: Path) -> dict:
        """The floors' results of each distinct floor key among ``cfgs``, per seed."""
        out = {}
        for cfg in cfgs:
            key = _floor_key(cfg)
            if key in out:
                continue
            fcfg = apply_overrides(cfg, {"variants": ",".join(floors)})
            d = where / f"floors{len(out)}"
            _, rows = _population(exp, fcfg, seeds, {}, d, engine, progress)
            bad = {m["name"]: m.get("error") for m in rows if m["status"] != "done"}
            if bad:                    # a random controller's run that fails leaves its seed without a floor
                raise StudyError(f"floor members of {d} failed: {bad}")
            out[key] = {m["overrides"]["seed"]: _variant_results(m, floors) for m in rows}
        return out

    def rule_rows(cfg, seeds, g, where: Path):
        rcfg = apply_overrides(cfg, {"variants": rule})
        members, rows = _population(exp, rcfg, seeds, g, where, engine, progress)
        points: dict = {}
        for m, row in zip(members, rows, strict=True):
            point = tuple((k, row["overrides"][k]) for k in g)
            points.setdefault(point, []).append((m.cfg, row["overrides"]["seed"], _variant_results(row, (rule,))))
        return points

    def table(points, floor_table) -> list[dict]:
        out = []
        for point, entries in points.items():
            cfg0 = entries[0][0]
            rows = [floor_table[_floor_key(c)][seed] | r for c, seed, r in entries]
            out.append({"setting": dict(point), "score": score(cfg0, rows, rule)})
        return out

    study_dir, eval_dir = run_dir / "study", run_dir / "evaluation"
    points = rule_rows(base, tuning, grid, study_dir / rule)
    floor_table = floor_rows([e[0] for entries in points.values() for e in entries[:1]], tuning, study_dir)
    trials = table(points, floor_table)
    best = max(trials, key=lambda t: (t["score"]["k"], t["score"]["median_ratio"] or 0.0))
    study_seconds, study_cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    chosen = apply_overrides(base, best["setting"])
    candidates = {"chosen": chosen}
    if best["setting"] and any(getattr(base, k) != getattr(chosen, k) for k in best["setting"]):
        candidates["defaults"] = base
    evaluation_rows = {}
    eval_floors = floor_rows(list(candidates.values()), evaluation, eval_dir)
    for name, cfg in candidates.items():
        pts = rule_rows(cfg, evaluation, {}, eval_dir / f"{rule}_{name}")
        (entry,) = table(pts, eval_floors)
        evaluation_rows[name] = entry["score"]
    report = {
        "experiment": experiment, "rule": rule, "grid": grid, "set": sets or {},
        "targets": list(type(base).TARGETS), "tuning_seeds": tuning, "evaluation_seeds": evaluation,
        "trials": trials, "best": best["setting"], "evaluation": evaluation_rows,
        "study_seconds": study_seconds, "study_cpu_seconds": study_cpu,
        "total_seconds": time.perf_counter() - t0, "total_cpu_seconds": _cpu_seconds() - c0,
    }
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "defaults.json").write_text(json.dumps(report, indent=2, default=str))
    (run_dir / "defaults.md").write_text(markdown(report))
    return report


def _fmt_score(s: dict) -> str:
    lo, hi = s["wilson95"]
    ratio = "—" if s["median_ratio"] is None else f"{s['median_ratio']:.2f}"
    return f"{s['k']}/{s['n']} [{lo:.2f}, {hi:.2f}] | {ratio}"


def markdown(report: dict) -> str:
    """The study's tables in Markdown (``defaults.md``)."""
    main = report["targets"][0]
    lines = [f"# {report['experiment']}, {report['rule']}: the study on seeds "
             f"{report['tuning_seeds'][0]}-{report['tuning_seeds'][-1]}", "",
             f"Success: {', '.join(report['targets'])} (upright where the body tilts) against the best of "
             f"{', '.join(FLOORS)}, with the same sensors and actuation. "
             f"Study: {report['study_seconds'] / 60:.1f} min, {report['study_cpu_seconds'] / 60:.1f} CPU min.", "",
             "| setting | success (95 % Wilson) | median ratio |", "|---|---|---|"]
    for t in sorted(report["trials"], key=lambda t: (-t["score"]["k"], -(t["score"]["median_ratio"] or 0))):
        setting = ", ".join(f"{k} = {v}" for k, v in t["setting"].items()) or "(defaults)"
        lines.append(f"| {setting} | {_fmt_score(t['score'])} |")
    lines += ["", f"Evaluation on seeds {report['evaluation_seeds'][0]}-{report['evaluation_seeds'][-1]}:", "",
              f"| | success (95 % Wilson) | median ratio | {main} mean ± sd | ratio mean ± sd |",
              "|---|---|---|---|---|"]
    for name, s in report["evaluation"].items():
        label = "chosen (" + (", ".join(f"{k} = {v}" for k, v in report["best"].items()) or "defaults") + ")" \
            if name == "chosen" else "defaults"
        value = "—" if s["value_mean"] is None else f"{s['value_mean']:.4g} ± {s['value_sd']:.2g}"
        ratio = "—" if s["ratio_mean"] is None else f"{s['ratio_mean']:.2f} ± {s['ratio_sd']:.2f}"
        lines.append(f"| {label} | {_fmt_score(s)} | {value} | {ratio} |")
    return "\n".join(lines) + "\n"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.defaults", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--experiment", required=True, help="a body experiment (swimmer, hopper, ...)")
    p.add_argument("--rule", required=True, help=f"the rule whose settings are chosen ({', '.join(RULES)})")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="a search axis (repeatable); the study runs every point")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a config value for the study and the evaluation (repeatable)")
    p.add_argument("--seeds", default=TUNING_SEEDS, help=f"tuning seeds (default {TUNING_SEEDS})")
    p.add_argument("--eval-seeds", default=EVALUATION_SEEDS, help=f"evaluation seeds (default {EVALUATION_SEEDS})")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local populations, or Ray Tune trials of one grid point each")
    p.add_argument("--logdir", default="runs", help="where the study's directory goes (default runs/)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from pitorch.train.members import parse_grid, parse_seeds

    try:
        tuning, evaluation = parse_seeds(args.seeds), parse_seeds(args.eval_seeds)
        if set(tuning) & set(evaluation):
            raise ConfigError(f"--seeds and --eval-seeds share seeds {sorted(set(tuning) & set(evaluation))}: the "
                              f"evaluation must be on seeds the study never saw")
        grid, sets = parse_grid(args.grid), parse_set(args.set)
        check_study(args.experiment, args.rule, grid, sets, tuning)
        run_dir = make_run_dir(args.logdir, f"defaults-{args.experiment}-{args.rule}", "study")
        print(f"python -m train.defaults: {args.experiment}, {args.rule}, in {run_dir}")
        report = run_defaults_study(args.experiment, args.rule, grid, sets=sets, tuning=tuning,
                                    evaluation=evaluation, run_dir=run_dir, engine=args.engine,
                                    progress=not args.no_progress)
    except ConfigError as exc:
        print(f"python -m train.defaults: error: {exc}", file=sys.stderr)
        return 2
    except StudyError as exc:
        print(f"python -m train.defaults: stopped: {exc}", file=sys.stderr)
        return 1
    print(markdown(report))
    print(f"written: {run_dir / 'defaults.json'}, {run_dir / 'defaults.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
