"""Run an experiment: its variants side by side in sub-directories, checkpoints, figures, summary.json, claims."""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from pathlib import Path

import torch

from pitorch.train.checkpoint import checkpoint_path, earlier_wall_time, save_text_atomic, write_run_file
from pitorch.train.config import ConfigError, dumps, to_dict
from pitorch.train.experiments import EXPERIMENTS, Experiment
from pitorch.train.hparams import experiment_summary, session_values
from pitorch.train.loop import Loop, WorldDivergedError
from pitorch.train.members import Member, groups
from pitorch.train.scalars import flat_scalars
from pitorch.train.stacking import member_view, stack_setups
from pitorch.train.tensorboard import RunLogger, RunLoggers

__all__ = ["make_run_dir", "run_experiment", "run_population", "population_summary", "resolve_device", "build_setup"]


def make_run_dir(logdir: str | Path, experiment: str, seed) -> Path:
    """``{logdir}/{experiment}__{seed}__{timestamp}`` (CleanRL's naming), made unique with a suffix; a population
    passes ``pop{P}`` for the seed. A ``logdir`` where no directory can be made is a :class:`ConfigError`."""
    base = Path(logdir) / f"{experiment}__{seed}__{int(time.time())}"
    path, k = base, 1
    while path.exists():
        path = base.with_name(f"{base.name}-{k}")
        k += 1
    try:
        path.mkdir(parents=True)
    except OSError as exc:      # a file in the way, a read-only or virtual file system: named, not a traceback
        raise ConfigError(f"logdir {str(logdir)!r} cannot hold a run directory: {exc.strerror or exc}") from exc
    return path


def resolve_device(name: str) -> torch.device:
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"device must be a torch device such as cpu or cuda, got {name!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} is not available here (torch.cuda.is_available() is False); use cpu")
    return device


def _results(logger: RunLogger, trajectory: list[dict]) -> dict:
    """A run's final scalars: the last value of every logged tag, and the largest normality along the path."""
    res = {k: v for k, v in logger.last.items()}
    norms = [p["controller/normality"] for p in trajectory if "controller/normality" in p]
    if norms:
        res["controller/max_normality"] = max(norms)
    return res


def build_setup(exp: Experiment, cfg, options: dict, device, dtype):
    """The Setup of one run (or one member) as ``python -m train`` builds it: the experiment's builder with a
    generator seeded by ``cfg.seed``, moved to the device and dtype, and the world's and model's per-call checks
    off (the loop validates what crosses its boundary itself)."""
    setup = exp.build(cfg, options, torch.Generator().manual_seed(cfg.seed))
    for module in (setup.world, setup.controller, setup.model):
        module.to(device=device, dtype=dtype)
    for module in (setup.world, setup.model):
        if hasattr(module, "check"):
            module.check = False
    return setup


def _log_figures(logger: RunLogger, figures: dict, step: int, world) -> None:
    """End-of-run figures: matplotlib figures as images, frames (T, H, W, 3) of a rendered body
    (models.bodies.render.clip_from_world) as an animation."""
    for tag, fig in figures.items():
        if hasattr(fig, "savefig"):
            logger.figure(tag, fig, step)
        else:
            from pitorch.models.bodies.render import CLIP_EVERY

            logger.animation(tag, fig, step, fps=1.0 / (CLIP_EVERY * world.dt))


def variant_names(exp: Experiment, results: dict) -> dict:
    """A run's results by variant, as summary.json keys them: an experiment without variants has one, named
    after the experiment, so that every summary has the same scheme, ``variants[variant][tag]``."""
    return {(v or exp.name): r for v, r in results.items()}


def run_experiment(exp: Experiment | str, cfg, run_dir: str | Path, *, resume: bool = False,
                   progress: bool = True) -> dict:
    """Run (or resume) ``exp`` with ``cfg`` in ``run_dir``; returns the summary (also written as summary.json).

    A single run is a population of one: its member is stacked and run by the same program as a population's
    (:func:`_run_batch`), its events, checkpoint and summary written straight into ``run_dir`` (one
    sub-directory per variant where the experiment has several)."""
    exp = EXPERIMENTS[exp] if isinstance(exp, str) else exp
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    save_text_atomic(dumps(cfg), run_dir / "config.json")   # on resume: the new steps (and schedule_steps)
    write_run_file(run_dir, exp.name)
    device = resolve_device(cfg.device)
    dtype = {"float64": torch.float64, "float32": torch.float32}[cfg.dtype]
    variants = exp.variants(cfg)
    results, status, t_start = {}, "done", time.perf_counter()
    loop_seconds, env_steps = 0.0, 0
    member = Member("", {"seed": cfg.seed}, cfg)
    for name, options in variants:
        vdir = run_dir / name if len(variants) > 1 else run_dir
        if exp.run is not None:
            logger = RunLogger(vdir)
            results[name] = exp.run(cfg, vdir, logger)
            logger.close()
            continue
        status, res, secs, steps = _run_batch(exp, [member], [0], name, options, vdir, [vdir], resume=resume,
                                              progress=progress, device=device, dtype=dtype)
        if 0 in res:
            results[name] = res[0]
        loop_seconds += secs
        env_steps += steps
        if status != "done":
            break
    summary = {
        "experiment": exp.name,
        "status": status,
        "config": to_dict(cfg),
        "wall_time": earlier_wall_time(run_dir, resume) + time.perf_counter() - t_start,
        "env_steps_per_second": env_steps / loop_seconds if loop_seconds > 0 else None,
    }
    named = variant_names(exp, results)
    summary["scalars"] = flat_scalars(named)
    summary["variants"] = named
    distance = {v: r["world/distance"] for v, r in named.items() if "world/distance" in r}
    if distance:
        summary["distance"] = distance
    if status == "done":
        if exp.summarize is not None:
            summary.update(exp.summarize(cfg, results))
        claims = exp.claims(cfg, results)
        summary["claims"] = [{"claim": c.claim, "measured": c.measured, "holds": c.holds, "status": c.status}
                             for c in claims]
        print(f"\n{exp.name}: the paper's claims beside the measured values")
        for c in claims:
            print(c.line())
    save_text_atomic(json.dumps(summary, indent=2, default=str), run_dir / "summary.json")
    return summary


FIGURE_MEMBERS = 8
"""A population draws the end-of-run figures (landscape, phase portrait) of its first this many members only:
each figure costs a fraction of a second, a study of hundreds of members would spend minutes drawing."""


def _aggregate(values: list[float]) -> dict:
    x = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    if not x:
        return {"n": 0}
    mean = sum(x) / len(x)
    std = math.sqrt(sum((v - mean) ** 2 for v in x) / (len(x) - 1)) if len(x) > 1 else 0.0
    return {"n": len(x), "mean": mean, "std": std, "min": min(x), "max": max(x)}


def _claims_table(exp: Experiment, members, results: list[dict]) -> list[dict]:
    """Per claim (in the experiment's order), over the members: how many it holds for, and the mean, standard
    deviation, min and max of its measured value (``Claim.value``)."""
    per_member = [exp.claims(m.cfg, res) for m, res in zip(members, results, strict=True)]
    table = []
    for i, first in enumerate(per_member[0]):
        claims = [cl[i] for cl in per_member]
        measured = [c for c in claims if c.holds is not None]
        table.append({
            "claim": first.claim,
            "claim_varies": any(c.claim != first.claim for c in claims),   # a grid over a value the claim names
            "quantity": first.quantity,
            "members": len(claims),
            "measured": len(measured),
            "holds": sum(bool(c.holds) for c in measured),
            "value": _aggregate([c.value for c in claims if c.value is not None]),
            "per_member": [{"member": m.name, "measured": c.measured, "holds": c.holds, "value": c.value}
                           for m, c in zip(members, claims, strict=True)],
        })
    return table


def _claim_lines(table: list[dict], what: str) -> list[str]:
    lines = []
    for row in table:
        v = row["value"]
        value = f", {row['quantity']} = {v['mean']:.4g} ± {v['std']:.2g} (min {v['min']:.4g}, max {v['max']:.4g})" \
            if row["quantity"] and v.get("n") else ""
        if not row["measured"]:
            lines.append(f"  [not measured] paper: {row['claim']}\n        measured: not judged (the comparison it "
                         f"needs was not run){value}")
            continue
        note = " (the first member's; the claim's numbers differ between members)" if row["claim_varies"] else ""
        lines.append(f"  [{row['holds']} of {row['measured']}] paper: {row['claim']}{note}\n"
                     f"        measured: holds in {row['holds']} of {row['measured']} {what}{value}")
    return lines


def _population_file(run_dir: Path, shard: str | None) -> Path:
    return run_dir / "population.json" if shard is None else run_dir / ".shards" / f"{shard}-population.json"


def _write_population(path: Path, exp: Experiment, members, failed: dict[str, str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    save_text_atomic(json.dumps({"experiment": exp.name, "members": [
        {"name": m.name, "overrides": m.overrides} for m in members], "failed": failed}, indent=2, default=str), path)


def _read_failed(path: Path) -> dict[str, str]:
    return json.loads(path.read_text()).get("failed", {}) if path.exists() else {}


def _run_batch(exp: Experiment, group, indices, name: str, options: dict, state_dir: Path, vdirs, *, resume: bool,
               progress: bool, device, dtype, on_log=None):
    """One batched program: the members ``group`` (their indices in the population: ``indices``) for one
    variant. Returns (status, {index: final scalars}, loop seconds, env steps); raises WorldDivergedError
    with ``member`` set where a member's world diverged."""
    setups = [build_setup(exp, m.cfg, options, device, dtype) for m in group]
    stacked = stack_setups(setups)
    cfg = group[0].cfg
    loop = Loop(stacked, state_dir, cfg, [m.cfg for m in group], progress=progress, on_log=on_log)
    purge = None
    if resume and checkpoint_path(state_dir).exists():
        loop.resume()
        purge = loop.global_step + 1   # events at the checkpoint's step and before it stay
    loggers = RunLoggers(RunLogger(d, purge_step=purge) for d in vdirs)
    results = {}
    try:
        status = loop.run(cfg.steps, loggers)
        for j, (m, logger) in enumerate(zip(group, loggers.loggers, strict=True)):
            if status != "done":
                break
            su = setups[j]
            if su.figures is not None and indices[j] < FIGURE_MEMBERS:
                _log_figures(logger, su.figures(member_view(loop, j)), loop.global_step, su.world)
            res = _results(logger, loop.trajectories[j])
            results[indices[j]] = res
            final = {k: v for k, v in res.items() if isinstance(v, float)}
            logger.hparams(session_values(exp.name, m.cfg, name or exp.name, m.name, m.overrides), final,
                           experiment_summary())
    finally:
        loggers.close()
        if hasattr(stacked.world, "close"):
            stacked.world.close()
    return status, results, loop.loop_seconds, loop.steps_run * cfg.batch * len(group)


def run_population(exp: Experiment | str, members, run_dir: str | Path, *, resume: bool = False,
                   progress: bool = True, shard: str | None = None, on_log=None) -> dict:
    """Run (or resume) the members of a population (:func:`train.members.make_members`) in ``run_dir``:
    each stackable group of members as one batched program (:mod:`train.stacking`), each member logging to
    ``run_dir/{member}`` (TensorBoard overlays them; the HPARAMS tab lists each member with its grid values),
    ``run_dir/{member}/summary.json`` as a single run's, and ``run_dir/summary.json`` with every member's
    scalars and, per claim, the count of members it holds for and the mean ± std, min, max of its value.

    ``shard`` names one shard of a study (:mod:`train.study`): its batches' checkpoints and its member list
    are kept apart from the other shards' (``.batches/{shard}-…``, ``.shards/``), its summary goes to
    ``.shards/{shard}.json`` (the study writes ``summary.json`` over all shards) and nothing is printed.
    ``on_log(step, rows)`` is called at every logging step with the members' scalars."""
    exp = EXPERIMENTS[exp] if isinstance(exp, str) else exp
    if exp.build is None:
        raise ConfigError(f"experiment {exp.name!r} has no training loop (it is computed, not learned): run it "
                          f"without --population/--seeds/--grid")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    base = members[0].cfg
    if shard is None:
        save_text_atomic(dumps(base), run_dir / "config.json")
        write_run_file(run_dir, exp.name)
    device = resolve_device(base.device)
    dtype = {"float64": torch.float64, "float32": torch.float32}[base.dtype]
    variants = exp.variants(base)
    results: list[dict] = [{} for _ in members]
    status, t_start, loop_seconds, env_steps = "done", time.perf_counter(), 0.0, 0
    batches = groups(members)
    pop_file = _population_file(run_dir, shard)
    failed: dict[str, str] = dict(_read_failed(pop_file)) if resume else {}
    _write_population(pop_file, exp, members, failed)
    prefix = "" if shard is None else f"{shard}-"

    def vdir(m, name):
        return run_dir / m.name / name if len(variants) > 1 else run_dir / m.name

    for name, options in variants:
        for gi, idx in enumerate(batches):
            active = [k for k in idx if members[k].name not in failed]
            again = resume
            while active:
                state_dir = run_dir / ".batches" / f"{prefix}{name or exp.name}-{gi}"
                group = [members[k] for k in active]
                try:
                    status, res, secs, steps = _run_batch(exp, group, active, name, options, state_dir,
                                                          [vdir(m, name) for m in group], resume=again,
                                                          progress=progress, device=device, dtype=dtype,
                                                          on_log=on_log)
                except WorldDivergedError as exc:
                    if exc.member is None:
                        raise
                    bad = active[exc.member]
                    # the others start this batch again without it (a member's numbers do not depend on the
                    # others): their logs and the batch's checkpoint go first, then the failure is recorded, so
                    # that a crash in between resumes a batch that still fits its checkpoint (or has none)
                    for k in active:
                        if k != bad:
                            shutil.rmtree(vdir(members[k], name), ignore_errors=True)
                    shutil.rmtree(state_dir, ignore_errors=True)
                    failed[members[bad].name] = f"{name or exp.name}: {exc}"
                    _write_population(pop_file, exp, members, failed)
                    active.remove(bad)
                    again = False
                    print(f"python -m train: member {members[bad].name} failed ({exc}); the other "
                          f"{len(active)} member(s) of its batch start again without it", file=sys.stderr)
                    continue
                for k, r in res.items():
                    results[k][name] = r
                loop_seconds += secs
                env_steps += steps
                break
            if status != "done":
                break
        if status != "done":
            break
    summary = population_summary(exp, members, results, failed, status=status, batches=len(batches),
                                 wall_time=earlier_wall_time(run_dir, resume and shard is None)
                                 + time.perf_counter() - t_start,
                                 env_steps_per_second=env_steps / loop_seconds if loop_seconds > 0 else None,
                                 run_dir=run_dir, report=shard is None)
    if shard is None:
        save_text_atomic(json.dumps(summary, indent=2, default=str), run_dir / "summary.json")
    else:
        summary["results"] = {m.name: r for m, r in zip(members, results, strict=True)}
        summary["loop_seconds"], summary["env_steps"] = loop_seconds, env_steps
        save_text_atomic(json.dumps(summary, indent=2, default=str), run_dir / ".shards" / f"{shard}.json")
    return summary


def population_summary(exp: Experiment, members, results: list[dict], failed: dict[str, str], *, status: str,
                       batches: int, wall_time: float, env_steps_per_second, run_dir: Path,
                       report: bool = True) -> dict:
    """The summary of a population (or a study): every member's scalars and status, the members' own
    ``summary.json``, and per claim the aggregate over the members that ended; printed with ``report``."""
    base = members[0].cfg
    summary = {
        "experiment": exp.name,
        "status": status,
        "population": len(members),
        "batches": batches,
        "config": to_dict(base),
        "wall_time": wall_time,
        "env_steps_per_second": env_steps_per_second,
    }
    flat = [flat_scalars(variant_names(exp, res)) for res in results]
    summary["members"] = [{"name": m.name, "overrides": m.overrides,
                           "status": "failed" if m.name in failed else status, "scalars": sc}
                          | ({"error": failed[m.name]} if m.name in failed else {})
                          for m, sc in zip(members, flat, strict=True)]
    summary["members_done"] = sum(m.name not in failed for m in members) if status == "done" else 0
    summary["members_failed"] = {m.name: failed[m.name] for m in members if m.name in failed}
    done = [k for k, m in enumerate(members) if m.name not in failed]
    if status == "done" and done:
        for k in done:
            m, res, sc = members[k], results[k], flat[k]
            claims = exp.claims(m.cfg, res)
            own = {"experiment": exp.name, "status": status, "member": m.name, "config": to_dict(m.cfg),
                   "scalars": sc, "claims": [{"claim": c.claim, "measured": c.measured, "holds": c.holds,
                                              "status": c.status, "value": c.value} for c in claims]}
            own["variants"] = variant_names(exp, res)
            if exp.summarize is not None:
                own.update(exp.summarize(m.cfg, res))
            save_text_atomic(json.dumps(own, indent=2, default=str), run_dir / m.name / "summary.json")
            save_text_atomic(dumps(m.cfg), run_dir / m.name / "config.json")
        table = _claims_table(exp, [members[k] for k in done], [results[k] for k in done])
        summary["claims"] = table
        # every scalar over the members that ended: mean, standard deviation, min and max (the tables of a seed study)
        summary["over_members"] = {key: _aggregate([flat[k].get(key) for k in done])
                                   for key in sorted({key for k in done for key in flat[k]})}
        if report:
            what = "seeds" if all(set(m.overrides) == {"seed"} for m in members) else "members"
            print(f"\n{exp.name}: the paper's claims beside the measured values, over {len(done)} {what}"
                  + (f" ({len(failed)} failed, not counted)" if failed else ""))
            for line in _claim_lines(table, what):
                print(line)
    for name, why in summary["members_failed"].items():
        if report:
            print(f"  failed: {name}: {why}")
        m = next(m for m in members if m.name == name)
        (run_dir / m.name).mkdir(parents=True, exist_ok=True)
        own = {"experiment": exp.name, "status": "failed", "member": m.name, "error": why, "config": to_dict(m.cfg)}
        save_text_atomic(json.dumps(own, indent=2, default=str), run_dir / m.name / "summary.json")
        save_text_atomic(dumps(m.cfg), run_dir / m.name / "config.json")
    return summary
