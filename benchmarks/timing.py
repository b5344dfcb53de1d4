"""Timing helpers: warm-up, calibrated inner repeats, interleaved medians, thread settings, machine facts.

Absolute times on a shared machine are noise; ratios of timings taken in the same run, interleaved so that a
burst of load from elsewhere hits both sides alike, are not. Every measurement here is therefore a set of
functions timed round-robin: each sample calls one function ``number`` times back to back (``number`` chosen
so that a sample lasts at least ``min_time`` seconds), and the statistic reported is the median over samples.
"""

from __future__ import annotations

import contextlib
import math
import os
import platform
import statistics
import time
from collections.abc import Callable

import torch

__all__ = ["Stats", "interleaved", "measure", "num_threads", "machine_facts", "ratio"]


class Stats(dict):
    """Seconds per call: ``median``, ``min``, ``max``, the per-sample ``samples`` and the inner ``number``."""

    @property
    def median(self) -> float:
        return self["median"]


def _stats(samples: list[float], number: int) -> Stats:
    return Stats(median=statistics.median(samples), min=min(samples), max=max(samples), samples=samples,
                 number=number)


def _calibrate(fn: Callable[[], object], min_time: float, max_number: int) -> int:
    t = time.perf_counter()
    fn()
    dt = time.perf_counter() - t
    if dt <= 0:
        return max_number
    return int(min(max_number, max(1, math.ceil(min_time / dt))))


def interleaved(fns: dict[str, Callable[[], object]], *, repeats: int = 5, warmup: int = 1,
                min_time: float = 0.02, max_number: int = 10_000) -> dict[str, Stats]:
    """Time several functions round-robin; returns {name: Stats} in seconds per call.

    Args:
        fns: zero-argument callables (each call is one unit of work: a solve, a loop step).
        repeats: samples per function (the median is taken over them).
        warmup: untimed calls of each function first (allocations, lazy imports, caches).
        min_time: each sample lasts at least this long (inner repetitions are calibrated after warm-up).
        max_number: cap on the inner repetitions.
    """
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    numbers = {k: _calibrate(fn, min_time, max_number) for k, fn in fns.items()}
    samples: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(max(1, repeats)):
        for k, fn in fns.items():
            number = numbers[k]
            t = time.perf_counter()
            for _ in range(number):
                fn()
            samples[k].append((time.perf_counter() - t) / number)
    return {k: _stats(v, numbers[k]) for k, v in samples.items()}


def measure(fn: Callable[[], object], **kw) -> Stats:
    """Time one function (see :func:`interleaved`)."""
    return interleaved({"f": fn}, **kw)["f"]


def ratio(num: float, den: float) -> float:
    """num / den, NaN where either is missing, zero or not finite."""
    if not (isinstance(num, (int, float)) and isinstance(den, (int, float))):
        return float("nan")
    if not (math.isfinite(num) and math.isfinite(den)) or den == 0:
        return float("nan")
    return num / den


@contextlib.contextmanager
def num_threads(n: int | None):
    """Run the block with ``torch.set_num_threads(n)`` (None: leave it), restoring the old value after."""
    old = torch.get_num_threads()
    if n is not None and n != old:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != old:
            torch.set_num_threads(old)


def machine_facts() -> dict:
    """What the numbers were measured on."""
    import numpy
    import scipy

    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    try:
        load = list(os.getloadavg())
    except (AttributeError, OSError):
        load = None
    return {
        "nproc": affinity if affinity is not None else os.cpu_count(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "load_average": load,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
    }
