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

import json
import math
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter

__all__ = ["RunLogger", "TAGS"]

TAGS = ("info/pi_true", "info/pi_model", "info/pi_estimate", "controller/phi", "controller/spectral_radius",
        "controller/normality", "model/prediction_error", "model/response_error")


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
        self.writer = SummaryWriter(str(self.run_dir), purge_step=purge_step)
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
        per tag, a ``simple_value``, gathered into one summary: one write to the event queue instead of one
        per tag) and one line of ``metrics.jsonl``."""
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
            self.writer.file_writer.add_summary(Summary(value=summary), global_step=int(step))
        self._fh.write(json.dumps(row) + "\n")

    def histogram(self, tag: str, values, step: int) -> None:
        self.writer.add_histogram(tag, values, global_step=step)

    def figure(self, tag: str, fig, step: int) -> None:
        self.writer.add_figure(tag, fig, global_step=step, close=True)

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
        self.writer.file_writer.add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), global_step=step)

    def text(self, tag: str, text: str, step: int = 0) -> None:
        self.writer.add_text(tag, text, global_step=step)

    def hparams(self, hparams: dict, metrics: dict) -> None:
        """The HPARAMS tab's entry for this run: its hyperparameters and, as its metrics, its curves.

        Only the session summaries of the hparams plugin (session start with the hyperparameters, session end)
        are written, into this run's own event file, and no experiment summary: TensorBoard then builds the
        table from every session under the logdir, with the union of their hyperparameters and of their scalar
        tags as metrics, whose values are the last points of each run's own curves. (An experiment summary per
        run would list only that run's metrics, and TensorBoard shows the first one it finds, so runs of other
        experiments, or variants with other guard counters, would lose columns.) ``SummaryWriter.add_hparams``
        would also write each metric again as a scalar at step 0: in the run directory that is a step going
        backwards, and TensorBoard then drops every earlier point of the curve (one point per chart); in a
        sub-directory it adds a second, one-point run beside every real one. A final metric that has no curve
        (``controller/max_normality``) is written once, as a scalar at the run's last step.
        """
        from torch.utils.tensorboard.summary import hparams as hparams_summaries

        clean = {k: v for k, v in hparams.items() if isinstance(v, (int, float, str, bool))}
        names = {k: 0.0 for k, v in metrics.items() if isinstance(v, (int, float)) and math.isfinite(v)}
        for k in names:   # a final metric without a curve (e.g. controller/max_normality): one point at the end
            if k not in self.last:
                self.writer.add_scalar(k, float(metrics[k]), global_step=self.last_step)
        _, session_start, session_end = hparams_summaries(clean, names)
        for summary in (session_start, session_end):
            self.writer.file_writer.add_summary(summary, global_step=self.last_step)

    def flush(self) -> None:
        self._fh.flush()
        self.writer.flush()

    def close(self) -> None:
        self.flush()
        self._fh.close()
        self.writer.close()
