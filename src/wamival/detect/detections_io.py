"""Detections files: what the detector found on each frame, with the homographies it estimated.

A detections file ``detections.csv`` has two siblings; together they hold a ``list[FrameDetections]``:

``detections.csv``
    Header ``frame,x,y,source,score,candidate,window,peak``; one row per detection; x = column,
    y = row in pixels of that frame; ``source`` is ``direct`` or ``regressed``; ``candidate``,
    ``window``, ``peak`` are the provenance of :class:`wamival.types.Detection` (``-1`` where it does
    not apply). Rows are grouped by frame, in the order of ``FrameDetections.detections``, so
    ``detection_index`` of a track step names the same detection after a round trip. Further
    columns are allowed and ignored on reading.
``detections_frames.csv``
    Header ``frame,n_detections,flags``: one row per frame, including frames without detections;
    ``flags`` joins ``FrameDetections.flags`` with ``;``. When this file is absent (a hand-made
    detections file), the frames are those named in the other two files, and a gap is an error.
``detections_homographies.csv``
    The homographies the detector estimated, in the layout of :mod:`wamival.scene.homographies`
    (the row ``from_frame = f - 1, to_frame = f`` is ``cur_from_prev`` of frame f). A frame without
    a row (the first frame, or a failed registration) has ``cur_from_prev = None``.

Frames are 1-based and must be consecutive: a missing frame is an error naming it and the fix.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from wamival.errors import InputError
from wamival.io import atomic_path, read_csv_table
from wamival.scene.homographies import Homographies, read_homographies_csv, write_homographies_csv
from wamival.types import Detection, FrameDetections

__all__ = [
    "COLUMNS",
    "FRAME_COLUMNS",
    "frames_path",
    "homographies_path",
    "read_detections_csv",
    "write_detections_csv",
]

COLUMNS = ("frame", "x", "y", "source", "score", "candidate", "window", "peak")
FRAME_COLUMNS = ("frame", "n_detections", "flags")


def homographies_path(path: str | os.PathLike[str]) -> Path:
    """The sibling file of ``path`` holding the estimated homographies: ``<stem>_homographies.csv``."""
    path = Path(path)
    return path.with_name(f"{path.stem}_homographies.csv")


def frames_path(path: str | os.PathLike[str]) -> Path:
    """The sibling file of ``path`` listing every frame: ``<stem>_frames.csv``."""
    path = Path(path)
    return path.with_name(f"{path.stem}_frames.csv")


def write_detections_csv(path: str | os.PathLike[str], frames: Sequence[FrameDetections]) -> None:
    """Write the detections of consecutive frames and their estimated homographies, atomically.

    Parameters
    ----------
    path : path-like
        The detections CSV; the siblings ``<stem>_frames.csv`` and ``<stem>_homographies.csv`` are
        written beside it.
    frames : sequence of FrameDetections
        In frame order, consecutive (frame numbers f, f + 1, ...).

    Raises
    ------
    ValueError
        When ``frames`` is empty or its frame numbers are not consecutive.
    """
    frames = list(frames)
    if not frames:
        raise ValueError("no frames to write; pass the FrameDetections of at least one frame")
    _check_consecutive([fd.frame for fd in frames], "frames to write")
    for fd in frames:
        for flag in fd.flags:
            if ";" in flag or "\n" in flag:
                raise ValueError(
                    f"frame {fd.frame}: flag {flag!r} contains ';' or a newline; rename the flag"
                )
    with atomic_path(path) as tmp, tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(COLUMNS)
        for fd in frames:
            for d in fd.detections:
                writer.writerow([
                    fd.frame, repr(float(d.x)), repr(float(d.y)), d.source, repr(float(d.score)),
                    int(d.candidate), int(d.window), int(d.peak),
                ])
    with atomic_path(frames_path(path)) as tmp, tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(FRAME_COLUMNS)
        for fd in frames:
            writer.writerow([fd.frame, len(fd.detections), ";".join(fd.flags)])
    with_h = [fd for fd in frames if fd.cur_from_prev is not None]
    homographies = Homographies(
        np.array([fd.frame - 1 for fd in with_h], dtype=np.int64),
        np.array([np.asarray(fd.cur_from_prev, dtype=np.float64) for fd in with_h]).reshape(-1, 3, 3),
    )
    write_homographies_csv(homographies_path(path), homographies)


def read_detections_csv(path: str | os.PathLike[str]) -> list[FrameDetections]:
    """Read a detections file and its siblings into one ``FrameDetections`` per frame, in frame order.

    Raises
    ------
    FileNotFoundError
        When ``path`` does not exist.
    ValueError
        On a missing column, a malformed row (naming the line), a missing frame, a detection count that
        disagrees with ``<stem>_frames.csv``, or a bad homography.
    """
    path = Path(path)
    by_frame: dict[int, list[Detection]] = {}
    with read_csv_table(path, COLUMNS, what="detections file", fix="write it with `wamival detect`") as rows:
        for lineno, row in rows:
            frame, detection = _parse_row(row, path, lineno)
            by_frame.setdefault(frame, []).append(detection)

    h_path = homographies_path(path)
    homographies = read_homographies_csv(h_path) if h_path.exists() else Homographies(
        np.zeros(0, np.int64), np.zeros((0, 3, 3))
    )
    pairs = zip(homographies.from_frames, homographies.matrices, strict=True)
    cur_from_prev = {int(f) + 1: m for f, m in pairs}

    f_path = frames_path(path)
    if f_path.exists():
        listed = _read_frames(f_path)
        for frame, dets in by_frame.items():
            if frame not in listed:
                raise InputError(
                    f"{path}: detections for frame {frame}, which {f_path.name} does not list; "
                    "add the frame there or remove the rows"
                )
            if len(dets) != listed[frame][0]:
                raise InputError(
                    f"{path}: frame {frame} has {len(dets)} detection rows but {f_path.name} says "
                    f"{listed[frame][0]}; the files are out of step, write them again"
                )
        numbers = sorted(listed)
        flags = {f: listed[f][1] for f in numbers}
    else:
        numbers = sorted(set(by_frame) | set(cur_from_prev))
        flags = {f: () for f in numbers}
    if not numbers:
        raise InputError(f"{path}: no frames (no detection rows and no frame list); the file is empty")
    _check_consecutive(numbers, str(path))
    stray = sorted(set(cur_from_prev) - set(numbers))
    if stray:
        raise InputError(
            f"{h_path}: homographies into frame(s) {stray} outside frames {numbers[0]}..{numbers[-1]}; "
            "remove those rows"
        )
    return [
        FrameDetections(
            frame=f,
            detections=tuple(by_frame.get(f, ())),
            cur_from_prev=cur_from_prev.get(f),
            flags=flags[f],
        )
        for f in numbers
    ]


def _parse_row(row: dict[str, str | None], path: Path, lineno: int) -> tuple[int, Detection]:
    try:
        frame = int(row["frame"] or "")
        values = [float(row[c] or "") for c in ("x", "y", "score")]
        provenance = [int(row[c] or "") for c in ("candidate", "window", "peak")]
    except (TypeError, ValueError):
        raise InputError(
            f"{path}: line {lineno} is malformed (frame, candidate, window, peak must be integers; "
            f"x, y, score numbers): {row}"
        ) from None
    if frame < 1:
        raise InputError(f"{path}: line {lineno} is for frame {frame}; frames are numbered from 1")
    if not all(np.isfinite(values)):
        raise InputError(f"{path}: line {lineno} has a non-finite x, y or score: {row}")
    try:
        detection = Detection(values[0], values[1], values[2], str(row["source"]), *provenance)
    except ValueError as exc:
        raise InputError(f"{path}: line {lineno}: {exc}") from None
    return frame, detection


def _read_frames(path: Path) -> dict[int, tuple[int, tuple[str, ...]]]:
    listed: dict[int, tuple[int, tuple[str, ...]]] = {}
    with read_csv_table(path, FRAME_COLUMNS, what="frame list") as rows:
        for lineno, row in rows:
            try:
                frame, count = int(row["frame"] or ""), int(row["n_detections"] or "")
            except (TypeError, ValueError):
                raise InputError(
                    f"{path}: line {lineno} is malformed (frame, n_detections must be integers): {row}"
                ) from None
            if frame in listed:
                raise InputError(f"{path}: line {lineno} lists frame {frame} a second time; remove one row")
            raw = row["flags"] or ""
            listed[frame] = (count, tuple(raw.split(";")) if raw else ())
    return listed


def _check_consecutive(numbers: Sequence[int], what: str) -> None:
    numbers = list(numbers)
    if numbers[0] < 1:
        raise InputError(f"{what}: frame {numbers[0]}; frames are numbered from 1")
    for a, b in zip(numbers[:-1], numbers[1:], strict=True):
        if b != a + 1:
            gap = f"frame {a + 1}" if b == a + 2 else f"frames {a + 1}..{b - 1}"
            raise InputError(
                f"{what}: {gap} missing (frames must be consecutive); give every frame from "
                f"{numbers[0]} to {numbers[-1]}, with no detection rows where a frame has none"
            )
