"""Checked numeric command-line options: finite, in range, and named in the error.

``type=number(low=0, low_open=True)`` makes argparse refuse ``--radius nan``, ``inf``, ``-1`` and ``0``
with ``argument --radius: must be a finite number > 0, got 'nan'`` before the command starts, so an
option given on the command line is held to the same rules as its configuration key (whose TOML and
``--set`` values :mod:`wamival.config` checks).

>>> number(low=0, low_open=True)("2.5")
2.5
>>> integer(low=1)("0")
Traceback (most recent call last):
...
argparse.ArgumentTypeError: must be an integer >= 1, got '0'
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable

__all__ = ["cpu_count", "integer", "number", "workers"]


def _bounds(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    parts = []
    if low is not None:
        parts.append(f"{'>' if low_open else '>='} {low:g}")
    if high is not None:
        parts.append(f"{'<' if high_open else '<='} {high:g}")
    return " and ".join(parts)


def number(*, low: float | None = None, high: float | None = None, low_open: bool = False,
           high_open: bool = False) -> Callable[[str], float]:
    """An argparse ``type``: a finite float within the bounds (open or closed)."""
    bounds = _bounds(low, high, low_open, high_open)
    want = "a finite number" + (f" {bounds}" if bounds else "")

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {want}, got {text!r}") from None
        ok = math.isfinite(value)
        ok = ok and (low is None or (value > low if low_open else value >= low))
        ok = ok and (high is None or (value < high if high_open else value <= high))
        if not ok:
            raise argparse.ArgumentTypeError(f"must be {want}, got {text!r}")
        return value

    return parse


def integer(*, low: int | None = None, high: int | None = None) -> Callable[[str], int]:
    """An argparse ``type``: an integer within ``low..high`` (inclusive)."""
    bounds = _bounds(low, high, False, False)
    want = "an integer" + (f" {bounds}" if bounds else "")

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {want}, got {text!r}") from None
        if (low is not None and value < low) or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"must be {want}, got {text!r}")
        return value

    return parse


def cpu_count() -> int:
    """The CPUs this process may use (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def workers(text: str) -> int:
    """An argparse ``type`` for ``--workers``: an integer in 1..the CPU count."""
    return integer(low=1, high=cpu_count())(text)
