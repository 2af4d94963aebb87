"""Reader of the WPAFB 2009 data set (AFRL Wright-Patterson Air Force Base wide-area motion imagery).

The real data is not shipped; this module reads it from disk in the layout most users convert it to,
and yields the same records (:class:`wamival.types.Frame`, :class:`wamival.types.GroundTruth`) as the
synthetic scene, so every later stage runs on either.

Layout inside ``root`` (the defaults of :func:`open_wpafb`; each file can also be named explicitly):

- **frames**: ``frame000001.png``, ``frame000002.png``, ... (1-based, contiguous) in ``root`` or in
  ``root/frames``; ``.tif`` / ``.tiff`` work the same way, and NITF (``frame%06d.ntf`` or
  ``frame%06d.r0``) through the optional extra ``pip install wamival[nitf]`` (rasterio, which bundles
  GDAL's NITF driver). A colour frame is converted to grey (ITU-R BT.601 weights); a 16-bit frame is
  scaled linearly to 8 bits (0..65535 -> 0..255).
- **ground truth**: the one file matching ``*truth*.csv`` in ``root`` (e.g. the AFRL file
  ``20091021_truth_rset0_frames0100-0611.csv``). Columns are found by name, in any case and any order;
  extra columns (latitude, longitude, ...) are ignored: ``FRAME_NUMBER``, the vehicle identity (``id``,
  ``TRACK_ID`` or ``TARGET_ID``), ``X`` (column) and ``Y`` (row) in pixels of the full frame. Frame 1 of
  the converted frames is ground-truth frame 100, so ``converted = FRAME_NUMBER - truth_offset`` with
  ``truth_offset = 99``.
- **homographies**: the one file matching ``*homograph*.csv``, ``*homograph*.mat`` or
  ``TransformationMatrices*.mat`` in ``root`` (the layouts of :mod:`wamival.scene.homographies`); it must
  hold one matrix from every frame but the last to the next.

Derived ground truth: a vehicle's velocity (pixels per frame, in the pixels of its frame) is its
position minus its position in the previous frame carried into this frame by the true homography
(camera motion removed); at its first frame the next frame's position, carried back, is used instead;
a vehicle seen in one frame only has zero velocity. Without homographies the frames are taken to be
stabilised (the camera motion is assumed to be the identity). ``moving`` applies the published WPAFB
rule, at least 0.8 m per frame, as a pixel threshold: the default ``moving_threshold_px = 1.6`` is
0.8 m at 0.5 m per pixel; use 3.2 for a ground sample distance of 0.25 m. ``length`` and ``width`` are
NaN (the WPAFB annotations are points).

Everything is checked when the scene is opened (file names, contiguity, each frame file's header and
size, every ground-truth row, every homography), but pixels are decoded only when a frame is asked for:
real frames are 12000 x 10000 px.
"""

from __future__ import annotations

import csv
import os
import re
import struct
import warnings
from collections.abc import Iterable, Sequence
from fnmatch import fnmatch
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from wamival.config import FRAME_RATE_HZ, WpafbConfig
from wamival.errors import InputError, reading, require_file
from wamival.io import atomic_path
from wamival.scene.base import Scene
from wamival.scene.homographies import Homographies, read_homographies
from wamival.types import Frame, GroundTruth

__all__ = [
    "DEFAULT_MOVING_THRESHOLD_PX",
    "DEFAULT_TRUTH_OFFSET",
    "TRUTH_COLUMNS",
    "WPAFB_FRAME_RATE_HZ",
    "find_frames",
    "open_wpafb",
    "read_frame_image",
    "read_frame_size",
    "read_wpafb_truth",
    "WpafbScene",
    "write_wpafb_truth_csv",
]

#: Converted frame 1 is ground-truth frame 100 of the AFRL truth files (the ``[wpafb]`` default).
DEFAULT_TRUTH_OFFSET = WpafbConfig.truth_offset
#: The published "moving" rule, 0.8 m per frame, at 0.5 m per pixel (the ``[wpafb]`` default).
DEFAULT_MOVING_THRESHOLD_PX = WpafbConfig.moving_threshold_px
#: Frame rate of the WPAFB 2009 sequence.
WPAFB_FRAME_RATE_HZ = FRAME_RATE_HZ

_FRAME_NAME = re.compile(r"^frame(\d{6})\.(png|tiff?|ntf|r0)$", re.IGNORECASE)
_NITF_SUFFIXES = (".ntf", ".r0")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

#: Accepted names (compared in lower case) of the ground-truth columns, in order of preference.
TRUTH_COLUMNS: dict[str, tuple[str, ...]] = {
    "frame": ("frame_number",),
    "id": ("id", "track_id", "target_id"),
    "x": ("x",),
    "y": ("y",),
}


# ----------------------------------------------------------------------------------------------- frames


def find_frames(root: str | os.PathLike[str]) -> list[Path]:
    """The frame files of a converted WPAFB directory, in frame order.

    Frames are ``frame%06d.<png|tif|tiff|ntf|r0>`` in ``root`` or, when ``root`` has none, in
    ``root/frames``. They must be numbered 1..N without gaps and share one format.

    Raises
    ------
    FileNotFoundError
        When ``root`` does not exist, holds no frame files, or a frame in 1..N is missing.
    ValueError
        When two files claim one frame number, or formats are mixed.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"WPAFB directory {root} does not exist or is not a directory")
    for folder in (root, root / "frames"):
        if not folder.is_dir():
            continue
        found: dict[int, Path] = {}
        for path in folder.iterdir():
            match = _FRAME_NAME.match(path.name)
            if not match or not path.is_file():
                continue
            number = int(match.group(1))
            if number in found:
                raise ValueError(
                    f"{found[number]} and {path} are both frame {number}; keep one of them"
                )
            found[number] = path
        if found:
            return _contiguous(found, folder)
    raise FileNotFoundError(
        f"no frames in {root} or {root / 'frames'}: expected files named frame000001.png (or .tif, "
        ".tiff, .ntf, .r0), numbered from 1"
    )


def _contiguous(found: dict[int, Path], folder: Path) -> list[Path]:
    numbers = sorted(found)
    if numbers[0] < 1:
        raise ValueError(
            f"{found[numbers[0]]}: frames are numbered from 1; rename the frames from frame000001"
        )
    suffixes = {p.suffix.lower().replace(".tiff", ".tif") for p in found.values()}
    if len(suffixes) > 1:
        raise ValueError(
            f"{folder} mixes frame formats ({', '.join(sorted(suffixes))}); convert all frames to one"
        )
    suffix = found[numbers[0]].suffix
    for expected in range(1, numbers[-1] + 1):
        if expected not in found:
            missing = folder / f"frame{expected:06d}{suffix}"
            raise FileNotFoundError(
                f"frame file {missing} is missing (frames 1..{numbers[-1]} expected without gaps); "
                "convert that frame, or remove the frames after it"
            )
    return [found[n] for n in numbers]


def read_frame_size(path: str | os.PathLike[str]) -> tuple[int, int]:
    """(H, W) of a frame file from its header alone (PNG, TIFF, BigTIFF; NITF through rasterio).

    Raises ``ValueError`` naming the file when the header is not a readable image header.
    """
    path = Path(path)
    if path.suffix.lower() in _NITF_SUFFIXES:
        with _open_nitf(path) as dataset:
            return int(dataset.height), int(dataset.width)
    try:
        with path.open("rb") as fh:
            head = fh.read(32)
            if head.startswith(_PNG_SIGNATURE):
                if len(head) < 24 or head[12:16] != b"IHDR":
                    raise ValueError("truncated PNG header")
                width, height = struct.unpack(">II", head[16:24])
            elif head[:2] in (b"II", b"MM"):
                height, width = _tiff_size(fh, head)
            else:
                raise ValueError("neither a PNG nor a TIFF file")
    except (OSError, ValueError, struct.error) as exc:
        raise ValueError(f"frame file {path} is unreadable ({exc}); re-convert that frame") from None
    if width < 1 or height < 1:
        raise ValueError(
            f"frame file {path} declares an empty image ({width}x{height}); re-convert that frame"
        )
    return int(height), int(width)


_TIFF_WIDTH, _TIFF_HEIGHT = 256, 257
_TIFF_TYPE_SIZE = {3: 2, 4: 4, 16: 8}  # SHORT, LONG, LONG8
_TIFF_TYPE_CODE = {3: "H", 4: "I", 16: "Q"}


def _tiff_size(fh: Any, head: bytes) -> tuple[int, int]:
    order = "<" if head[:2] == b"II" else ">"
    (magic,) = struct.unpack(order + "H", head[2:4])
    if magic == 42:
        (offset,) = struct.unpack(order + "I", head[4:8])
        count_fmt, entry_size, value_size = "H", 12, 4
    elif magic == 43:
        (offset,) = struct.unpack(order + "Q", head[8:16])
        count_fmt, entry_size, value_size = "Q", 20, 8
    else:
        raise ValueError(f"bad TIFF magic number {magic}")
    fh.seek(offset)
    count_bytes = fh.read(struct.calcsize(count_fmt))
    (count,) = struct.unpack(order + count_fmt, count_bytes)
    entries = fh.read(count * entry_size)
    if len(entries) < count * entry_size:
        raise ValueError("truncated TIFF directory")
    size: dict[int, int] = {}
    for i in range(count):
        entry = entries[i * entry_size:(i + 1) * entry_size]
        tag, kind = struct.unpack(order + "HH", entry[:4])
        if tag in (_TIFF_WIDTH, _TIFF_HEIGHT) and kind in _TIFF_TYPE_CODE:
            value = entry[entry_size - value_size:entry_size - value_size + _TIFF_TYPE_SIZE[kind]]
            (size[tag],) = struct.unpack(order + _TIFF_TYPE_CODE[kind], value)
    if _TIFF_WIDTH not in size or _TIFF_HEIGHT not in size:
        raise ValueError("TIFF directory has no image width and length")
    return size[_TIFF_HEIGHT], size[_TIFF_WIDTH]


def read_frame_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Decode one frame file into grey levels.

    Returns
    -------
    ndarray of shape (H, W), uint8
        Row-major grey levels; a colour file is converted with BT.601 weights, a 16-bit file scaled
        linearly (0..65535 -> 0..255).

    Raises
    ------
    ValueError
        Naming the file when it cannot be decoded or has an unsupported pixel type.
    """
    path = Path(path)
    if path.suffix.lower() in _NITF_SUFFIXES:
        return _read_nitf(path)
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if image is None:
        raise ValueError(f"frame file {path} is missing or cannot be decoded; re-convert that frame")
    if image.ndim == 3:
        channels = image.shape[2]
        if channels == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        elif channels == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
        elif channels in (1, 2):  # grey, or grey and alpha
            image = np.ascontiguousarray(image[:, :, 0])
        else:
            raise ValueError(f"frame file {path} has {channels} channels; convert it to grey or RGB")
    return _to_uint8(image, path)


def _to_uint8(image: np.ndarray, path: Path) -> np.ndarray:
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        return ((image.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    raise ValueError(f"frame file {path} has pixel type {image.dtype}; convert it to 8- or 16-bit integers")


def _open_nitf(path: Path) -> Any:
    try:
        import rasterio
    except ImportError:
        raise ValueError(
            f"reading the NITF frame {path} needs rasterio: pip install wamival[nitf] "
            "(or convert the frames to PNG)"
        ) from None
    try:
        with warnings.catch_warnings():
            # Frames are used in pixel coordinates: a frame without a geotransform is the normal case.
            warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
            return rasterio.open(path)
    except Exception as exc:  # rasterio raises RasterioIOError and GDAL errors of several types
        raise ValueError(
            f"frame file {path} is not a readable NITF image ({exc}); re-convert that frame"
        ) from None


def _read_nitf(path: Path) -> np.ndarray:
    with _open_nitf(path) as dataset:
        try:
            bands = dataset.read()
        except Exception as exc:  # GDAL read errors surface as several rasterio types
            raise ValueError(f"frame file {path} cannot be decoded ({exc}); re-convert that frame") from None
    image = bands[0]
    if bands.shape[0] >= 3:  # rasterio bands are in R, G, B order; the weights sum to 1, so no overflow
        rgb = bands[:3].astype(np.float64)
        grey = 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]
        image = (np.rint(grey) if bands.dtype.kind in "ui" else grey).astype(bands.dtype)
    return _to_uint8(np.ascontiguousarray(image), path)


# ---------------------------------------------------------------------------------------- ground truth


def read_wpafb_truth(
    path: str | os.PathLike[str],
    *,
    n_frames: int,
    truth_offset: int = DEFAULT_TRUTH_OFFSET,
    homographies: Homographies | None = None,
    moving_threshold_px: float = DEFAULT_MOVING_THRESHOLD_PX,
) -> dict[int, GroundTruth]:
    """Read a WPAFB ground-truth CSV into ``{converted frame: GroundTruth}`` for frames 1..n_frames.

    Parameters
    ----------
    path : path
        The CSV (columns ``FRAME_NUMBER``, ``id`` / ``TRACK_ID`` / ``TARGET_ID``, ``X``, ``Y``, in any
        case; others ignored).
    n_frames : int
        Number of converted frames; every row must fall on one of them.
    truth_offset : int
        ``FRAME_NUMBER - truth_offset`` is the 1-based converted frame (99 for the AFRL files).
    homographies : Homographies, optional
        True frame-to-frame motion (one matrix from each frame 1..n_frames-1 to the next), used to
        remove camera motion from velocities; without it the frames are taken to be stabilised.
    moving_threshold_px : float
        A vehicle is ``moving`` when it moved at least this many pixels since the previous frame.

    Returns
    -------
    dict of int to GroundTruth
        One entry for every frame 1..n_frames (empty where the CSV has no rows), vehicles in file order.

    Raises
    ------
    ValueError
        Naming the file, the line and the fix: missing columns, malformed values, a row for a frame
        that does not exist, one vehicle twice in a frame.
    """
    path = require_file(path, "a WPAFB ground-truth CSV (FRAME_NUMBER, id, X, Y)")
    if not moving_threshold_px >= 0:
        raise InputError(f"moving_threshold_px must be >= 0, got {moving_threshold_px}")
    frames, ids, xy = _parse_truth_rows(path, n_frames=n_frames, truth_offset=truth_offset)
    if homographies is not None:
        _check_coverage(homographies, n_frames, "the ground truth")
    velocity = _velocities(frames, ids, xy, homographies)
    moving = np.hypot(velocity[:, 0], velocity[:, 1]) >= moving_threshold_px
    nan = np.full(len(frames), np.nan)
    order = np.argsort(frames, kind="stable")
    bounds = np.searchsorted(frames[order], np.arange(1, n_frames + 2))
    truths = {}
    for frame in range(1, n_frames + 1):
        rows = order[bounds[frame - 1]:bounds[frame]]
        truths[frame] = GroundTruth(
            frame, ids[rows], xy[rows], velocity[rows], moving[rows], nan[rows], nan[rows]
        )
    return truths


def _truth_columns(header: Sequence[str], path: Path) -> dict[str, int]:
    names = [h.strip().lower() for h in header]
    found: dict[str, int] = {}
    for key, aliases in TRUTH_COLUMNS.items():
        for alias in aliases:
            if alias in names:
                found[key] = names.index(alias)
                break
    missing = [TRUTH_COLUMNS[k][0].upper() if k != "id" else "id" for k in TRUTH_COLUMNS if k not in found]
    if missing:
        hint = ""
        if {"frame", "id", "x", "y"} <= set(names):
            hint = " (this looks like a wamival ground_truth.csv: open its directory with wamival.scene)"
        raise InputError(
            f"ground-truth file {path}: missing column(s) {', '.join(missing)}; a WPAFB truth CSV needs "
            f"FRAME_NUMBER, id (or TRACK_ID), X and Y, found {', '.join(h.strip() for h in header) or 'none'}"
            + hint
        )
    return found


def _parse_row(row: Sequence[str], col: dict[str, int]) -> tuple[int, int, float, float]:
    """One row's (FRAME_NUMBER, id, X, Y); ``ValueError`` saying what is wrong with it."""
    values = []
    for key in ("frame", "id"):
        values.append(_exact_integer(row[col[key]], "id" if key == "id" else "FRAME_NUMBER"))
    x, y = float(row[col["x"]]), float(row[col["y"]])
    if not (np.isfinite(x) and np.isfinite(y)):
        raise ValueError("non-finite position")
    return values[0], values[1], x, y


def _exact_integer(text: str, name: str) -> int:
    """An integer cell read exactly: ``17`` or ``17.0``, never rounded through a float beyond 2^53."""
    try:
        value = int(text)
    except ValueError:
        number = float(text)
        if not number.is_integer():
            raise ValueError(f"{name} {text!r} is not an integer") from None
        if abs(number) >= 2**53:
            raise ValueError(f"{name} {text!r} is written as a float beyond 2^53, where floats skip "
                             "integers; write it as an integer") from None
        value = int(number)
    limit = 2**53 if name == "FRAME_NUMBER" else 2**63  # frame numbers pass through float64 arrays
    if not -limit <= value < limit:
        raise ValueError(f"{name} {text!r} is out of range")
    return value


def _parse_truth_rows(
    path: Path, *, n_frames: int, truth_offset: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(converted frames, ids, xy) of every row, checked; vectorised, since real files have ~1e6 rows."""
    rows: list[list[str]] = []
    lines: list[int] = []
    with reading(path, "a WPAFB ground-truth CSV (FRAME_NUMBER, id, X, Y)"), \
            path.open(newline="", encoding="utf-8-sig") as fh:
        reader = csv.reader(fh)
        header = next(reader, [])
        col = _truth_columns(header, path)
        width = max(col.values()) + 1
        for row in reader:
            if len(row) < width:
                if not any(cell.strip() for cell in row):
                    continue
                _parse_rows_one_by_one(path, rows, lines, col)  # an earlier bad row is reported first
                _malformed(path, reader.line_num, row, f"{len(row)} fields, expected at least {width}")
            rows.append(row)
            lines.append(reader.line_num)
    try:
        table = {key: np.array([r[i] for r in rows], dtype=np.float64).reshape(-1) for key, i in col.items()}
        # ids exactly, as integers: a float64 cannot tell ids apart beyond 2^53
        ids = np.array([r[col["id"]].strip() for r in rows], dtype=np.int64).reshape(-1)
        ok = np.array_equal(table["frame"], np.floor(table["frame"])) and bool(
            np.all(np.abs(table["frame"]) < 2**53)) and all(
            np.isfinite(table[k]).all() for k in ("x", "y")
        )
    except (ValueError, OverflowError):  # a value NumPy cannot parse, or an id written as a float
        ok = False
    if not ok:
        parsed, ids = _parse_rows_one_by_one(path, rows, lines, col)
        table = {key: parsed[:, j] for j, key in enumerate(("frame", "id", "x", "y"))}
    truth_frames = table["frame"].astype(np.int64)
    frames = truth_frames - truth_offset
    outside = np.flatnonzero((frames < 1) | (frames > n_frames))
    if outside.size:
        k = outside[0]
        raise InputError(
            f"ground-truth file {path}: line {lines[k]} is for FRAME_NUMBER {truth_frames[k]}, i.e. "
            f"converted frame {frames[k]} (offset {truth_offset}), which does not exist (frames "
            f"1..{n_frames}, FRAME_NUMBER {1 + truth_offset}..{n_frames + truth_offset}); "
            "convert that frame, trim the file, or give the right truth_offset"
        )
    order = np.lexsort((ids, frames))  # stable: repeats stay in file order
    repeat = (frames[order][1:] == frames[order][:-1]) & (ids[order][1:] == ids[order][:-1])
    if repeat.any():
        hits = np.flatnonzero(repeat)
        k = hits[np.argmin(order[hits + 1])]  # the repeat that comes first in the file
        first, again = order[k], order[k + 1]
        raise InputError(
            f"ground-truth file {path}: line {lines[again]} repeats vehicle {ids[again]} in FRAME_NUMBER "
            f"{truth_frames[again]} (first on line {lines[first]}); remove one of them"
        )
    return frames, ids, np.column_stack([table["x"], table["y"]]).reshape(-1, 2)


def _parse_rows_one_by_one(
    path: Path, rows: list[list[str]], lines: list[int], col: dict[str, int]
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) FRAME_NUMBER, id, X, Y and the (N,) exact int64 ids, row by row, raising for the first bad
    row (the slow path)."""
    parsed = []
    for row, lineno in zip(rows, lines, strict=True):
        try:
            parsed.append(_parse_row(row, col))
        except ValueError as exc:
            _malformed(path, lineno, row, str(exc))
    ids = np.array([p[1] for p in parsed], dtype=np.int64)
    return np.array(parsed, dtype=np.float64).reshape(-1, 4), ids


def _malformed(path: Path, lineno: int, row: Sequence[str], reason: str) -> NoReturn:
    raise InputError(
        f"ground-truth file {path}: line {lineno} is malformed ({reason}): {','.join(row)}; "
        "fix or remove that line"
    )


def _carry(matrices: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Points (K, 2) through per-point homographies (K, 3, 3)."""
    hom = np.einsum("kij,kj->ki", matrices, np.column_stack([xy, np.ones(len(xy))]))
    return hom[:, :2] / hom[:, 2:3]


def _velocities(
    frames: np.ndarray, ids: np.ndarray, xy: np.ndarray, homographies: Homographies | None
) -> np.ndarray:
    velocity = np.zeros((len(frames), 2))
    if len(frames) < 2:
        return velocity
    order = np.lexsort((frames, ids))
    f, i = frames[order], ids[order]
    linked = (i[1:] == i[:-1]) & (f[1:] == f[:-1] + 1)  # row order[k+1] follows row order[k]
    cur, prev = order[1:][linked], order[:-1][linked]
    if homographies is None:
        backward = xy[cur] - xy[prev]
        forward = backward
    else:
        # homographies.matrices[j] maps frame j + 1 into frame j + 2 (coverage checked by the caller)
        cur_from_prev = homographies.matrices[frames[cur] - 2]
        backward = xy[cur] - _carry(cur_from_prev, xy[prev])
        forward = _carry(np.linalg.inv(cur_from_prev), xy[cur]) - xy[prev]
    velocity[cur] = backward
    first = np.ones(len(frames), dtype=bool)
    first[cur] = False
    starts = first[prev]  # a link whose earlier row has no predecessor: its velocity looks forward
    velocity[prev[starts]] = forward[starts]
    return velocity


def write_wpafb_truth_csv(
    path: str | os.PathLike[str], truths: Iterable[GroundTruth], *, truth_offset: int = DEFAULT_TRUTH_OFFSET
) -> None:
    """Write ground truth in the WPAFB layout (``id,FRAME_NUMBER,X,Y``), atomically.

    ``FRAME_NUMBER = frame + truth_offset``. Only identities and positions are written: the reader
    derives velocity and ``moving`` again.
    """
    with atomic_path(path) as tmp, tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(["id", "FRAME_NUMBER", "X", "Y"])
        for gt in truths:
            for k in range(len(gt)):
                writer.writerow([int(gt.ids[k]), gt.frame + truth_offset, repr(float(gt.xy[k, 0])),
                                 repr(float(gt.xy[k, 1]))])


def _check_coverage(homographies: Homographies, n_frames: int, what: str) -> None:
    expected = np.arange(1, n_frames, dtype=np.int64)
    if len(homographies) != len(expected) or not np.array_equal(homographies.from_frames, expected):
        have = (
            f"frames {homographies.from_frames.min()}..{homographies.from_frames.max() + 1} "
            f"({len(homographies)} matrices)" if len(homographies) else "no matrices"
        )
        raise ValueError(
            f"the homographies map {have}, but {what} needs {n_frames - 1} matrices for {n_frames} "
            "frames (one from each frame but the last to the next); give the homography file of these frames"
        )


# ------------------------------------------------------------------------------------------------ scene


class WpafbScene(Scene):
    """A converted WPAFB 2009 directory as a :class:`~wamival.scene.base.Scene`; pixels are read lazily.

    Build it with :func:`open_wpafb`. ``frame(t)`` decodes one file and attaches the ground truth of
    frame t (when known) and the true ``cur_from_prev`` homography (frames t >= 2, when known).
    """

    def __init__(
        self,
        frame_paths: Sequence[Path],
        shape: tuple[int, int],
        *,
        truth: dict[int, GroundTruth] | None,
        homographies: Homographies | None,
        sources: dict[str, Any],
    ) -> None:
        self._paths = tuple(frame_paths)
        self._shape = shape
        self._truth = truth
        self._homographies = homographies
        self._sources = sources

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of every frame."""
        return self._shape

    @property
    def homographies(self) -> Homographies | None:
        """The true frame-to-frame homographies, when a file was given or found."""
        return self._homographies

    @property
    def frame_rate_hz(self) -> float:
        """1.25 Hz, the rate of the WPAFB 2009 sequence."""
        return WPAFB_FRAME_RATE_HZ

    @property
    def frame_paths(self) -> tuple[Path, ...]:
        """The frame files, frame 1 first."""
        return self._paths

    def __len__(self) -> int:
        return len(self._paths)

    def truth(self, index: int) -> GroundTruth | None:
        """The ground truth of frame ``index`` (1-based) without decoding its pixels; None when unknown."""
        self._check_index(index)
        return None if self._truth is None else self._truth[index]

    def frame(self, index: int) -> Frame:
        """Frame ``index`` (1-based), decoded from its file."""
        self._check_index(index)
        path = self._paths[index - 1]
        image = read_frame_image(path)
        if image.shape != self._shape:
            raise ValueError(
                f"frame file {path} decodes to {image.shape[1]}x{image.shape[0]} px but its header and "
                f"frame 1 say {self._shape[1]}x{self._shape[0]}; re-convert that frame"
            )
        cur_from_prev = None
        if self._homographies is not None and index >= 2:
            cur_from_prev = self._homographies.cur_from_prev(index)
        return Frame(index, image, self.truth(index), cur_from_prev)

    def metadata(self) -> dict[str, Any]:
        """Where the data came from and how it was interpreted (JSON-serialisable)."""
        return {
            "source": "wpafb",
            "frames": len(self),
            "height": self._shape[0],
            "width": self._shape[1],
            "frame_rate_hz": WPAFB_FRAME_RATE_HZ,
            "first_frame_file": str(self._paths[0]),
            **self._sources,
        }



def _find_one(root: Path, patterns: Sequence[str], what: str, argument: str) -> Path | None:
    hits = sorted({
        p for p in root.iterdir()
        if p.is_file() and any(_glob_match(p.name, pattern) for pattern in patterns)
    })
    if len(hits) > 1:
        raise ValueError(
            f"{root} holds several {what} files ({', '.join(p.name for p in hits)}); "
            f"name one with {argument}="
        )
    return hits[0] if hits else None


def _glob_match(name: str, pattern: str) -> bool:
    return fnmatch(name.lower(), pattern.lower())


def open_wpafb(
    root: str | os.PathLike[str],
    *,
    truth: str | os.PathLike[str] | None = None,
    homographies: str | os.PathLike[str] | None = None,
    truth_offset: int = DEFAULT_TRUTH_OFFSET,
    moving_threshold_px: float = DEFAULT_MOVING_THRESHOLD_PX,
) -> WpafbScene:
    """Open a converted WPAFB 2009 directory (layout in the module docstring).

    Parameters
    ----------
    root : path
        The directory holding the frames (or a ``frames`` folder) and, optionally, the truth and
        homography files.
    truth : path, optional
        The ground-truth CSV; by default the one ``*truth*.csv`` in ``root``, if any.
    homographies : path, optional
        The homography CSV or MAT file; by default the one ``*homograph*.csv|mat`` or
        ``TransformationMatrices*.mat`` in ``root``, if any.
    truth_offset : int
        ``FRAME_NUMBER - truth_offset`` is the converted frame (99: frame 1 is truth frame 100).
    moving_threshold_px : float
        Displacement per frame from which a vehicle counts as moving (1.6 px = 0.8 m at 0.5 m/px).

    Raises
    ------
    FileNotFoundError, ValueError
        Naming the file and the fix: a missing or unreadable frame, frames of different sizes, a truth
        CSV with missing columns or rows for frames that do not exist, a singular or non-3x3
        homography, homographies that do not cover the frames.
    """
    root = Path(root)
    paths = find_frames(root)
    shape = read_frame_size(paths[0])
    for path in paths[1:]:
        size = read_frame_size(path)
        if size != shape:
            raise ValueError(
                f"frame file {path} is {size[1]}x{size[0]} px but {paths[0].name} is {shape[1]}x{shape[0]}; "
                "all frames of a sequence must have one size: re-convert that frame"
            )
    n = len(paths)
    homography_path = (
        Path(homographies) if homographies is not None
        else _find_one(root, ("*homograph*.csv", "*homograph*.mat", "transformationmatrices*.mat"),
                       "homography", "homographies")
    )
    matrices = None
    if homography_path is not None:
        matrices = read_homographies(homography_path)
        _check_coverage(matrices, n, f"{n} frames in {paths[0].parent}")
    truth_path = (
        Path(truth) if truth is not None else _find_one(root, ("*truth*.csv",), "ground-truth", "truth")
    )
    records = None
    if truth_path is not None:
        records = read_wpafb_truth(
            truth_path, n_frames=n, truth_offset=truth_offset, homographies=matrices,
            moving_threshold_px=moving_threshold_px,
        )
    sources = {
        "truth": None if truth_path is None else str(truth_path),
        "homographies": None if homography_path is None else str(homography_path),
        "truth_offset": truth_offset,
        "moving_threshold_px": moving_threshold_px,
        "motion_compensated_velocity": matrices is not None,
    }
    return WpafbScene(paths, shape, truth=records, homographies=matrices, sources=sources)
