"""Ground-truth CSV of a scene directory: ``frame,id,x,y,vx,vy,moving,length,width``.

One row per vehicle per frame; x = column, y = row in pixels of that frame; vx, vy in pixels per frame;
``moving`` is 0 or 1; frames are 1-based.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from wamival.errors import InputError
from wamival.io import atomic_path, read_csv_table
from wamival.types import GroundTruth

__all__ = ["COLUMNS", "read_ground_truth_csv", "write_ground_truth_csv"]

COLUMNS = ("frame", "id", "x", "y", "vx", "vy", "moving", "length", "width")


def write_ground_truth_csv(path: str | os.PathLike[str], truths: Iterable[GroundTruth]) -> None:
    """Write the ground truth of many frames, atomically."""
    with atomic_path(path) as tmp, tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(COLUMNS)
        for gt in truths:
            for i in range(len(gt)):
                writer.writerow([
                    gt.frame, int(gt.ids[i]), f"{gt.xy[i, 0]:.3f}", f"{gt.xy[i, 1]:.3f}",
                    f"{gt.velocity[i, 0]:.3f}", f"{gt.velocity[i, 1]:.3f}", int(gt.moving[i]),
                    f"{gt.length[i]:.2f}", f"{gt.width[i]:.2f}",
                ])


def read_ground_truth_csv(
    path: str | os.PathLike[str], *, n_frames: int | None = None
) -> dict[int, GroundTruth]:
    """Read a ground-truth CSV into ``{frame: GroundTruth}`` (frames without rows are absent).

    Vehicle ids are integers of int64 range, kept exactly (never through a float); ``moving`` is 0 or
    1; positions, velocities and sizes are finite. With ``n_frames`` given, a row for a frame outside
    1..n_frames is an error naming the line.

    Raises
    ------
    FileNotFoundError
        When ``path`` does not exist.
    InputError
        On any content that is not a ground-truth CSV, naming the file and the line.
    """
    path = Path(path)
    rows: dict[int, list[tuple[float, ...]]] = {}
    ids: dict[int, list[int]] = {}
    seen: dict[tuple[int, int], int] = {}
    with read_csv_table(path, COLUMNS, what="ground-truth file") as table:
        for lineno, row in table:
            try:
                frame, vehicle = int(row["frame"]), int(row["id"])
                values = tuple(float(row[c]) for c in COLUMNS[2:])
            except (TypeError, ValueError):
                raise InputError(f"{path}: line {lineno} is malformed: {row}") from None
            # length and width may be unknown (nan); nothing may be infinite
            if not all(math.isfinite(v) for v in values[:4]) or any(math.isinf(v) for v in values[5:]):
                raise InputError(f"{path}: line {lineno}: x, y, vx, vy must be finite numbers and length, "
                                 f"width finite or nan: {row}")
            if not _INT64_MIN <= vehicle <= _INT64_MAX:
                raise InputError(f"{path}: line {lineno}: vehicle id {vehicle} is outside the 64-bit integer "
                                 "range; renumber the vehicles")
            if values[4] not in (0.0, 1.0):
                raise InputError(f"{path}: line {lineno}: moving must be 0 or 1, got {row['moving']!r}")
            if frame < 1 or (n_frames is not None and frame > n_frames):
                limit = f"1..{n_frames}" if n_frames is not None else ">= 1"
                raise InputError(
                    f"{path}: line {lineno} is for frame {frame}, which does not exist (frames {limit}); "
                    "remove the row or add the frame"
                )
            key = (frame, vehicle)
            if key in seen:
                raise InputError(
                    f"{path}: line {lineno} repeats vehicle {vehicle} in frame {frame} (first on line "
                    f"{seen[key]}); remove one of them"
                )
            seen[key] = lineno
            rows.setdefault(frame, []).append(values)
            ids.setdefault(frame, []).append(vehicle)
    return {frame: _truth_from_rows(frame, ids[frame], r) for frame, r in sorted(rows.items())}


_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


def _truth_from_rows(frame: int, ids: list[int], rows: list[tuple[float, ...]]) -> GroundTruth:
    a = np.array(rows, dtype=np.float64).reshape(-1, 7)
    return GroundTruth(
        frame=frame, ids=np.array(ids, dtype=np.int64), xy=a[:, 0:2], velocity=a[:, 2:4],
        moving=a[:, 4] != 0, length=a[:, 5], width=a[:, 6],
    )
