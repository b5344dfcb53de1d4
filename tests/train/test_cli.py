"""`python -m train` end to end: every experiment, the TensorBoard tag contract, claims at default budgets,
resume after SIGINT / SIGKILL equals an uninterrupted run, determinism, and the CLI's exit status 2."""

import json
import math
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import run_train
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.tensorboard import TAGS

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--steps", "40", "--batch", "4", "--no-progress", "--set", "warmup=5", "--set", "histogram_every=10",
        "--set", "checkpoint_every=20"]


def run_main(capsys, *args):
    """``python -m train`` in this process (no interpreter start-up and imports, seconds per run): its exit status
    must be 0; returns its captured output (``.out``, ``.err``)."""
    from pitorch.train.__main__ import main

    capsys.readouterr()
    code = main(list(args))
    out = capsys.readouterr()
    assert code == 0, out.err[-3000:]
    return out


def only_run_dir(logdir: Path) -> Path:
    dirs = [p for p in logdir.iterdir() if p.is_dir()]
    assert len(dirs) == 1, dirs
    return dirs[0]


def event_tags(directory: Path) -> dict:
    acc = EventAccumulator(str(directory), size_guidance={"scalars": 0, "histograms": 0, "images": 0})
    acc.Reload()
    return acc.Tags()


def variant_dirs(run_dir: Path) -> list[Path]:
    subs = [p for p in run_dir.iterdir() if p.is_dir()]
    return subs or [run_dir]


BODIES = ("swimmer", "halfcheetah", "hopper", "ant", "humanoid", "overactuated")
# every kind of variant on some body, a rule and a floor on each (each variant of a body costs seconds)
BODY_VARIANTS = {"swimmer": "tipi,sox,colored,random", "halfcheetah": "dep,initial,uniform", "hopper": "sox,uniform",
                 "ant": "dep,colored", "humanoid": "dep,uniform", "overactuated": "tipi,pink"}
# the humanoid runs on servos (torques are its default, as the ant's, which runs on them here; the swimmer, the
# cheetah and the hopper run on their default servos): the actuation through the CLI, the clip and the floor on
# the servos of a free-torso body
BODY_SETS = {"humanoid": ("--set", "actuation=servo")}
# the bodies with a fixed base (no speed, no ground coverage) and a named effector; they log the joint spread
EFFECTOR_BODIES = ("overactuated",)


# the MyoSuite bodies run the body experiments' code with muscle sensors: tests/train/test_muscle_experiments.py
# runs the legs through the runner (a population against its single runs), tests/models/test_muscles.py makes each
# default body; here the overactuated arm stands for the bodies with a fixed base and an effector
@pytest.mark.parametrize("name", [n for n in EXPERIMENTS if n not in ("landscape", "myoarm", "myoleg", "myohand")])
def test_each_experiment_end_to_end(name, tmp_path, capsys):
    args = ["--experiment", name, "--logdir", str(tmp_path), *TINY]
    if name in BODIES:   # a process of its own: the clip needs a fresh OpenGL context
        out = run_train(*args, "--set", "clip_steps=8", "--set", f"variants={BODY_VARIANTS[name]}",
                        *BODY_SETS.get(name, ())).stdout
    else:
        out = run_main(capsys, *args).out
    run_dir = only_run_dir(tmp_path)
    assert run_dir.name.startswith(f"{name}__1__")
    assert f"tensorboard --logdir {tmp_path}" in out
    assert "paper:" in out and "measured:" in out
    config = json.loads((run_dir / "config.json").read_text())
    assert config["steps"] == 40 and config["batch"] == 4
    if name in BODY_SETS:
        assert config["actuation"] == BODY_SETS[name][1].split("=")[1]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "done" and summary["env_steps_per_second"] > 0
    assert summary["config"] == config and summary["claims"]
    # a physics engine has no true T, V, D: no closed-form true PI and no response error there; and the PI of
    # the model's linearization exists only while that is stable (not logged otherwise, never NaN)
    required = [t for t in TAGS if name not in BODIES or t not in ("info/pi_true", "model/response_error",
                                                                   "info/pi_model")]
    for vdir in variant_dirs(run_dir):
        tags = event_tags(vdir)
        for tag in required:
            assert tag in tags["scalars"], (vdir, tag)
        assert "controller/C" in tags["histograms"]
        assert any(t.startswith("figures/phase_portrait") for t in tags["images"])
        assert (vdir / "checkpoint.pt").exists()
        torch.load(vdir / "checkpoint.pt", weights_only=True)   # tensors and plain values only: no code runs
        rows = [json.loads(line) for line in (vdir / "metrics.jsonl").read_text().splitlines()]
        assert rows[-1]["step"] == 40
    if name in BODIES:
        travels = name not in EFFECTOR_BODIES
        for vdir in variant_dirs(run_dir):
            tags = event_tags(vdir)
            assert {"world/joint_amplitude", "world/distance"} <= set(tags["scalars"]), vdir
            assert "world/clip" in tags["images"], vdir
            if travels:
                assert "world/speed" in tags["scalars"], vdir
                assert {"world/coverage", "world/upright"} & set(tags["scalars"]), vdir   # what the root allows
                assert {"figures/paths", "figures/cells"} <= set(tags["images"]), vdir
            else:
                assert not {"world/speed", "world/coverage", "figures/cells", "figures/paths"} & (
                    set(tags["scalars"]) | set(tags["images"])), vdir
            if name in EFFECTOR_BODIES:
                assert {"world/joint_spread", "world/effector_coverage"} <= set(tags["scalars"]), vdir
                assert "figures/effector" in tags["images"], vdir
        # the floor and every variant's ratio to it (a run of one variant has no floor to compare with)
        assert set(summary["floor"]) <= {"world/speed", "world/coverage", "world/upright", "world/joint_spread",
                                         "world/effector_coverage"}
        main_measure = "world/speed" if name not in EFFECTOR_BODIES else "world/effector_coverage"
        assert summary["floor"][main_measure]["variant"] in ("uniform", "colored", "pink", "random")
        assert all(v in summary["variants"] for v in summary["to_floor"])
    for tag in ("controller/spectral_radius",) + (("info/pi_true", "info/pi_model") if name not in BODIES else ()):
        for variant, final in summary["variants"].items():   # one scheme for one variant or many
            assert summary["scalars"][f"{variant}/{tag}"] == final[tag]
            assert math.isfinite(float(final[tag]))


def test_landscape_experiment(tmp_path, capsys):
    out = run_main(capsys, "--experiment", "landscape", "--logdir", str(tmp_path), "--no-progress")
    run_dir = only_run_dir(tmp_path)
    assert "tau = 4: global max" in out.out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert all(c["holds"] for c in summary["claims"]) and len(summary["claims"]) == 4
    assert "figures/landscape" in event_tags(run_dir)["images"]


@pytest.mark.slow
@pytest.mark.parametrize("name,target", [("resonance", 1.2)])
def test_claims_at_default_budget(name, target, tmp_path, capsys):
    """resonance: φ → ω = 1.2 within 0.1 rad, with the learned model, default budget (the sweep's φ → π/2 is
    checked at its default budget by tests/train/test_population.py, on its members and single runs)."""
    run_main(capsys, "--experiment", name, "--logdir", str(tmp_path), "--no-progress", "--set", "variants=phi")
    summary = json.loads((only_run_dir(tmp_path) / "summary.json").read_text())
    assert abs(summary["variants"]["phi"]["controller/angle"] - target) < 0.1
    assert all(c["holds"] for c in summary["claims"])


def _metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


RESUME = ["--experiment", "sweep", "--no-progress", "--set", "variants=phi", "--batch", "8",
          "--set", "checkpoint_every=25", "--set", "log_every=5", "--set", "warmup=10"]


@pytest.fixture(scope="session")
def uninterrupted(tmp_path_factory):
    """The uninterrupted run both interruption tests compare with (session-scoped: once per xdist worker; a module
    fixture is made again each time a worker comes back to its module)."""
    ref_dir = tmp_path_factory.mktemp("ref")
    run_train(*RESUME, "--steps", "600", "--logdir", str(ref_dir))
    return only_run_dir(ref_dir)


@pytest.mark.slow
@pytest.mark.parametrize("sig,at", [(signal.SIGINT, 137), (signal.SIGKILL, 262)])
def test_interrupted_and_resumed_equals_uninterrupted(sig, at, tmp_path, uninterrupted):
    """Stop a run mid-way (SIGINT: a clean stop after a checkpoint; SIGKILL: a crash after logs past the last
    checkpoint reached the disk), resume it, and get exactly the logged values and final parameters of an
    uninterrupted run. The signal comes at a loop step (``PITORCH_FAULT``), not after a timer, so the run is
    interrupted on any machine, however fast."""
    steps, ref = "600", uninterrupted

    logdir = tmp_path / "cut"
    cut_run = run_train(*RESUME, "--steps", steps, "--logdir", str(logdir), check=False,
                        env_extra={"PITORCH_FAULT": f"{signal.Signals(sig).name}@{at}"})
    cut = only_run_dir(logdir)
    stopped_at = _metrics(cut)[-1]["step"]
    if sig == signal.SIGINT:
        assert cut_run.returncode == 130, cut_run.stderr
        assert "Traceback" not in cut_run.stderr
        assert "--resume" in cut_run.stdout
        assert stopped_at == at - at % 5
        assert json.loads((cut / "summary.json").read_text())["status"] == "interrupted"
    else:
        assert cut_run.returncode == -signal.SIGKILL
        assert stopped_at == 260   # logged past the checkpoint at step 250
        assert not (cut / "summary.json").exists()
    resumed = run_train("--resume", str(cut), "--no-progress")
    assert "Traceback" not in resumed.stderr
    a, b = _metrics(ref), _metrics(cut)
    assert [r["step"] for r in a] == [r["step"] for r in b]
    assert a == b, f"logged values differ after resuming (stopped near step {stopped_at})"
    sa = json.loads((ref / "summary.json").read_text())["scalars"]
    sb = json.loads((cut / "summary.json").read_text())["scalars"]
    assert sa == sb


def test_same_seed_same_run_other_seed_other_run(tmp_path, capsys):
    args = ["--experiment", "consistency", "--set", "variants=pullback", *TINY]
    run_main(capsys, *args, "--logdir", str(tmp_path / "a"))
    run_main(capsys, *args, "--logdir", str(tmp_path / "b"))
    run_main(capsys, *args, "--seed", "2", "--logdir", str(tmp_path / "c"))
    a, b, c = (_metrics(only_run_dir(tmp_path / x)) for x in "abc")
    assert a == b
    assert a != c


def test_config_file_and_set(tmp_path, capsys):
    toml = tmp_path / "cfg.toml"
    toml.write_text("omega = 0.8\nbatch = 4\n[extra]\nlr = 0.25\n")
    run_main(capsys, "--experiment", "resonance", "--config", str(toml), "--set", "variants=phi", "--steps", "20",
             "--no-progress", "--logdir", str(tmp_path / "runs"))
    config = json.loads((only_run_dir(tmp_path / "runs") / "config.json").read_text())
    assert config["omega"] == 0.8 and config["lr"] == 0.25 and config["batch"] == 4 and config["steps"] == 20


def test_list_and_help():
    out = run_train("--list").stdout
    for name in EXPERIMENTS:
        assert name in out
    assert len(out.splitlines()) == len(EXPERIMENTS) + 2          # one line each, and how to see the fields
    help_text = run_train("--help").stdout
    assert "--resume" in help_text and "``" not in help_text and "Examples::" not in help_text


def test_list_one_experiment(capsys):
    from pitorch.train.__main__ import main

    assert main(["--list", "resonance"]) == 0
    one = capsys.readouterr().out
    assert "omega" in one and "damping" in one and "env_id" not in one
    assert main(["--list", "--experiment", "resonance"]) == 0
    assert capsys.readouterr().out == one
    assert main(["--list", "nope"]) == 2
    assert "unknown experiment 'nope'" in capsys.readouterr().err


def test_run_dirs_are_unique(tmp_path):
    from pitorch.train.runner import make_run_dir

    a = make_run_dir(tmp_path, "sweep", 1)
    b = make_run_dir(tmp_path, "sweep", 1)
    assert a != b and a.exists() and b.exists()
    shutil.rmtree(a)


@pytest.mark.slow
def test_tanh_chain_pi_estimate_rises(tmp_path, capsys):
    """TiPI on the ChainWorld at its default budget: the sampled PI of the sensor stream rises during the run
    and ends above that of the initial controller held fixed."""
    run_main(capsys, "--experiment", "tanh-chain", "--logdir", str(tmp_path), "--no-progress",
             "--set", "variants=tipi,initial,random")   # both baselines: the claim is measured, not "not measured"
    run_dir = only_run_dir(tmp_path)
    rows = _metrics(run_dir / "tipi")
    early = next(r["info/pi_estimate"] for r in rows if r["step"] >= 300)
    final = float(rows[-1]["info/pi_estimate"])
    assert final > early + 1.0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert final > float(summary["variants"]["initial"]["info/pi_estimate"])
    assert all(c["holds"] for c in summary["claims"])


def test_swimmer_summary_has_distance(tmp_path, capsys):
    pytest.importorskip("mujoco", reason="the optional extra mujoco is not installed")
    run_main(capsys, "--experiment", "swimmer", "--logdir", str(tmp_path), *TINY, "--set", "variants=tipi,random",
             "--set", "clip_steps=0")   # no clip: no OpenGL context in this process
    summary = json.loads((only_run_dir(tmp_path) / "summary.json").read_text())
    assert set(summary["distance"]) == {"tipi", "random"}
    assert all(math.isfinite(float(x)) for x in summary["distance"].values())


def test_report_figure(tmp_path, capsys):
    run_main(capsys, "--experiment", "tanh-chain", "--logdir", str(tmp_path / "runs"), *TINY, "--set",
             "variants=tipi,initial")
    run_dir = only_run_dir(tmp_path / "runs")
    out = subprocess.run([sys.executable, "-m", "train.report", str(run_dir), "--out", str(tmp_path / "r.png")],
                         cwd=ROOT, capture_output=True, text=True, check=True)
    assert (tmp_path / "r.png").stat().st_size > 10_000 and "r.png" in out.stdout


SCHEDULED = [("sweep", "phi"), ("consistency", "pullback"), ("hebbian", None), ("tanh-chain", "tipi"),
             ("tanh-chain", "linearized")]


@pytest.mark.parametrize("every", [1, 3, 7])
@pytest.mark.parametrize("name,variant", SCHEDULED)
def test_cosine_schedule_counts_loop_steps(name, variant, every, tmp_path):
    """With update_every = k the scheduler steps once per update, yet it spans the run's loop steps: the rate
    after the last update is lr · lr_final (it once ended near 0.5 lr for k > 1), for every rule, TiPI too."""
    from pitorch.train.config import apply_overrides
    from pitorch.train.loop import Loop
    from pitorch.train.tensorboard import RunLogger

    exp = EXPERIMENTS[name]
    sets = {"steps": 103, "warmup": 10, "update_every": every, "lr_schedule": "cosine", "lr_final": 0.05,
            "batch": 4, "log_every": 10}
    cfg = apply_overrides(exp.config(), sets | ({"variants": variant} if variant else {}))
    ((_, options),) = exp.variants(cfg)
    setup = exp.build(cfg, options, torch.Generator().manual_seed(1))
    loop, logger = Loop(setup, tmp_path, cfg, progress=False), RunLogger(tmp_path)
    assert loop.run(cfg.steps, logger) == "done"
    logger.close()
    sched = loop.setup.rule.schedule
    assert sched.factor is not None
    updates = len(range(cfg.warmup, cfg.steps, every))
    assert sched.updates == updates
    for group, base in zip(loop.setup.rule.optimizer.param_groups, sched.bases, strict=True):
        assert float(group["lr"]) == pytest.approx(float(base) * cfg.lr_final, rel=1e-12)
    lrs = [r["controller/lr"] for r in _metrics(tmp_path)]
    assert lrs[0] == pytest.approx(float(sched.bases[0]))
    assert all(a >= b for a, b in zip(lrs[:-1], lrs[1:], strict=True))


def test_resume_beyond_the_budget_keeps_the_schedule(tmp_path, capsys):
    """`--resume RUN --steps N` with N past the budget: the cosine ends where it was planned to, and the extra
    steps run at lr_final · lr (stated in --help)."""
    args = ["--experiment", "sweep", "--set", "variants=phi", "--steps", "60", "--batch", "4", "--no-progress",
            "--set", "warmup=10", "--set", "log_every=10", "--logdir", str(tmp_path)]
    run_main(capsys, *args)
    run_dir = only_run_dir(tmp_path)
    lr_end = _metrics(run_dir)[-1]["controller/lr"]
    run_main(capsys, "--resume", str(run_dir), "--steps", "100", "--no-progress")
    config = json.loads((run_dir / "config.json").read_text())
    assert config["steps"] == 100 and config["schedule_steps"] == 60
    rows = _metrics(run_dir)
    assert rows[-1]["step"] == 100
    assert {r["controller/lr"] for r in rows if r["step"] >= 60} == {lr_end}
    assert lr_end == pytest.approx(1.0 * 0.05)   # SweepConfig: lr = 1, lr_final = 0.05
    from pitorch.train.__main__ import main

    with pytest.raises(SystemExit) as stop:
        main(["--help"])
    assert stop.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert "--steps beyond the run's budget keeps the learning-rate schedule" in help_text


def test_a_claim_whose_comparison_did_not_run_is_not_measured(tmp_path, capsys):
    """`--set variants=tipi` runs no baseline: the TiPI claim prints [not measured] (never [ok]) and says so in
    summary.json; with the baselines run, the same claim is decided."""
    out = run_main(capsys, "--experiment", "tanh-chain", "--set", "variants=tipi", *TINY, "--logdir",
                   str(tmp_path / "a"))
    assert "[not measured] paper: TiPI raises" in out.out and "[ok]" not in out.out
    (claim,) = json.loads((only_run_dir(tmp_path / "a") / "summary.json").read_text())["claims"]
    assert claim["holds"] is None and claim["status"] == "not measured" and "not run: initial, random" in \
        claim["measured"]
    out = run_main(capsys, "--experiment", "tanh-chain", "--set", "variants=tipi,initial,random", *TINY,
                   "--logdir", str(tmp_path / "b"))
    (claim,) = json.loads((only_run_dir(tmp_path / "b") / "summary.json").read_text())["claims"]
    assert claim["holds"] in (True, False) and claim["status"] in ("ok", "NOT MET")
    assert "[not measured]" not in out.out


def test_tuple_fields_from_set_toml_and_config_json(tmp_path):
    """variants and taus are tuple fields: a comma-separated --set, a TOML list and config.json's JSON list all
    give the same tuple; an unknown or repeated variant is a ConfigError naming the valid ones."""
    from pitorch.train.config import ConfigError, apply_overrides, dumps, from_dict, load_toml

    exp = EXPERIMENTS["tanh-chain"]
    a = apply_overrides(exp.config(), {"variants": "tipi, random"})
    toml = tmp_path / "c.toml"
    toml.write_text('variants = ["tipi", "random"]\n')
    b = apply_overrides(exp.config(), load_toml(toml))
    c = from_dict(exp.config, json.loads(dumps(a)))
    assert a.variants == b.variants == c.variants == ("tipi", "random")
    land = apply_overrides(EXPERIMENTS["landscape"].config(), {"taus": "2,3"})
    assert land.taus == (2, 3)
    for bad in ("tipi,bogus", "tipi,tipi", ""):
        with pytest.raises(ConfigError, match="variants"):
            apply_overrides(exp.config(), {"variants": bad})
    with pytest.raises(ConfigError, match="taus"):
        apply_overrides(EXPERIMENTS["landscape"].config(), {"taus": "0,1"})
