"""Detection quality: precision, recall and F1 with the rule of the published detector.

Rule: a detection is a true positive when an unmatched MOVING ground-truth vehicle lies within
``radius`` px (10 by default); matching is one-to-one. We solve it per frame as an assignment
(``scipy.optimize.linear_sum_assignment``) on the distance matrix with pairs beyond the radius gated
out, which maximises the number of matches (then minimises their total distance), so the figures do
not depend on the order of the detections. Detections of stopped or parked vehicles are false
positives, as in the WPAFB protocol (its ground truth keeps only moving vehicles). Frames flagged
``warm-up`` are left out (the detector cannot see anything there).

Per-stage figures (``background`` = every candidate blob, ``dr`` = the blobs N_dr kept, ``final`` =
the detections after the blob rules and N_lp) show what each stage contributes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from wamival.check import check_array
from wamival.types import FrameDetections, GroundTruth

__all__ = [
    "count_frame",
    "Counts",
    "evaluate_detections",
    "evaluate_points",
    "match_points",
    "observable",
    "observable_points",
    "observable_truths",
]


@dataclass(frozen=True)
class Counts:
    """True positives, false positives, false negatives, and the figures derived from them."""

    tp: int
    fp: int
    fn: int

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 1.0

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else 1.0

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r else 0.0

    def __add__(self, other: Counts) -> Counts:
        return Counts(self.tp + other.tp, self.fp + other.fp, self.fn + other.fn)

    def to_dict(self) -> dict[str, float]:
        return {"tp": self.tp, "fp": self.fp, "fn": self.fn, "precision": self.precision,
                "recall": self.recall, "f1": self.f1}


def match_points(detections: np.ndarray, truth: np.ndarray, radius: float = 10.0) -> np.ndarray:
    """One-to-one matches of detections to ground-truth points within ``radius``.

    Parameters
    ----------
    detections : ndarray of shape (D, 2)
        Detected locations (x, y) in pixels.
    truth : ndarray of shape (T, 2)
        Moving ground-truth vehicle centres (x, y) in pixels.
    radius : float
        Largest distance of a match, in pixels.

    Returns
    -------
    ndarray of shape (M, 2), int64
        Index pairs (detection, truth), at most one per detection and per truth point; M is the
        largest number of pairs possible within the radius.
    """
    d = check_array(detections, "detections", shape=(None, 2), finite=True).astype(np.float64)
    t = check_array(truth, "truth", shape=(None, 2), finite=True).astype(np.float64)
    if len(d) == 0 or len(t) == 0:
        return np.zeros((0, 2), np.int64)
    dist = np.hypot(d[:, None, 0] - t[None, :, 0], d[:, None, 1] - t[None, :, 1])
    gated = dist > radius
    cost = np.where(gated, 1e6 + dist, dist)
    rows, cols = linear_sum_assignment(cost)
    ok = ~gated[rows, cols]
    return np.stack([rows[ok], cols[ok]], axis=1).astype(np.int64)


def count_frame(detections: np.ndarray, truth: GroundTruth, radius: float = 10.0) -> Counts:
    """TP / FP / FN of one frame's detections (D, 2) against its moving ground truth."""
    moving = truth.xy[truth.moving]
    pairs = match_points(detections, moving, radius)
    return Counts(len(pairs), len(detections) - len(pairs), len(moving) - len(pairs))


def evaluate_points(points: Mapping[int, np.ndarray], truths: Mapping[int, GroundTruth],
                    radius: float = 10.0) -> dict[str, object]:
    """Overall and per-frame figures of per-frame detection points.

    Parameters
    ----------
    points : mapping of frame number to ndarray of shape (D, 2)
        The frames to evaluate and their detections.
    truths : mapping of frame number to GroundTruth
        Must hold every frame of ``points``.

    Returns
    -------
    dict
        ``overall`` (tp, fp, fn, precision, recall, f1), ``per_frame`` (list of the same with
        ``frame``), ``frames`` (count), ``radius``.
    """
    total = Counts(0, 0, 0)
    per_frame = []
    for frame in sorted(points):
        if frame not in truths:
            raise ValueError(f"frame {frame} has detections but no ground truth; evaluate against the scene "
                             "the detections came from")
        c = count_frame(np.asarray(points[frame]).reshape(-1, 2), truths[frame], radius)
        total = total + c
        per_frame.append({"frame": frame, **c.to_dict()})
    return {"radius": radius, "frames": len(per_frame), "overall": total.to_dict(), "per_frame": per_frame}


def evaluate_detections(frames: Sequence[FrameDetections], truths: Mapping[int, GroundTruth],
                        radius: float = 10.0) -> dict[str, object]:
    """:func:`evaluate_points` over the detections of frames not flagged ``warm-up``."""
    points = {fd.frame: fd.xy for fd in frames if "warm-up" not in fd.flags}
    return evaluate_points(points, truths, radius)


def observable(xy: np.ndarray, shape: tuple[int, int], cur_from_olders: Sequence[np.ndarray],
               margin: float = 1.0) -> np.ndarray:
    """Which points of the current frame every older frame also saw (a background model's view).

    Parameters
    ----------
    xy : ndarray of shape (K, 2)
        Points (x, y) in the current frame.
    shape : (H, W)
        Frame shape.
    cur_from_olders : sequence of ndarray of shape (3, 3)
        Homographies from each of the L older frames into the current one (true ones for evaluation).
    margin : float
        Points closer than this to an older frame's edge count as unseen.

    Returns
    -------
    ndarray of shape (K,), bool
    """
    from wamival.geometry import apply_homography

    pts = check_array(xy, "xy", shape=(None, 2)).astype(np.float64)
    h, w = shape
    rect = np.array([[margin, margin], [w - 1 - margin, margin], [w - 1 - margin, h - 1 - margin],
                     [margin, h - 1 - margin]], dtype=np.float64)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)
    for hom in cur_from_olders:
        quad = apply_homography(hom, rect)
        edges = np.roll(quad, -1, axis=0) - quad
        rel = pts[:, None, :] - quad[None, :, :]
        cross = edges[None, :, 0] * rel[:, :, 1] - edges[None, :, 1] * rel[:, :, 0]
        sign = np.sign(np.sum(edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1]
                              - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]))
        inside &= np.all(cross * sign >= 0, axis=1)
    return inside


def _cur_from_olders(frame: int, cur_from_prev: Mapping[int, np.ndarray], n_frames: int) -> list[np.ndarray]:
    """Homographies from each of the ``n_frames`` frames before ``frame`` into it (fewer when unknown)."""
    homs = []
    acc = np.eye(3)
    for k in range(n_frames):
        h = cur_from_prev.get(frame - k)
        if h is None:
            break
        acc = acc @ h
        homs.append(acc.copy())
    return homs


def observable_truths(truths: Mapping[int, GroundTruth], cur_from_prev: Mapping[int, np.ndarray],
                      shape: tuple[int, int], n_frames: int) -> dict[int, GroundTruth]:
    """Each frame's ground truth restricted to vehicles that the L = ``n_frames`` previous frames saw.

    ``cur_from_prev[f]`` maps frame f - 1 into frame f (the scene's TRUE homographies). Frames
    without L previous homographies keep no vehicles.
    """
    out = {}
    for frame, truth in truths.items():
        homs = _cur_from_olders(frame, cur_from_prev, n_frames)
        if len(homs) < n_frames:
            out[frame] = truth.select(np.zeros(len(truth), dtype=bool))
            continue
        out[frame] = truth.select(observable(truth.xy, shape, homs))
    return out


def observable_points(points: Mapping[int, np.ndarray], cur_from_prev: Mapping[int, np.ndarray],
                      shape: tuple[int, int], n_frames: int) -> dict[int, np.ndarray]:
    """Each frame's (D, 2) points (x, y) restricted to the region :func:`observable_truths` keeps, so
    that detections in the border strips are neither hits nor false alarms of the observable region."""
    out = {}
    for frame, xy in points.items():
        homs = _cur_from_olders(frame, cur_from_prev, n_frames)
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        out[frame] = xy[observable(xy, shape, homs)] if len(homs) == n_frames else xy[:0]
    return out
