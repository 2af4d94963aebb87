"""Ground-truth CSV of a scene directory: ``frame,id,x,y,vx,vy,moving,length,width``.

One row per vehicle per frame; x = column, y = row in pixels of that frame; vx, vy in pixels per frame;
``moving`` is 0 or 1; frames are 1-based.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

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

    With ``n_frames`` given, a row for a frame outside 1..n_frames is an error naming the line.
    """
    path = Path(path)
    rows: dict[int, list[tuple[float, ...]]] = {}
    seen: dict[tuple[int, int], int] = {}
    with read_csv_table(path, COLUMNS, what="ground-truth file") as table:
        for lineno, row in table:
            try:
                frame = int(row["frame"])
                values = (int(row["id"]), *(float(row[c]) for c in COLUMNS[2:]))
            except (TypeError, ValueError):
                raise ValueError(f"{path}: line {lineno} is malformed: {row}") from None
            if frame < 1 or (n_frames is not None and frame > n_frames):
                limit = f"1..{n_frames}" if n_frames is not None else ">= 1"
                raise ValueError(
                    f"{path}: line {lineno} is for frame {frame}, which does not exist (frames {limit}); "
                    "remove the row or add the frame"
                )
            key = (frame, int(values[0]))
            if key in seen:
                raise ValueError(
                    f"{path}: line {lineno} repeats vehicle {key[1]} in frame {frame} (first on line "
                    f"{seen[key]}); remove one of them"
                )
            seen[key] = lineno
            rows.setdefault(frame, []).append(values)
    return {frame: _truth_from_rows(frame, r) for frame, r in sorted(rows.items())}


def _truth_from_rows(frame: int, rows: list[tuple[float, ...]]) -> GroundTruth:
    a = np.array(rows, dtype=np.float64).reshape(-1, 8)
    return GroundTruth(
        frame=frame, ids=a[:, 0].astype(np.int64), xy=a[:, 1:3], velocity=a[:, 3:5],
        moving=a[:, 5] != 0, length=a[:, 6], width=a[:, 7],
    )
