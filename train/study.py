"""Studies on Ray Tune: the members of ``--seeds``/``--grid`` split into shards, each shard one Tune trial
(a function trainable) that runs its members as one population (:func:`train.runner.run_population`).

``python -m train … --engine ray`` starts a local Ray instance (or joins the cluster of ``RAY_ADDRESS`` /
``--ray-address``), runs one trial per shard of ``--shard-size`` members with ``--cpus-per-trial`` /
``--gpus-per-trial``, and writes every member's directory, events and summary into the same
``runs/{experiment}__pop{P}__{timestamp}`` layout as a local population: Tune's own result folders (under
``.tune/`` in the run directory) are not where the results are. Each trial reports the means over its members
of the logged scalars to Tune at every ``log_every``. A trial whose worker dies is restarted by Tune
(``FailureConfig(max_failures=...)``) and resumes from its members' last checkpoints, so it ends with the
numbers of an uninterrupted study. The run directory must be on a filesystem that every node sees.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from pitorch.train.config import ConfigError, apply_overrides, to_dict
from pitorch.train.experiments import EXPERIMENTS

__all__ = ["require_ray", "run_study", "shards"]

MAX_FAILURES = 3
"""Restarts of a trial whose worker died (each resumes from the members' last checkpoints)."""


def require_ray():
    """Import Ray Tune or raise ConfigError naming the extra (exit status 2 at the CLI)."""
    try:
        import ray
        from ray import tune
    except ImportError:
        raise ConfigError("--engine ray needs Ray Tune, which is not installed: install the optional extra with "
                          "pip install 'pitorch[ray]'") from None
    return ray, tune


def shards(members, size: int) -> list[list]:
    """The members in order, in consecutive shards of ``size`` (the last may be smaller)."""
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ConfigError(f"--shard-size must be an integer >= 1, got {size!r}")
    return [members[i:i + size] for i in range(0, len(members), size)]


def _shard_name(k: int) -> str:
    return f"shard{k:03d}"


def _trainable(config):
    """One Tune trial: the members of one shard as one population, resumed from their checkpoints if a
    previous attempt of this trial left any; reports the members' mean scalars at every logging step."""
    import torch
    from ray import tune

    from pitorch.models.bodies.physics import limit_threads
    from pitorch.train.members import members_from_records
    from pitorch.train.runner import run_population

    config = config["shard"]
    torch.set_num_threads(max(1, int(config["threads"])))
    limit_threads(config["threads"])       # a shard's bodies take at most the trial's CPUs for their physics
    exp = EXPERIMENTS[config["experiment"]]
    base = apply_overrides(exp.config(), config["base"])
    members = members_from_records(base, config["members"])

    def report(step, rows):
        keys = set().union(*rows) - {"step"}
        means = {}
        for k in keys:
            vals = [r[k] for r in rows if k in r and isinstance(r[k], float)]
            if vals:
                means[k] = sum(vals) / len(vals)
        tune.report({"loop_step": step, "members": len(rows), **means})

    run_population(exp, members, config["run_dir"], resume=True, progress=False, shard=config["shard"],
                   on_log=report)


def run_study(exp, members, run_dir: str | Path, *, shard_size: int = 8, cpus_per_trial: float = 1,
              gpus_per_trial: float = 0, address: str | None = None, resume: bool = False, num_cpus: int | None = None,
              max_failures: int = MAX_FAILURES, verbose: int = 1) -> dict:
    """Run the members as Ray Tune trials of ``shard_size`` members each (module docstring); returns the study's
    summary (also ``run_dir/summary.json``), in the format of a local population's."""
    from pitorch.train.checkpoint import save_text_atomic
    from pitorch.train.config import dumps
    from pitorch.train.members import groups
    from pitorch.train.runner import population_summary

    ray, tune = require_ray()
    exp = EXPERIMENTS[exp] if isinstance(exp, str) else exp
    run_dir = Path(run_dir).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    if exp.build is None:
        raise ConfigError(f"experiment {exp.name!r} has no training loop (it is computed, not learned)")
    if cpus_per_trial <= 0 or gpus_per_trial < 0:
        raise ConfigError(f"--cpus-per-trial must be > 0 and --gpus-per-trial >= 0, got {cpus_per_trial}, "
                          f"{gpus_per_trial}")
    base = members[0].cfg
    save_text_atomic(dumps(base), run_dir / "config.json")
    parts = shards(members, shard_size)
    save_text_atomic(json.dumps({"experiment": exp.name, "engine": "ray", "shard_size": shard_size,
                                 "members": [{"name": m.name, "overrides": m.overrides} for m in members]},
                                indent=2, default=str), run_dir / "population.json")
    todo = []
    for k, part in enumerate(parts):
        done_file = run_dir / ".shards" / f"{_shard_name(k)}.json"
        if resume and done_file.exists():
            done = json.loads(done_file.read_text())
            if [m["name"] for m in done.get("members", [])] != [m.name for m in part]:
                raise ConfigError(f"the study in {str(run_dir)!r} had other members in {_shard_name(k)} (another "
                                  f"--shard-size or member list); resume it with its own, as recorded in "
                                  f"population.json")
            if done.get("status") == "done":
                continue   # a finished shard of a resumed study: its results are on disk
        todo.append({"experiment": exp.name, "base": to_dict(base), "run_dir": str(run_dir), "shard": _shard_name(k),
                     "threads": max(1, int(cpus_per_trial)),
                     "members": [{"name": m.name, "overrides": m.overrides} for m in part]})
    address = address or os.environ.get("RAY_ADDRESS")
    started = False
    t0 = time.perf_counter()
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:   # a local instance for this command: loopback only, no dashboard, stopped at the end
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False, configure_logging=False,
                     _node_ip_address="127.0.0.1")
        started = True
    try:
        if todo:
            trainable = tune.with_resources(_trainable, {"cpu": cpus_per_trial, "gpu": gpus_per_trial})
            tuner = tune.Tuner(trainable, param_space={"shard": tune.grid_search(todo)},
                               run_config=tune.RunConfig(storage_path=str(run_dir / ".tune"), name="trials",
                                                         verbose=verbose,
                                                         failure_config=tune.FailureConfig(max_failures=max_failures)))
            grid = tuner.fit()
            errors = {r.config["shard"]["shard"]: str(r.error) for r in grid if r.error is not None}
        else:
            errors = {}
    finally:
        if started:
            ray.shutdown()
    results, failed, statuses, loop_seconds, env_steps = [{} for _ in members], {}, [], 0.0, 0
    index = {m.name: k for k, m in enumerate(members)}
    for k in range(len(parts)):
        path = run_dir / ".shards" / f"{_shard_name(k)}.json"
        if not path.exists():
            statuses.append("failed")
            continue
        part = json.loads(path.read_text())
        statuses.append(part["status"])
        failed.update(part.get("members_failed", {}))
        for name, res in part.get("results", {}).items():
            results[index[name]] = res
        loop_seconds += part.get("loop_seconds", 0.0)
        env_steps += part.get("env_steps", 0)
    status = "done" if all(s == "done" for s in statuses) else "failed"
    for k, part in enumerate(parts):   # members of a trial that Tune gave up on
        if statuses[k] != "done":
            for m in part:
                failed.setdefault(m.name, f"its trial {_shard_name(k)} did not finish: "
                                          + errors.get(_shard_name(k), "no result"))
    # the study is done when every trial ended; members that did not end are counted as failed, with the reason
    summary = population_summary(exp, members, results, failed, status="done", batches=len(groups(members)),
                                 wall_time=time.perf_counter() - t0,
                                 env_steps_per_second=env_steps / loop_seconds if loop_seconds > 0 else None,
                                 run_dir=run_dir)
    summary["engine"], summary["shards"] = "ray", len(parts)
    summary["trials_status"] = status   # "failed" where a trial did not end (its members are in members_failed)
    save_text_atomic(json.dumps(summary, indent=2, default=str), run_dir / "summary.json")
    return summary
