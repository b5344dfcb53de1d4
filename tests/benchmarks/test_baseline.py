"""``python -m benchmarks --baseline REF``: REF's tree is laid out so that ``python -m train`` runs REF's own code in
either layout (the top-level packages of December 2026's early mains, or ``pitorch.train`` and ``pitorch.models``
of today's), the comparison alternates the sides and names a regression. No timing is asserted."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import __main__ as bench
from benchmarks import baseline

ROOT = Path(__file__).resolve().parents[2]
OLD_LAYOUT = "316b982"   # train/, models/ as top-level packages


def _has(ref: str) -> bool:
    try:
        baseline.resolve(ref)
        return True
    except baseline.BaselineError:
        return False


def _resolved(where: Path, *modules: str) -> list[str]:
    """The files ``modules`` are imported from by a Python process started in ``where`` (one process)."""
    code = "import importlib\n" + "".join(f"print(importlib.import_module({m!r}).__file__)\n" for m in modules)
    out = subprocess.run([sys.executable, "-c", code], cwd=where, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


def test_this_checkouts_layout_imports_its_own_files(tmp_path):
    where = baseline.lay_out(ROOT, tmp_path / "this")
    cases = (("pitorch.train.loop", "train/loop.py"), ("pitorch.models.forward", "models/forward.py"),
             ("pitorch.online", "pitorch/online.py"), ("train", "train/__init__.py"))
    got = _resolved(where, *(m for m, _ in cases))
    assert [Path(g).resolve() for g in got] == [(ROOT / path).resolve() for _, path in cases]
    # the swimmer run pins its torque motors where the tree has the field (the swimmer drives servos by default)
    assert "actuation" in baseline.known_fields(where, "swimmer")


@pytest.mark.skipif(not _has(OLD_LAYOUT), reason=f"{OLD_LAYOUT} is not in this clone's history")
def test_an_old_layouts_worktree_imports_its_own_files(tmp_path):
    worktree = tmp_path / "src"
    subprocess.run(["git", "worktree", "add", "--detach", "--force", str(worktree), OLD_LAYOUT], cwd=ROOT,
                   check=True, capture_output=True)
    try:
        where = baseline.lay_out(worktree, tmp_path / "ref")
        loop, forward = (Path(p).resolve() for p in _resolved(where, "train.loop", "models.forward"))
        assert loop == (worktree / "train" / "loop.py").resolve()
        assert forward == (worktree / "models" / "forward.py").resolve()
        fields = baseline.known_fields(where, "swimmer")        # before servos: nothing to pin, torques it is
        assert "lr" in fields and "actuation" not in fields
        run = baseline.TrainRun("tiny sweep", ("--experiment", "sweep", "--batch", "16", "--steps", "300"), "")
        counted = baseline.count_calls(where, run, tmp_path / "logs", steps="30")   # its own train.loop's Loop
        assert counted["steps"] == 60 and counted["torch"] > 10 and counted["python"] > 10
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=ROOT, capture_output=True)


def test_the_comparison_alternates_the_sides_and_names_a_regression(monkeypatch):
    calls = []
    rates = {"this": iter([90.0, 80.0, 100.0]), "ref": iter([100.0, 100.0, 100.0])}

    def fake_run(where, run, logdir, steps=None):
        side = where.name
        calls.append(side)
        return next(rates[side])

    def fake_count(where, run, logdir, steps=None):
        n = {"this": 300.0, "ref": 250.0}[where.name]
        return {"python": n, "c": 2 * n, "torch": 3 * n, "steps": int(steps)}

    monkeypatch.setattr(baseline, "run_once", fake_run)
    monkeypatch.setattr(baseline, "count_calls", fake_count)
    result = baseline.compare("HEAD", repeats=3, runs=[baseline.RUNS[0]], progress=lambda s: None)
    assert calls == ["this", "ref", "ref", "this", "this", "ref"]
    (row,) = result["rows"]
    assert row["ratio"] == pytest.approx(0.9) and row["regression"]
    assert row["calls"]["this"]["steps"] == int(baseline.COUNT_STEPS["sweep B=4096"])
    text = baseline.table(result)
    assert "REGRESSION" in text and f"regressions (below {baseline.REGRESSION:.2f}x of HEAD): sweep B=4096" in text
    assert "torch 900 / 750 (1.20x) c 600 / 500 (1.20x) python 300 / 250 (1.20x)" in text


def test_the_comparison_counts_instructions_when_asked(monkeypatch):
    monkeypatch.setattr(baseline, "run_once", lambda where, run, logdir, steps=None: 100.0)
    monkeypatch.setattr(baseline, "count_calls", lambda where, run, logdir, steps=None:
                        {"python": 1.0, "c": 1.0, "torch": 1.0, "steps": 1})
    seen = []

    def fake_instructions(where, run, logdir, steps=None):
        seen.append((where.name, steps))
        return {"instructions": {"this": 7.5e6, "ref": 8.0e6}[where.name], "steps": int(steps)}

    monkeypatch.setattr(baseline, "count_instructions", fake_instructions)
    plain = baseline.compare("HEAD", repeats=1, runs=[baseline.RUNS[0]], progress=lambda s: None)
    assert not seen and "instructions" not in baseline.table(plain)
    result = baseline.compare("HEAD", repeats=1, runs=[baseline.RUNS[0]], progress=lambda s: None, instructions=True)
    assert seen == [("this", baseline.COUNT_STEPS["sweep B=4096"]), ("ref", baseline.COUNT_STEPS["sweep B=4096"])]
    assert "  sweep B=4096       7,500,000 / 8,000,000 (0.938x)" in baseline.table(result)


def test_instructions_without_a_baseline_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        bench.main(["--baseline-instructions", "--no-write"])
    assert exc.value.code == 2
    assert "--baseline-instructions needs --baseline REF" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("PITORCH_TEST_VALGRIND") != "1",
                    reason="a run under valgrind (about 45 s): PITORCH_TEST_VALGRIND=1 runs it")
@pytest.mark.skipif(not baseline.can_count_instructions(), reason="valgrind's callgrind is not installed")
def test_the_instructions_of_a_real_run_are_counted_inside_the_loop(tmp_path):
    """A real ``python -m train`` process under callgrind (a tiny sweep, about 45 s, most of it importing torch
    under valgrind): only ``Loop.run`` is counted. A step of 16 worlds is a few million instructions; the start-up
    (importing torch alone is some five billion) counted too would make it a hundred million or more a step."""
    where = baseline.lay_out(ROOT, tmp_path / "this")
    run = baseline.TrainRun("tiny sweep", ("--experiment", "sweep", "--batch", "16", "--steps", "300"), "")
    got = baseline.count_instructions(where, run, tmp_path / "logs", steps="25")
    assert got["steps"] == 50   # two variants
    assert 1e5 < got["instructions"] < 3e7
    assert not list((tmp_path / "logs").glob("*/summary.json")) and not list((tmp_path / "logs").glob("callgrind*"))


def test_a_ref_that_names_no_commit_is_a_usage_error():
    with pytest.raises(SystemExit) as exc:
        bench.main(["--baseline", "no-such-ref-anywhere", "--no-write"])
    assert exc.value.code == 2


def test_one_run_reads_the_loops_env_steps_per_second_from_its_summary(tmp_path):
    """A real ``python -m train`` process from the laid-out tree (a tiny sweep): its rate, and its run removed."""
    where = baseline.lay_out(ROOT, tmp_path / "this")
    run = baseline.TrainRun("tiny sweep", ("--experiment", "sweep", "--batch", "16", "--steps", "300"), "")
    rate = baseline.run_once(where, run, tmp_path / "logs", steps="30")
    assert rate > 0
    assert not list((tmp_path / "logs").glob("*/summary.json"))


def test_a_failing_run_names_the_command_and_its_exit_status(tmp_path):
    where = baseline.lay_out(ROOT, tmp_path / "this")
    run = baseline.TrainRun("bad", ("--experiment", "no-such-experiment", "--steps", "3"), "")
    with pytest.raises(baseline.BaselineError, match=r"python -m train --experiment no-such-experiment .* \(exit 2\)"):
        baseline.run_once(where, run, tmp_path / "logs")


def test_the_calls_of_a_real_run_are_counted_inside_the_loop_and_the_same_twice(tmp_path):
    """A real ``python -m train`` process of the laid-out tree (a tiny sweep past its warm-up, so that its rule
    steps): calls counted only inside ``Loop.run``, per step, with both variants' steps, and the same numbers for
    the same run (they do not depend on the machine's load)."""
    where = baseline.lay_out(ROOT, tmp_path / "this")
    run = baseline.TrainRun("tiny sweep", ("--experiment", "sweep", "--batch", "16", "--steps", "300"), "")
    first = baseline.count_calls(where, run, tmp_path / "logs", steps="120")
    assert first["steps"] == 240                          # two variants of 120 steps
    assert first["python"] > 10 and first["c"] > 10 and first["torch"] > 10
    assert baseline.count_calls(where, run, tmp_path / "logs", steps="120") == first
    assert not list((tmp_path / "logs").glob("*/summary.json"))
