"""A body's per-step history and the measures of behaviour read from it: speed, joint amplitude, the path.

:class:`Rows` keeps rows appended once per step in one growing array, so that the window of the last rows behind
a measure is a slice. The measures are plain functions of those rows; :class:`models.bodies.GymWorld` keeps three
of them (the root's x displacements, its x, y path, the scaled joint angles) and calls these.
"""

from __future__ import annotations

import numpy as np

__all__ = ["Rows", "speed", "joint_amplitude"]


class Rows:
    """Rows of one shape appended once per step (a body's displacements, path, joint angles), kept in one
    array that doubles when full: a window of the last rows is a slice, not a stack of thousands of arrays at
    every log step."""

    def __init__(self, shape: tuple[int, ...], rows: np.ndarray | None = None):
        self.shape = tuple(shape)
        self._n = 0 if rows is None else len(rows)
        self._buf = np.zeros((max(1024, 2 * self._n), *self.shape))
        if rows is not None and self._n:
            self._buf[:self._n] = rows

    def append(self, row) -> None:
        if self._n == len(self._buf):
            self._buf = np.concatenate([self._buf, np.zeros_like(self._buf)])
        self._buf[self._n] = row
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, index):
        return self.array()[index]

    def last(self, k: int) -> np.ndarray:
        """The last k rows (fewer if there are fewer), oldest first: a view."""
        return self._buf[max(0, self._n - int(k)):self._n]

    def array(self) -> np.ndarray:
        """All rows, oldest first: a view."""
        return self._buf[:self._n]


def speed(dx: Rows, window: int, dt: float) -> float:
    """|Δx| over the last ``window`` steps divided by their simulated seconds (``window`` · ``dt``), mean over
    bodies (m/s), from the per-step x displacements ``dx`` (steps, B). Locomotion without a reward has no
    preferred direction, hence the absolute value per body."""
    w = min(int(window), len(dx))
    if w < 1:
        return 0.0
    total = dx.last(w).sum(0)
    return float(np.mean(np.abs(total)) / (w * dt))


def joint_amplitude(angles: Rows, window: int) -> float:
    """Standard deviation over the last ``window`` steps of the scaled joint angles (steps, B, m), mean over joints
    and bodies: 1/√3 ≈ 0.58 for angles spread evenly over the whole range."""
    if not len(angles):
        return 0.0
    x = angles.last(max(int(window), 2))
    return float(x.std(0).mean())
