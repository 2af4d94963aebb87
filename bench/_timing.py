"""Timing for the benchmarks: the median of >= 5 repeats after a warm-up, with the min-max spread.

A single run on this shared 2-core machine moves by 2x with the load of others; the median of
several repeats after a warm-up (imports, caches, first-call allocations) and its spread say how far a
figure can be trusted. Ratios are formed from two timings measured in the same run, with the spread
of the ratio from the extremes (baseline min / ours max to baseline max / ours min).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

MIN_REPEATS = 5


@dataclass(frozen=True)
class Timing:
    """Seconds of each timed repeat (the warm-up is not among them)."""

    runs: tuple[float, ...]

    @property
    def median(self) -> float:
        return statistics.median(self.runs)

    @property
    def low(self) -> float:
        return min(self.runs)

    @property
    def high(self) -> float:
        return max(self.runs)

    def scaled(self, factor: float) -> Timing:
        """The same timing per unit of work (``factor`` = 1 / units)."""
        return Timing(tuple(r * factor for r in self.runs))

    def format(self, unit: str = "s", scale: float = 1.0, digits: int = 3) -> str:
        """``median (min-max, n=R) unit``, each value multiplied by ``scale`` (1e3 for ms)."""
        m, lo, hi = (v * scale for v in (self.median, self.low, self.high))
        return f"{m:.{digits}f} {unit} ({lo:.{digits}f}-{hi:.{digits}f}, n={len(self.runs)})"


def timed(fn: Callable[[], Any], *, repeats: int = MIN_REPEATS, warmup: int = 1) -> tuple[Timing, Any]:
    """Run ``fn`` ``warmup`` times untimed, then ``repeats`` times timed; the timing and the last result."""
    if repeats < MIN_REPEATS:
        raise ValueError(f"repeats must be >= {MIN_REPEATS} (a median of fewer is no figure), got {repeats}")
    result = None
    for _ in range(warmup):
        result = fn()
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        runs.append(time.perf_counter() - t0)
    return Timing(tuple(runs)), result


def ratio(baseline: Timing, ours: Timing) -> str:
    """``baseline / ours`` of the medians, with the spread from the extremes: ``12.3x (9.8-15.1x)``."""
    mid = baseline.median / ours.median
    return f"{mid:.1f}x ({baseline.low / ours.high:.1f}-{baseline.high / ours.low:.1f}x)"
