"""Atomic checkpoints: write to a temporary file in the same directory, fsync, then rename over the old one.

A reader (or a resumed run) therefore sees either the previous complete checkpoint or the new complete one,
never a torn file, whenever the writer is killed (SIGKILL included).
"""

from __future__ import annotations

import os
import pickle
import tempfile
from pathlib import Path

import torch

__all__ = ["CHECKPOINT_NAME", "RUN_FILE", "save_atomic", "save_text_atomic", "load", "checkpoint_path",
           "write_run_file", "experiment_of", "read_summary", "earlier_wall_time"]

CHECKPOINT_NAME = "checkpoint.pt"


def checkpoint_path(run_dir: str | Path) -> Path:
    return Path(run_dir) / CHECKPOINT_NAME


def _umask_mode() -> int:
    """The mode a plain ``open`` gives a new file (0o666 less the umask): a temporary file of ``mkstemp`` is 0o600,
    and the run's files should be as readable as its TensorBoard events."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def save_atomic(obj, path: str | Path) -> None:
    """torch.save ``obj`` to ``path`` atomically (temporary file + fsync + os.replace), with the mode a plain
    ``open`` would give it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, _umask_mode())
        with os.fdopen(fd, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def save_text_atomic(text: str, path: str | Path) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, _umask_mode())
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def load(path: str | Path) -> dict:
    """Load a checkpoint written by :func:`save_atomic` (on CPU; the loop moves tensors to its device).

    ``weights_only=True``: a checkpoint holds tensors and plain Python values only, so loading one from
    elsewhere cannot run code. A file that is not a whole checkpoint (truncated by a full disk, or another file)
    raises :class:`CheckpointError` naming it."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, ValueError, OSError, pickle.UnpicklingError) as exc:
        raise CheckpointError(f"{path} is not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or "step" not in state:
        raise CheckpointError(f"{path} is not a checkpoint of python -m train (no step in it)")
    return state


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read back (truncated, or not a checkpoint)."""


RUN_FILE = "run.json"
"""Written into every run directory when the run starts: ``{"experiment": name}``, so that a run directory can be
resumed or rendered under any name (a copy, a renamed folder)."""


def write_run_file(run_dir: str | Path, experiment: str) -> None:
    import json

    save_text_atomic(json.dumps({"experiment": experiment}), Path(run_dir) / RUN_FILE)


def experiment_of(run_dir: str | Path) -> str | None:
    """The experiment a run directory was made by: from its ``run.json``, else from the ``"experiment"`` of its
    ``population.json`` or ``summary.json`` (runs of earlier versions), else from its name
    (``{experiment}__{seed}__{timestamp}``); None where none of these tells."""
    import json

    run_dir = Path(run_dir)
    for name in (RUN_FILE, "population.json", "summary.json"):
        try:
            value = json.loads((run_dir / name).read_text()).get("experiment")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(value, str):
            return value
    return run_dir.name.split("__")[0] or None


def read_summary(run_dir: str | Path) -> dict:
    """The run directory's summary.json, or {} where it has none or none that parses as a JSON object."""
    import json

    try:
        summary = json.loads((Path(run_dir) / "summary.json").read_text())
    except (OSError, ValueError):
        return {}
    return summary if isinstance(summary, dict) else {}


def earlier_wall_time(run_dir: str | Path, resume: bool) -> float:
    """On resume, the wall time of the invocations before (their summary.json's ``wall_time``; 0 for a run that
    was interrupted before it wrote one): a summary's ``wall_time`` is the sum over the invocations that made it."""
    value = read_summary(run_dir).get("wall_time") if resume else None
    return float(value) if isinstance(value, (int, float)) else 0.0
