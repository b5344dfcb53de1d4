"""`python -m train`'s error paths: every bad input exits with status 2 and one message that names the value, with
no traceback and nothing written."""

import pytest
from conftest import run_train

BAD = {
    "unknown experiment": (["--experiment", "nope"], "valid experiments: sweep"),
    "unknown key": (["--set", "nope=1"], "valid keys: steps"),
    "wrong type": (["--set", "steps=many"], "steps must be an integer"),
    "negative steps": (["--steps", "-5"], "steps = -5 is out of range"),
    "bad float": (["--set", "lr=nan"], "lr must be a finite number"),
    "bad choice": (["--set", "dtype=float16"], "dtype must be one of float64, float32"),
    "set without =": (["--set", "steps"], "--set expects key=value"),
    "missing config": (["--config", "/nonexistent.toml"], "does not exist"),
    "bad resume": (["--resume", "/nonexistent"], "is not a run directory"),
    "bad variant": (["--set", "variants=phi,psi"], "variants must be a comma-separated subset"),
    "argparse": (["--steps", "ten"], "invalid int value"),
    "unstable start": (["--experiment", "resonance", "--set", "c=0.6"], "c + w must be < 1"),
    "no cuda": (["--device", "cuda"], "is not available"),
    "a body that cannot tilt": (["--experiment", "swimmer", "--set", "orientation=true"],
                                "'Swimmer-v5' with orientation = true and actuation = 'servo' cannot be used"),
    "a grid member's body": (["--experiment", "swimmer", "--grid", "orientation=false,true"],
                             "'Swimmer-v5' with orientation = true and actuation = 'servo' cannot be used"),
    "another body's keywords": (["--experiment", "overactuated", "--set", "env_id=Reacher-v5"],
                                "cannot be made with env_kwargs"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_cli_exits_2(name, tmp_path, capsys):
    """In this process (an error path ends before any run starts): the status is 2, the message names the value,
    nothing is written, and no exception escapes ``main`` (argparse's own errors end in SystemExit(2))."""
    from pitorch.train.__main__ import main

    args, message = BAD[name]
    if name == "no cuda":
        import torch
        if torch.cuda.is_available():
            pytest.skip("this machine has CUDA")
    capsys.readouterr()
    try:
        code = main([*args, "--logdir", str(tmp_path)])
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err
    assert "Traceback" not in err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("name", ["unknown key", "argparse"])
def test_bad_cli_exits_2_as_a_process(name, tmp_path):
    """The same, as the shell sees it: the process's exit status is 2 and stderr has no traceback."""
    args, message = BAD[name]
    out = run_train(*args, "--logdir", str(tmp_path), check=False)
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert message in out.stderr and "Traceback" not in out.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("damage, message", [
    ({"a_field_of_another_version": 1}, "does not fit this version's stationary config"),
    ("{\"steps\": ", "is not a JSON config"),
    (None, "is not a run directory (no config.json in it)"),
], ids=["another version", "not json", "missing"])
def test_resume_of_a_damaged_config_exits_2_naming_the_file(damage, message, tmp_path, capsys):
    """--resume of a run directory whose config.json is missing, not JSON, or of another version: status 2, one
    message that names config.json, no traceback, and the directory left as it was."""
    import json

    from pitorch.train.__main__ import main

    assert main(["--experiment", "stationary", "--steps", "20", "--no-progress", "--logdir", str(tmp_path)]) == 0
    (run_dir,) = tmp_path.iterdir()
    config = run_dir / "config.json"
    if damage is None:
        config.unlink()
    elif isinstance(damage, dict):
        config.write_text(json.dumps(json.loads(config.read_text()) | damage))
    else:
        config.write_text(damage)
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    capsys.readouterr()
    code = main(["--resume", str(run_dir), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and message in " ".join(err.split()) and "Traceback" not in err
    assert damage is None or str(config) in " ".join(err.split())
    assert {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()} == before
