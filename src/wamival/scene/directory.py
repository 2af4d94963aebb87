"""A scene on disk, and reading it back.

Layout of a scene directory::

    OUT_DIR/frames/frame000001.png ...   grey-level uint8 PNG, frames numbered from 1
    OUT_DIR/ground_truth.csv             frame,id,x,y,vx,vy,moving,length,width (scene/groundtruth.py)
    OUT_DIR/homographies.csv             row k maps frame k into frame k + 1 (scene/homographies.py)
    OUT_DIR/scene.json                   every parameter, the package version, a summary
    OUT_DIR/contact_sheet.png            optional picture for judging realism (scene/contact_sheet.py)

:func:`write_scene` builds the directory under a temporary name and moves it into place only when
complete; :func:`open_scene` reads one back lazily (a directory without ``scene.json`` is taken for the
WPAFB layout and read by :func:`wamival.scene.wpafb.open_wpafb`).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wamival import __version__
from wamival.errors import InputError, reading, require_file
from wamival.io import atomic_directory, write_json_atomic
from wamival.progress import progress_bar
from wamival.scene.base import Scene
from wamival.scene.contact_sheet import contact_sheet as make_contact_sheet
from wamival.scene.groundtruth import read_ground_truth_csv, write_ground_truth_csv
from wamival.scene.homographies import Homographies, read_homographies_csv, write_homographies_csv
from wamival.types import Frame, GroundTruth

__all__ = ["FRAME_PATTERN", "DirectoryScene", "frame_path", "open_scene", "write_scene"]

FRAME_PATTERN = "frame{:06d}.png"
_FRAME_RE = re.compile(r"^frame(\d{6})\.png$")


def frame_path(root: str | os.PathLike[str], index: int) -> Path:
    """Path of frame ``index`` (1-based) in a scene directory."""
    return Path(root) / "frames" / FRAME_PATTERN.format(index)


def write_scene(scene: Scene, out_dir: str | os.PathLike[str], *, force: bool = False,
                contact_sheet: bool = True, show_progress: bool | None = None) -> dict[str, Any]:
    """Write every frame, the ground truth, the homographies, scene.json and a contact sheet.

    Parameters
    ----------
    scene : Scene
        Any scene; frames are rendered and written one at a time (constant memory).
    out_dir : path
        The directory to create. Nothing is written there until everything is complete.
    force : bool
        Replace ``out_dir`` when it exists (only once the new scene is complete).
    contact_sheet : bool
        Also write ``contact_sheet.png`` (of the middle frame).
    show_progress : bool, optional
        Progress bar on stderr (default: when stderr is a terminal).

    Returns
    -------
    dict
        The summary also stored in scene.json: ``path``, ``frames``, ``shape`` (H, W), ``vehicles``
        (distinct ids), ``vehicles_per_frame`` and ``moving_per_frame`` (means), ``files``.

    Raises
    ------
    FileExistsError
        When ``out_dir`` exists and ``force`` is false (nothing is touched).
    """
    out = Path(out_dir)
    n = len(scene)
    sheet_index = (n + 1) // 2
    truths: list[GroundTruth] = []
    ids: set[int] = set()
    sheet_frame: Frame | None = None
    with atomic_directory(out, overwrite=force) as tmp:
        (tmp / "frames").mkdir()
        with progress_bar(total=n, desc="simulate", unit="frame", enabled=show_progress) as bar:
            for frame in scene:
                path = frame_path(tmp, frame.index)
                if not cv2.imwrite(str(path), frame.image, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
                    raise OSError(f"could not write {path}; check the free space and rights of {out.parent}")
                if frame.truth is not None:
                    truths.append(frame.truth)
                    ids.update(int(i) for i in frame.truth.ids)
                if frame.index == sheet_index:
                    sheet_frame = frame
                bar.update(1)
        write_ground_truth_csv(tmp / "ground_truth.csv", truths)
        files = ["frames/", "ground_truth.csv"]
        homographies = scene.homographies
        if homographies is not None:
            write_homographies_csv(tmp / "homographies.csv", homographies)
            files.append("homographies.csv")
        if contact_sheet and sheet_frame is not None:
            sheet_path = tmp / "contact_sheet.png"
            if not cv2.imwrite(str(sheet_path), make_contact_sheet(sheet_frame)):
                raise OSError(f"could not write {sheet_path}")
            files.append("contact_sheet.png")
        files.append("scene.json")
        summary = {
            "path": str(out),
            "frames": n,
            "shape": list(scene.shape),
            "vehicles": len(ids),
            "vehicles_per_frame": float(np.mean([len(t) for t in truths])) if truths else 0.0,
            "moving_per_frame": float(np.mean([t.moving.sum() for t in truths])) if truths else 0.0,
            "contact_sheet_frame": sheet_index if contact_sheet else None,
            "files": files,
        }
        meta = dict(scene.metadata())
        meta.setdefault("wamival_version", __version__)
        meta["summary"] = summary
        write_json_atomic(tmp / "scene.json", meta)
    return summary


def read_scene_json(path: Path) -> dict[str, Any]:
    """The parameters of a scene directory: a JSON object whose ``frames`` (an integer >= 1) and
    ``shape`` ([H, W], integers >= 1) are checked when present; :class:`InputError` naming the file
    and key otherwise."""
    what = "the scene.json of `wamival simulate` (a JSON object)"
    require_file(path, what)
    with reading(path, what):
        text = path.read_text(encoding="utf-8")
    try:
        meta = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise InputError(f"{path} is not valid JSON ({exc}); regenerate the scene") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path} holds a JSON {type(meta).__name__}; give {what}")
    frames = meta.get("frames")
    if "frames" in meta and (isinstance(frames, bool) or not isinstance(frames, int) or frames < 1):
        raise InputError(f"{path}: frames must be an integer >= 1 (the number of frame files), got "
                         f"{frames!r}")
    shape = meta.get("shape")
    if shape is not None and not (
        isinstance(shape, list) and len(shape) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in shape)
    ):
        raise InputError(f"{path}: shape must be [height, width] in pixels (two integers >= 1), got "
                         f"{shape!r}")
    return meta


def check_homography_frames(homographies: Homographies, n_frames: int, source: str) -> None:
    """Every frame 2..n_frames needs the homography from the frame before; none may map other frames.

    Raises :class:`InputError` naming the frames without a homography and the rows for frames that
    do not exist.
    """
    have = {int(f) for f in homographies.from_frames}
    extra = sorted(f for f in have if not 1 <= f < n_frames)
    if extra:
        raise InputError(
            f"{source}: rows map frame(s) {_ranges(extra)} to the next, beyond the last frame (the scene has "
            f"frames 1..{n_frames}); remove those rows"
        )
    missing = [f + 1 for f in range(1, n_frames) if f not in have]
    if missing:
        raise InputError(
            f"{source}: no homography into frame(s) {_ranges(missing)} (rows from_frame = f - 1, "
            f"to_frame = f); a scene needs one for every frame 2..{n_frames}: add the rows or regenerate it"
        )


def _ranges(numbers: list[int]) -> str:
    """``[1, 2, 3, 7]`` as ``"1..3, 7"`` (at most five runs, then ``...``)."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and n == runs[-1][1] + 1:
            runs[-1][1] = n
        else:
            runs.append([n, n])
    text = [f"{a}" if a == b else f"{a}..{b}" for a, b in runs[:5]]
    return ", ".join(text) + (", ..." if len(runs) > 5 else "")


class DirectoryScene(Scene):
    """A scene read back from a directory written by :func:`write_scene`; frames load on demand."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self._meta = read_scene_json(self.root / "scene.json")
        frames_dir = self.root / "frames"
        if not frames_dir.is_dir():
            raise FileNotFoundError(f"{frames_dir} does not exist; a scene directory holds its frames there")
        numbers = {int(m.group(1)) for p in frames_dir.iterdir() if (m := _FRAME_RE.match(p.name))}
        expected = self._meta.get("frames", len(numbers))
        present = sum(1 for i in numbers if 1 <= i <= expected)
        if present < expected:
            # counted before any list of expected frames is built: a huge "frames" costs nothing
            first = min(set(range(1, present + 2)) - numbers)
            raise FileNotFoundError(
                f"frame file {frame_path(self.root, first)} is missing ({self.root / 'scene.json'} says "
                f"{expected} frames, {frames_dir} holds {present} of them); restore the frames or regenerate "
                "the scene with `wamival simulate --force`"
            )
        self._n = expected
        shape = self._meta.get("shape")
        self._shape: tuple[int, int] | None = (shape[0], shape[1]) if shape else None
        self._truth = read_ground_truth_csv(self.root / "ground_truth.csv", n_frames=self._n)
        hom_path = self.root / "homographies.csv"
        self._homographies: Homographies | None = None
        if hom_path.exists():
            hom = read_homographies_csv(hom_path)
            check_homography_frames(hom, self._n, str(hom_path))
            self._homographies = hom

    @property
    def shape(self) -> tuple[int, int]:
        if self._shape is None:
            self._shape = self.frame(1).shape
        return self._shape

    def __len__(self) -> int:
        return self._n

    @property
    def homographies(self) -> Homographies | None:
        return self._homographies

    @property
    def frame_rate_hz(self) -> float:
        return float(self._meta.get("frame_rate_hz", 1.25))

    def metadata(self) -> dict[str, Any]:
        return dict(self._meta)

    def frame(self, index: int) -> Frame:
        self._check_index(index)
        path = frame_path(self.root, index)
        if not path.is_file():
            raise FileNotFoundError(f"frame file {path} is missing; restore it or regenerate the scene")
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise ValueError(f"frame file {path} is unreadable (not a PNG image); restore it or regenerate "
                             "the scene")
        if image.ndim != 2 or image.dtype != np.uint8:
            raise ValueError(
                f"frame file {path} is {image.dtype} of shape {image.shape}; frames must be 8-bit grey-level"
            )
        if self._shape is not None and image.shape != self._shape:
            raise ValueError(f"frame file {path} is {image.shape[1]}x{image.shape[0]} px, the scene "
                             f"{self._shape[1]}x{self._shape[0]}; restore it or regenerate the scene")
        truth = self._truth.get(index, GroundTruth.empty(index))
        cur_from_prev = None
        if index > 1 and self._homographies is not None:
            try:
                cur_from_prev = self._homographies.cur_from_prev(index)
            except KeyError:
                cur_from_prev = None
        return Frame(index=index, image=image, truth=truth, cur_from_prev=cur_from_prev)


def open_scene(path: str | os.PathLike[str]) -> Scene:
    """Open a scene directory: one written by :func:`write_scene`, or (no scene.json) the WPAFB layout."""
    root = Path(path)
    if not root.is_dir():
        raise FileNotFoundError(f"scene directory {root} does not exist; run `wamival simulate {root}`")
    if (root / "scene.json").is_file():
        return DirectoryScene(root)
    from wamival.scene.wpafb import open_wpafb

    return open_wpafb(root)
