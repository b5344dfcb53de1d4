"""The muscle and overactuated experiments through the program users run: populations equal their single runs, a
muscle world resumes bit for bit (the muscle lengths' running ranges included), a missing extra exits 2 naming
it, and DEP's drive survives overactuation where i.i.d. noise does not."""

from __future__ import annotations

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
    """Two members of the legs (DEP batched; each with its own bodies, seed and noise, the lengths' ranges stacked):
    every scalar equals its single run's to 1e-6."""
    from test_population import TOL, _compare

    pop, _, worst = _compare("myoleg", tmp_path, {"steps": 40, "batch": 1, "variants": "dep",
                                                  "log_every": 10, "warmup": 5}, seeds=(1, 2))
    assert pop["batches"] == 1
    assert worst <= TOL
    scalars = pop["members"][0]["scalars"]
    assert {"dep/world/joint_spread", "dep/world/effector_coverage", "dep/world/speed"} <= set(scalars)


@needs_myo
def test_a_muscle_world_resumes_bit_for_bit_from_its_state_dict():
    """The world's state (the bodies' integration state, the muscles' activations among it, and the lengths'
    running ranges) continues exactly: 20 steps, a checkpoint, 15 more; a fresh world loaded from the checkpoint
    senses the same 15 steps to the last bit (an uninterrupted loop's run is what tests/train/test_cli.py's
    resume tests check for every experiment)."""
    import torch

    from pitorch.models import GymWorld

    def world():
        return GymWorld("myoElbowPose1D6MRandom-v0", batch=2, seed=5, noise=0.05,
                        generator=torch.Generator().manual_seed(9))

    g = torch.Generator().manual_seed(0)
    actions = [2 * torch.rand(2, 6, dtype=torch.float64, generator=g) - 1 for _ in range(35)]
    a = world()
    a.reset()
    for u in actions[:20]:
        a.step(u)
    state = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in a.state_dict().items()}
    gen_state = a.generator.get_state()
    want = [a.step(u).clone() for u in actions[20:]]
    b = world()
    b.reset()
    b.load_state_dict(state)
    b.generator.set_state(gen_state)
    got = [b.step(u) for u in actions[20:]]
    for x, y in zip(got, want, strict=True):
        assert torch.equal(x, y)
    assert torch.equal(b.length_low, a.length_low) and torch.equal(b.length_high, a.length_high)
    assert b.joint_spread(10) == a.joint_spread(10)
    a.close()
    b.close()


def test_dep_survives_overactuation_where_uniform_noise_collapses(tmp_path):
    """k = 100 actuators per joint, 1000 steps: DEP's hand covers at least twice the cells of uniform noise's
    (the claim of the run); uniform noise at k = 100 covers at most half of what it covers at k = 1."""
    from pitorch.train.config import apply_overrides
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.members import make_members
    from pitorch.train.runner import run_population

    exp = EXPERIMENTS["overactuated"]
    cfg = apply_overrides(exp.config(), {"steps": 1000, "variants": "dep,uniform", "log_every": 500})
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


def test_render_learn_keeps_dep_learning_and_refuses_other_rules(tmp_path, capsys):
    """`python -m train.render RUN_DIR/dep --learn` drives the arm with DEP still learning (its C changes while it
    drives, so the frames keep moving); --learn on a floor exits 2 naming the variant."""
    import imageio.v3 as iio
    import numpy as np

    from pitorch.train.config import apply_overrides
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.runner import run_experiment

    exp = EXPERIMENTS["overactuated"]
    cfg = apply_overrides(exp.config(), {"steps": 100, "variants": "dep,uniform", "actuators_per_joint": 3})
    run_dir = tmp_path / "overactuated__1__1"
    run_experiment(exp, cfg, run_dir, progress=False)
    env = dict(os.environ, OMP_NUM_THREADS="1")      # the render in a process of its own: a fresh OpenGL context
    out = subprocess.run([sys.executable, "-m", "train.render", str(run_dir / "dep"), "--learn", "--steps", "40",
                          "--every", "4", "--size", "96x72", "--out", str(tmp_path / "dep.gif")], cwd=ROOT, env=env,
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    frames = iio.imread(tmp_path / "dep.gif")
    assert len(frames) >= 2 and np.abs(frames[-1].astype(int) - frames[0]).mean() > 0
    from pitorch.train.render import main

    assert main([str(run_dir / "uniform"), "--learn", "--steps", "2"]) == 2
    assert "--learn drives the dep variant only" in capsys.readouterr().err
