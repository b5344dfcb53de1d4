"""The muscle and overactuated experiments through the program users run: populations equal their single runs, a
killed run resumes bit for bit (the muscle lengths' running ranges included), a missing extra exits 2 naming it,
and DEP's drive survives overactuation where i.i.d. noise does not."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("gymnasium")
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    HAVE_MYO = __import__("importlib").util.find_spec("myosuite") is not None
needs_myo = pytest.mark.skipif(not HAVE_MYO, reason="needs the myo extra (MyoSuite)")

ROOT = Path(__file__).resolve().parents[2]


def test_missing_myo_extra_exits_2_naming_it(monkeypatch, capsys, tmp_path):
    from pitorch.train.__main__ import main

    monkeypatch.setitem(sys.modules, "myosuite", None)
    assert main(["--experiment", "myoarm", "--logdir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "pip install 'pitorch[myo]'" in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())


def test_an_unknown_effector_exits_2_naming_it(capsys, tmp_path):
    from pitorch.train.__main__ import main

    assert main(["--experiment", "overactuated", "--set", "effector=elbow_tip", "--logdir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "effector 'elbow_tip' is not a site" in err and "hand" in err
    assert not any(tmp_path.iterdir())


@needs_myo
def test_muscle_members_equal_their_single_runs(tmp_path):
    """Two members of the legs (DEP, TiPI and the pink floor batched; each with its own bodies, seed and noise):
    every scalar equals its single run's to 1e-6."""
    from test_population import TOL, _compare

    pop, _, worst = _compare("myoleg", tmp_path, {"steps": 60, "batch": 2, "variants": "dep,tipi,pink",
                                                  "log_every": 10, "warmup": 5}, seeds=(1, 2))
    assert pop["batches"] == 1
    assert worst <= TOL


@needs_myo
@pytest.mark.slow
def test_muscle_resume_is_bit_identical(tmp_path):
    """Killed after step 35 (past the checkpoint at step 20) and resumed: the checkpoint restores the bodies'
    integration state (the muscles' activations among it) and the lengths' running ranges."""
    args = [sys.executable, "-W", "ignore", "-m", "train", "--experiment", "myohand", "--steps", "60", "--batch", "2",
            "--no-progress", "--set", "variants=dep", "--set", "warmup=5", "--set", "log_every=5",
            "--set", "checkpoint_every=20"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    subprocess.run(args + ["--logdir", str(tmp_path / "full")], cwd=ROOT, env=env, check=True, capture_output=True)
    cut = subprocess.run(args + ["--logdir", str(tmp_path / "cut")], cwd=ROOT, capture_output=True,
                         env=dict(env, PITORCH_FAULT="SIGKILL@35"))
    assert cut.returncode == -9, cut.stderr
    (full_dir,) = (tmp_path / "full").iterdir()
    (cut_dir,) = (tmp_path / "cut").iterdir()
    subprocess.run([sys.executable, "-W", "ignore", "-m", "train", "--resume", str(cut_dir), "--no-progress"],
                   cwd=ROOT, env=env, check=True, capture_output=True)
    a = [json.loads(x) for x in (full_dir / "metrics.jsonl").read_text().splitlines()]
    b = [json.loads(x) for x in (cut_dir / "metrics.jsonl").read_text().splitlines()]
    assert a == b
    assert "world/joint_spread" in a[-1] and "world/effector_coverage" in a[-1]


def test_dep_survives_overactuation_where_uniform_noise_collapses(tmp_path):
    """k = 100 actuators per joint, 1500 steps: DEP's hand covers at least twice the cells of uniform noise's
    (the claim of the run); uniform noise at k = 100 covers at most half of what it covers at k = 1."""
    from pitorch.train.config import apply_overrides
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.members import make_members
    from pitorch.train.runner import run_population

    exp = EXPERIMENTS["overactuated"]
    cfg = apply_overrides(exp.config(), {"steps": 1500, "variants": "dep,uniform", "log_every": 500})
    members = make_members(cfg, seeds=[1], grid={"actuators_per_joint": ["1", "100"]})
    pop = run_population(exp, members, tmp_path / "pop", progress=False)
    assert pop["status"] == "done"
    by_k = {m.cfg.actuators_per_joint: row["scalars"] for m, row in zip(members, pop["members"], strict=True)}
    dep, uniform = (by_k[100][f"{v}/world/effector_coverage"] for v in ("dep", "uniform"))
    assert dep >= 2 * uniform
    assert uniform <= 0.5 * by_k[1]["uniform/world/effector_coverage"]
    assert dep >= 0.5 * by_k[1]["dep/world/effector_coverage"]
    claims = {c["claim"]: c for c in pop["claims"]}
    (effector,) = [c for name, c in claims.items() if name.startswith("DEP moves its hand")]
    assert effector["holds"] >= 1
