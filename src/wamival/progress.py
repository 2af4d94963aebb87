"""Progress bars for long work: counts, rate and time left, on stderr; silent when not a terminal
unless asked."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

__all__ = ["progress", "progress_bar"]

T = TypeVar("T")


def progress(iterable: Iterable[T], *, total: int | None = None, desc: str = "", unit: str = "it",
             enabled: bool | None = None) -> Iterator[T]:
    """Wrap ``iterable`` in a progress bar (tqdm) showing counts and time left.

    ``enabled=None`` shows the bar when stderr is a terminal and ``WAMIVAL_PROGRESS`` is not ``0``;
    ``WAMIVAL_PROGRESS=1`` forces it on (e.g. in logs).
    """
    if enabled is None:
        env = os.environ.get("WAMIVAL_PROGRESS")
        enabled = env == "1" or (env != "0" and sys.stderr.isatty())
    return iter(tqdm(iterable, total=total, desc=desc, unit=unit, disable=not enabled, dynamic_ncols=True))


def progress_bar(*, total: int, desc: str = "", unit: str = "it", enabled: bool | None = None) -> tqdm:
    """A manually updated bar (``bar.update(n)``, ``bar.set_postfix(...)``); use as a context manager."""
    if enabled is None:
        env = os.environ.get("WAMIVAL_PROGRESS")
        enabled = env == "1" or (env != "0" and sys.stderr.isatty())
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, dynamic_ncols=True)
