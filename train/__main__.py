"""``python -m train``: run a self-organization experiment and watch it in TensorBoard.

Examples::

    python -m train                                  # the default experiment (sweep), under a minute
    python -m train --list
    python -m train --experiment resonance --set omega=0.8 --steps 3000
    python -m train --config my.toml --seed 3
    python -m train --resume runs/sweep__1__1765650000 --steps 4000
    python -m train --experiment sweep --seeds 1:16               # 16 learners as one batched program
    python -m train --experiment stationary --grid lr=0.01,0.02 --grid damping=0.05,0.1 --seeds 1:4
    python -m train --experiment swimmer --seeds 1:8 --engine ray --shard-size 4   # Ray Tune trials (pitorch[ray])
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import textwrap
from pathlib import Path

from pitorch.train.checkpoint import CheckpointError, experiment_of, read_summary
from pitorch.train.config import ConfigError, apply_overrides, describe, from_dict, load_toml, parse_set
from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.loop import STOP, WorldDivergedError
from pitorch.train.runner import make_run_dir, resolve_device, run_experiment, run_population

DEFAULT = "sweep"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # exit 2 with one paragraph, never a traceback
        self.exit(2, f"python -m train: error: {message}. See python -m train --help.\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m train", description=plain_text(__doc__),
                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--list", nargs="?", const="", default=None, metavar="EXPERIMENT",
                   help="list the experiments, then exit; with an experiment (--list swimmer, or --list --experiment "
                        "swimmer) its config fields")
    p.add_argument("--experiment", default=None, help=f"experiment name (default {DEFAULT}; see --list)")
    p.add_argument("--steps", type=int, default=None, help="total loop steps")
    p.add_argument("--seed", type=int, default=None, help="seed")
    p.add_argument("--batch", type=int, default=None, help="parallel worlds B")
    p.add_argument("--device", default=None, help="torch device (cpu, cuda)")
    p.add_argument("--logdir", default="runs", help="TensorBoard log root (default runs/)")
    p.add_argument("--config", default=None, help="TOML file of config fields")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="set any config field (repeatable)")
    p.add_argument("--resume", default=None, metavar="RUN_DIR",
                   help="continue RUN_DIR from its checkpoint with its own config, up to --steps. A --steps "
                        "beyond the run's budget keeps the learning-rate schedule as it was (the cosine ends "
                        "at the original budget, the extra steps run at lr_final * lr; recorded as "
                        "schedule_steps in the run's config.json)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: the loop's small matrices are fastest single-threaded; "
                        "see python -m benchmarks)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--population", type=int, default=None, metavar="P",
                   help="run P independent learners (seeds SEED .. SEED+P-1) as one batched program; each member "
                        "logs to its own sub-directory and summary.json aggregates the claims over them")
    p.add_argument("--seeds", default=None, metavar="SEEDS",
                   help="one member per seed: 1:16 (both ends included) or 1,4,9")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="one member per value (repeatable; grids and seeds combine into their product). Members "
                        "that differ only in per-member fields (seed, learning rates, damping, initial values, "
                        "world parameters: MEMBER_FIELDS of the config) run as one batched program; other "
                        "fields split the population into batches run one after another")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: the members in this process (default); ray: shards of --shard-size members as Ray "
                        "Tune trials (needs pip install 'pitorch[ray]'; RAY_ADDRESS or --ray-address for a cluster)")
    p.add_argument("--shard-size", type=int, default=8, help="members per Ray Tune trial (default 8)")
    p.add_argument("--cpus-per-trial", type=float, default=1.0, help="CPUs per Ray Tune trial (default 1)")
    p.add_argument("--gpus-per-trial", type=float, default=0.0, help="GPUs per Ray Tune trial (default 0)")
    p.add_argument("--ray-address", default=None, help="a Ray cluster's address (default: RAY_ADDRESS, else a local "
                                                       "Ray instance started and stopped by this command)")
    return p


def _fail(message: str) -> int:
    print("python -m train: error: " + textwrap.fill(message, width=110, break_long_words=False,
                                                      break_on_hyphens=False), file=sys.stderr)
    return 2


def _print_list(name: str | None) -> int:
    """The experiments, one line each; with ``name`` that experiment's config fields instead."""
    if not name:
        for key, exp in EXPERIMENTS.items():
            print(f"{key:12s} {exp.summary}")
        print("\nan experiment's config fields: python -m train --list EXPERIMENT (set them with --set key=value "
              "or in a --config TOML file)")
        return 0
    if name not in EXPERIMENTS:
        return _fail(f"unknown experiment {name!r}; valid experiments: {', '.join(EXPERIMENTS)}")
    exp = EXPERIMENTS[name]
    print(f"{name}: {exp.summary}\n\nconfig fields (set with --set key=value or in a --config TOML file):")
    print("\n".join(describe(exp.config)))
    return 0


def _finished(run_dir: Path, steps: int) -> bool:
    """Whether ``run_dir`` ended its run ("done" in its summary.json) at ``steps`` steps or more."""
    summary = read_summary(run_dir)
    return summary.get("status") == "done" and int(summary.get("config", {}).get("steps") or 0) >= steps > 0


def _handle_signal(signum, frame):
    STOP.set()


def plain_text(doc: str) -> str:
    """A module docstring as a terminal shows it: without reST's ``literal`` quotes and ``Examples::`` colons."""
    return doc.replace("``", "").replace("::\n", ":\n")


def main(argv=None) -> int:
    from pitorch.models.bodies import default_gl

    default_gl()   # before anything imports mujoco: offscreen rendering (the body clips) through EGL
    args = _parser().parse_args(argv)
    if args.list is not None:
        return _print_list(args.list or args.experiment)
    if args.threads < 1:
        return _fail(f"--threads must be >= 1, got {args.threads}")
    import torch

    torch.set_num_threads(args.threads)
    cli = {k: v for k, v in (("steps", args.steps), ("seed", args.seed), ("batch", args.batch),
                             ("device", args.device)) if v is not None}
    members = None
    try:
        if args.resume:
            run_dir = Path(args.resume)
            if not (run_dir / "config.json").exists():
                return _fail(f"--resume {args.resume!r} is not a run directory (no config.json in it)")
            name = experiment_of(run_dir)
            if name not in EXPERIMENTS:
                return _fail(f"cannot tell the experiment of {args.resume!r}: it has no run.json naming one of "
                             f"{', '.join(EXPERIMENTS)}, and its name is not {{experiment}}__{{seed}}__{{timestamp}}")
            exp = EXPERIMENTS[name]
            saved = run_dir / "config.json"
            try:
                cfg = from_dict(exp.config, json.loads(saved.read_text()))
            except json.JSONDecodeError as e:
                return _fail(f"{saved} is not a JSON config ({e})")
            except ConfigError as e:   # a field this version does not know, or a value it refuses
                return _fail(f"{saved} does not fit this version's {exp.name} config (a run of another version of "
                             f"pitorch?): {str(e).split('; valid keys')[0]}")
            if "steps" in cli and cli["steps"] != cfg.steps:
                # the learning-rate schedule keeps the span it was started with (see --help)
                keep = {"schedule_steps": cfg.schedule_steps or cfg.steps} if hasattr(cfg, "schedule_steps") else {}
                cfg = apply_overrides(cfg, {"steps": cli["steps"], **keep})
            if args.set or args.config:
                return _fail("--resume continues a run with its own config: --set and --config cannot be used with it")
            if args.population is not None or args.seeds or args.grid:
                return _fail("--resume continues a population with its own members: --population, --seeds and "
                             "--grid cannot be used with it")
            if (run_dir / "population.json").exists():
                from pitorch.train.members import members_from_records

                pop = json.loads((run_dir / "population.json").read_text())
                members = members_from_records(cfg, pop["members"])
                if pop.get("engine") == "ray":
                    if args.engine != "ray":
                        return _fail(f"{args.resume!r} is a Ray Tune study: resume it with --engine ray")
                    args.shard_size = pop["shard_size"]
            elif args.engine == "ray":
                return _fail(f"--engine ray resumes a study; {args.resume!r} is a single run")
            if args.engine != "ray" and _finished(run_dir, cfg.steps):   # a study checks its shards itself
                print(f"{run_dir} is finished ({cfg.steps} steps): nothing to resume, nothing changed (its "
                      f"summary: {run_dir / 'summary.json'}; give a larger --steps to run on)")
                return 0
        else:
            name = args.experiment or DEFAULT
            if name not in EXPERIMENTS:
                return _fail(f"unknown experiment {name!r}; valid experiments: {', '.join(EXPERIMENTS)}")
            exp = EXPERIMENTS[name]
            cfg = exp.config()
            if args.config:
                cfg = apply_overrides(cfg, load_toml(args.config))
            cfg = apply_overrides(cfg, parse_set(args.set))
            cfg = apply_overrides(cfg, cli)
            exp.variants(cfg)  # validates variant selections
            exp.check_requirements()
            if exp.preflight is not None:
                exp.preflight(cfg)
            resolve_device(cfg.device)
            if args.engine == "ray":
                from pitorch.train.study import require_ray

                require_ray()
                if args.population is None and not args.seeds and not args.grid:
                    return _fail("--engine ray runs a study: give its members with --population, --seeds or --grid")
            if args.population is not None or args.seeds or args.grid:
                from pitorch.train.members import make_members, parse_grid, parse_seeds

                if exp.build is None:
                    return _fail(f"--population, --seeds and --grid need an experiment with a training loop; "
                                 f"{name!r} is computed, not learned")
                members = make_members(cfg, population=args.population,
                                       seeds=parse_seeds(args.seeds) if args.seeds else None,
                                       grid=parse_grid(args.grid))
                if exp.preflight is not None:        # a grid may give a member a body the base config has not
                    for member in members:
                        exp.preflight(member.cfg)
                run_dir = make_run_dir(args.logdir, name, f"pop{len(members)}")
            else:
                run_dir = make_run_dir(args.logdir, name, cfg.seed)
    except ConfigError as exc:
        return _fail(str(exc))
    print(f"{exp.name}: logging to {run_dir}\n  watch it with: {tensorboard_command()} --logdir {run_dir.parent}")
    old = {s: signal.signal(s, _handle_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        if members is not None and args.engine == "ray":
            from pitorch.train.study import run_study

            summary = run_study(exp, members, run_dir, shard_size=args.shard_size, cpus_per_trial=args.cpus_per_trial,
                                gpus_per_trial=args.gpus_per_trial, address=args.ray_address, resume=bool(args.resume))
        elif members is not None:
            summary = run_population(exp, members, run_dir, resume=bool(args.resume), progress=not args.no_progress)
        else:
            summary = run_experiment(exp, cfg, run_dir, resume=bool(args.resume), progress=not args.no_progress)
    except WorldDivergedError as exc:
        print(f"python -m train: stopped: {exc}", file=sys.stderr)
        return 1
    except (ConfigError, CheckpointError) as exc:
        return _fail(str(exc))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if summary.get("members_failed") and not summary.get("members_done"):
        print(f"python -m train: stopped: every member failed ({run_dir / 'summary.json'})", file=sys.stderr)
        return 1
    if summary["status"] != "done":
        print(f"\ninterrupted at a step boundary; checkpoint and logs are in {run_dir}\n"
              f"  continue with: python -m train --resume {run_dir}")
        return 130
    print(f"\nsummary: {run_dir / 'summary.json'}  ({summary['wall_time']:.1f} s, "
          f"{summary['env_steps_per_second'] or 0:.0f} env-steps/s)\n"
          f"  {tensorboard_command()} --logdir {run_dir.parent}")
    return 0


def tensorboard_command() -> str:
    """How to start TensorBoard from here: the ``tensorboard`` beside this Python (a virtual environment's, which
    need not be on PATH), relative to the working directory where it lies below it; plain ``tensorboard``
    otherwise."""
    beside = Path(sys.executable).with_name("tensorboard")
    if not beside.exists():
        return "tensorboard"
    try:
        return str(beside.relative_to(Path.cwd()))
    except ValueError:
        return str(beside)


def cli() -> None:
    """The ``pitorch-train`` command (and ``python -m train``, ``python -m pitorch.train``): :func:`main` with its
    exit status."""
    try:
        sys.exit(main())
    except BrokenPipeError:   # `python -m train --list | head`: the reader left; no traceback for it
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(0)


if __name__ == "__main__":
    cli()
