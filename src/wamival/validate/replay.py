"""The replay cache: a clean detector run stored once, and attacked runs replayed from it.

A window perturbation leaves registration, background and candidates untouched (DESIGN.md section 4),
so an attacked Test(s, k) needs only

1. the CNN outputs of the perturbed windows (:func:`wamival.detect.pipeline.run_dr` / ``run_lp`` on
   those windows alone),
2. the detections of the perturbed frames (:func:`wamival.detect.pipeline.replay_detections`: blob
   rules, N_lp peaks and provenance recomputed from the substituted outputs), and
3. the tracker from the first attacked frame on (:func:`wamival.track.tracker.resume_track`: the clean
   track's steps before it are kept as they are).

Every other frame's detections are the clean run's, unchanged, and an empty perturbation returns the
clean track bit for bit.

On disk (``build_cache`` writes it, :meth:`ReplayCache.load` reads it, both read-only afterwards)::

    DIR/meta.json                  frames, start frame, steps, targets and their start points, a key
    DIR/frames/frame000006.npz     one FrameRecord per frame: candidates, windows (uint8), CNN outputs,
                                   the N_lp placement, the detections with provenance, the homography

Files are plain ``.npz`` arrays read with ``allow_pickle=False`` and JSON, so a worker never unpickles
anything. The registration details (match counts) are not stored: a loaded record's ``registration`` is
None and its estimated homography lives in ``detections.cur_from_prev``, which is all the replay uses.
Clean tracks are recomputed at load from the stored detections with the same tracker (a few dozen
Kalman steps), so they are exactly the tracks of a fresh run on those detections.

Perturbed windows are uint8, like the clean ones: the adversary re-quantises its float perturbation
to grey levels (see :mod:`wamival.validate.adversary`), because what an attacker can change is the
8-bit imagery; the CNNs see ``window / 255`` as in the clean run.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wamival.config import Config
from wamival.detect.models import DetectorModels
from wamival.detect.pipeline import Detector, replay_detections, run_dr, run_lp
from wamival.io import atomic_directory, atomic_path, write_json_atomic
from wamival.progress import progress
from wamival.track.multi import MultiTrackResult, resume_multi_tracker, run_multi_tracker
from wamival.track.tracker import resume_track, run_tracker
from wamival.types import Candidates, Detection, Frame, FrameDetections, FrameRecord, LPPlacement, Track

__all__ = [
    "CACHE_FORMAT",
    "META_FILE",
    "attacked_detections",
    "build_cache",
    "cache_key",
    "clean_multi",
    "clean_tracks",
    "load_detections",
    "load_record",
    "Perturbation",
    "replay",
    "replay_frame",
    "replay_run",
    "ReplayCache",
    "resume_target",
    "save_record",
]

#: Format version of a cache directory.
CACHE_FORMAT = 1
META_FILE = "meta.json"

#: ``{frame: {"dr": {candidate_index: window}, "lp": {window_index: window}}}``; windows are uint8 of
#: shape (N + 1, 21, 21) for N_dr and (N + 1, 45, 45) for N_lp.
Perturbation = Mapping[int, Mapping[str, Mapping[int, np.ndarray]]]


def _frame_file(directory: Path, frame: int) -> Path:
    return directory / "frames" / f"frame{frame:06d}.npz"


def _record_arrays(record: FrameRecord) -> dict[str, np.ndarray]:
    dets = record.detections.detections
    members = record.lp.members
    h = record.detections.cur_from_prev
    return {
        "cand_xy": record.candidates.xy, "cand_area": record.candidates.area,
        "cand_bbox": record.candidates.bbox, "dr_origins": record.dr_origins,
        "dr_windows": record.dr_windows, "dr_prob": record.dr_prob, "to_lp": record.to_lp,
        "lp_origins": record.lp.origins,
        "lp_members": np.concatenate(members).astype(np.int64) if members else np.zeros(0, np.int64),
        "lp_member_counts": np.array([len(m) for m in members], np.int64),
        "lp_windows": record.lp_windows, "lp_heatmaps": record.lp_heatmaps,
        "det_xy": np.array([[d.x, d.y] for d in dets], np.float64).reshape(-1, 2),
        "det_score": np.array([d.score for d in dets], np.float64),
        "det_regressed": np.array([d.source == "regressed" for d in dets], bool),
        "det_index": np.array([[d.candidate, d.window, d.peak] for d in dets], np.int64).reshape(-1, 3),
        "cur_from_prev": np.eye(3) if h is None else np.asarray(h, np.float64),
        "has_homography": np.array(h is not None),
        "frame": np.array(record.frame, np.int64),
        "flags": np.array(list(record.flags), dtype=np.str_).reshape(-1),
    }


def save_record(record: FrameRecord, path: str | os.PathLike[str]) -> None:
    """Write one FrameRecord as a plain ``.npz`` (atomically; see the module notes for what is kept)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **_record_arrays(record))


_DETECTION_ARRAYS = ("frame", "det_xy", "det_score", "det_regressed", "det_index", "cur_from_prev",
                     "has_homography", "flags")


def _read(path: str | os.PathLike[str], names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"replay cache file {path} is missing; rebuild the cache (delete its "
                                "directory and rerun the campaign)")
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in (z.files if names is None else names)}


def _detections(a: dict[str, np.ndarray]) -> FrameDetections:
    frame = int(a["frame"])
    dets = tuple(
        Detection(float(xy[0]), float(xy[1]), float(score), "regressed" if reg else "direct",
                  int(idx[0]), int(idx[1]), int(idx[2]))
        for xy, score, reg, idx in zip(a["det_xy"], a["det_score"], a["det_regressed"], a["det_index"],
                                       strict=True)
    )
    h = a["cur_from_prev"] if bool(a["has_homography"]) else None
    return FrameDetections(frame, dets, h, tuple(str(f) for f in a["flags"]))


def load_detections(path: str | os.PathLike[str]) -> FrameDetections:
    """Read only the detections of a record written by :func:`save_record` (the windows stay on disk)."""
    return _detections(_read(path, _DETECTION_ARRAYS))


def load_record(path: str | os.PathLike[str]) -> FrameRecord:
    """Read a FrameRecord written by :func:`save_record` (no pickles; ``registration`` is None)."""
    a = _read(path)
    counts = a["lp_member_counts"]
    members = tuple(np.split(a["lp_members"], np.cumsum(counts)[:-1])) if len(counts) else ()
    return FrameRecord(
        int(a["frame"]), None, Candidates(a["cand_xy"], a["cand_area"], a["cand_bbox"]), a["dr_origins"],
        a["dr_windows"], a["dr_prob"], a["to_lp"], LPPlacement(a["lp_origins"], members), a["lp_windows"],
        a["lp_heatmaps"], _detections(a),
    )


@dataclass(frozen=True, eq=False)
class ReplayCache:
    """A clean run, read back: every frame's detections and the clean track of every target.

    Attributes
    ----------
    directory : Path
        The cache directory (records of attacked frames are read from it on demand).
    first_frame, last_frame : int
        The frames stored (1-based, inclusive): the tracks' span.
    start_frame : int
        Frame of every track's step 1 (the tracker's step 0).
    steps : int
        Track length in steps.
    start_points : dict of int to ndarray of shape (2,)
        Target id -> start point (x, y) in pixels of ``start_frame``.
    detections : dict of int to FrameDetections
        The clean detections of every stored frame.
    tracks : dict of int to Track
        Target id -> its clean track.
    key : str
        What the cache was built from (see :func:`cache_key`).
    multi : MultiTrackResult or None
        With ``track.tracker = "multi"``: the clean run of the multi-target tracker over every stored
        frame (its state kept after each frame, so an attacked run reruns from the first attacked frame).
    multi_ids : dict of int to int
        Target id -> the id of its multi-target track (the one holding it on the start frame).
    """

    directory: Path
    first_frame: int
    last_frame: int
    start_frame: int
    steps: int
    start_points: dict[int, np.ndarray]
    detections: dict[int, FrameDetections]
    tracks: dict[int, Track]
    key: str
    multi: MultiTrackResult | None = None
    multi_ids: dict[int, int] = field(default_factory=dict)

    @property
    def frames(self) -> range:
        return range(self.first_frame, self.last_frame + 1)

    def record(self, frame: int) -> FrameRecord:
        """The full clean record of ``frame`` (candidates, windows, CNN outputs), read from disk."""
        if frame not in self.frames:
            raise ValueError(f"frame {frame} is not in the replay cache (frames {self.first_frame}.."
                             f"{self.last_frame}); attack a step inside the track")
        return load_record(_frame_file(self.directory, frame))

    def track(self, target: int) -> Track:
        """The clean track of ``target``."""
        if target not in self.tracks:
            raise ValueError(f"target {target} is not in the replay cache (targets {sorted(self.tracks)}); "
                             "rebuild the cache with it")
        return self.tracks[target]

    def frame_of_step(self, s: int) -> int:
        """The frame of 1-based track step ``s`` (step 1 is the start frame)."""
        if not 1 <= s <= self.steps:
            raise ValueError(f"step {s} is outside the track (steps 1..{self.steps}); pick s, k with "
                             f"s + k - 1 <= {self.steps}")
        return self.start_frame + s - 1

    @classmethod
    def load(cls, directory: str | os.PathLike[str], *, config: Config) -> ReplayCache:
        """Read a cache directory and recompute the clean tracks with ``config.track``.

        Raises
        ------
        FileNotFoundError
            The directory or one of its files is missing.
        ValueError
            It is not a replay cache of this format.
        """
        directory = Path(directory)
        meta_path = directory / META_FILE
        if not meta_path.is_file():
            raise FileNotFoundError(f"{meta_path} does not exist; build the replay cache first "
                                    "(`wamival campaign` does)")
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            fmt = int(meta["format"])
            first, last = int(meta["first_frame"]), int(meta["last_frame"])
            start_frame, steps = int(meta["start_frame"]), int(meta["steps"])
            points = {int(t): np.asarray(xy, np.float64) for t, xy in meta["targets"].items()}
            key = str(meta["key"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{meta_path} is not a replay cache's meta file ({exc!r}); delete {directory} "
                             "and rerun") from None
        if fmt != CACHE_FORMAT:
            raise ValueError(f"{directory} is a replay cache of format {fmt}, this wamival reads "
                             f"{CACHE_FORMAT}; delete it and rerun")
        detections = {f: load_detections(_frame_file(directory, f)) for f in range(first, last + 1)}
        if config.track.tracker == "multi":
            multi, ids, tracks = clean_multi(detections, points, start_frame=start_frame, steps=steps,
                                             config=config)
            return cls(directory, first, last, start_frame, steps, points, detections, tracks, key, multi,
                       ids)
        tracks = clean_tracks(detections, points, start_frame=start_frame, config=config)
        return cls(directory, first, last, start_frame, steps, points, detections, tracks, key)


def clean_tracks(detections: Mapping[int, FrameDetections], start_points: Mapping[int, np.ndarray], *,
                 start_frame: int, config: Config) -> dict[int, Track]:
    """The clean track of every target over ``detections`` (frame -> FrameDetections)."""
    seq = [detections[f] for f in sorted(detections)]
    return {int(t): run_tracker(seq, start_xy=xy, start_frame=start_frame, config=config.track,
                                target_id=int(t))
            for t, xy in start_points.items()}


def clean_multi(detections: Mapping[int, FrameDetections], start_points: Mapping[int, np.ndarray], *,
                start_frame: int, steps: int, config: Config
                ) -> tuple[MultiTrackResult, dict[int, int], dict[int, Track]]:
    """The multi-target tracker's clean run over every frame of ``detections``, and for each target
    the id and the steps (from ``start_frame``) of the track that holds it on the start frame.

    Raises
    ------
    ValueError
        When no track lies within ``track.hold_distance_px`` of a target's start point.
    """
    result = run_multi_tracker([detections[f] for f in sorted(detections)], config=config.track,
                               keep_states=True)
    ids, tracks = {}, {}
    for t, xy in start_points.items():
        holder = result.holder(xy, start_frame, max_distance=config.track.hold_distance_px)
        if holder is None:
            raise ValueError(
                f"target {t}: no multi-target track within {config.track.hold_distance_px:g} px of its start "
                f"point on frame {start_frame} (its detections were missed); choose other targets or raise "
                "track.warmup_frames / track.hold_distance_px"
            )
        ids[int(t)] = holder
        tracks[int(t)] = result.track(holder, from_frame=start_frame, max_steps=steps, target_id=int(t))
    return result, ids, tracks


def resume_target(cache: ReplayCache, target: int, detections: Mapping[int, FrameDetections], *,
                  from_frame: int, config: Config) -> tuple[Track, MultiTrackResult | None]:
    """The target's track when the detections from ``from_frame`` on are ``detections`` (the clean ones
    before it): the paper tracker resumed, or the multi-target tracker rerun from that frame and the
    target's track followed by its identity (the track born from the same detection on the same frame).

    Returns the track and, for the multi-target tracker, the whole attacked run (None for the paper's).
    """
    seq = [detections[f] for f in sorted(detections)]
    clean = cache.track(target)
    if cache.multi is None:
        return resume_track(clean, seq, from_frame=from_frame, config=config.track), None
    attacked = resume_multi_tracker(cache.multi, seq, from_frame=from_frame, config=config.track)
    tid = cache.multi_ids[target]
    born, key = cache.multi.birth(tid)
    same = attacked.born_from(born, key) if born >= from_frame else tid
    if same is None:
        same = attacked.holder(cache.start_points[target], cache.start_frame,
                               max_distance=config.track.hold_distance_px)
    if same is None:
        return Track((), cache.start_frame, cache.start_points[target], target), attacked
    track = attacked.track(same, from_frame=cache.start_frame, max_steps=cache.steps, target_id=target)
    return track, attacked


def cache_key(*parts: Any) -> str:
    """A SHA-256 over the canonical JSON of what a cache was built from (scene, models, config, ...)."""
    from wamival.io import config_hash

    return config_hash(list(parts))


def build_cache(
    frames: Iterable[Frame],
    directory: str | os.PathLike[str],
    *,
    config: Config,
    models: DetectorModels,
    start_frame: int,
    steps: int,
    start_points: Mapping[int, np.ndarray],
    key: str = "",
    overwrite: bool = False,
    show_progress: bool | None = None,
) -> ReplayCache:
    """Run the detector once over a scene and store the records of frames start_frame..+steps-1.

    Parameters
    ----------
    frames : iterable of Frame
        The scene from frame 1 (the background model warms up on the frames before ``start_frame``);
        frames after the last stored one are not read.
    directory : path
        The cache directory; it appears only when complete.
    config : Config
    models : DetectorModels
    start_frame, steps : int
        The tracks' first frame and length.
    start_points : mapping of int to ndarray of shape (2,)
        Target id -> start point (x, y) in pixels of ``start_frame``.
    key : str
        Stored in meta.json, to tell a stale cache (see :func:`cache_key`).
    overwrite : bool
        Replace an existing directory.

    Returns
    -------
    ReplayCache
        The cache, loaded back from ``directory``.
    """
    directory = Path(directory)
    last = start_frame + steps - 1
    # the multi-target tracker's warm-up frames before the start (the paper's tracker ignores them)
    first = max(1, start_frame - config.track.warmup_frames)
    detector = Detector(config, models)
    with atomic_directory(directory, overwrite=overwrite) as tmp:
        (tmp / "frames").mkdir()
        for frame in progress(frames, total=last, desc="clean run", unit="frame", enabled=show_progress):
            if frame.index > last:
                break
            record = detector.step(frame.image, frame.index)
            if record.frame >= first:
                save_record(record, _frame_file(tmp, record.frame))
        missing = [f for f in range(first, last + 1) if not _frame_file(tmp, f).is_file()]
        if missing:
            raise ValueError(f"the scene ends before frame {missing[0]}; tracks of {steps} steps from "
                             f"frame {start_frame} need frames up to {last}")
        import torch

        write_json_atomic(tmp / META_FILE, {
            # the CNNs' float results depend on the thread count: an image-space run reruns the detector
            "torch_threads": torch.get_num_threads(),
            "format": CACHE_FORMAT, "first_frame": first, "last_frame": last,
            "start_frame": start_frame, "steps": steps, "key": key,
            "targets": {str(int(t)): [float(v) for v in np.asarray(xy).reshape(2)]
                        for t, xy in start_points.items()},
        })
    return ReplayCache.load(directory, config=config)


def _check_window(window: np.ndarray, shape: tuple[int, ...], what: str) -> np.ndarray:
    w = np.asarray(window)
    if w.dtype != np.uint8 or w.shape != shape:
        raise ValueError(f"{what} must be uint8 of shape {shape} (re-quantised grey levels), got "
                         f"{w.dtype} of shape {w.shape}")
    return w


def replay_frame(record: FrameRecord, windows: Mapping[str, Mapping[int, np.ndarray]], *,
                 models: DetectorModels, config: Config) -> FrameDetections:
    """The detections of one frame with some of its CNN input windows replaced.

    Parameters
    ----------
    record : FrameRecord
        The frame's clean record.
    windows : mapping
        ``{"dr": {candidate_index: window}, "lp": {window_index: window}}`` (either may be absent);
        uint8 windows of the record's window shapes.
    models : DetectorModels
    config : Config

    Returns
    -------
    FrameDetections
        The record's own detections when nothing is replaced; otherwise recomputed from the clean
        outputs with the replaced windows' outputs substituted.
    """
    unknown = sorted(set(windows) - {"dr", "lp"})
    if unknown:
        raise ValueError(f"perturbation of frame {record.frame} names {unknown}; use 'dr' and 'lp'")
    dr, lp = dict(windows.get("dr", {})), dict(windows.get("lp", {}))
    if not dr and not lp:
        return record.detections
    dr_prob = lp_heat = None
    if dr:
        idx = np.array(sorted(dr), np.int64)
        if idx.min() < 0 or idx.max() >= len(record.dr_windows):
            raise ValueError(f"frame {record.frame}: N_dr window index out of range "
                             f"0..{len(record.dr_windows) - 1}")
        shape = record.dr_windows.shape[1:]
        stack = np.stack([_check_window(dr[int(i)], shape, "an N_dr window") for i in idx])
        dr_prob = record.dr_prob.copy()
        dr_prob[idx] = run_dr(models, stack, config.cnn)
    if lp:
        idx = np.array(sorted(lp), np.int64)
        if idx.min() < 0 or idx.max() >= len(record.lp_windows):
            raise ValueError(f"frame {record.frame}: N_lp window index out of range "
                             f"0..{len(record.lp_windows) - 1}")
        shape = record.lp_windows.shape[1:]
        stack = np.stack([_check_window(lp[int(i)], shape, "an N_lp window") for i in idx])
        lp_heat = record.lp_heatmaps.copy()
        lp_heat[idx] = run_lp(models, stack, config.cnn)
    return replay_detections(record, config=config, dr_prob=dr_prob, lp_heatmaps=lp_heat)


def attacked_detections(cache: ReplayCache, perturbed: Perturbation, *, models: DetectorModels,
                        config: Config) -> dict[int, FrameDetections]:
    """Every stored frame's detections under ``perturbed``; frames not perturbed keep the clean ones."""
    out = dict(cache.detections)
    for frame, windows in perturbed.items():
        out[int(frame)] = replay_frame(cache.record(int(frame)), windows, models=models, config=config)
    return out


def replay(cache: ReplayCache, perturbed: Perturbation, *, models: DetectorModels, config: Config,
           target: int, s: int) -> Track:
    """The attacked track of ``target``: perturbed windows recomputed, the tracker rerun from step s.

    Parameters
    ----------
    cache : ReplayCache
    perturbed : mapping
        ``{frame: {"dr": {candidate_index: window}, "lp": {window_index: window}}}``, uint8 windows.
    models : DetectorModels
    config : Config
    target : int
        The target whose clean track is resumed.
    s : int
        First attacked step (1-based step of the track); the steps before it are the clean track's.

    Returns
    -------
    Track
        Equal (bit for bit) to the clean track when ``perturbed`` is empty.
    """
    return replay_run(cache, perturbed, models=models, config=config, target=target, s=s)[0]


def replay_run(cache: ReplayCache, perturbed: Perturbation, *, models: DetectorModels, config: Config,
               target: int, s: int) -> tuple[Track, MultiTrackResult | None]:
    """:func:`replay`, and with the multi-target tracker its whole attacked run (None for the paper's)."""
    from_frame = cache.frame_of_step(s)
    early = [f for f in perturbed if int(f) < from_frame]
    if early:
        raise ValueError(f"perturbation of frame {min(early)} lies before step {s} (frame {from_frame}); "
                         "start the replay at the first attacked step")
    dets = attacked_detections(cache, perturbed, models=models, config=config)
    return resume_target(cache, target, dets, from_frame=from_frame, config=config)
