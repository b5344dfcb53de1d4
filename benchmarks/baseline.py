"""``python -m benchmarks --baseline REF``: the end-to-end runs of ``python -m train`` in this checkout and in a git
worktree of REF, alternating, with the ratio of their env-steps/s and any regression named.

A speed claim measured only against the main of the day hides a loss that began before it; this section measures
against a fixed earlier commit, in the same process environment, run after run. Each run is a fresh
``python -m train`` process (one torch thread) whose ``summary.json`` gives the loop's env-steps/s (the loop's own
time, without start-up and logging set-up). The runs alternate (this tree, REF, this tree, …), so a machine that
slows down or speeds up during the measurement slows both alike; the median of each side is reported.

Both layouts run: REF's tree is laid out in a temporary directory in which ``pitorch``, ``models``, ``train`` and
``benchmarks`` are links to the worktree's directories, and ``pitorch/models`` and ``pitorch/train`` links to its
``models/`` and ``train/`` (the installed names of the current layout, where ``train`` imports
``pitorch.train``). The processes run from that directory, so Python finds every package there, before any
installed copy.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

REGRESSION = 0.95
"""A run whose env-steps/s is below this fraction of REF's is named a regression in the report."""


@dataclass(frozen=True)
class TrainRun:
    name: str
    args: tuple[str, ...]
    what: str
    pins: tuple[tuple[str, str], ...] = ()
    """Config values set (``--set``) on a side whose experiment has the field, so that both sides run the same
    thing where a default changed after REF (a REF from before the field ran with that value)."""


RUNS = (
    TrainRun("sweep B=4096", ("--experiment", "sweep", "--batch", "4096", "--steps", "300"),
             "the linear sweep, 4 096 worlds, 300 steps"),
    TrainRun("swimmer tipi P=1", ("--experiment", "swimmer", "--steps", "3000", "--set", "variants=tipi"),
             "one TiPI swimmer on its torque motors (mujoco extra), 3 000 steps", pins=(("actuation", "torque"),)),
    TrainRun("tanh-chain tipi", ("--experiment", "tanh-chain", "--steps", "3000", "--set", "variants=tipi"),
             "TiPI on the tanh ring, 16 worlds, 3 000 steps"),
)
QUICK_STEPS = {"sweep B=4096": "100", "swimmer tipi P=1": "1000", "tanh-chain tipi": "1000"}


class BaselineError(RuntimeError):
    """REF cannot be checked out or run (named in the message)."""


def _git(*args: str, cwd: Path = ROOT) -> str:
    out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True)
    if out.returncode != 0:
        raise BaselineError(f"git {' '.join(args)} failed: {out.stderr.strip()}")
    return out.stdout.strip()


def resolve(ref: str) -> str:
    """The commit REF names (BaselineError if it names none)."""
    return _git("rev-parse", "--verify", "--quiet", f"{ref}^{{commit}}")


def lay_out(tree: Path, dest: Path) -> Path:
    """A directory from which ``python -m train`` runs ``tree``'s code in either layout (module docstring)."""
    dest.mkdir(parents=True, exist_ok=True)
    for name in ("models", "train", "benchmarks"):
        if (tree / name).is_dir():
            (dest / name).symlink_to(tree / name, target_is_directory=True)
    package = dest / "pitorch"
    package.mkdir()
    for entry in (tree / "pitorch").iterdir():
        (package / entry.name).symlink_to(entry, target_is_directory=entry.is_dir())
    for name in ("models", "train"):
        if (tree / name).is_dir() and not (package / name).exists():
            (package / name).symlink_to(tree / name, target_is_directory=True)
    return dest


def _env() -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
    env.pop("PYTHONPATH", None)
    return env


_FIELDS = """
import dataclasses, importlib, json, sys
for name in ("pitorch.train.experiments", "train.experiments"):
    try:
        experiments = importlib.import_module(name)
        break
    except ImportError:
        continue
print(json.dumps([f.name for f in dataclasses.fields(experiments.EXPERIMENTS[sys.argv[1]].config)]))
"""


@functools.cache
def known_fields(where: Path, experiment: str) -> frozenset[str]:
    """The config fields of ``experiment`` in the tree laid out at ``where`` (either layout), read by a Python process
    started there."""
    out = subprocess.run([sys.executable, "-c", _FIELDS, experiment], cwd=where, capture_output=True, text=True,
                         env=_env(), timeout=300)
    if out.returncode != 0:
        tail = out.stderr.strip().splitlines()[-1:] or ["no output"]
        raise BaselineError(f"the config fields of {experiment} cannot be read in {where}: {tail[0]}")
    return frozenset(json.loads(out.stdout.strip().splitlines()[-1]))


def run_once(where: Path, run: TrainRun, logdir: Path, steps: str | None = None) -> float:
    """env-steps/s of one ``python -m train`` process run from ``where``."""
    args = list(run.args)
    if steps is not None:
        args[args.index("--steps") + 1] = steps
    if run.pins:
        fields = known_fields(where, args[args.index("--experiment") + 1])
        for key, value in run.pins:
            if key in fields:
                args += ["--set", f"{key}={value}"]
    logdir.mkdir(parents=True, exist_ok=True)
    env = _env()
    out = subprocess.run([sys.executable, "-m", "train", *args, "--seed", "1", "--no-progress", "--logdir",
                          str(logdir)], cwd=where, capture_output=True, text=True, env=env, timeout=1800)
    if out.returncode != 0:
        tail = (out.stderr or out.stdout).strip().splitlines()[-3:]
        raise BaselineError(f"python -m train {' '.join(args)} failed in {where} (exit {out.returncode}): "
                            f"{' | '.join(tail)}")
    summaries = sorted(logdir.glob("*/summary.json"), key=lambda p: p.stat().st_mtime)
    if not summaries:
        raise BaselineError(f"python -m train {' '.join(args)} in {where} wrote no summary.json")
    rate = json.loads(summaries[-1].read_text()).get("env_steps_per_second")
    if not rate:
        raise BaselineError(f"{summaries[-1]} has no env_steps_per_second")
    shutil.rmtree(summaries[-1].parent)
    return float(rate)


def available(run: TrainRun) -> bool:
    if "swimmer" in run.args:
        try:
            import mujoco  # noqa: F401
        except ImportError:
            return False
    return True


def compare(ref: str, *, repeats: int = 3, quick: bool = False, runs=RUNS, progress=print) -> dict:
    """Alternate each run ``repeats`` times in this checkout and in REF's worktree; the medians, their ratio
    (this / REF) and whether it is a regression (ratio < :data:`REGRESSION`)."""
    commit = resolve(ref)
    rows = []
    with tempfile.TemporaryDirectory(prefix="pitorch-baseline-") as tmp:
        tmp = Path(tmp)
        worktree = tmp / "src"
        _git("worktree", "add", "--detach", "--force", str(worktree), commit)
        try:
            sides = {"this": lay_out(ROOT, tmp / "this"), "ref": lay_out(worktree, tmp / "ref")}
            for run in runs:
                if not available(run):
                    progress(f"  {run.name}: skipped (mujoco is not installed)")
                    continue
                steps = QUICK_STEPS.get(run.name) if quick else None
                rates = {"this": [], "ref": []}
                for k in range(repeats):
                    for side in ("this", "ref") if k % 2 == 0 else ("ref", "this"):
                        t0 = time.perf_counter()
                        rates[side].append(run_once(sides[side], run, tmp / "logs" / side, steps))
                        progress(f"  {run.name} [{side}] {rates[side][-1]:,.0f} env-steps/s "
                                 f"({time.perf_counter() - t0:.0f} s)")
                this, base = statistics.median(rates["this"]), statistics.median(rates["ref"])
                rows.append({"name": run.name, "what": run.what, "this": rates["this"], "ref": rates["ref"],
                             "ratio": this / base, "regression": this / base < REGRESSION})
        finally:
            _git("worktree", "remove", "--force", str(worktree))
    return {"ref": ref, "commit": commit, "head": resolve("HEAD"), "repeats": repeats, "rows": rows}


def table(result: dict) -> str:
    """The comparison as a text table, a regression named under it."""
    lines = [f"this checkout ({result['head'][:7]}) against {result['ref']} ({result['commit'][:7]}): median "
             f"env-steps/s of {result['repeats']} alternating runs each",
             f"  {'run':18s} {'this':>12s} {'ref':>12s} {'ratio':>7s}"]
    for r in result["rows"]:
        flag = "  REGRESSION" if r["regression"] else ""
        lines.append(f"  {r['name']:18s} {statistics.median(r['this']):12,.0f} {statistics.median(r['ref']):12,.0f} "
                     f"{r['ratio']:6.2f}x{flag}")
    bad = [r["name"] for r in result["rows"] if r["regression"]]
    lines.append(f"regressions (below {REGRESSION:.2f}x of {result['ref']}): {', '.join(bad)}" if bad
                 else f"no regression against {result['ref']}")
    return "\n".join(lines)
