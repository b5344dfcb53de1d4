"""The installed names: the wheel claims no generic top-level module (models, train, benchmarks), and a user's own
modules of those names in the working directory break neither ``import pitorch`` nor the command line."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHADOWS = 'raise ImportError("the user\'s own module was imported")\n'


@pytest.fixture
def users_directory(tmp_path):
    """A working directory with a user's own models.py, train.py and benchmarks/ that must never be imported."""
    (tmp_path / "models.py").write_text(SHADOWS)
    (tmp_path / "train.py").write_text(SHADOWS)
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "__init__.py").write_text(SHADOWS)
    return tmp_path


def _run(args, cwd):
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=120)


def test_library_imports_beside_users_own_modules(users_directory):
    out = _run([sys.executable, "-c", "import pitorch, pitorch.optim, pitorch.models, pitorch.train.experiments; "
                "print(pitorch.models.GymWorld.__module__)"], users_directory)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "pitorch.models.bodies.world"


@pytest.mark.parametrize("command", [[sys.executable, "-m", "pitorch.train"],
                                     [str(Path(sys.executable).with_name("pitorch-train"))]],
                         ids=["python -m pitorch.train", "pitorch-train"])
def test_command_line_runs_beside_users_own_modules(users_directory, command):
    out = _run(command + ["--list"], users_directory)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] == "sweep"


def test_checkout_keeps_python_m_train():
    out = _run([sys.executable, "-m", "train", "--list", "sweep"], ROOT)
    assert out.returncode == 0, out.stderr
    assert "frequency sweep" in out.stdout


def test_wheel_installs_only_the_pitorch_name(tmp_path):
    built = _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                  "--disable-pip-version-check", "-w", str(tmp_path), str(ROOT)], ROOT)
    assert built.returncode == 0, built.stderr
    (wheel,) = tmp_path.glob("pitorch-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"pitorch", wheel.name.split("-py3")[0] + ".dist-info"}
    assert "pitorch/models/bodies/physics.py" in names and "pitorch/train/experiments/bodies.py" in names
    entry_points = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "pitorch-train = pitorch.train.__main__:cli" in entry_points
