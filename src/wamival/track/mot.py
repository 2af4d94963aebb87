"""Multi-object tracking metrics of a tracks file against a scene's ground truth, from the field's libraries.

Every figure is computed by a maintained library; this module only builds their inputs:

- **motmetrics** (py-motmetrics): MOTA, MOTP (mean distance of the matched pairs, pixels), IDF1, ID
  switches, and the counts behind them. A track and a vehicle may be matched on a frame when they are at
  most ``max_distance`` px apart (Euclidean; the validation's same-location distance, 10 px, by default).
- **TrackEval**: HOTA (with DetA, AssA, LocA), over the localisation thresholds alpha = 0.05 .. 0.95 of
  the similarity ``max(0, 1 - d / max_distance)`` (points have no boxes, so a distance stands for the IoU:
  at alpha = 0.5 a match is within half of ``max_distance``).
- **Stone Soup** metric generators: GOSPA (``GOSPAMetric``, alpha = 2, the given ``p`` and cut-off
  ``c = max_distance``) and OSPA (``OSPAMetric``), averaged over the frames.

Ground truth is the *moving* vehicles inside the frame on every frame the tracks file covers: the
detector finds moving vehicles only (background subtraction), so a parked vehicle is no missed target.
"""

from __future__ import annotations

import datetime
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.distance import cdist

from wamival.track.multi_io import TrackRows
from wamival.types import GroundTruth

__all__ = [
    "LIBRARIES",
    "build_sequences",
    "evaluate_tracks",
    "hota_summary",
    "motmetrics_summary",
    "ospa_summary",
    "require_libraries",
    "Sequences",
    "trackeval_data",
]

LIBRARIES = ("motmetrics", "trackeval", "stonesoup")


def require_libraries() -> None:
    """Raise ``ValueError`` naming the install command when a metrics library is missing."""
    import importlib.util

    missing = [name for name in LIBRARIES if importlib.util.find_spec(name) is None]
    if missing:
        raise ValueError(
            f"the tracking metrics need {', '.join(missing)}; install them with "
            "pip install 'wamival[mot]' (or pip install motmetrics trackeval stonesoup)"
        )


@dataclass(frozen=True)
class Sequences:
    """Per-frame ground truth and tracks, and their distances: the input every library takes.

    Attributes
    ----------
    frames : list of int
    gt_ids, track_ids : list of ndarray of shape (g_t,) and (h_t,), int64
    gt_xy, track_xy : list of ndarray of shape (g_t, 2) and (h_t, 2), float64
    distances : list of ndarray of shape (g_t, h_t), float64
        Euclidean distance in pixels.
    """

    frames: list[int]
    gt_ids: list[np.ndarray]
    track_ids: list[np.ndarray]
    gt_xy: list[np.ndarray]
    track_xy: list[np.ndarray]
    distances: list[np.ndarray]


def build_sequences(
    tracks: TrackRows, truths: Sequence[GroundTruth], *, frame_shape: tuple[int, int] | None = None
) -> Sequences:
    """Pair the tracks with the moving ground-truth vehicles (inside the frame) of the frames they cover.

    Raises
    ------
    ValueError
        When the ground truth lacks a frame of the tracks file.
    """
    by_frame = {gt.frame: gt for gt in truths}
    frames = list(range(int(tracks.frame.min()), int(tracks.frame.max()) + 1))
    absent = [f for f in frames if f not in by_frame]
    if absent:
        raise ValueError(
            f"the scene has no ground truth for frame(s) {absent[:5]} of the tracks file; evaluate the "
            "tracks against the scene they were made on"
        )
    out = Sequences([], [], [], [], [], [])
    for f in frames:
        gt = by_frame[f]
        keep = gt.moving.copy()
        if frame_shape is not None:
            h, w = frame_shape
            keep &= (gt.xy[:, 0] >= 0) & (gt.xy[:, 0] <= w - 1) & (gt.xy[:, 1] >= 0) & (gt.xy[:, 1] <= h - 1)
        ids, xy = tracks.at(f)
        out.frames.append(f)
        out.gt_ids.append(gt.ids[keep].astype(np.int64))
        out.gt_xy.append(gt.xy[keep].astype(np.float64))
        out.track_ids.append(ids)
        out.track_xy.append(xy)
        both = keep.any() and len(xy)
        out.distances.append(cdist(gt.xy[keep], xy) if both else np.zeros((int(keep.sum()), len(xy))))
    return out


def motmetrics_summary(seq: Sequences, *, max_distance: float) -> dict[str, float]:
    """MOTA, MOTP (px), IDF1, ID switches and the counts, from motmetrics."""
    import motmetrics as mm

    acc = mm.MOTAccumulator(auto_id=False)
    for f, g, h, d in zip(seq.frames, seq.gt_ids, seq.track_ids, seq.distances, strict=True):
        acc.update(g.tolist(), h.tolist(), np.where(d <= max_distance, d, np.nan), frameid=f)
    names = ["mota", "motp", "idf1", "idp", "idr", "num_switches", "num_false_positives", "num_misses",
             "num_objects", "num_predictions", "mostly_tracked", "mostly_lost", "num_unique_objects"]
    summary = mm.metrics.create().compute(acc, metrics=names, name="tracks")
    return {name: float(summary[name].iloc[0]) for name in names}


def trackeval_data(seq: Sequences, *, max_distance: float) -> dict[str, object]:
    """The sequence in TrackEval's input layout (ids renumbered 0.., similarity ``max(0, 1 - d / D)``)."""
    gt_all = np.unique(np.concatenate(seq.gt_ids)) if seq.gt_ids else np.zeros(0, np.int64)
    tr_all = np.unique(np.concatenate(seq.track_ids)) if seq.track_ids else np.zeros(0, np.int64)
    return {
        "num_timesteps": len(seq.frames),
        "num_gt_ids": len(gt_all),
        "num_tracker_ids": len(tr_all),
        "num_gt_dets": int(sum(len(g) for g in seq.gt_ids)),
        "num_tracker_dets": int(sum(len(t) for t in seq.track_ids)),
        "gt_ids": [np.searchsorted(gt_all, g) for g in seq.gt_ids],
        "tracker_ids": [np.searchsorted(tr_all, t) for t in seq.track_ids],
        "similarity_scores": [np.clip(1.0 - d / max_distance, 0.0, None) for d in seq.distances],
    }


def hota_summary(seq: Sequences, *, max_distance: float) -> dict[str, float]:
    """HOTA, DetA, AssA, LocA (averaged over alpha) and HOTA at alpha = 0.5, from TrackEval."""
    from trackeval.metrics import HOTA

    res = HOTA().eval_sequence(trackeval_data(seq, max_distance=max_distance))
    half = int(np.argmin(np.abs(np.arange(0.05, 0.99, 0.05) - 0.5)))
    return {
        "hota": float(np.mean(res["HOTA"])),
        "deta": float(np.mean(res["DetA"])),
        "assa": float(np.mean(res["AssA"])),
        "loca": float(np.mean(res["LocA"])),
        "hota_alpha_0.5": float(res["HOTA"][half]),
    }


def _vectorised(metric_class: type) -> type:
    """``metric_class`` (a Stone Soup GOSPA/OSPA generator) with its cost matrix built at once.

    Stone Soup fills the matrix ``min(c, Euclidean distance)`` one Python call per pair (about 60 s for
    a 2048x2048 scene of 30 frames); this builds the same matrix with one ``cdist`` (equal to Stone Soup's
    own, tests/unit/track/test_mot.py). The assignment and the metric stay Stone Soup's.
    """

    class Vectorised(metric_class):
        def compute_cost_matrix(self, track_states, truth_states, complete=False):
            m, n = len(track_states), len(truth_states)
            size = (max(m, n),) * 2 if complete else (m, n)
            cost = np.full(size, float(self.c))
            if m and n:
                a = np.hstack([np.asarray(s.state_vector, np.float64) for s in track_states]).T
                b = np.hstack([np.asarray(s.state_vector, np.float64) for s in truth_states]).T
                d = cdist(a, b)
                cost[:m, :n] = np.where(d < self.c, d, float(self.c))
            return cost

    Vectorised.__name__ = metric_class.__name__
    return Vectorised


def ospa_summary(seq: Sequences, *, cutoff: float, p: float = 1.0) -> dict[str, float]:
    """GOSPA (alpha = 2; total, localisation, missed, false) and OSPA, mean over frames, from Stone Soup."""
    from stonesoup.metricgenerator.ospametric import GOSPAMetric, OSPAMetric
    from stonesoup.types.state import State

    t0 = datetime.datetime(2009, 1, 1)

    def states(xys, ids):
        out, names = [], []
        for f, xy, who in zip(seq.frames, xys, ids, strict=True):
            time = t0 + datetime.timedelta(seconds=f)
            out += [State(np.asarray(pt, np.float64).reshape(2, 1), timestamp=time) for pt in xy]
            names += [int(i) for i in who]
        return out, names

    tracks, track_names = states(seq.track_xy, seq.track_ids)
    truths, truth_names = states(seq.gt_xy, seq.gt_ids)
    args = (tracks, track_names, truths, truth_names)
    gospa = _vectorised(GOSPAMetric)(c=cutoff, p=p).compute_over_time(*args)
    ospa = _vectorised(OSPAMetric)(c=cutoff, p=p).compute_over_time(*args)
    values = [m.value for m in gospa.value]
    return {
        "gospa": float(np.mean([v["distance"] for v in values])),
        "gospa_localisation": float(np.mean([v["localisation"] for v in values])),
        "gospa_missed": float(np.mean([v["missed"] for v in values])),
        "gospa_false": float(np.mean([v["false"] for v in values])),
        "ospa": float(np.mean([m.value for m in ospa.value])),
    }


def evaluate_tracks(
    tracks: TrackRows, truths: Sequence[GroundTruth], *, max_distance: float = 10.0,
    frame_shape: tuple[int, int] | None = None, ospa_p: float = 1.0,
) -> dict[str, float]:
    """All the metrics of a tracks file against ground truth: one flat dict of floats (see module doc)."""
    if not max_distance > 0:
        raise ValueError(f"max_distance must be > 0 px, got {max_distance}")
    require_libraries()
    seq = build_sequences(tracks, truths, frame_shape=frame_shape)
    out: dict[str, float] = {"frames": float(len(seq.frames)), "max_distance_px": float(max_distance)}
    out.update(motmetrics_summary(seq, max_distance=max_distance))
    out.update(hota_summary(seq, max_distance=max_distance))
    out.update(ospa_summary(seq, cutoff=max_distance, p=ospa_p))
    return out
