"""Checkpoints that cannot be resumed are named, not a traceback: a file cut short, and a checkpoint of the format
from before a single run was a population of one."""

import pytest
import torch


def test_truncated_checkpoint_is_named_not_a_traceback(tmp_path, capsys):
    """A checkpoint cut short (a full disk, a copy that stopped) makes `--resume` and `python -m train.render`
    exit 2 naming the file, not raise from inside torch.load."""
    from pitorch.train.__main__ import main
    from pitorch.train.checkpoint import CheckpointError, load

    logdir = tmp_path / "runs"
    assert main(["--experiment", "sweep", "--steps", "30", "--set", "variants=phi", "--no-progress",
                 "--logdir", str(logdir)]) == 0
    (run_dir,) = logdir.iterdir()
    ckpt = run_dir / "checkpoint.pt"
    data = ckpt.read_bytes()
    ckpt.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="is not a readable checkpoint"):
        load(ckpt)
    capsys.readouterr()
    assert main(["--resume", str(run_dir), "--steps", "60", "--no-progress"]) == 2
    err = " ".join(capsys.readouterr().err.split())   # the CLI wraps its message
    assert "checkpoint.pt is not a readable checkpoint" in err and "Traceback" not in err


def test_a_checkpoint_of_the_old_single_run_format_is_named(tmp_path):
    """A checkpoint written before the single run became a population of one (one generator state, one trajectory)
    is refused with a named error, not a KeyError from inside the loop."""
    from pitorch.train.checkpoint import CheckpointError
    from pitorch.train.config import apply_overrides
    from pitorch.train.experiments import EXPERIMENTS
    from pitorch.train.loop import Loop

    exp = EXPERIMENTS["sweep"]
    cfg = apply_overrides(exp.config(), {"steps": 10, "variants": "phi"})
    ((_, options),) = exp.variants(cfg)
    loop = Loop(exp.build(cfg, options, torch.Generator().manual_seed(1)), tmp_path, cfg, progress=False)
    old = loop.state_dict()
    old["generator"] = old["generator"][0]
    old["trajectory"] = old.pop("trajectories")[0]
    with pytest.raises(CheckpointError, match="cannot resume it; start the run again"):
        loop.load_state_dict(old)


def test_a_run_directory_resumes_under_another_name(tmp_path, capsys):
    """A run directory copied under another name resumes: its run.json names the experiment (before, the
    directory's name had to); without run.json, summary.json's does."""
    import json
    import shutil

    from pitorch.train.__main__ import main

    logdir = tmp_path / "runs"
    assert main(["--experiment", "sweep", "--steps", "30", "--set", "variants=phi", "--no-progress",
                 "--logdir", str(logdir)]) == 0
    (run_dir,) = logdir.iterdir()
    assert json.loads((run_dir / "run.json").read_text()) == {"experiment": "sweep"}
    copy = tmp_path / "my-favourite-run"
    shutil.copytree(run_dir, copy)
    assert main(["--resume", str(copy), "--steps", "60", "--no-progress"]) == 0
    assert json.loads((copy / "summary.json").read_text())["config"]["steps"] == 60
    (copy / "run.json").unlink()
    assert main(["--resume", str(copy), "--steps", "70", "--no-progress"]) == 0
    (copy / "run.json").unlink()
    (copy / "summary.json").unlink()
    capsys.readouterr()
    assert main(["--resume", str(copy), "--steps", "80", "--no-progress"]) == 2
    assert "cannot tell the experiment" in capsys.readouterr().err


def test_run_files_have_the_mode_of_a_plain_open(tmp_path):
    """config.json, summary.json and checkpoint.pt are written through temporary files (mode 0600 from
    mkstemp): they get the mode a plain open gives (0666 less the umask), as the TensorBoard events do."""
    import os

    from pitorch.train.checkpoint import save_atomic, save_text_atomic

    old = os.umask(0o022)
    try:
        save_text_atomic("{}", tmp_path / "summary.json")
        save_atomic({"step": 1}, tmp_path / "checkpoint.pt")
        with open(tmp_path / "plain", "w") as fh:
            fh.write("x")
    finally:
        os.umask(old)
    want = (tmp_path / "plain").stat().st_mode & 0o777
    assert want == 0o644
    for name in ("summary.json", "checkpoint.pt"):
        assert (tmp_path / name).stat().st_mode & 0o777 == want, name


def test_resuming_a_finished_run_says_so_and_changes_nothing(tmp_path, capsys):
    """`--resume` of a finished, intact run runs no step and writes nothing: every file of the run directory keeps
    its bytes and its modification time, and the command says that the run is finished (exit status 0)."""
    from pitorch.train.__main__ import main

    logdir = tmp_path / "runs"
    assert main(["--experiment", "sweep", "--steps", "40", "--set", "variants=phi", "--no-progress",
                 "--logdir", str(logdir)]) == 0
    (run_dir,) = logdir.iterdir()
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in run_dir.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert main(["--resume", str(run_dir), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "is finished (40 steps): nothing to resume, nothing changed" in out
    after = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in run_dir.rglob("*") if p.is_file()}
    assert after == before


def test_a_config_saved_before_a_field_existed_resumes_with_the_value_it_ran_with(tmp_path, capsys):
    """A run saved before ``tipi_recompute_g`` existed ran TiPI with the emitted actions' g′: resumed, its config
    (and so its summary and HPARAMS) says False, as its optimizer's restored state does; a config that names the
    field keeps it, and a new run takes the new default."""
    import json

    from pitorch.train.__main__ import main
    from pitorch.train.config import from_dict
    from pitorch.train.experiments import EXPERIMENTS

    exp = EXPERIMENTS["tanh-chain"]
    assert exp.config().tipi_recompute_g is True
    assert from_dict(exp.config, {}).tipi_recompute_g is False
    assert from_dict(exp.config, {"tipi_recompute_g": True}).tipi_recompute_g is True
    assert not hasattr(from_dict(EXPERIMENTS["sweep"].config, {}), "tipi_recompute_g")
    # the swimmer drives servos by default now; a swimmer saved before actuation existed ran on torques
    swimmer = EXPERIMENTS["swimmer"].config
    assert swimmer().actuation == "servo" and from_dict(swimmer, {}).actuation == "torque"
    assert from_dict(swimmer, {"actuation": "servo"}).actuation == "servo"

    logdir = tmp_path / "runs"
    assert main(["--experiment", "tanh-chain", "--steps", "20", "--set", "variants=tipi", "--no-progress",
                 "--logdir", str(logdir)]) == 0
    (run_dir,) = logdir.iterdir()
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved.pop("tipi_recompute_g") is True
    (run_dir / "config.json").write_text(json.dumps(saved))
    assert main(["--resume", str(run_dir), "--steps", "30", "--no-progress"]) == 0
    assert json.loads((run_dir / "summary.json").read_text())["config"]["tipi_recompute_g"] is False
