"""Track quality against ground truth, and detections simulated from ground truth.

A track is scored against the ground-truth vehicle it was started on: the position error of every
step (Euclidean, pixels of that step's frame), its mean and maximum, the first step at which it is
*lost* (error above ``lost_px``, 10 px by default, or the vehicle absent from the ground truth) and
the step at which it halted. A track is *tracked for n steps* when it has n steps, none lost and none
halted before the last.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from wamival.check import check_array
from wamival.geometry import check_homography
from wamival.types import Detection, FrameDetections, GroundTruth, Track

__all__ = [
    "detections_from_truth",
    "evaluate_track",
    "QualitySummary",
    "summarise",
    "TrackEvaluation",
    "visible_moving_targets",
]


@dataclass(frozen=True, eq=False)
class TrackEvaluation:
    """The quality of one track against its ground-truth vehicle.

    Attributes
    ----------
    target_id : int
    frames : ndarray of shape (n,), int64
    errors : ndarray of shape (n,), float64
        Position error per step in pixels; NaN where the vehicle is absent from the ground truth.
    lost_step : int or None
        First step whose error exceeds the threshold (or whose vehicle is absent); None when never.
    halted_step : int or None
        The step at which the track halted; None when it did not.
    """

    target_id: int
    frames: np.ndarray
    errors: np.ndarray
    lost_step: int | None
    halted_step: int | None

    @property
    def mean_error(self) -> float:
        """Mean error over the steps where the vehicle is known (NaN when none)."""
        ok = np.isfinite(self.errors)
        return float(self.errors[ok].mean()) if ok.any() else float("nan")

    @property
    def max_error(self) -> float:
        ok = np.isfinite(self.errors)
        return float(self.errors[ok].max()) if ok.any() else float("nan")

    def tracked_for(self, steps: int) -> bool:
        """True when the track has at least ``steps`` steps, none lost among them, none halted before."""
        if len(self.errors) < steps:
            return False
        if self.lost_step is not None and self.lost_step < steps:
            return False
        return self.halted_step is None or self.halted_step >= steps - 1


def evaluate_track(
    track: Track,
    truths: Mapping[int, GroundTruth] | Sequence[GroundTruth],
    *,
    target_id: int | None = None,
    lost_px: float = 10.0,
) -> TrackEvaluation:
    """Score ``track`` against ground-truth vehicle ``target_id`` (default: ``track.target_id``).

    Raises
    ------
    ValueError
        When no target id is known, or ``lost_px`` is not positive.
    """
    vid = track.target_id if target_id is None else target_id
    if vid is None:
        raise ValueError("the track has no target_id; pass target_id= naming its ground-truth vehicle")
    if not lost_px > 0:
        raise ValueError(f"lost_px must be > 0, got {lost_px}")
    by_frame = dict(truths) if isinstance(truths, Mapping) else {gt.frame: gt for gt in truths}
    errors = np.full(len(track), np.nan)
    for i, step in enumerate(track.steps):
        gt = by_frame.get(step.frame)
        pos = None if gt is None else gt.position_of(vid)
        if pos is not None:
            errors[i] = float(np.hypot(*(step.mean[:2] - pos)))
    bad = np.flatnonzero(~(errors <= lost_px))
    return TrackEvaluation(
        target_id=int(vid),
        frames=track.frames,
        errors=errors,
        lost_step=int(bad[0]) if bad.size else None,
        halted_step=track.halted_at,
    )


@dataclass(frozen=True)
class QualitySummary:
    """Quality over many tracks.

    Attributes
    ----------
    n_tracks : int
    steps : int
        The track length asked for.
    fraction_tracked : float
        Fraction of tracks tracked for all ``steps`` steps.
    mean_error : float
        Mean of the per-step errors of all tracks, over the steps before each one is lost (pixels).
    mean_error_all : float
        Mean of all per-step errors, lost steps included.
    """

    n_tracks: int
    steps: int
    fraction_tracked: float
    mean_error: float
    mean_error_all: float


def summarise(evaluations: Sequence[TrackEvaluation], *, steps: int = 30) -> QualitySummary:
    """The fraction of tracks tracked for ``steps`` steps and their mean errors."""
    if not evaluations:
        raise ValueError("no track evaluations to summarise; track at least one target")
    tracked = [e.tracked_for(steps) for e in evaluations]
    before_lost = [e.errors[: e.lost_step] if e.lost_step is not None else e.errors for e in evaluations]
    kept = np.concatenate(before_lost)
    kept = kept[np.isfinite(kept)]
    every = np.concatenate([e.errors for e in evaluations])
    every = every[np.isfinite(every)]
    return QualitySummary(
        n_tracks=len(evaluations),
        steps=steps,
        fraction_tracked=float(np.mean(tracked)),
        mean_error=float(kept.mean()) if kept.size else float("nan"),
        mean_error_all=float(every.mean()) if every.size else float("nan"),
    )


def detections_from_truth(
    truths: Sequence[GroundTruth],
    homographies: Mapping[int, np.ndarray | None] | None,
    *,
    frame_shape: tuple[int, int],
    rng: np.random.Generator,
    noise_px: float = 1.0,
    miss_rate: float = 0.1,
    clutter_per_mpx: float = 20.0,
) -> list[FrameDetections]:
    """Detections simulated from ground truth: the moving vehicles, with noise, misses and clutter.

    Parameters
    ----------
    truths : sequence of GroundTruth
        One per frame, consecutive frames.
    homographies : mapping frame -> ndarray of shape (3, 3) or None, or None
        The ``cur_from_prev`` to give each frame (e.g. the scene's true ones, or perturbed ones);
        a frame absent from the mapping gets None.
    frame_shape : (H, W)
        Frame size in pixels; clutter is uniform over it, detections outside it are dropped.
    rng : numpy.random.Generator
    noise_px : float
        Standard deviation of the Gaussian position noise per axis (pixels, >= 0).
    miss_rate : float
        Probability that a moving vehicle is not detected on a frame, in [0, 1].
    clutter_per_mpx : float
        Mean number of false detections per million pixels per frame (Poisson, >= 0).

    Returns
    -------
    list of FrameDetections
        Detections in random order (so the index carries no information), source ``direct``, with
        candidate = position in the list and score 1; true detections come from the vehicle's ``xy``.
    """
    if not noise_px >= 0:
        raise ValueError(f"noise_px must be >= 0, got {noise_px}")
    if not 0 <= miss_rate <= 1:
        raise ValueError(f"miss_rate must be in [0, 1], got {miss_rate}")
    if not clutter_per_mpx >= 0:
        raise ValueError(f"clutter_per_mpx must be >= 0, got {clutter_per_mpx}")
    height, width = frame_shape
    homographies = homographies or {}
    out = []
    for gt in truths:
        moving = gt.xy[gt.moving]
        kept = moving[rng.random(len(moving)) >= miss_rate]
        noisy = kept + rng.normal(0.0, noise_px, kept.shape) if noise_px > 0 else kept.copy()
        n_clutter = rng.poisson(clutter_per_mpx * height * width / 1e6)
        clutter = np.column_stack(
            [rng.uniform(0, width - 1, n_clutter), rng.uniform(0, height - 1, n_clutter)]
        )
        xy = np.vstack([noisy, clutter])
        inside = (xy[:, 0] >= 0) & (xy[:, 0] <= width - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= height - 1)
        xy = xy[inside][rng.permutation(int(inside.sum()))]
        h = homographies.get(gt.frame)
        dets = tuple(Detection(float(x), float(y), 1.0, "direct", i) for i, (x, y) in enumerate(xy))
        out.append(FrameDetections(gt.frame, dets, None if h is None else check_homography(h)))
    return out


def visible_moving_targets(
    truths: Sequence[GroundTruth],
    *,
    start_frame: int,
    steps: int,
    frame_shape: tuple[int, int],
    margin: float = 0.0,
) -> list[int]:
    """Ids of vehicles present, moving and inside the frame (by ``margin`` px) on all ``steps`` frames.

    Parameters
    ----------
    truths : sequence of GroundTruth
        Ground truth covering frames ``start_frame .. start_frame + steps - 1``.
    """
    by_frame = {gt.frame: gt for gt in truths}
    height, width = frame_shape
    ids: set[int] | None = None
    for f in range(start_frame, start_frame + steps):
        if f not in by_frame:
            raise ValueError(
                f"no ground truth for frame {f}; the scene needs frames up to {start_frame + steps - 1}"
            )
        gt = by_frame[f]
        xy = check_array(gt.xy, "xy", shape=(None, 2))
        ok = (
            gt.moving
            & (xy[:, 0] >= margin) & (xy[:, 0] <= width - 1 - margin)
            & (xy[:, 1] >= margin) & (xy[:, 1] <= height - 1 - margin)
        )
        here = {int(i) for i in gt.ids[ok]}
        ids = here if ids is None else ids & here
    return sorted(ids or ())
