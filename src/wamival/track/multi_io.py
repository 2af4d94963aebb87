"""Tracks CSV: every confirmed track of the multi-target tracker, one row per track per frame.

Columns: ``frame,track_id,x,y,vx,vy,confirmed,detection_key,detection_index,distance,coasted,deleted``.
x = column, y = row in pixels of that frame; ``confirmed`` is 0 on the steps before the track's
confirmation (its tentative start), 1 after; ``detection_index`` is -1 and ``detection_key`` empty where
the track coasted; ``deleted`` is 1 on a track's last row when the tracker deleted it there. Rows are
sorted by frame, then track id. A deleted track's *tail*, the coasted steps after its last detection up
to its deletion, is left out unless ``tails=True`` (``track.multi_write_tails``): the tracker gave those
predictions up, and a vehicle that stopped or left the frame would otherwise be written on for
``track.delete_misses`` frames, false positives to any MOT metric. Only the first four columns are
needed to read a file back (:func:`read_tracks_csv`), so tracks written by another tracker can be
evaluated too.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wamival.errors import InputError
from wamival.io import atomic_path, read_csv_table
from wamival.track.multi import MultiTrackResult

__all__ = ["COLUMNS", "REQUIRED", "confirmed_rows", "read_tracks_csv", "TrackRows", "write_tracks_csv"]

COLUMNS = (
    "frame", "track_id", "x", "y", "vx", "vy", "confirmed", "detection_key", "detection_index", "distance",
    "coasted", "deleted",
)
REQUIRED = COLUMNS[:4]


def _written_rows(
    result: MultiTrackResult, first_frame: int | None, last_frame: int | None, tails: bool
):
    """(frame record, its detections, the row indices to write) per frame in range."""
    ids = result.confirmed_ids()
    last_hit: dict[int, int] = {}
    deleted: set[int] = set()
    for ft in result.frames:
        for track_id in ft.ids[ft.detection_index >= 0]:
            last_hit[int(track_id)] = ft.frame
        deleted.update(int(i) for i in ft.ids[ft.deleted])
    for ft, fd in zip(result.frames, result.detections, strict=True):
        lo = ft.frame if first_frame is None else first_frame
        hi = ft.frame if last_frame is None else last_frame
        if not lo <= ft.frame <= hi:
            continue
        keep = np.isin(ft.ids, ids)
        if not tails:
            keep &= ~np.array([int(i) in deleted and ft.frame > last_hit[int(i)] for i in ft.ids], bool)
        yield ft, fd, np.flatnonzero(keep)


def write_tracks_csv(
    path: str | os.PathLike[str], result: MultiTrackResult, *, first_frame: int | None = None,
    last_frame: int | None = None, tails: bool = False,
) -> int:
    """Write the steps of every track confirmed at some frame, in frames ``first_frame..last_frame``
    (default: all), atomically; a deleted track's tail only with ``tails`` (module docstring). Returns the
    number of tracks written."""
    written: set[int] = set()
    with atomic_path(path) as tmp, tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(COLUMNS)
        for ft, fd, rows in _written_rows(result, first_frame, last_frame, tails):
            for k in rows:
                index = int(ft.detection_index[k])
                written.add(int(ft.ids[k]))
                writer.writerow([
                    ft.frame, int(ft.ids[k]), *(repr(float(v)) for v in ft.mean[k]), int(ft.confirmed[k]),
                    fd.detections[index].key if index >= 0 else "", index, repr(float(ft.distance[k])),
                    int(index < 0), int(ft.deleted[k]),
                ])
    return len(written)


@dataclass(frozen=True, eq=False)
class TrackRows:
    """Tracks read from a tracks CSV.

    Attributes
    ----------
    frame, track_id : ndarray of shape (n,), int64
    xy : ndarray of shape (n, 2), float64
    """

    frame: np.ndarray
    track_id: np.ndarray
    xy: np.ndarray

    def at(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Track ids (k,) and positions (k, 2) on ``frame``."""
        sel = self.frame == frame
        return self.track_id[sel], self.xy[sel]


def confirmed_rows(
    result: MultiTrackResult, *, first_frame: int, last_frame: int, tails: bool = False
) -> TrackRows:
    """The rows :func:`write_tracks_csv` writes (frame, track id, position), without the file."""
    frames, ids, xy = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros((0, 2))]
    for ft, _, rows in _written_rows(result, first_frame, last_frame, tails):
        frames.append(np.full(len(rows), ft.frame, np.int64))
        ids.append(ft.ids[rows])
        xy.append(ft.mean[rows, :2])
    return TrackRows(np.concatenate(frames), np.concatenate(ids), np.concatenate(xy))


def read_tracks_csv(path: str | os.PathLike[str]) -> TrackRows:
    """Read the columns ``frame,track_id,x,y`` of a tracks CSV (further columns are ignored).

    Raises
    ------
    FileNotFoundError
        When the file does not exist.
    InputError
        On a missing column, a malformed row, a track listed twice on one frame, or frames out of order,
        naming the file and the line.
    """
    path = Path(path)
    frames, ids, xy = [], [], []
    seen: dict[tuple[int, int], int] = {}
    with read_csv_table(
        path,
        REQUIRED,
        what="tracks file",
        fix="write it with `wamival track SCENE --all --tracker multi`",
        expected=f"a tracks file starts with the columns {','.join(REQUIRED)} (one row per track per frame)",
    ) as rows:
        for lineno, row in rows:
            try:
                frame, tid = int(row["frame"] or ""), int(row["track_id"] or "")
                x, y = float(row["x"] or ""), float(row["y"] or "")
            except (TypeError, ValueError):
                raise InputError(
                    f"{path}: line {lineno} is malformed (frame, track_id integers; x, y numbers): {row}"
                ) from None
            if not (np.isfinite(x) and np.isfinite(y)):
                raise InputError(f"{path}: line {lineno} has a non-finite x or y: {row}")
            if not (1 <= frame < 2**62 and -(2**63) <= tid < 2**63):
                raise InputError(f"{path}: line {lineno}: frame must be >= 1 and track_id a 64-bit integer: "
                                 f"{row}")
            if frames and frame < frames[-1]:
                raise InputError(
                    f"{path}: line {lineno} is frame {frame} after frame {frames[-1]}; frames out of order, "
                    "sort the rows by frame"
                )
            if (frame, tid) in seen:  # pairs, not an arithmetic key that large ids would overflow
                raise InputError(
                    f"{path}: track {tid} has two rows on frame {frame} (lines {seen[frame, tid]} and "
                    f"{lineno}); keep one row per track per frame"
                )
            seen[frame, tid] = lineno
            frames.append(frame)
            ids.append(tid)
            xy.append((x, y))
    if not frames:
        raise InputError(f"{path}: no rows; the tracks file is empty")
    out = TrackRows(np.array(frames, np.int64), np.array(ids, np.int64), np.array(xy, np.float64))
    return out
