"""Track CSV: one row per step.

Columns: ``frame,x,y,vx,vy``, then the upper triangle of the 4x4 covariance in the state order
[x, y, vx, vy] (``cov_x_x, cov_x_y, cov_x_vx, cov_x_vy, cov_y_y, ..., cov_vy_vy``), then
``detection_key`` (empty when coasted), ``detection_index`` (-1 when coasted), ``distance``
(Mahalanobis distance of the nearest detection, ``inf`` without detections), ``coasted``, ``halted``,
``homography_missing`` (0 or 1). x = column, y = row in pixels of that step's frame.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

from wamival.errors import InputError
from wamival.io import atomic_path, read_csv_table
from wamival.types import Track, TrackStep

__all__ = ["COLUMNS", "COV_COLUMNS", "read_track_csv", "write_track_csv"]

_NAMES = ("x", "y", "vx", "vy")
_UPPER = [(i, j) for i in range(4) for j in range(i, 4)]
COV_COLUMNS = tuple(f"cov_{_NAMES[i]}_{_NAMES[j]}" for i, j in _UPPER)
COLUMNS = (
    "frame", "x", "y", "vx", "vy", *COV_COLUMNS,
    "detection_key", "detection_index", "distance", "coasted", "halted", "homography_missing",
)


def write_track_csv(path: str | os.PathLike[str], track: Track) -> None:
    """Write ``track`` one row per step, atomically (full float precision, so reading it back is exact)."""
    with atomic_path(path) as tmp, tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(COLUMNS)
        for s in track.steps:
            writer.writerow([
                s.frame, *(repr(float(v)) for v in s.mean),
                *(repr(float(s.covariance[i, j])) for i, j in _UPPER),
                s.detection_key or "", -1 if s.detection_index is None else s.detection_index,
                repr(float(s.distance)), int(s.coasted), int(s.halted), int(s.homography_missing),
            ])


def _step_problem(frame: int, mean: np.ndarray, cov: np.ndarray, index: int, distance: float,
                  flags: list[int]) -> str | None:
    """What is wrong with one parsed step, or None."""
    if frame < 1:
        return f"frame {frame} is below 1 (frames are numbered from 1)"
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        return "the state and its covariance must be finite"
    if index < -1:
        return f"detection_index {index} is below -1 (-1 means coasted)"
    if distance < 0:
        return f"distance {distance} is negative (nan at the start step, inf without detections)"
    if any(f not in (0, 1) for f in flags):
        return f"coasted, halted and homography_missing must be 0 or 1, got {flags}"
    return None


def read_track_csv(path: str | os.PathLike[str], *, target_id: int | None = None) -> Track:
    """Read a track CSV back.

    The predicted state is not stored: the returned steps carry the posterior in its place, and the
    track's ``start_xy`` is step 0's position (the start point itself unless ``update_at_start``).

    Raises
    ------
    FileNotFoundError
        When the file does not exist.
    InputError
        (a ValueError) on a missing column, a malformed row (naming the line: a number that does not
        parse, a non-finite state or covariance, a frame below 1, a flag other than 0 or 1), or
        non-consecutive frames.
    """
    path = Path(path)
    steps = []
    with read_csv_table(path, COLUMNS, what="track file", fix="write it with `wamival track`") as rows:
        for lineno, row in rows:
            try:
                frame = int(row["frame"])
                mean = np.array([float(row[c]) for c in _NAMES])
                cov = np.zeros((4, 4))
                for (i, j), c in zip(_UPPER, COV_COLUMNS, strict=True):
                    cov[i, j] = cov[j, i] = float(row[c])
                index = int(row["detection_index"])
                distance = float(row["distance"])
                flags = [int(row[c]) for c in ("coasted", "halted", "homography_missing")]
            except (TypeError, ValueError, OverflowError):
                raise InputError(f"{path}: line {lineno} is malformed: {row}") from None
            problem = _step_problem(frame, mean, cov, index, distance, flags)
            if problem:
                raise InputError(f"{path}: line {lineno}: {problem}; write the file with `wamival track`")
            if steps and frame != steps[-1].frame + 1:
                raise InputError(f"{path}: line {lineno} is frame {frame} after frame {steps[-1].frame}; "
                                 "a track's frames are consecutive")
            steps.append(TrackStep(
                frame, mean, cov, mean, cov, row["detection_key"] or None, None if index < 0 else index,
                distance, bool(flags[0]), bool(flags[1]), bool(flags[2]),
            ))
    if not steps:
        raise InputError(f"{path}: no steps; the track file is empty")
    return Track(tuple(steps), steps[0].frame, steps[0].mean[:2].copy(), target_id)
