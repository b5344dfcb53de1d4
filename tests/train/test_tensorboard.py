"""What a user sees in TensorBoard: the real `tensorboard` program, queried over its HTTP API.

Reading the event files with EventAccumulator is not enough: the server's loader drops the earlier points of
a curve when a step goes backwards (the hparams summary once did that, leaving one point per chart), and it
applies the purge of a resumed run. So these tests start `tensorboard` on a free loopback port and count the
points it serves for every curve, against the rows of `metrics.jsonl`, for a fresh run and for a run that
was killed after events past its last checkpoint reached the disk and was then resumed.
"""

import contextlib
import json
import math
import os
import re
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from pitorch.train.hparams import HEADLINE

ROOT = Path(__file__).resolve().parents[2]
ARGS = ["--experiment", "sweep", "--steps", "200", "--batch", "8", "--no-progress", "--set", "warmup=10",
        "--set", "checkpoint_every=50", "--set", "log_every=10"]


def _train(*args, env=None, check=True):
    env = dict(os.environ, OMP_NUM_THREADS="1", **(env or {}))
    return subprocess.run([sys.executable, "-m", "train", *args], cwd=ROOT, capture_output=True, text=True,
                          env=env, check=check, timeout=300)


def _train_here(*args) -> None:
    """``python -m train`` in this process (no interpreter start-up and imports): status 0 or the test fails."""
    from pitorch.train.__main__ import main

    assert main(list(args)) == 0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tensorboard_program() -> str:
    exe = Path(sys.executable).parent / "tensorboard"
    if not exe.exists():
        pytest.fail(f"the tensorboard program is not installed beside {sys.executable}")
    return str(exe)


class Server:
    def __init__(self, base: str):
        self.base = base

    def get(self, path: str, **query):
        url = f"{self.base}{path}" + ("?" + urllib.parse.urlencode(query) if query else "")
        with urllib.request.urlopen(url, timeout=10) as r:
            return json.loads(r.read())

    def post(self, path: str, body: dict):
        req = urllib.request.Request(f"{self.base}{path}", data=json.dumps(body).encode(), method="POST",
                                     headers={"Content-Type": "application/json", "X-XSRF-Protected": "1"})
        with urllib.request.urlopen(req, timeout=10) as r:
            return json.loads(r.read())

    def scalars(self, run: str, tag: str) -> list:
        return self.get("/data/plugin/scalars/scalars", run=run, tag=tag)

    def histograms(self, run: str, tag: str) -> list:
        return self.get("/data/plugin/histograms/histograms", run=run, tag=tag)

    def session_groups(self) -> list:
        body = {"experimentName": "", "allowedStatuses": ["STATUS_UNKNOWN", "STATUS_SUCCESS", "STATUS_FAILURE",
                                                          "STATUS_RUNNING"],
                "colParams": [], "startIndex": 0, "sliceSize": 1000}
        return self.post("/data/plugin/hparams/session_groups", body)["sessionGroups"]


@contextlib.contextmanager
def tensorboard(logdir: Path):
    """`tensorboard --logdir LOGDIR` on a free loopback port, stopped (and waited for) at the end."""
    port = _free_port()
    proc = subprocess.Popen([_tensorboard_program(), "--logdir", str(logdir), "--host", "127.0.0.1",
                             "--port", str(port), "--reload_interval", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    server = Server(f"http://127.0.0.1:{port}")
    try:
        deadline = time.time() + 60
        while True:
            try:
                server.get("/data/runs")
                break
            except OSError:
                if proc.poll() is not None or time.time() > deadline:
                    pytest.fail(f"tensorboard did not start: {proc.stderr.read() if proc.poll() is not None else ''}")
                time.sleep(0.2)
        yield server
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _wait_for(fn, timeout: float = 60.0):
    """fn() until it returns a truthy value (TensorBoard loads event files in the background)."""
    deadline = time.time() + timeout
    while True:
        value = fn()
        if value or time.time() > deadline:
            return value
        time.sleep(0.5)


def _rows(variant_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (variant_dir / "metrics.jsonl").read_text().splitlines()]


def _check_curves(server: Server, logdir: Path, variant_dir: Path) -> None:
    run = variant_dir.relative_to(logdir).as_posix()
    rows = _rows(variant_dir)
    tags = sorted({k for r in rows for k in r if k != "step"})
    assert "controller/angle" in tags and "info/pi_true" in tags
    _wait_for(lambda: run in server.get("/data/runs"))
    for tag in tags:
        expected = [(r["step"], r[tag]) for r in rows if tag in r and isinstance(r[tag], float)]

        def served(tag=tag, expected=expected):
            points = server.scalars(run, tag)
            return points if len(points) == len(expected) else None

        points = _wait_for(served) or server.scalars(run, tag)
        assert len(points) == len(expected), (f"TensorBoard serves {len(points)} points of {tag} in {run}; "
                                              f"metrics.jsonl has {len(expected)}")
        assert [p[1] for p in points] == [s for s, _ in expected]
        for (_, _, value), (_, want) in zip(points, expected, strict=True):
            assert value == pytest.approx(want, rel=1e-6, abs=1e-30)   # stored as float32


def _check_hparams(server: Server, logdir: Path, run_dir: Path) -> None:
    summary = json.loads((run_dir / "summary.json").read_text())
    variants = summary["variants"]
    names = {v: (run_dir / v).relative_to(logdir).as_posix() for v in variants}
    wanted = {v: {k: x for k, x in final.items() if isinstance(x, float) and math.isfinite(x) and k in HEADLINE}
              for v, final in variants.items()}
    assert all(wanted.values()), "a variant with no headline metric"

    def metrics_of(session):
        return {m["name"]["tag"]: m["value"] for m in session["metricValues"]}

    def groups():   # until every session lists every final metric (the server loads event files in the background)
        got = {s["name"]: dict(s, hparams=g["hparams"]) for g in server.session_groups() for s in g["sessions"]}
        ready = all(names[v] in got and set(wanted[v]) <= set(metrics_of(got[names[v]])) for v in variants)
        return got if ready else None

    sessions = _wait_for(groups) or {s["name"]: dict(s, hparams=g["hparams"]) for g in server.session_groups()
                                      for s in g["sessions"]}
    for variant in variants:
        assert names[variant] in sessions, f"the HPARAMS tab does not list {names[variant]}"
        session = sessions[names[variant]]
        metrics = metrics_of(session)
        assert set(wanted[variant]) <= set(metrics), sorted(set(wanted[variant]) - set(metrics))
        for tag, want in wanted[variant].items():
            assert metrics[tag] == pytest.approx(want, rel=1e-6, abs=1e-30), tag
        assert session["hparams"]["variant"] == variant
        assert session["hparams"]["experiment"] == summary["experiment"]
        assert "batch" not in session["hparams"] and "lr" in session["hparams"]   # what tells runs apart only
    _check_default_columns(server)


def _check_default_columns(server: Server) -> None:
    """The columns the HPARAMS table shows before anything is ticked (TensorBoard's dashboard: the first five
    hyperparameters, those marked as differing first, and the first five metrics) are the variant, the seed,
    the experiment and the headline metrics."""
    experiment = server.post("/data/plugin/hparams/experiment", {"experimentName": ""})
    infos = sorted(experiment["hparamInfos"], key=lambda h: not h.get("differs", False))   # a stable sort
    shown = [h["name"] for h in infos[:5]]
    assert {"experiment", "variant", "seed"} <= set(shown), shown
    metrics = [m["name"]["tag"] for m in experiment["metricInfos"][:5]]
    assert metrics[:2] == ["world/speed", "info/pi_estimate"] and "controller/phi" in metrics, metrics


@pytest.mark.slow
def test_tensorboard_serves_whole_curves_and_hparams(tmp_path):
    """A fresh run, and one killed after events past its checkpoint were written, then resumed: TensorBoard
    serves every point of every curve, and the HPARAMS tab lists each variant with its final metrics."""
    fresh, cut, other = tmp_path / "fresh", tmp_path / "cut", tmp_path / "other"
    _train_here(*ARGS, "--logdir", str(fresh))
    # a run of another experiment under the same logdir: its own metrics (and hparams) appear in the table too
    _train_here("--experiment", "consistency", "--steps", "60", "--batch", "4", "--no-progress", "--set",
                "warmup=5", "--logdir", str(other))
    killed = _train(*ARGS, "--logdir", str(cut), env={"PITORCH_FAULT": "SIGKILL@175"}, check=False)
    assert killed.returncode == -9, killed.stderr
    (cut_dir,) = cut.iterdir()
    assert max(r["step"] for r in _rows(cut_dir / "phi")) == 170   # events past the checkpoint at step 150
    _train_here("--resume", str(cut_dir), "--no-progress")
    (fresh_dir,) = fresh.iterdir()
    assert _rows(fresh_dir / "phi") == _rows(cut_dir / "phi")
    (other_dir,) = other.iterdir()
    with tensorboard(tmp_path) as server:
        for run_dir in (fresh_dir, cut_dir):
            for variant in ("phi", "phi+c"):
                _check_curves(server, tmp_path, run_dir / variant)
            _check_hparams(server, tmp_path, run_dir)
        _check_hparams(server, tmp_path, other_dir)


@pytest.mark.slow
def test_tensorboard_shows_each_member_of_a_population(tmp_path):
    """A population of 2 learning rates x 2 seeds: TensorBoard serves each member's variants as runs of their
    own with whole curves, and the HPARAMS tab lists each member with its grid value, seed, member name and
    final metrics."""
    _train_here(*ARGS, "--grid", "lr=0.5,1", "--seeds", "1:2", "--logdir", str(tmp_path))
    (pop_dir,) = tmp_path.iterdir()
    summary = json.loads((pop_dir / "summary.json").read_text())
    names = [m["name"] for m in summary["members"]]
    assert names == ["lr=0.5,seed=1", "lr=0.5,seed=2", "lr=1,seed=1", "lr=1,seed=2"]
    with tensorboard(tmp_path) as server:
        for name in names:
            for variant in ("phi", "phi+c"):
                _check_curves(server, tmp_path, pop_dir / name / variant)

        def all_sessions():
            got = {s["name"]: (g["hparams"], s) for g in server.session_groups() for s in g["sessions"]}
            return got if len(got) == 2 * len(names) else None

        sessions = _wait_for(all_sessions) or {}
        assert len(sessions) == 2 * len(names)
        for m in summary["members"]:
            own = json.loads((pop_dir / m["name"] / "summary.json").read_text())
            for variant in ("phi", "phi+c"):
                hparams, session = sessions[f"{pop_dir.name}/{m['name']}/{variant}"]
                assert hparams["member"] == m["name"] and hparams["variant"] == variant
                assert hparams["lr"] == m["overrides"]["lr"] and hparams["seed"] == m["overrides"]["seed"]
                metrics = {v["name"]["tag"]: v["value"] for v in session["metricValues"]}
                want = own["variants"][variant]["controller/phi"]
                assert metrics["controller/phi"] == pytest.approx(want, rel=1e-6)
                # the histograms of C, made for all members at once (train.tensorboard.histogram_protos): one
                # per histogram step, each counting the member's n x m entries of C
                run = f"{pop_dir.name}/{m['name']}/{variant}"
                hist = _wait_for(lambda run=run: server.histograms(run, "controller/C"))
                assert [h[1] for h in hist] == [0, 100, 200], run
                assert all(sum(b[2] for b in h[2]) == 4 for h in hist), run


def test_event_records_are_tensorboards_own_framing(tmp_path):
    """train.tensorboard.tf_record (CRC-32C in C) writes byte for byte what TensorBoard's RecordWriter writes."""
    import io
    import random

    from tensorboard.summary.writer.record_writer import RecordWriter

    from pitorch.train.tensorboard import tf_record

    rng = random.Random(0)
    for n in (0, 1, 7, 64, 333, 4096):
        data = bytes(rng.randrange(256) for _ in range(n))
        buf = io.BytesIO()
        RecordWriter(buf).write(data)
        assert tf_record(data) == buf.getvalue(), n


HISTOGRAM_CASES = {   # name: rows of values, each row one histogram
    "normal 2x2 matrices": lambda rng: rng.standard_normal((16, 2, 2)),
    "tiny values": lambda rng: rng.standard_normal((3, 7)) * 1e-13,
    "all zero": lambda rng: np.zeros((2, 3)),
    "the outermost edges": lambda rng: np.array([[1e20, -1e20, 0.0, 5.0]]),
    "beyond the last edge (not counted)": lambda rng: np.array([[3e20, 1.0], [-3e20, -1.0]]),
    "wide spread": lambda rng: rng.standard_normal((4, 20)) * 1e5,
    "values on edges": lambda rng: np.array([[_bins()[0], _bins()[-1], _bins()[700], _bins()[701], -_bins()[-1]]]),
    "one value, float32": lambda rng: rng.standard_normal((5, 1)).astype(np.float32),
}


def _bins():
    from pitorch.train.tensorboard import _BINS

    return _BINS


@pytest.mark.parametrize("case", list(HISTOGRAM_CASES))
def test_histogram_protos_equal_torchs_make_histogram(case):
    """train.tensorboard.histogram_protos (one bincount for all rows, protos parsed from their wire format)
    gives, row by row, the proto torch's SummaryWriter.add_histogram(bins="tensorflow") builds."""
    from torch.utils.tensorboard.summary import make_histogram

    from pitorch.train.tensorboard import histogram_protos

    values = HISTOGRAM_CASES[case](np.random.default_rng(0))
    protos = histogram_protos(values)
    assert len(protos) == values.shape[0]
    for row, proto in zip(values, protos, strict=True):
        want = make_histogram(row.astype(float), bins=_bins())
        assert proto == want
        assert proto.SerializeToString() == want.SerializeToString()


def test_histogram_protos_refuse_empty_rows():
    from pitorch.train.tensorboard import histogram_protos

    with pytest.raises(ValueError, match=re.escape("values must have at least one element per row, got shape (3, 0)")):
        histogram_protos(np.zeros((3, 0)))
    with pytest.raises(ValueError, match="The histogram is empty"):   # every value beyond the edges
        histogram_protos(np.array([[1e21]]))


def test_a_new_event_file_sorts_after_the_existing_ones(tmp_path):
    """TensorBoard reads a run's event files in name order: a file made in the same second as an existing one
    (a run resumed right after it was killed), or after a clock step back, still sorts after it."""
    from pitorch.train.tensorboard import EventFile

    later = int(time.time()) + 5
    (tmp_path / f"events.out.tfevents.{later:010d}.host.99999.0").write_bytes(b"")
    new = EventFile(tmp_path)
    new.close()
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names[-1] == new.path.name and names[-1].split(".")[3] == f"{later + 1:010d}"
