"""The records that flow between stages: frozen dataclasses over NumPy arrays.

Convention: frames are numbered from 1 (``frame000001.png`` is frame 1); pixel coordinates are
(x, y) with x = column and y = row, in pixels of the frame named by the record; velocities are in
pixels per frame (the time unit of the whole package is one frame, 0.8 s at 1.25 Hz). Homographies are
(3, 3) float64 named by the frames they map, e.g. ``cur_from_prev`` (see :mod:`wamival.geometry`).

Records holding arrays compare by identity (``eq=False``); compare their arrays explicitly.

In pipeline order: the scene (:class:`GroundTruth`, :class:`Frame`); the detector's stages
(:class:`RegistrationResult`, :class:`Candidates`, :class:`LPPlacement`), its output
(:class:`Detection`, :class:`FrameDetections`) and everything it computed on a frame
(:class:`FrameRecord`, what a replay needs); the tracker's (:class:`TrackStep`, :class:`Track`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from wamival.check import check_array, check_image
from wamival.geometry import check_homography

__all__ = [
    "Candidates",
    "Detection",
    "Frame",
    "FrameDetections",
    "FrameRecord",
    "GroundTruth",
    "LPPlacement",
    "RegistrationResult",
    "Track",
    "TrackStep",
]


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """The vehicles present in one frame.

    Attributes
    ----------
    frame : int
        1-based frame number.
    ids : ndarray of shape (K,), int64
        Vehicle identities, stable across frames.
    xy : ndarray of shape (K, 2), float64
        Vehicle centres (x = column, y = row) in pixels of this frame.
    velocity : ndarray of shape (K, 2), float64
        Image-plane velocity (vx, vy) in pixels per frame.
    moving : ndarray of shape (K,), bool
        Whether the vehicle moved between the previous frame and this one (ground-truth rule of the
        WPAFB annotations: at least 0.8 m per frame).
    length, width : ndarray of shape (K,), float64
        Vehicle footprint in pixels (NaN where unknown, e.g. WPAFB ground truth).
    """

    frame: int
    ids: np.ndarray
    xy: np.ndarray
    velocity: np.ndarray
    moving: np.ndarray
    length: np.ndarray
    width: np.ndarray

    def __post_init__(self) -> None:
        if self.frame < 1:
            raise ValueError(f"ground-truth frame {self.frame} is not >= 1 (frames are numbered from 1)")
        k = len(np.asarray(self.ids).reshape(-1))
        object.__setattr__(self, "ids", check_array(self.ids, "ids", shape=(k,)).astype(np.int64))
        object.__setattr__(self, "xy", check_array(self.xy, "xy", shape=(k, 2)).astype(np.float64))
        object.__setattr__(
            self, "velocity", check_array(self.velocity, "velocity", shape=(k, 2)).astype(np.float64)
        )
        object.__setattr__(self, "moving", check_array(self.moving, "moving", shape=(k,)).astype(bool))
        object.__setattr__(self, "length", check_array(self.length, "length", shape=(k,)).astype(np.float64))
        object.__setattr__(self, "width", check_array(self.width, "width", shape=(k,)).astype(np.float64))

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def empty(cls, frame: int) -> GroundTruth:
        """A frame with no vehicles."""
        z = np.zeros(0)
        return cls(frame, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)), z.astype(bool), z, z)

    def select(self, mask: np.ndarray) -> GroundTruth:
        """The vehicles where ``mask`` (bool of shape (K,) or integer indices) selects."""
        return GroundTruth(
            self.frame, self.ids[mask], self.xy[mask], self.velocity[mask], self.moving[mask],
            self.length[mask], self.width[mask],
        )

    def position_of(self, vehicle_id: int) -> np.ndarray | None:
        """The (2,) position of ``vehicle_id`` in this frame, or None when it is absent."""
        hit = np.flatnonzero(self.ids == vehicle_id)
        return None if hit.size == 0 else self.xy[hit[0]].copy()


@dataclass(frozen=True, eq=False)
class Frame:
    """One grey-level frame of a scene with what is known about it.

    Attributes
    ----------
    index : int
        1-based frame number.
    image : ndarray of shape (H, W), uint8
        Grey levels, row-major (row = y, column = x).
    truth : GroundTruth or None
        The vehicles in this frame, when ground truth is known.
    cur_from_prev : ndarray of shape (3, 3) or None
        The true homography from the previous frame into this one (None for the first frame of a
        sequence, or when unknown). For evaluation and tests only: the tracker uses its own estimate.
    """

    index: int
    image: np.ndarray
    truth: GroundTruth | None = None
    cur_from_prev: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.index < 1:
            raise ValueError(f"frame index must be >= 1 (frames are numbered from 1), got {self.index}")
        check_image(self.image, f"image of frame {self.index}")
        if self.truth is not None and self.truth.frame != self.index:
            raise ValueError(f"frame {self.index} was given the ground truth of frame {self.truth.frame}")
        if self.cur_from_prev is not None:
            h = check_homography(self.cur_from_prev, f"cur_from_prev of frame {self.index}")
            object.__setattr__(self, "cur_from_prev", h)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the image."""
        return self.image.shape  # type: ignore[return-value]


@dataclass(frozen=True)
class Detection:
    """One vehicle detection with its provenance: which candidate, window and CNN output produced it.

    Attributes
    ----------
    x, y : float
        Location in pixels of the frame (x = column, y = row).
    score : float
        The CNN score that accepted it: N_dr's vehicle probability for a direct detection, N_lp's
        heat-map value for a regressed one.
    source : str
        ``"direct"`` (a kept blob, N_dr only) or ``"regressed"`` (a heat-map peak of N_lp).
    candidate : int
        Index of the candidate blob in the frame's candidate list.
    window : int
        Index of the N_lp window in the frame (-1 for a direct detection).
    peak : int
        Flat index of the heat-map cell in the N_lp output (-1 for a direct detection).
    """

    x: float
    y: float
    score: float
    source: str
    candidate: int
    window: int = -1
    peak: int = -1

    def __post_init__(self) -> None:
        if self.source not in ("direct", "regressed"):
            raise ValueError(f"detection source must be 'direct' or 'regressed', got {self.source!r}")

    @property
    def key(self) -> str:
        """A stable key naming the provenance within its frame, e.g. ``direct:c12`` or ``lp:w3:p110``."""
        if self.source == "direct":
            return f"direct:c{self.candidate}"
        return f"lp:w{self.window}:p{self.peak}"


@dataclass(frozen=True, eq=False)
class FrameDetections:
    """The detections of one frame.

    Attributes
    ----------
    frame : int
        1-based frame number.
    detections : tuple of Detection
    cur_from_prev : ndarray of shape (3, 3) or None
        The homography the detector estimated from the previous frame into this one (None when the
        registration failed or for the first frame); the tracker carries its state with it.
    flags : tuple of str
        Anything that went wrong on this frame (e.g. ``"registration-failed"``), empty when all is well.
    """

    frame: int
    detections: tuple[Detection, ...] = ()
    cur_from_prev: np.ndarray | None = None
    flags: tuple[str, ...] = field(default_factory=tuple)

    @property
    def xy(self) -> np.ndarray:
        """(D, 2) float64 detection locations."""
        if not self.detections:
            return np.zeros((0, 2))
        return np.array([[d.x, d.y] for d in self.detections], dtype=np.float64)

    def __len__(self) -> int:
        return len(self.detections)


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """The outcome of registering one frame to the previous one.

    Attributes
    ----------
    cur_from_prev : ndarray of shape (3, 3), float64, or None
        Maps pixel coordinates (x, y) of the previous frame into the current one (h33 = 1); None when
        the registration failed.
    n_matches : int
        Descriptor matches at the coarse level that passed the ratio test.
    n_inliers : int
        RANSAC inliers of the final estimate (the refined one when refinement ran).
    ok : bool
        Whether ``cur_from_prev`` is trustworthy.
    reason : str
        Empty when ``ok``; otherwise what went wrong and what to try.
    """

    cur_from_prev: np.ndarray | None
    n_matches: int
    n_inliers: int
    ok: bool
    reason: str = ""


@dataclass(frozen=True, eq=False)
class Candidates:
    """The candidate blobs Q_bc of one frame.

    Attributes
    ----------
    xy : ndarray of shape (K, 2), float64
        Blob centroids (x = column, y = row) in pixels of the current frame.
    area : ndarray of shape (K,), int64
        Pixels in each blob.
    bbox : ndarray of shape (K, 4), int64
        Bounding boxes (x0, y0, width, height) in pixels.
    """

    xy: np.ndarray
    area: np.ndarray
    bbox: np.ndarray

    def __len__(self) -> int:
        return len(self.area)

    @classmethod
    def empty(cls) -> Candidates:
        """No blobs."""
        return cls(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 4), np.int64))


@dataclass(frozen=True, eq=False)
class LPPlacement:
    """Where the N_lp windows of one frame lie and which blobs each was placed for.

    Attributes
    ----------
    origins : ndarray of shape (M, 2), int64
        Top-left corners (x0, y0) of the windows.
    members : tuple of M ndarrays of int64
        Candidate indices of the blobs each window was placed for.
    """

    origins: np.ndarray
    members: tuple[np.ndarray, ...]

    def __len__(self) -> int:
        return len(self.origins)

    @classmethod
    def empty(cls) -> LPPlacement:
        return cls(np.zeros((0, 2), np.int64), ())


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """Everything the detector computed on one frame.

    Attributes
    ----------
    frame : int
        1-based frame number.
    registration : RegistrationResult or None
        The frame-to-previous registration (None for the first frame).
    candidates : Candidates
        The K candidate blobs Q_bc (empty on warm-up / failed frames).
    dr_origins : ndarray of shape (K, 2), int64
        Top-left (x0, y0) of each candidate's N_dr window.
    dr_windows : ndarray of shape (K, N + 1, 21, 21), uint8
        N_dr inputs: current frame then the N previous aligned frames, most recent first.
    dr_prob : ndarray of shape (K,), float32
        N_dr's vehicle probability per candidate.
    to_lp : ndarray of shape (K,), bool
        Kept blobs routed to N_lp by the blob rules.
    lp : LPPlacement
        The M N_lp windows' origins and the candidates each was placed for.
    lp_windows : ndarray of shape (M, N + 1, 45, 45), uint8
    lp_heatmaps : ndarray of shape (M, 15, 15), float32
        N_lp's heat maps in [0, 1].
    detections : FrameDetections
        The detections O with provenance; ``cur_from_prev`` is the ESTIMATED homography.
    timings : dict of str to float
        Seconds spent in each stage on this frame: ``registration``, ``background``, ``candidates``,
        ``windows`` (cutting both CNNs' windows, blob rules and N_lp placement), ``dr`` and ``lp`` (the
        networks alone) and ``refine`` (heat-map peaks and the detections).
    """

    frame: int
    registration: RegistrationResult | None
    candidates: Candidates
    dr_origins: np.ndarray
    dr_windows: np.ndarray
    dr_prob: np.ndarray
    to_lp: np.ndarray
    lp: LPPlacement
    lp_windows: np.ndarray
    lp_heatmaps: np.ndarray
    detections: FrameDetections
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def flags(self) -> tuple[str, ...]:
        return self.detections.flags


@dataclass(frozen=True, eq=False)
class TrackStep:
    """One step of a track: the state in one frame and how it was reached.

    Attributes
    ----------
    frame : int
        1-based frame number; ``mean`` is in pixels of this frame.
    mean : ndarray of shape (4,), float64
        Posterior state ``[x, y, vx, vy]`` (x = column, y = row; velocity in pixels per frame).
    covariance : ndarray of shape (4, 4), float64
        Posterior covariance.
    predicted_mean : ndarray of shape (4,), float64
        The state before the update: carried and predicted (step 0: the initial state).
    predicted_covariance : ndarray of shape (4, 4), float64
    detection_key : str or None
        Provenance key (``Detection.key``) of the detection used in the update; None when coasted.
    detection_index : int or None
        Its index in the frame's ``FrameDetections.detections``.
    distance : float
        Mahalanobis distance of the nearest detection, accepted or not (``inf`` without detections;
        NaN on step 0 when it is not associated).
    coasted : bool
        No detection was accepted; the state is the prediction (False on an unassociated step 0).
    halted : bool
        ``trace(covariance)`` exceeded the limit; this is the track's last step.
    homography_missing : bool
        The frame had no estimated homography; the state was carried by the identity.
    """

    frame: int
    mean: np.ndarray
    covariance: np.ndarray
    predicted_mean: np.ndarray
    predicted_covariance: np.ndarray
    detection_key: str | None
    detection_index: int | None
    distance: float
    coasted: bool
    halted: bool
    homography_missing: bool = False

    @property
    def x(self) -> float:
        return float(self.mean[0])

    @property
    def y(self) -> float:
        return float(self.mean[1])

    @property
    def xy(self) -> np.ndarray:
        """(2,) position."""
        return self.mean[:2].copy()

    @property
    def trace(self) -> float:
        return float(np.trace(self.covariance))


@dataclass(frozen=True, eq=False)
class Track:
    """A track: its steps over consecutive frames from ``start_frame``.

    Attributes
    ----------
    steps : tuple of TrackStep
        Step i is in frame ``start_frame + i``.
    start_frame : int
    start_xy : ndarray of shape (2,), float64
        The start point (x, y) in pixels of the start frame.
    target_id : int or None
        The ground-truth vehicle the track was started on, when known.
    """

    steps: tuple[TrackStep, ...]
    start_frame: int
    start_xy: np.ndarray
    target_id: int | None = None

    def __len__(self) -> int:
        return len(self.steps)

    @property
    def xy(self) -> np.ndarray:
        """(n, 2) float64 positions, one row per step."""
        return np.array([s.mean[:2] for s in self.steps], dtype=np.float64).reshape(-1, 2)

    @property
    def frames(self) -> np.ndarray:
        """(n,) int64 frame numbers."""
        return np.array([s.frame for s in self.steps], dtype=np.int64)

    @property
    def halted_at(self) -> int | None:
        """Index of the step at which the track halted, None when it did not."""
        for i, s in enumerate(self.steps):
            if s.halted:
                return i
        return None
