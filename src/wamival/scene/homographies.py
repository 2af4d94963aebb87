"""Frame-to-frame homography files: the CSV layout of the shared WPAFB file, and its MATLAB original.

CSV layout: header ``from_frame,to_frame,h11,h12,h13,h21,h22,h23,h31,h32,h33``; one row per matrix,
row-major; row k maps pixel coordinates (x = column, y = row) of frame ``from_frame`` into frame
``to_frame = from_frame + 1``: ``[x', y', w]^T = H [x, y, 1]^T``, then divide by w. Frames are 1-based.
In the names of :mod:`wamival.geometry`, each matrix is ``next_from_cur`` of its ``from_frame``.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wamival.errors import InputError, require_file
from wamival.geometry import check_homography
from wamival.io import atomic_path, read_csv_table

__all__ = [
    "COLUMNS",
    "Homographies",
    "read_homographies",
    "read_homographies_csv",
    "read_homographies_mat",
    "write_homographies_csv",
]

COLUMNS = ("from_frame", "to_frame", "h11", "h12", "h13", "h21", "h22", "h23", "h31", "h32", "h33")


@dataclass(frozen=True, eq=False)
class Homographies:
    """A sequence of frame-to-frame homographies.

    Attributes
    ----------
    from_frames : ndarray of shape (M,), int64
        1-based source frame of each matrix; the target is ``from_frames + 1``.
    matrices : ndarray of shape (M, 3, 3), float64
        ``matrices[i]`` maps frame ``from_frames[i]`` into frame ``from_frames[i] + 1``.
    """

    from_frames: np.ndarray
    matrices: np.ndarray

    def __len__(self) -> int:
        return len(self.from_frames)

    def next_from_cur(self, frame: int) -> np.ndarray:
        """The matrix mapping ``frame`` into ``frame + 1``; ``KeyError`` when absent."""
        hit = np.flatnonzero(self.from_frames == frame)
        if hit.size == 0:
            raise KeyError(f"no homography from frame {frame} to frame {frame + 1}")
        return self.matrices[hit[0]].copy()

    def cur_from_prev(self, frame: int) -> np.ndarray:
        """The matrix mapping ``frame - 1`` into ``frame``; ``KeyError`` when absent."""
        return self.next_from_cur(frame - 1)


def _validated(
    from_frames: list[int], to_frames: list[int], mats: list[np.ndarray], source: str
) -> Homographies:
    checked = []
    seen: dict[int, int] = {}
    for i, (f, t, h) in enumerate(zip(from_frames, to_frames, mats, strict=True)):
        if t != f + 1:
            raise InputError(
                f"{source}: row {i + 1} maps frame {f} to {t}; rows must map a frame to the next one"
            )
        if f < 1:
            raise InputError(f"{source}: row {i + 1} maps frame {f} to {t}; frames are numbered from 1, so "
                             "remove that row")
        if f in seen:
            raise InputError(f"{source}: rows {seen[f]} and {i + 1} both map frame {f} to {t}; remove one")
        seen[f] = i + 1
        try:
            checked.append(check_homography(h, f"{source}: homography of row {i + 1} (frame {f} -> {t})"))
        except ValueError as exc:
            raise InputError(f"{exc}; fix or remove that row") from None
    arr = np.array(checked, dtype=np.float64).reshape(-1, 3, 3)
    return Homographies(np.asarray(from_frames, dtype=np.int64), arr)


def read_homographies_csv(path: str | os.PathLike[str]) -> Homographies:
    """Read a homography CSV; :class:`~wamival.errors.InputError` naming the file, the row and the fix on
    bad content (``FileNotFoundError`` when it does not exist)."""
    path = Path(path)
    froms, tos, mats = [], [], []
    with read_csv_table(path, COLUMNS, what="homography file") as rows:
        for lineno, row in rows:
            try:
                froms.append(int(row["from_frame"]))
                tos.append(int(row["to_frame"]))
                mats.append(np.array([float(row[c]) for c in COLUMNS[2:]]).reshape(3, 3))
            except (TypeError, ValueError):
                raise InputError(f"{path}: line {lineno} is not a row of numbers: {row}") from None
    return _validated(froms, tos, mats, str(path))


def write_homographies_csv(path: str | os.PathLike[str], homographies: Homographies) -> None:
    """Write ``homographies`` in the CSV layout, atomically."""
    with atomic_path(path) as tmp, tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(COLUMNS)
        for f, h in zip(homographies.from_frames, homographies.matrices, strict=True):
            writer.writerow([int(f), int(f) + 1, *(repr(float(v)) for v in h.reshape(-1))])


def read_homographies_mat(path: str | os.PathLike[str], variable: str = "TransMatrix") -> Homographies:
    """Read the MATLAB v7.3 file of the WPAFB homographies (a cell array of 3x3 matrices).

    Cell k (1-based) maps frame k into frame k + 1; empty cells (the last one of the WPAFB file) are
    skipped. Read through ``hdf5storage``, which undoes MATLAB's column-major storage (plain h5py gives
    the matrices transposed).
    """
    import hdf5storage

    path = require_file(path, f"a MATLAB v7.3 file holding the cell array {variable}")
    try:
        data = hdf5storage.loadmat(str(path), variable_names=[variable])
    except Exception as exc:  # h5py raises OSError, hdf5storage various types for a non-HDF5 file
        raise InputError(f"{path} is not a MATLAB v7.3 (HDF5) file: {exc}") from None
    if variable not in data:
        raise InputError(f"{path} has no variable {variable!r}")
    cells = np.asarray(data[variable], dtype=object).reshape(-1)
    froms, mats = [], []
    for k, cell in enumerate(cells, start=1):
        mat = np.asarray(cell, dtype=np.float64)
        if mat.size == 0:
            continue
        froms.append(k)
        mats.append(mat)
    return _validated(froms, [f + 1 for f in froms], mats, str(path))


def read_homographies(path: str | os.PathLike[str]) -> Homographies:
    """Read a homography file by its suffix: ``.csv`` or ``.mat``."""
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        return read_homographies_csv(path)
    if suffix == ".mat":
        return read_homographies_mat(path)
    raise InputError(f"homography file {path}: unknown format {suffix!r}; give a .csv or .mat file")
