"""Blob rules, N_lp window placement, heat-map peaks and the pure detections-from-CNN-outputs step.

Rules (DESIGN.md steps 5-7):

- A candidate is **kept** when N_dr's vehicle probability is >= ``refine.dr_threshold``.
- A kept blob goes to **location prediction** (N_lp) when another kept blob's centroid lies within
  ``refine.near_distance_px``, or when its bounding box is wider or taller than ``refine.large_blob_px``
  (the paper's rule), or when it has more than ``refine.large_blob_area_px`` pixels (beyond the paper:
  two vehicles merged into one blob below 20x20 px were detected once; seed 7, BENCHMARKS.md); any
  other kept blob is a **direct** detection at its centroid.
- N_lp windows: the blobs routed to N_lp are grouped (connected components of the "near" relation);
  each group's bounding box is covered by the fewest 45x45 windows whose inner part (the window less
  ``refine.lp_margin_px`` on each side) tiles the box, so every vehicle lies at least the margin inside
  some window.
- Heat-map peaks: cells above ``refine.lp_threshold`` that are maxima of their 3x3 neighbourhood; the
  location is refined to the value-weighted centroid of that neighbourhood. Cell (r, c) of a window
  with origin (x0, y0) is centred on pixel (x0 + s*c + (s-1)/2, y0 + s*r + (s-1)/2), s = 45 / 15 = 3.
- A peak is accepted only within ``refine.peak_margin_px`` of the bounding box of a kept blob routed
  to N_lp that the window was placed for (this keeps N_lp from re-detecting direct detections or
  clutter seen at a window's edge); its provenance candidate is the nearest such blob. Regressed
  detections closer than ``refine.dedupe_px`` are merged (highest score kept): peaks of overlapping
  windows, and the twin peaks two cells (about 6 px) apart that N_lp leaves on one vehicle.

:func:`detections_from_outputs` is pure: given the candidates, the window placement and the CNN
outputs it recomputes the detections, so an attacked replay substitutes perturbed windows' outputs
without touching registration, background or candidates. If perturbed N_dr outputs route a blob to
N_lp that no stored window covers, that blob is reported as a direct detection and the frame is
flagged ``"lp-window-missing"`` (the stored windows were placed for the clean routing).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from wamival.check import check_array
from wamival.config import CNNConfig, RefineConfig
from wamival.types import Candidates, Detection, FrameDetections, LPPlacement

__all__ = ["detections_from_outputs", "heatmap_peaks", "large_blobs", "place_lp_windows", "route_blobs"]


def _near_pairs(xy: np.ndarray, radius: float) -> np.ndarray:
    if len(xy) < 2 or radius <= 0:
        return np.zeros((0, 2), np.int64)
    return cKDTree(xy).query_pairs(radius, output_type="ndarray").astype(np.int64).reshape(-1, 2)


def route_blobs(candidates: Candidates, kept: np.ndarray, *, config: RefineConfig) -> np.ndarray:
    """Which kept blobs go to N_lp.

    Parameters
    ----------
    candidates : Candidates
    kept : ndarray of shape (K,), bool
        Blobs N_dr kept.
    config : RefineConfig
        ``near_distance_px``, ``large_blob_px`` and ``large_blob_area_px``.

    Returns
    -------
    ndarray of shape (K,), bool
        True for kept blobs near another kept blob or large (:func:`large_blobs`).
    """
    kept = check_array(kept, "kept", shape=(len(candidates),), dtype=bool)
    to_lp = np.zeros(len(candidates), dtype=bool)
    idx = np.flatnonzero(kept)
    if idx.size == 0:
        return to_lp
    pairs = _near_pairs(candidates.xy[idx], config.near_distance_px)
    to_lp[idx[pairs.reshape(-1)]] = True
    to_lp |= kept & large_blobs(candidates, config=config)
    return to_lp


def large_blobs(candidates: Candidates, *, config: RefineConfig) -> np.ndarray:
    """Blobs that go to N_lp by their size alone, kept or not.

    Parameters
    ----------
    candidates : Candidates
    config : RefineConfig
        ``large_blob_px`` (the paper's rule: wider or taller than that) and ``large_blob_area_px``
        (more pixels than that; 0 = off).

    Returns
    -------
    ndarray of shape (K,), bool
    """
    large = (candidates.bbox[:, 2] > config.large_blob_px) | (candidates.bbox[:, 3] > config.large_blob_px)
    if config.large_blob_area_px > 0:
        large |= candidates.area > config.large_blob_area_px
    return large


def place_lp_windows(candidates: Candidates, to_lp: np.ndarray, *, config: RefineConfig,
                     cnn: CNNConfig) -> LPPlacement:
    """Cover each group of blobs routed to N_lp with the fewest windows (see module notes).

    Parameters
    ----------
    candidates : Candidates
    to_lp : ndarray of shape (K,), bool
    config : RefineConfig
        ``near_distance_px`` (grouping) and ``lp_margin_px``.
    cnn : CNNConfig
        ``lp_window``.

    Returns
    -------
    LPPlacement
    """
    idx = np.flatnonzero(to_lp)
    if idx.size == 0:
        return LPPlacement.empty()
    size = cnn.lp_window
    inner = max(1, size - 2 * config.lp_margin_px)
    pairs = _near_pairs(candidates.xy[idx], config.near_distance_px)
    n_groups, label = connected_components(
        _adjacency(len(idx), pairs), directed=False) if len(pairs) else (len(idx), np.arange(len(idx)))
    origins, members = [], []
    for g in range(n_groups):
        group = idx[label == g]
        box = candidates.bbox[group]
        x0, y0 = box[:, 0].min(), box[:, 1].min()
        x1, y1 = (box[:, 0] + box[:, 2]).max(), (box[:, 1] + box[:, 3]).max()
        for cx in _tile_centres(x0, x1, inner):
            for cy in _tile_centres(y0, y1, inner):
                ox, oy = int(round(cx)) - size // 2, int(round(cy)) - size // 2
                inside = _boxes_touch(box, ox, oy, size)
                if inside.any():
                    origins.append((ox, oy))
                    members.append(group[inside].astype(np.int64))
    return LPPlacement(np.array(origins, dtype=np.int64).reshape(-1, 2), tuple(members))


def _adjacency(n: int, pairs: np.ndarray):  # scipy sparse matrix
    from scipy.sparse import coo_matrix

    return coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))


def _tile_centres(lo: int, hi: int, inner: int) -> np.ndarray:
    """Centres of the fewest segments of length ``inner`` covering [lo, hi) evenly."""
    extent = max(hi - lo, 1)
    n = int(np.ceil(extent / inner))
    if n == 1:
        return np.array([(lo + hi - 1) / 2.0])
    return np.linspace(lo + inner / 2.0, hi - inner / 2.0, n)


def _boxes_touch(box: np.ndarray, ox: int, oy: int, size: int) -> np.ndarray:
    return ((box[:, 0] < ox + size) & (box[:, 0] + box[:, 2] > ox)
            & (box[:, 1] < oy + size) & (box[:, 1] + box[:, 3] > oy))


def heatmap_peaks(heat: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Cells above ``threshold`` that are maxima of their 3x3 neighbourhood.

    Parameters
    ----------
    heat : ndarray of shape (G, G), float
        One heat map, values in [0, 1].
    threshold : float
        delta_lp.

    Returns
    -------
    flat : ndarray of shape (P,), int64
        Row-major flat indices of the peak cells (row * G + col).
    offset : ndarray of shape (P, 2), float64
        Sub-cell position (dc, dr) of each peak: the value-weighted centroid of its 3x3 neighbourhood,
        in cells, relative to the peak cell.
    """
    heat = np.asarray(heat, dtype=np.float64)
    g = heat.shape[0]
    padded = np.pad(heat, 1, mode="constant", constant_values=-np.inf)
    neigh = np.stack([padded[1 + dr:1 + dr + g, 1 + dc:1 + dc + g]
                      for dr in (-1, 0, 1) for dc in (-1, 0, 1)])
    is_max = heat >= neigh.max(axis=0)
    # plateaus: keep only the first cell (row-major) among equal neighbours
    earlier = np.stack([padded[1 + dr:1 + dr + g, 1 + dc:1 + dc + g]
                        for dr, dc in ((-1, -1), (-1, 0), (-1, 1), (0, -1))])
    is_max &= ~np.any(earlier == heat, axis=0)
    rows, cols = np.nonzero(is_max & (heat > threshold))
    offsets = np.zeros((len(rows), 2))
    for k, (r, c) in enumerate(zip(rows, cols, strict=False)):
        r0, r1, c0, c1 = max(r - 1, 0), min(r + 2, g), max(c - 1, 0), min(c + 2, g)
        patch = np.clip(heat[r0:r1, c0:c1], 0, None)
        total = patch.sum()
        if total > 0:
            rr, cc = np.mgrid[r0:r1, c0:c1]
            offsets[k] = ((patch * cc).sum() / total - c, (patch * rr).sum() / total - r)
    return (rows * g + cols).astype(np.int64), offsets


def detections_from_outputs(
    frame: int,
    candidates: Candidates,
    dr_prob: np.ndarray,
    placement: LPPlacement,
    lp_heatmaps: np.ndarray,
    *,
    config: RefineConfig,
    cnn: CNNConfig,
    cur_from_prev: np.ndarray | None = None,
    flags: Sequence[str] = (),
) -> FrameDetections:
    """The detections of one frame from its candidates and the two CNNs' outputs (a pure function).

    Parameters
    ----------
    frame : int
        1-based frame number.
    candidates : Candidates
        The K candidate blobs.
    dr_prob : ndarray of shape (K,), float
        N_dr's vehicle probability for each candidate, in [0, 1].
    placement : LPPlacement
        The M N_lp windows and the blobs each was placed for.
    lp_heatmaps : ndarray of shape (M, G, G), float
        N_lp's heat maps (G = ``cnn.lp_output``), in [0, 1].
    config : RefineConfig
    cnn : CNNConfig
    cur_from_prev : ndarray of shape (3, 3), optional
        The estimated homography, passed through to the result.
    flags : sequence of str
        Flags of the frame so far, passed through (``"lp-window-missing"`` may be added).

    Returns
    -------
    FrameDetections
        Direct detections (blob centroids, score = N_dr probability) then regressed ones (heat-map
        peaks, score = heat value), each with its provenance (candidate, window, peak).
    """
    k = len(candidates)
    dr_prob = check_array(dr_prob, "dr_prob", shape=(k,)).astype(np.float64)
    g = cnn.lp_output
    lp_heatmaps = check_array(lp_heatmaps, "lp_heatmaps", shape=(len(placement), g, g)).astype(np.float64)
    kept = dr_prob >= config.dr_threshold
    to_lp = route_blobs(candidates, kept, config=config)
    covered = np.zeros(k, dtype=bool)
    for members in placement.members:
        covered[members] = True
    flags = list(flags)
    uncovered = to_lp & ~covered
    if uncovered.any():
        flags.append("lp-window-missing")
    direct = (kept & ~to_lp) | uncovered
    detections = [Detection(float(candidates.xy[i, 0]), float(candidates.xy[i, 1]), float(dr_prob[i]),
                            "direct", int(i)) for i in np.flatnonzero(direct)]
    cell = cnn.lp_window / g
    regressed: list[Detection] = []
    for w, (origin, members) in enumerate(zip(placement.origins, placement.members, strict=False)):
        active = members[to_lp[members]]
        if active.size == 0:
            continue
        flat, offsets = heatmap_peaks(lp_heatmaps[w], config.lp_threshold)
        if flat.size == 0:
            continue
        boxes = candidates.bbox[active].astype(np.float64)
        for p, off in zip(flat, offsets, strict=False):
            r, c = divmod(int(p), g)
            x = origin[0] + cell * (c + off[0]) + (cell - 1) / 2
            y = origin[1] + cell * (r + off[1]) + (cell - 1) / 2
            dx = np.maximum(np.maximum(boxes[:, 0] - x, x - (boxes[:, 0] + boxes[:, 2] - 1)), 0)
            dy = np.maximum(np.maximum(boxes[:, 1] - y, y - (boxes[:, 1] + boxes[:, 3] - 1)), 0)
            dist = np.hypot(dx, dy)
            j = int(np.argmin(dist))
            if dist[j] > config.peak_margin_px:
                continue
            regressed.append(Detection(float(x), float(y), float(lp_heatmaps[w, r, c]), "regressed",
                                       int(active[j]), w, int(p)))
    detections += _dedupe(regressed, config.dedupe_px)
    return FrameDetections(frame, tuple(detections), cur_from_prev, tuple(flags))


def _dedupe(dets: list[Detection], radius: float) -> list[Detection]:
    """Merge detections closer than ``radius``, keeping the highest score (stable order otherwise)."""
    if len(dets) < 2:
        return dets
    order = sorted(range(len(dets)), key=lambda i: -dets[i].score)
    xy = np.array([[d.x, d.y] for d in dets])
    taken = np.zeros(len(dets), dtype=bool)
    keep = []
    for i in order:
        if taken[i]:
            continue
        keep.append(i)
        taken |= np.hypot(*(xy - xy[i]).T) < radius
    return [dets[i] for i in sorted(keep)]
