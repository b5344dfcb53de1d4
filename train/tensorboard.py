"""TensorBoard logging with a documented tag contract, plus a JSON-lines copy of every scalar.

Tags (grouped with slashes):

=============================  =====================================================================
tag                            meaning
=============================  =====================================================================
info/pi_true                   closed-form PI of the true closed loop R = T + V C with D = D1 + V D2 Vᵀ
info/pi_model                  closed-form PI of the learned model R̂ = T̂ + V̂ C with the learned noise D̂
info/pi_estimate               online Gaussian plug-in estimate from the sampled sensor stream
controller/phi                 rotation angle (radians, [0, π]) of the dominant eigenvalue of R (n ≥ 2)
controller/spectral_radius     spectral radius of R
controller/normality           ‖[R, Rᵀ]‖_F (0 for normal R)
controller/c, controller/angle the rotation controller's own c and φ (rotation controllers only)
controller/lr                  the learning rate of the controller's next update (first parameter group)
model/prediction_error         mean squared prediction error ‖ξ‖² of the forward model
model/response_error           ‖V̂ − V‖_F (where the true V is known)
model/world_error              ‖T̂ − T‖_F
guard/...                      counts of the loop's numerical guards (rejected steps, unstable models)
=============================  =====================================================================

``metrics.jsonl`` in the run directory holds one line per logging step with every scalar of that step, so
runs can be compared exactly (resume tests do) without parsing event files.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import socket
import struct
import time
from pathlib import Path

__all__ = ["RunLogger", "RunLoggers", "EventFile", "TAGS", "histogram_protos"]

TAGS = ("info/pi_true", "info/pi_model", "info/pi_estimate", "controller/phi", "controller/spectral_radius",
        "controller/normality", "model/prediction_error", "model/response_error")


_FILE_COUNTER = itertools.count()


def _crc32c_function():
    """CRC-32C (Castagnoli) of bytes: google-crc32c's C implementation (a dependency), else TensorBoard's own
    pure-Python one, which costs about 25 µs for a logging step's record (most of the logger's time)."""
    try:
        import google_crc32c

        return google_crc32c.value
    except ImportError:   # pragma: no cover - the dependency is installed
        from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import crc32c

        return crc32c


_CRC32C = _crc32c_function()


def masked_crc32c(data: bytes) -> int:
    """The TFRecord format's masked CRC: rotate the CRC-32C right by 15 bits and add 0xa282ead8 (mod 2³²)."""
    crc = _CRC32C(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def tf_record(data: bytes) -> bytes:
    """One TFRecord: the length (uint64), its masked CRC, the data, the data's masked CRC (little-endian) — the
    framing of TensorBoard's event files."""
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", masked_crc32c(header)) + data + struct.pack("<I", masked_crc32c(data))


def _default_bins() -> list[float]:
    """TensorFlow's default histogram bucket edges (what ``SummaryWriter.add_histogram(bins="tensorflow")``
    uses): ±1e-12 · 1.1^k up to 1e20, and 0."""
    edges, v = [], 1e-12
    while v < 1e20:
        edges.append(v)
        v *= 1.1
    return [-x for x in reversed(edges)] + [0.0] + edges


_BINS = _default_bins()
_EDGES = None   # _BINS as a float64 array, made at the first histogram


def _packed_doubles(field: int, x) -> bytes:
    """Protobuf wire format of a packed repeated double field: key, byte length (varint), little-endian doubles."""
    data = x.astype("<f8").tobytes()
    n, length = len(data), bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        length.append(low | 0x80 if n else low)
        if not n:
            return bytes([field << 3 | 2]) + bytes(length) + data


def histogram_protos(values) -> list:
    """``HistogramProto`` s of the rows of ``values`` (P, ...): row k's proto equals
    ``torch.utils.tensorboard.summary.make_histogram(values[k].astype(float), bins=_BINS)`` field by field
    (what ``SummaryWriter.add_histogram(bins="tensorflow")`` writes).

    Two things make that slow for a population: ``np.histogram`` per row checks and converts the 1,551 edges
    each time (0.3 ms), and building the proto from Python lists of its ≈1,000 buckets costs 0.6 ms (the
    protobuf runtime appends the floats one by one): 64 members' histograms took 60 ms at each histogram step.
    Here the bucket counts of all rows come from one ``searchsorted`` and one ``bincount``, and each proto is
    parsed from its wire format written with NumPy (fields 1-5: min, max, num, sum, sum_squares as doubles;
    6, 7: bucket_limit, bucket as packed doubles).

    np.histogram's buckets are [e_i, e_{i+1}), the last one closed; values outside [e_0, e_last] are not
    counted. The proto keeps the buckets from the one before the first non-empty bucket (an empty bucket at
    the left edge if there is none) to the last non-empty one, and their right limits."""
    import numpy as np
    from tensorboard.compat.proto.summary_pb2 import HistogramProto

    global _EDGES
    if _EDGES is None:
        _EDGES = np.asarray(_BINS, dtype=np.float64)
    edges = _EDGES
    values = np.asarray(values, dtype=np.float64)
    rows = values.reshape(values.shape[0], -1) if values.ndim else values.reshape(1, 1)
    if rows.shape[1] == 0:
        raise ValueError(f"values must have at least one element per row, got shape {tuple(values.shape)}")
    nb = len(edges) - 1
    idx = np.searchsorted(edges, rows, side="right") - 1
    idx[rows == edges[-1]] = nb - 1                       # the last bucket is closed on the right
    inside = (idx >= 0) & (idx < nb)
    flat = (idx + nb * np.arange(rows.shape[0])[:, None])[inside]
    counts = np.bincount(flat, minlength=rows.shape[0] * nb).reshape(rows.shape[0], nb)
    protos = []
    for k in range(rows.shape[0]):
        row, c = rows[k], counts[k]
        nonzero = np.flatnonzero(c)
        if nonzero.size == 0:   # make_histogram's own error for the same input
            raise ValueError("The histogram is empty, please file a bug report.")
        start, end = int(nonzero[0]), int(nonzero[-1]) + 1
        bucket = c[start - 1:end] if start > 0 else np.concatenate([[0], c[:end]])
        wire = struct.pack("<BdBdBdBdBd", 0x09, row.min(), 0x11, row.max(), 0x19, len(row), 0x21, row.sum(),
                           0x29, row.dot(row))   # key = field << 3 | 1 (64-bit)
        wire += _packed_doubles(6, edges[start:end + 1]) + _packed_doubles(7, bucket)
        protos.append(HistogramProto.FromString(wire))
    return protos


def event_file_time(logdir: str | Path) -> int:
    """The time for a new event file's name in ``logdir``: now, in whole seconds, or one second after the latest
    existing file's if that is not earlier (so that the new file's name sorts after every existing one)."""
    now = int(time.time())
    times = []
    for f in Path(logdir).glob("events.out.tfevents.*"):
        part = f.name.split(".")[3]
        if part.isdigit():
            times.append(int(part))
    return max([now, *(t + 1 for t in times)])


class EventFile:
    """A TensorBoard event file written in the calling thread: TFRecords (:func:`tf_record`, the framing of
    TensorBoard's ``RecordWriter``, with the CRC in C) of ``Event`` protos, but no writer thread and no queue.
    ``torch.utils.tensorboard.SummaryWriter`` starts one thread per run directory; a population of hundreds of
    members, each logging to its own directory, would run hundreds of threads that contend with the training
    loop for the interpreter at every logging step.

    The file is named as TensorBoard names its own (``events.out.tfevents.{time}.{host}.{pid}.{n}``) and starts
    with the version record. With ``purge_step`` (a resumed run) a ``SessionLog.START`` at that step follows,
    which tells TensorBoard to drop the earlier files' events from that step on, as ``SummaryWriter(purge_step=…)``
    does. TensorBoard reads a directory's event files in the order of their names, so the time in a new file's
    name is later than every existing file's (:func:`event_file_time`): a run resumed within the second it was
    killed in would otherwise sort before the killed run's file when its pid is smaller, and TensorBoard would
    then read the old events last, as a restart, and keep only them. Records are buffered; :meth:`flush` puts
    them on disk.
    """

    def __init__(self, logdir: str | Path, purge_step: int | None = None):
        from tensorboard.compat.proto.event_pb2 import Event, SessionLog

        self._Event = Event
        stamp = event_file_time(logdir)
        name = f"events.out.tfevents.{stamp:010d}.{socket.gethostname()}.{os.getpid()}.{next(_FILE_COUNTER)}"
        self.path = Path(logdir) / name
        self._fh = open(self.path, "wb")  # noqa: SIM115 (kept open for the run)
        self.add_event(Event(wall_time=time.time(), file_version="brain.Event:2"))
        if purge_step is not None:
            self.add_event(Event(wall_time=time.time(), step=int(purge_step), file_version="brain.Event:2"))
            self.add_event(Event(wall_time=time.time(), step=int(purge_step),
                                 session_log=SessionLog(status=SessionLog.START)))

    def add_event(self, event) -> None:
        self._fh.write(tf_record(event.SerializeToString()))

    def add_summary(self, summary, global_step: int) -> None:
        self.add_event(self._Event(wall_time=time.time(), step=int(global_step), summary=summary))

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            self._fh.close()


class RunLogger:
    """Scalars, histograms and figures to TensorBoard and ``metrics.jsonl``.

    Args:
        run_dir: the run directory (created).
        purge_step: on resume, the first step after the checkpoint: the interrupted run's events from this
            step on are dropped from TensorBoard (``SummaryWriter(purge_step=...)``) and from ``metrics.jsonl``.
    """

    def __init__(self, run_dir: str | Path, purge_step: int | None = None):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.events = EventFile(self.run_dir, purge_step=purge_step)
        self.jsonl = self.run_dir / "metrics.jsonl"
        lines = [line for line in self.jsonl.read_text().splitlines() if line] if self.jsonl.exists() else []
        rows = [json.loads(line) for line in lines]
        if purge_step is not None and lines:
            kept = [(line, row) for line, row in zip(lines, rows, strict=True) if row["step"] < purge_step]
            self.jsonl.write_text("".join(line + "\n" for line, _ in kept))
            rows = [row for _, row in kept]
        self.last: dict[str, float] = {}
        self.last_step = 0
        for row in rows:
            self.last_step = max(self.last_step, int(row["step"]))
            self.last.update({k: v for k, v in row.items() if k != "step"})
        self._fh = open(self.jsonl, "a")  # noqa: SIM115 (kept open for the run)

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """One logging step's scalars: one TensorBoard event holding all of them (what ``add_scalar`` writes
        per tag, a ``simple_value``, gathered into one summary: one record instead of one per tag) and one line
        of ``metrics.jsonl``."""
        from tensorboard.compat.proto.summary_pb2 import Summary

        row = {"step": int(step)}
        self.last_step = max(self.last_step, int(step))
        summary = []
        for tag, value in values.items():
            value = float(value)
            summary.append(Summary.Value(tag=tag, simple_value=value))
            row[tag] = value if math.isfinite(value) else str(value)
            self.last[tag] = row[tag]
        if summary:
            self.events.add_summary(Summary(value=summary), global_step=int(step))
        self._fh.write(json.dumps(row) + "\n")

    def histogram(self, tag: str, values, step: int, proto=None) -> None:
        """A histogram of ``values`` (any shape), as ``SummaryWriter.add_histogram(bins="tensorflow")`` writes
        it; ``proto``: its ``HistogramProto`` already made (:func:`histogram_protos` of many runs at once)."""
        from tensorboard.compat.proto.summary_pb2 import Summary

        if proto is None:
            values = values.detach().cpu().numpy() if hasattr(values, "detach") else values
            proto = histogram_protos([values])[0]
        self.events.add_summary(Summary(value=[Summary.Value(tag=tag, histo=proto)]), global_step=step)

    def figure(self, tag: str, fig, step: int) -> None:
        """A matplotlib figure as a PNG image (what ``SummaryWriter.add_figure`` shows); the figure is closed."""
        import io

        import matplotlib.pyplot as plt
        from tensorboard.compat.proto.summary_pb2 import Summary

        buf = io.BytesIO()
        fig.canvas.draw()
        W, H = fig.canvas.get_width_height()
        fig.savefig(buf, format="png")
        plt.close(fig)
        image = Summary.Image(height=H, width=W, colorspace=4, encoded_image_string=buf.getvalue())
        self.events.add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), global_step=step)

    def animation(self, tag: str, frames, step: int, fps: float = 12.5) -> None:
        """Frames (T, H, W, 3) uint8 as one animated GIF image: TensorBoard's IMAGES tab shows it playing
        (what ``add_video`` does, without its moviepy dependency)."""
        import io

        import imageio.v3 as iio
        from tensorboard.compat.proto.summary_pb2 import Summary

        buf = io.BytesIO()
        iio.imwrite(buf, frames, extension=".gif", duration=1000.0 / fps, loop=0)
        T, H, W, _ = frames.shape
        image = Summary.Image(height=H, width=W, colorspace=3, encoded_image_string=buf.getvalue())
        self.events.add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), global_step=step)

    def text(self, tag: str, text: str, step: int = 0) -> None:
        from torch.utils.tensorboard.summary import text as text_summary

        self.events.add_summary(text_summary(tag, text), global_step=step)

    def hparams(self, hparams: dict, metrics: dict, experiment=None) -> None:
        """The HPARAMS tab's entry for this run: its hyperparameters and, as its metrics, its curves.

        The session summaries of the hparams plugin (session start with the hyperparameters, session end) go into
        this run's own event file, after ``experiment``, the experiment summary that declares the table's
        columns (:func:`pitorch.train.hparams.experiment_summary`: the same for every run, so that whichever one
        TensorBoard finds first, runs of other experiments keep their columns). Each metric's value is the last
        point of the run's own curve. ``SummaryWriter.add_hparams`` would also write each metric again as a
        scalar at step 0: in the run directory that is a step going backwards, and TensorBoard then drops every
        earlier point of the curve (one point per chart); in a sub-directory it adds a second, one-point run
        beside every real one. A final metric that has no curve (``controller/max_normality``) is written once,
        as a scalar at the run's last step.
        """
        from torch.utils.tensorboard.summary import hparams as hparams_summaries

        clean = {k: v for k, v in hparams.items() if isinstance(v, (int, float, str, bool))}
        names = {k: 0.0 for k, v in metrics.items() if isinstance(v, (int, float)) and math.isfinite(v)}
        for k in names:   # a final metric without a curve (e.g. controller/max_normality): one point at the end
            if k not in self.last:
                from tensorboard.compat.proto.summary_pb2 import Summary

                value = Summary.Value(tag=k, simple_value=float(metrics[k]))
                self.events.add_summary(Summary(value=[value]), global_step=self.last_step)
        _, session_start, session_end = hparams_summaries(clean, names)
        for summary in (*(() if experiment is None else (experiment,)), session_start, session_end):
            self.events.add_summary(summary, global_step=self.last_step)

    def flush(self) -> None:
        self._fh.flush()
        self.events.flush()

    def close(self) -> None:
        self.flush()
        self._fh.close()
        self.events.close()


class RunLoggers:
    """One :class:`RunLogger` per member of a loop, flushed and closed together."""

    def __init__(self, loggers):
        self.loggers = list(loggers)

    def flush(self) -> None:
        for lg in self.loggers:
            lg.flush()

    def close(self) -> None:
        for lg in self.loggers:
            lg.close()
