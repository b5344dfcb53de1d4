"""A body's per-step history and the measures of behaviour read from it: speed, joint amplitude, coverage,
upright, the path.

:class:`Rows` keeps rows appended once per step in one growing array, so that the window of the last rows behind
a measure is a slice. The measures are plain functions of those rows; :class:`models.bodies.GymWorld` keeps three
of them (the root's x displacements, its x, y path, the scaled joint angles, the height of its up-axis) and calls
these.
"""

from __future__ import annotations

import numpy as np

__all__ = ["Rows", "MemberRows", "CellCounter", "speed", "joint_amplitude", "joint_spread", "coverage",
           "visited_cells", "upright", "effector_coverage", "CELL", "EFFECTOR_CELL"]

CELL = 1.0
"""m: the side of the cells that ``coverage`` counts (METRA's ``MjNumUniqueCoords``)."""
EFFECTOR_CELL = 0.02
"""m: the side of the cells that ``effector_coverage`` counts (DEP-RL's reaching measure: 2 cm cubes)."""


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


class MemberRows:
    """Member k's rows of :class:`Rows` whose rows carry a leading member dimension (P, ...): what a world of a
    :class:`models.bodies.stack.BodyStack` reads its measures from. Views; the shared rows grow underneath."""

    def __init__(self, rows: Rows, k: int):
        self.rows, self.k = rows, int(k)
        self.shape = rows.shape[1:]

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, index):
        return self.array()[index]

    def append(self, row) -> None:
        raise TypeError("a member's rows are appended by its BodyStack, for all members at once")

    def last(self, k: int) -> np.ndarray:
        return self.rows.last(k)[:, self.k]

    def array(self) -> np.ndarray:
        return self.rows.array()[:, self.k]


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


def joint_spread(angles: Rows, window: int) -> float:
    """Over the last ``window`` steps, the standard deviation of each joint's angle as a fraction of the joint's
    range, mean over joints and bodies, from the scaled angles (steps, B, m) in [−1, 1] (a range of 2): half
    their standard deviation. A joint swept evenly over its whole range gives 1/√12 ≈ 0.29; a joint at rest 0."""
    return 0.5 * joint_amplitude(angles, window)


def effector_coverage(positions: np.ndarray, cell: float = EFFECTOR_CELL) -> float:
    """The number of distinct cubes of side ``cell`` that a site (a hand, a foot) visited, from its positions
    (steps, B, 3) over the run, mean over the B bodies: DEP-RL's state-space coverage of the end effector."""
    if not len(positions):
        return 0.0
    cells = np.floor(np.asarray(positions) / cell).astype(np.int64)
    return float(np.mean([len(np.unique(cells[:, b], axis=0)) for b in range(cells.shape[1])]))


def visited_cells(path: np.ndarray, ground: tuple[int, ...]) -> list[np.ndarray]:
    """Per body, the distinct cells (⌊x / CELL⌋, ⌊y / CELL⌋) its root visited, from the path (steps, B, 2), over
    the ``ground`` axes only (x alone for a planar runner): a list of B integer arrays (cells, len(ground))."""
    if not ground or not len(path):
        return [np.zeros((0, len(ground)), dtype=np.int64) for _ in range(path.shape[1])]
    cells = np.floor(path[:, :, list(ground)] / CELL).astype(np.int64)
    return [np.unique(cells[:, b], axis=0) for b in range(cells.shape[1])]


def coverage(path: np.ndarray, ground: tuple[int, ...]) -> float:
    """The number of distinct 1 m cells the root visited over the whole path (steps, B, 2), mean over bodies:
    METRA's coverage (Park et al. 2024, ``MjNumUniqueCoords``; also LSD's, DADS' and DIAYN's measure), over the
    (x, y) cells for a body that travels over the ground, over x alone for a planar runner (``ground``).
    0 for a fixed base."""
    if not ground:
        return 0.0
    return float(np.mean([len(c) for c in visited_cells(path, ground)]))


class CellCounter:
    """:func:`coverage` (or :func:`effector_coverage`) kept up to date as the path grows: each call folds in only the
    path's rows since the last one (a log step at step T costs O(new rows), not O(T log T) over the whole path),
    and gives the same number.

    Args:
        axes: the columns of the path's rows whose cells are counted (the ground axes of a root; all three of an
            effector's position).
        cell: the cells' side (:data:`CELL` for a root, :data:`EFFECTOR_CELL` for an effector).

    Cells are encoded as one int64 each (21 bits per axis, exact for |cells| < 2²⁰) and kept per body as a sorted
    array of the distinct codes."""

    BITS = 21

    def __init__(self, axes: tuple[int, ...], cell: float = CELL):
        if len(axes) > 3:
            raise ValueError(f"axes must name at most 3 columns, got {axes!r}")
        self.axes, self.cell = tuple(axes), float(cell)
        self._rows = None
        self._seen: list[np.ndarray] = []
        self._done = 0

    def count(self, path) -> float:
        """The coverage of ``path`` (a :class:`Rows` or :class:`MemberRows` of (B, d) rows): mean distinct cells."""
        if not self.axes:
            return 0.0
        if path is not self._rows or len(path) < self._done:     # another history (a reset, a loaded checkpoint)
            self._rows, self._done, self._seen = path, 0, []
        new = path.array()[self._done:]
        if len(new):
            cells = np.floor(new[:, :, list(self.axes)] / self.cell).astype(np.int64) + (1 << (self.BITS - 1))
            code = np.zeros(cells.shape[:2], dtype=np.int64)
            for i in range(len(self.axes)):
                code |= cells[..., i] << (self.BITS * i)
            if not self._seen:
                self._seen = [np.zeros(0, dtype=np.int64) for _ in range(code.shape[1])]
            self._seen = [np.union1d(seen, code[:, b]) for b, seen in enumerate(self._seen)]
            self._done = len(path)
        return float(np.mean([len(s) for s in self._seen])) if self._seen else 0.0


def upright(up: Rows) -> float:
    """The fraction of steps with the torso's up-axis above the horizontal (its z component, ``xmat[2, 2]``, > 0),
    mean over bodies, from the per-step z components (steps, B): 1 for a body that never fell over, 0 for a
    cheetah that has lain on its back since the first step."""
    if not len(up):
        return 0.0
    return float((up.array() > 0).mean())
