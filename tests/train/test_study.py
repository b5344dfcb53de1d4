"""Studies on Ray Tune (``--engine ray``): a study of 2 shards x 2 members equals the local population member by
member; a trial whose worker is SIGKILLed is restarted by Tune and ends with the uninterrupted numbers; a
resumed study runs only its unfinished shards; without the extra the CLI names it. Each study starts its own
local Ray instance (2 CPUs, no dashboard, loopback)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
STUDY = ["--experiment", "sweep", "--seeds", "1:4", "--steps", "200", "--no-progress", "--set", "variants=phi",
         "--set", "checkpoint_every=100"]


def run_train(*args, env_extra=None):
    env = dict(os.environ, OMP_NUM_THREADS="1", **(env_extra or {}))
    env.pop("RAY_ADDRESS", None)
    return subprocess.run([sys.executable, "-m", "train", *args], cwd=ROOT, capture_output=True, text=True,
                          env=env, timeout=600)


def only(path: Path) -> Path:
    (d,) = [p for p in path.iterdir() if p.is_dir()]
    return d


@pytest.fixture(scope="session")
def local_population(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("local")
    out = run_train(*STUDY, "--logdir", str(logdir))
    assert out.returncode == 0, out.stderr
    return only(logdir)


def _members(run_dir: Path) -> dict:
    return {m["name"]: m for m in json.loads((run_dir / "summary.json").read_text())["members"]}


@pytest.fixture(scope="session")
def killed_study(local_population, tmp_path_factory):
    """A study of 2 shards x 2 members, one of whose workers is SIGKILLed at loop step 150 (after its checkpoint at
    100; PITORCH_FAULT_ONCE: only once): Tune restarts the trial, which resumes from the members' checkpoints.
    One Ray study serves the three tests below (each start of a local Ray instance costs half a minute of CPU):
    session-scoped, so that an xdist worker makes it at most once (a module fixture is made again each time a
    worker comes back to its module)."""
    pytest.importorskip("ray")
    tmp = tmp_path_factory.mktemp("study")
    marker = tmp / "fault-fired"
    out = run_train(*STUDY, "--engine", "ray", "--shard-size", "2", "--logdir", str(tmp / "runs"),
                    env_extra={"PITORCH_FAULT": "SIGKILL@150", "PITORCH_FAULT_ONCE": str(marker)})
    assert out.returncode == 0, out.stderr[-3000:]
    assert marker.exists(), "the fault never fired"
    return only(tmp / "runs"), out


@pytest.mark.slow
def test_study_equals_local_population(local_population, killed_study):
    run_dir, out = killed_study
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["engine"] == "ray" and summary["shards"] == 2 and summary["members_done"] == 4
    local = _members(local_population)
    for name, m in _members(run_dir).items():
        assert m["status"] == "done"
        for k, v in local[name]["scalars"].items():
            assert abs(m["scalars"][k] - v) <= 1e-6 * max(1.0, abs(v)), (name, k)
        # the member's own files, in the local layout (not in Tune's result folders)
        assert (run_dir / name / "metrics.jsonl").exists() and list((run_dir / name).glob("events.out.tfevents.*"))
    assert "over 4 seeds" in out.stdout


@pytest.mark.slow
def test_killed_trial_is_restarted_and_ends_with_the_same_numbers(local_population, killed_study):
    """Every member's metrics.jsonl of the study whose worker was killed equals the uninterrupted local
    population's, line for line."""
    run_dir, _ = killed_study
    for name in _members(run_dir):
        a = (local_population / name / "metrics.jsonl").read_text()
        b = (run_dir / name / "metrics.jsonl").read_text()
        assert a == b, name


@pytest.mark.slow
def test_resumed_study_runs_only_its_unfinished_shards(local_population, killed_study, tmp_path):
    import shutil

    run_dir = tmp_path / "study"
    shutil.copytree(killed_study[0], run_dir)
    finished = run_dir / ".shards" / "shard000.json"
    unfinished = run_dir / ".shards" / "shard001.json"
    stamp = finished.stat().st_mtime_ns
    unfinished.unlink()   # as if the study had been stopped before its second trial ended
    again = run_train("--resume", str(run_dir), "--engine", "ray", "--no-progress")
    assert again.returncode == 0, again.stderr[-3000:]
    assert finished.stat().st_mtime_ns == stamp and unfinished.exists()
    local = _members(local_population)
    for name, m in _members(run_dir).items():
        assert m["scalars"] == pytest.approx(local[name]["scalars"], rel=1e-6, abs=1e-6), name


def test_missing_ray_names_the_extra(tmp_path):
    fake = tmp_path / "fake"
    (fake / "ray").mkdir(parents=True)
    (fake / "ray" / "__init__.py").write_text("raise ImportError('no ray here')\n")
    env = {"PYTHONPATH": str(fake) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = run_train(*STUDY, "--engine", "ray", "--logdir", str(tmp_path / "runs"), env_extra=env)
    assert out.returncode == 2
    assert "pip install 'pitorch[ray]'" in " ".join(out.stderr.split())   # the message is wrapped
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_ray_needs_members(tmp_path):
    pytest.importorskip("ray")
    out = run_train("--experiment", "sweep", "--engine", "ray", "--logdir", str(tmp_path))
    assert out.returncode == 2 and "--population, --seeds or --grid" in out.stderr


def test_resume_with_other_shards_is_refused(tmp_path):
    """A finished shard file records its members: resuming with another shard size (or member list) is a
    ConfigError, raised before any Ray instance starts."""
    pytest.importorskip("ray")
    from pitorch.train.config import ConfigError, apply_overrides
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.members import make_members
    from pitorch.train.study import run_study

    cfg = apply_overrides(EXPERIMENTS["sweep"].config(), {"steps": 20})
    members = make_members(cfg, seeds=[1, 2, 3, 4])
    (tmp_path / ".shards").mkdir()
    (tmp_path / ".shards" / "shard000.json").write_text(json.dumps(
        {"status": "done", "members": [{"name": "seed=1"}, {"name": "seed=2"}]}))
    with pytest.raises(ConfigError, match="other members in shard000"):
        run_study("sweep", members, tmp_path, shard_size=4, resume=True)
