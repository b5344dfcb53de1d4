"""``python -m benchmarks --baseline REF``: the end-to-end runs of ``python -m train`` in this checkout and in a git
worktree of REF, alternating, with the ratio of their env-steps/s and any regression named, and the function calls
per loop step of each side (:func:`count_calls`), which the machine's load does not move; with
``--baseline-instructions``, the machine instructions per loop step too (:func:`count_instructions`, valgrind).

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
COUNT_STEPS = {"sweep B=4096": "300", "swimmer tipi P=1": "600", "tanh-chain tipi": "600"}
"""Steps of the runs whose calls are counted (:func:`count_calls`): past each experiment's warm-up, so that its rule
steps are counted too."""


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


def _args(where: Path, run: TrainRun, steps: str | None) -> list[str]:
    """The run's ``python -m train`` arguments in the tree laid out at ``where``: ``steps`` in place of its own,
    its pins where that tree's experiment has the field."""
    args = list(run.args)
    if steps is not None:
        args[args.index("--steps") + 1] = steps
    if run.pins:
        fields = known_fields(where, args[args.index("--experiment") + 1])
        for key, value in run.pins:
            if key in fields:
                args += ["--set", f"{key}={value}"]
    return args


def run_once(where: Path, run: TrainRun, logdir: Path, steps: str | None = None) -> float:
    """env-steps/s of one ``python -m train`` process run from ``where``."""
    args = _args(where, run, steps)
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


_LOOP_MODULE = """
import importlib, runpy, sys
from pathlib import Path

# the loop module that this tree's CLI uses: pitorch.train.loop in today's layout, train.loop (relative imports of
# the top-level train package) in the early one; the laid-out tree can import both, as two copies
main = Path("train/__main__.py").read_text()
loop_module = importlib.import_module("pitorch.train.loop" if "pitorch.train." in main else "train.loop")
run, steps = loop_module.Loop.run, [0]
"""

_RUN_TRAIN = """
loop_module.Loop.run = counted   # python -m train with the arguments after the snippet's own (sys.argv[1])
sys.argv = ["train", *sys.argv[2:]]
try:
    runpy.run_module("train", run_name="__main__", alter_sys=True)
except SystemExit as exc:
    if exc.code not in (0, None):
        raise
"""

_COUNT = _LOOP_MODULE + """
import json

from torch.overrides import TorchFunctionMode

counts = {"call": 0, "c_call": 0, "torch": 0}


def hook(frame, event, arg):
    if event == "call" or event == "c_call":
        counts[event] += 1


class Torch(TorchFunctionMode):   # torch's functions, tensor methods, operators and indexing; not property reads
    def __torch_function__(self, func, types, args=(), kwargs=None):
        if getattr(func, "__name__", "") != "__get__":
            counts["torch"] += 1
        return func(*args, **(kwargs or {}))


WHAT = sys.argv[1]   # "profile": Python and C calls; "torch": torch's operations (one process each, unmixed)


def counted(self, total_steps, *args, **kwargs):
    start = self.global_step
    if WHAT == "profile":
        sys.setprofile(hook)
    mode = Torch() if WHAT == "torch" else None
    try:
        if mode is not None:
            mode.__enter__()
        return run(self, total_steps, *args, **kwargs)
    finally:
        sys.setprofile(None)
        if mode is not None:
            mode.__exit__(None, None, None)
        steps[0] += self.global_step - start
""" + _RUN_TRAIN + """
print("CALLS " + json.dumps({"python": counts["call"], "c": counts["c_call"], "torch": counts["torch"],
                            "steps": steps[0]}))
"""


def count_calls(where: Path, run: TrainRun, logdir: Path, steps: str | None = None) -> dict:
    """The calls per loop step of one ``python -m train`` run from ``where``, counted inside ``Loop.run`` only:
    ``python``, the Python functions entered, and ``c``, the C functions called by name (torch's and NumPy's
    functions and methods, builtins), both by a profile hook (``sys.setprofile``); ``torch``, torch's functions,
    tensor methods, operators and indexing, by a ``TorchFunctionMode`` (property reads such as ``.mT`` left out), in
    a second process, so that neither count sees the other's machinery.
    NumPy's operators and indexing are seen by neither. Each is divided by the steps run. Unlike env-steps/s, the
    counts do not depend on what else the machine is doing, so a loop that does more work per step shows it even
    where the timings' spread hides it; they are not a time (a call of a 4 096-row product counts one, as does a
    shape test). The hooks cost several times the run's own time: ``steps`` keeps it short."""
    args = _args(where, run, steps)
    logdir.mkdir(parents=True, exist_ok=True)
    got = {}
    for what in ("profile", "torch"):
        out = subprocess.run([sys.executable, "-c", _COUNT, what, *args, "--seed", "1", "--no-progress", "--logdir",
                              str(logdir)], cwd=where, capture_output=True, text=True, env=_env(), timeout=1800)
        line = next((x for x in out.stdout.splitlines() if x.startswith("CALLS ")), None)
        if out.returncode != 0 or line is None:
            tail = (out.stderr or out.stdout).strip().splitlines()[-3:]
            raise BaselineError(f"counting the calls of python -m train {' '.join(args)} failed in {where} (exit "
                                f"{out.returncode}): {' | '.join(tail)}")
        counts = json.loads(line[len("CALLS "):])
        if what == "profile":
            got.update(python=counts["python"], c=counts["c"], steps=counts["steps"])
        else:
            got["torch"] = counts["torch"]
        for summary in logdir.glob("*/summary.json"):
            shutil.rmtree(summary.parent)
    n = max(got["steps"], 1)
    return {"python": got["python"] / n, "c": got["c"] / n, "torch": got["torch"] / n, "steps": got["steps"]}


_INSTRUCTIONS = _LOOP_MODULE + """
import os, subprocess, time


def toggle(state):   # callgrind's instrumentation on or off in this process; it answers between two blocks of code
    ask = subprocess.Popen(["callgrind_control", "-i", state, str(os.getpid())], stdout=subprocess.DEVNULL)
    while ask.poll() is None:
        time.sleep(0.002)


def counted(self, total_steps, *args, **kwargs):
    start = self.global_step
    toggle("on")
    try:
        return run(self, total_steps, *args, **kwargs)
    finally:
        toggle("off")
        steps[0] += self.global_step - start
""" + _RUN_TRAIN + """
print(f"STEPS {steps[0]}")
"""


def can_count_instructions() -> bool:
    """Whether valgrind's callgrind (and its ``callgrind_control``) are on the PATH."""
    return shutil.which("valgrind") is not None and shutil.which("callgrind_control") is not None


def count_instructions(where: Path, run: TrainRun, logdir: Path, steps: str | None = None) -> dict:
    """The machine instructions per loop step of one ``python -m train`` run from ``where``, executed inside
    ``Loop.run`` only (valgrind's callgrind, its instrumentation switched on when the loop starts and off when it
    returns; start-up, imports and the end-of-run figures are not counted). Every instruction of the process
    counts, torch's kernels, NumPy's and the interpreter's alike, so that, unlike the calls of :func:`count_calls`,
    the count weighs a 4 096-row product by its work; and, unlike a time, it does not depend on what else the
    machine is doing (two runs of one tree agree to a fraction of a percent). It is not a time either: a cache
    miss counts as nothing. The run is about fifty times slower under callgrind: ``steps`` keeps it short, and a
    body's end-of-run clip (outside the loop) is not rendered."""
    if not can_count_instructions():
        raise BaselineError("counting instructions needs valgrind (callgrind and callgrind_control) on the PATH")
    args = _args(where, run, steps)
    if "clip_steps" in known_fields(where, args[args.index("--experiment") + 1]):
        args += ["--set", "clip_steps=0"]   # a body's end-of-run clip: outside the loop, minutes under callgrind
    logdir.mkdir(parents=True, exist_ok=True)
    profile = logdir / "callgrind.out"
    out = subprocess.run(["valgrind", "--tool=callgrind", "--instr-atstart=no", f"--callgrind-out-file={profile}",
                          sys.executable, "-c", _INSTRUCTIONS, "instructions", *args, "--seed", "1", "--no-progress",
                          "--logdir", str(logdir)], cwd=where, capture_output=True, text=True, env=_env(), timeout=3600)
    line = next((x for x in out.stdout.splitlines() if x.startswith("STEPS ")), None)
    total = next((x.split(":")[-1] for x in out.stderr.splitlines() if "Collected :" in x), None)
    if out.returncode != 0 or line is None or total is None:
        tail = (out.stderr or out.stdout).strip().splitlines()[-3:]
        raise BaselineError(f"counting the instructions of python -m train {' '.join(args)} failed in {where} "
                            f"(exit {out.returncode}): {' | '.join(tail)}")
    for summary in logdir.glob("*/summary.json"):
        shutil.rmtree(summary.parent)
    profile.unlink(missing_ok=True)
    n = int(line.split()[1])
    return {"instructions": int(total.replace(",", "").strip()) / max(n, 1), "steps": n}


def available(run: TrainRun) -> bool:
    if "swimmer" in run.args:
        try:
            import mujoco  # noqa: F401
        except ImportError:
            return False
    return True


def compare(ref: str, *, repeats: int = 3, quick: bool = False, runs=RUNS, progress=print,
            instructions: bool = False) -> dict:
    """Alternate each run ``repeats`` times in this checkout and in REF's worktree; the medians, their ratio
    (this / REF) and whether it is a regression (ratio < :data:`REGRESSION`). With ``instructions``, each side's
    instructions per loop step too (:func:`count_instructions`, one run each)."""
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
                calls = {side: count_calls(sides[side], run, tmp / "logs" / side, COUNT_STEPS.get(run.name))
                         for side in ("this", "ref")}
                progress(f"  {run.name}: calls per step, torch {calls['this']['torch']:.0f} [this], "
                         f"{calls['ref']['torch']:.0f} [ref]")
                if instructions:
                    for side in ("this", "ref"):
                        calls[side]["instructions"] = count_instructions(
                            sides[side], run, tmp / "logs" / side, COUNT_STEPS.get(run.name))["instructions"]
                    progress(f"  {run.name}: instructions per step {calls['this']['instructions']:,.0f} [this], "
                             f"{calls['ref']['instructions']:,.0f} [ref]")
                rows.append({"name": run.name, "what": run.what, "this": rates["this"], "ref": rates["ref"],
                             "ratio": this / base, "regression": this / base < REGRESSION, "calls": calls})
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
    counted = [r for r in result["rows"] if "calls" in r]
    if counted:
        lines.append("calls per loop step, this / ref (counted inside Loop.run, not timed): torch operations, C "
                     "functions by name, Python functions")
        for r in counted:
            t, b = r["calls"]["this"], r["calls"]["ref"]
            lines.append(f"  {r['name']:18s}" + "".join(f" {key} {t[key]:.0f} / {b[key]:.0f} "
                                                        f"({t[key] / max(b[key], 1e-9):.2f}x)"
                                                        for key in ("torch", "c", "python")))
        measured = [r for r in counted if "instructions" in r["calls"]["this"]]
        if measured:
            lines.append("machine instructions per loop step, this / ref (callgrind, inside Loop.run)")
            for r in measured:
                t, b = r["calls"]["this"]["instructions"], r["calls"]["ref"]["instructions"]
                lines.append(f"  {r['name']:18s} {t:,.0f} / {b:,.0f} ({t / b:.3f}x)")
    bad = [r["name"] for r in result["rows"] if r["regression"]]
    lines.append(f"regressions (below {REGRESSION:.2f}x of {result['ref']}): {', '.join(bad)}" if bad
                 else f"no regression against {result['ref']}")
    return "\n".join(lines)
