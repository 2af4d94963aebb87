"""The detector pipeline: registration -> background -> candidates -> N_dr -> rules -> N_lp -> detections.

:class:`Detector` holds the only state (the background model's frame buffer and the previous frame);
:meth:`Detector.step` returns a :class:`FrameRecord` holding everything a replay needs: the estimated
homography, the candidates, every CNN input window (uint8) with its origin, the CNN outputs, the
routing to N_lp and the detections with their provenance. The last step is the pure
:func:`wamival.detect.refine.detections_from_outputs`, so an attacked replay can substitute the
outputs for perturbed windows (:func:`replay_detections`) without recomputing anything upstream.

Frames before L previous frames exist (warm-up) and frames whose registration failed give records
with no detections and the flag ``"warm-up"`` or ``"registration-failed"``.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from wamival.check import check_image
from wamival.config import CNNConfig, Config
from wamival.detect.background import BackgroundModel
from wamival.detect.candidates import find_candidates
from wamival.detect.inference import inference_nets
from wamival.detect.models import DetectorModels, check_models_match
from wamival.detect.refine import detections_from_outputs, place_lp_windows, route_blobs
from wamival.detect.registration import CoarseFeatures, coarse_features, estimate_homography
from wamival.detect.windows import extract_windows, window_origins
from wamival.progress import progress as progress_iter
from wamival.types import (
    Candidates,
    Frame,
    FrameDetections,
    FrameRecord,
    LPPlacement,
    RegistrationResult,
)

__all__ = [
    "detect_scene",
    "Detector",
    "FrontEnd",
    "FrontEndResult",
    "replay_detections",
    "run_dr",
    "run_lp",
    "stage_points",
]


def _empty_record(frame: int, registration: RegistrationResult | None, channels: int, config: Config,
                  flags: tuple[str, ...], timings: dict[str, float]) -> FrameRecord:
    s, t, g = config.cnn.dr_window, config.cnn.lp_window, config.cnn.lp_output
    h = registration.cur_from_prev if registration is not None and registration.ok else None
    return FrameRecord(
        frame, registration, Candidates.empty(), np.zeros((0, 2), np.int64),
        np.zeros((0, channels, s, s), np.uint8), np.zeros(0, np.float32), np.zeros(0, bool),
        LPPlacement.empty(), np.zeros((0, channels, t, t), np.uint8), np.zeros((0, g, g), np.float32),
        FrameDetections(frame, (), h, flags), timings,
    )


def run_dr(models: DetectorModels, windows: np.ndarray, cnn: CNNConfig | None = None) -> np.ndarray:
    """N_dr vehicle probabilities (K,) float32 for uint8 windows (K, N + 1, S, S), batched, no grad.

    ``cnn`` gives ``batch_size`` (``lp_batch_size`` for N_lp), ``precision`` and ``device`` (default:
    the reference fp32); the networks run on the copy :func:`wamival.detect.inference.inference_nets`
    prepares once per pair.
    """
    cnn = cnn or CNNConfig()
    nets = inference_nets(models, precision=cnn.precision, device=cnn.device)
    return nets.dr_prob(windows, cnn.batch_size)


def run_lp(models: DetectorModels, windows: np.ndarray, cnn: CNNConfig | None = None) -> np.ndarray:
    """N_lp heat maps (M, G, G) float32 in [0, 1] for uint8 windows (M, N + 1, S, S) (see :func:`run_dr`)."""
    cnn = cnn or CNNConfig()
    nets = inference_nets(models, precision=cnn.precision, device=cnn.device)
    return nets.lp_heatmaps(windows, cnn.lp_batch_size)


@dataclass(frozen=True, eq=False)
class FrontEndResult:
    """Registration, background and candidates of one frame (what precedes the CNNs).

    Attributes
    ----------
    frame : int
    registration : RegistrationResult or None
    cur_from_prev : ndarray of shape (3, 3) or None
        The estimated homography (None on the first frame or a failed registration).
    flags : tuple of str
        ``"warm-up"`` or ``"registration-failed"`` when no candidates could be computed.
    candidates : Candidates
    channels : tuple of ndarray of shape (H, W), uint8
        The current frame then the N previous aligned frames, most recent first (empty when flagged).
    timings : dict of str to float
    """

    frame: int
    registration: RegistrationResult | None
    cur_from_prev: np.ndarray | None
    flags: tuple[str, ...]
    candidates: Candidates
    channels: tuple[np.ndarray, ...]
    timings: dict[str, float]


class FrontEnd:
    """Registration, background model and candidate extraction over a sequence of frames.

    Parameters
    ----------
    config : Config
        Sections registration, background, candidates and cnn (``n_previous``).
    """

    def __init__(self, config: Config) -> None:
        if config.cnn.n_previous > config.background.n_frames:
            raise ValueError(f"cnn.n_previous ({config.cnn.n_previous}) must not exceed background.n_frames "
                             f"({config.background.n_frames}): the CNN windows reuse the aligned frames")
        self.config = config
        self.background = BackgroundModel(config.background)
        self._previous: np.ndarray | None = None
        self._previous_features: CoarseFeatures | None = None
        self._next_index = 1

    def step(self, image: np.ndarray, index: int | None = None) -> FrontEndResult:
        """Register ``image`` to the previous frame, update the background and find candidates.

        Raises
        ------
        ValueError
            When the frame is not (H, W) uint8 or its shape differs from the previous frames'.
        """
        image = check_image(image, "frame")
        if self._previous is not None and self._previous.shape != image.shape:
            raise ValueError(f"frame of shape {image.shape} differs from the previous frames "
                             f"{self._previous.shape}; every frame of a sequence must have one size")
        frame = self._next_index if index is None else int(index)
        self._next_index = frame + 1
        cfg = self.config
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        registration = None
        cur_from_prev = None
        flags: tuple[str, ...] = ()
        features = coarse_features(image, config=cfg.registration)
        if self._previous is not None:
            registration = estimate_homography(self._previous, image, config=cfg.registration,
                                               prev_features=self._previous_features, cur_features=features)
            cur_from_prev = registration.cur_from_prev
            if not registration.ok:
                flags = ("registration-failed",)
        self._previous, self._previous_features = image, features
        t1 = time.perf_counter()
        timings["registration"] = t1 - t0
        bg = self.background.update(image, cur_from_prev)
        t2 = time.perf_counter()
        timings["background"] = t2 - t1
        if bg is None:
            return FrontEndResult(frame, registration, cur_from_prev, flags or ("warm-up",),
                                  Candidates.empty(), (), timings)
        candidates = find_candidates(image, bg.background, bg.valid, config=cfg.candidates)
        timings["candidates"] = time.perf_counter() - t2
        channels = (image, *bg.aligned[:cfg.cnn.n_previous])
        return FrontEndResult(frame, registration, cur_from_prev, flags, candidates, channels, timings)


class Detector:
    """The moving-vehicle detector; feed frames in order with :meth:`step`.

    Parameters
    ----------
    config : Config
        Sections registration, background, candidates, cnn and refine are used.
    models : DetectorModels
        The trained N_dr and N_lp; their architecture must match ``config.cnn``.
    """

    def __init__(self, config: Config, models: DetectorModels) -> None:
        check_models_match(models, config.cnn)
        self.config = config
        self.models = models
        models.dr.eval()
        models.lp.eval()
        # prepare the inference copies now, so an unavailable device or precision fails before frame 1
        # and the first frame with candidates does not pay for folding and reordering the weights
        inference_nets(models, precision=config.cnn.precision, device=config.cnn.device).prepare()
        self.front = FrontEnd(config)

    def step(self, image: np.ndarray, index: int | None = None) -> FrameRecord:
        """Process the next frame.

        Parameters
        ----------
        image : ndarray of shape (H, W), uint8
            The frame; every frame of a sequence must have the same shape.
        index : int, optional
            Its 1-based frame number (default: one more than the last).

        Returns
        -------
        FrameRecord

        Raises
        ------
        ValueError
            When the frame is not (H, W) uint8 or its shape differs from the previous frames'.
        """
        cfg = self.config
        fe = self.front.step(image, index)
        timings = fe.timings
        if fe.flags:
            return _empty_record(fe.frame, fe.registration, cfg.cnn.n_previous + 1, cfg, fe.flags, timings)
        t3 = time.perf_counter()
        candidates = fe.candidates
        dr_origins = window_origins(candidates.xy, cfg.cnn.dr_window)
        dr_windows = extract_windows(fe.channels, dr_origins, cfg.cnn.dr_window)
        t4 = time.perf_counter()
        dr_prob = run_dr(self.models, dr_windows, cfg.cnn)
        t5 = time.perf_counter()
        to_lp = route_blobs(candidates, dr_prob >= cfg.refine.dr_threshold, config=cfg.refine)
        placement = place_lp_windows(candidates, to_lp, config=cfg.refine, cnn=cfg.cnn)
        lp_windows = extract_windows(fe.channels, placement.origins, cfg.cnn.lp_window)
        t6 = time.perf_counter()
        lp_heatmaps = run_lp(self.models, lp_windows, cfg.cnn)
        t7 = time.perf_counter()
        detections = detections_from_outputs(fe.frame, candidates, dr_prob, placement, lp_heatmaps,
                                             config=cfg.refine, cnn=cfg.cnn, cur_from_prev=fe.cur_from_prev,
                                             flags=fe.flags)
        t8 = time.perf_counter()
        timings["windows"] = (t4 - t3) + (t6 - t5)
        timings["dr"] = t5 - t4
        timings["lp"] = t7 - t6
        timings["refine"] = t8 - t7
        return FrameRecord(fe.frame, fe.registration, candidates, dr_origins, dr_windows, dr_prob, to_lp,
                           placement, lp_windows, lp_heatmaps, detections, timings)


def replay_detections(record: FrameRecord, *, config: Config, dr_prob: np.ndarray | None = None,
                      lp_heatmaps: np.ndarray | None = None) -> FrameDetections:
    """Recompute a frame's detections with substituted CNN outputs (None keeps the record's own).

    Parameters
    ----------
    record : FrameRecord
    config : Config
    dr_prob : ndarray of shape (K,), optional
        N_dr probabilities, e.g. of perturbed windows.
    lp_heatmaps : ndarray of shape (M, 15, 15), optional
        N_lp heat maps, e.g. of perturbed windows.
    """
    base_flags = tuple(f for f in record.flags if f != "lp-window-missing")
    if "warm-up" in base_flags or "registration-failed" in base_flags:
        return record.detections
    return detections_from_outputs(
        record.frame, record.candidates, record.dr_prob if dr_prob is None else dr_prob, record.lp,
        record.lp_heatmaps if lp_heatmaps is None else lp_heatmaps, config=config.refine, cnn=config.cnn,
        cur_from_prev=record.detections.cur_from_prev, flags=base_flags)


def detect_scene(scene: Iterable[Frame], *, config: Config, models: DetectorModels,
                 progress: bool | None = None) -> list[FrameRecord]:
    """Run the detector over every frame of a scene (any iterable of :class:`wamival.types.Frame`).

    ``progress`` None shows a bar when stderr is a terminal (see :mod:`wamival.progress`); True or
    False forces it on or off.
    """
    detector = Detector(config, models)
    total = len(scene) if hasattr(scene, "__len__") else None  # type: ignore[arg-type]
    return [detector.step(f.image, f.index)
            for f in progress_iter(scene, total=total, desc="detect", unit="frame", enabled=progress)]


def stage_points(records: Iterable[FrameRecord], *,
                 dr_threshold: float = 0.5) -> dict[str, dict[int, np.ndarray]]:
    """Per-stage detection points of every non-warm-up frame, for per-stage evaluation.

    Returns
    -------
    dict
        ``background``: every candidate centroid; ``dr``: the centroids of the candidates N_dr kept
        (probability >= ``dr_threshold``); ``final``: the detections. Each maps frame -> (D, 2) (x, y).
    """
    out: dict[str, dict[int, np.ndarray]] = {"background": {}, "dr": {}, "final": {}}
    for r in records:
        if "warm-up" in r.flags:
            continue
        out["background"][r.frame] = r.candidates.xy
        out["dr"][r.frame] = r.candidates.xy[r.dr_prob >= dr_threshold]
        out["final"][r.frame] = r.detections.xy
    return out
