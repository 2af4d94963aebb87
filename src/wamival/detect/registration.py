"""Frame-to-frame registration: a projective homography from feature points, matching and RANSAC.

Scheme (one registration per frame, DESIGN.md step 1):

1. **Coarse.** ORB (or SIFT) features on a reduced level of both frames (at most
   ``registration.pyramid_scale`` of full size, and smaller for large frames so that the reduced level
   holds at most ``registration.coarse_max_pixels``), brute-force Hamming (L2 for SIFT) matching with
   Lowe's ratio test (the Hamming distances as one exact int8 matrix product,
   :func:`two_nearest_hamming`), RANSAC homography. Global matching has no search window, so platform
   motion of any size (WPAFB: up to ~320 px per frame at full resolution) is found.
2. **Refine** (``registration.refine``). Corner points on a grid of small tiles of the previous frame at
   full resolution, predicted into the current frame by the coarse homography, tracked by pyramidal
   Lucas-Kanade on the tile crops only (so the cost does not grow with the frame size), then a second
   RANSAC on those sub-pixel correspondences with a tight threshold. This gives sub-pixel accuracy
   over the whole frame.

Too few matches or inliers at either step gives ``ok=False`` with the reason; no homography is
invented. Convention: homographies map pixel coordinates (x = column, y = row) and are named by the
frames they map; composition is ``cur_from_older = cur_from_prev @ prev_from_older``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from wamival.check import check_image
from wamival.config import RegistrationConfig
from wamival.geometry import normalise_homography
from wamival.types import RegistrationResult

__all__ = [
    "chain",
    "coarse_features",
    "CoarseFeatures",
    "compose",
    "estimate_homography",
    "two_nearest_hamming",
]


def _failed(n_matches: int, n_inliers: int, reason: str) -> RegistrationResult:
    return RegistrationResult(None, n_matches, n_inliers, False, reason)


def _coarse_scale(shape: tuple[int, int], config: RegistrationConfig) -> float:
    pixels = shape[0] * shape[1]
    return float(min(config.pyramid_scale, np.sqrt(config.coarse_max_pixels / pixels), 1.0))


def _reduce(image: np.ndarray, scale: float) -> np.ndarray:
    if scale >= 1.0:
        return image
    size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _features(image: np.ndarray, config: RegistrationConfig) -> tuple[np.ndarray, np.ndarray | None]:
    if config.features == "sift":
        detector = cv2.SIFT_create(nfeatures=config.max_features)
    else:
        detector = cv2.ORB_create(nfeatures=config.max_features, scaleFactor=1.2, nlevels=4,
                                  edgeThreshold=15, patchSize=15, fastThreshold=7)
    keypoints, descriptors = detector.detectAndCompute(image, None)
    xy = np.array([k.pt for k in keypoints], dtype=np.float32).reshape(-1, 2)
    return xy, descriptors


@dataclass(frozen=True, eq=False)
class CoarseFeatures:
    """Feature points of one frame on the coarse level, as the coarse registration step uses them.

    Computing them once per frame and handing them to the next frame's registration (as its
    ``prev_features``) halves the feature detection of a sequence without changing any result.

    Attributes
    ----------
    shape : (H, W)
        The full-resolution frame's shape.
    scale : float
        Coarse level / full resolution.
    xy : ndarray of shape (F, 2), float32
        Keypoints (x, y) on the coarse level.
    descriptors : ndarray of shape (F, D) or None
    """

    shape: tuple[int, int]
    scale: float
    xy: np.ndarray
    descriptors: np.ndarray | None


def coarse_features(image: np.ndarray, *, config: RegistrationConfig | None = None) -> CoarseFeatures:
    """The coarse-level feature points of ``image`` ((H, W) uint8), see :class:`CoarseFeatures`."""
    config = config or RegistrationConfig()
    image = check_image(image, "image")
    scale = _coarse_scale(image.shape, config)
    xy, des = _features(_reduce(image, scale), config)
    return CoarseFeatures(image.shape, scale, xy, des)


def _match(des_prev: np.ndarray, des_cur: np.ndarray, config: RegistrationConfig) -> np.ndarray:
    """(M, 2) index pairs (prev, cur) passing Lowe's ratio test.

    Binary (ORB) descriptors go through :func:`two_nearest_hamming`, the same nearest and second
    nearest distances as OpenCV's brute-force ``knnMatch`` (so the same pairs, in the same order),
    2.7x as fast, when OpenMP's threads sleep at barriers (``OMP_WAIT_POLICY=PASSIVE``, as the
    ``wamival`` CLI and the benches set it); under OpenMP's spinning default its threads and
    OpenCV's competed for the cores and the int8 product was slower than OpenCV's matcher (0.7x in
    the same run; BENCHMARKS.md, "Throughput, session 4"), so that case, and SIFT descriptors (L2),
    use ``cv2.BFMatcher``.
    """
    int8 = _HAS_INT_MM and os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE"
    if config.features == "sift" or not int8:
        knn = cv2.BFMatcher(cv2.NORM_L2 if config.features == "sift" else cv2.NORM_HAMMING).knnMatch(
            des_prev, des_cur, k=2)
        pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn
                 if len(m) == 2 and m[0].distance < config.ratio * m[1].distance]
        return np.array(pairs, dtype=np.int64).reshape(-1, 2)
    nearest, first, second = two_nearest_hamming(des_prev, des_cur)
    good = np.flatnonzero(np.isfinite(second) & (first < config.ratio * second))
    return np.stack([good, nearest[good]], axis=1).astype(np.int64).reshape(-1, 2)


_HAS_INT_MM = hasattr(torch, "_int_mm")
HAMMING_CHUNK = 512


def two_nearest_hamming(query: np.ndarray, train: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each query descriptor's nearest train descriptor and its two smallest Hamming distances.

    Bits b in {0, 1} become s = 2b - 1 in {-1, +1}; then the Hamming distance of two D-bit
    descriptors is (D - s_q . s_t) / 2, and all dot products come from one int8 matrix product with
    int32 sums (exact), HAMMING_CHUNK query rows at a time.

    Parameters
    ----------
    query : ndarray of shape (Q, B), uint8
        Packed binary descriptors (ORB: B = 32 bytes, D = 256 bits).
    train : ndarray of shape (T, B), uint8

    Returns
    -------
    nearest : ndarray of shape (Q,), int64
        Index of a train descriptor at the smallest distance (which one, among ties, is unspecified).
    first, second : ndarray of shape (Q,), float64
        The smallest and the second smallest distance (equal on a tie; ``inf`` for ``second`` when
        T < 2, and both ``inf`` when T = 0).
    """
    q_count, t_count = len(query), len(train)
    nearest = np.zeros(q_count, np.int64)
    first, second = np.full(q_count, np.inf), np.full(q_count, np.inf)
    if q_count == 0 or t_count == 0:
        return nearest, first, second
    bits = query.shape[1] * 8

    def signs(packed: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.unpackbits(packed, axis=1).astype(np.int8) * 2 - 1)

    train_t = signs(np.ascontiguousarray(train)).t().contiguous()
    query_s = signs(np.ascontiguousarray(query))
    low = torch.iinfo(torch.int32).min
    with torch.inference_mode():
        for start in range(0, q_count, HAMMING_CHUNK):
            dots = torch._int_mm(query_s[start:start + HAMMING_CHUNK], train_t)
            top, index = dots.max(dim=1)
            rows = slice(start, start + len(top))
            nearest[rows] = index.numpy()
            first[rows] = (bits - top.numpy().astype(np.float64)) / 2
            if t_count > 1:
                dots.scatter_(1, index[:, None], low)
                second[rows] = (bits - dots.amax(dim=1).numpy().astype(np.float64)) / 2
    return nearest, first, second


def _tile_points(prev: np.ndarray, config: RegistrationConfig) -> np.ndarray:
    """(P, 2) float32 corner points (x, y) of ``prev`` on a grid of small tiles, full resolution."""
    h, w = prev.shape
    n = config.refine_grid
    half = config.refine_tile // 2
    points = []
    for cy in np.linspace(half, h - 1 - half, n):
        for cx in np.linspace(half, w - 1 - half, n):
            x0, y0 = max(0, int(cx) - half), max(0, int(cy) - half)
            crop = prev[y0:y0 + 2 * half, x0:x0 + 2 * half]
            if crop.shape[0] < 16 or crop.shape[1] < 16:
                continue
            corners = cv2.goodFeaturesToTrack(crop, maxCorners=config.refine_points_per_tile,
                                              qualityLevel=0.01, minDistance=5, blockSize=5)
            if corners is not None:
                points.append(corners.reshape(-1, 2) + np.float32([x0, y0]))
    return np.concatenate(points).astype(np.float32) if points else np.zeros((0, 2), np.float32)


def _track_points(prev: np.ndarray, cur: np.ndarray, points: np.ndarray, predicted: np.ndarray,
                  config: RegistrationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Lucas-Kanade on crops around each tile; returns the (P, 2) tracked points and a (P,) ok mask.

    Each tile's crop of ``prev`` is paired with a crop of ``cur`` of the same size, shifted by the
    coarse motion of that tile, so the cost depends on the tile size and not on the frame size.
    """
    h, w = cur.shape
    pad = 24
    tracked = np.zeros_like(points)
    good = np.zeros(len(points), dtype=bool)
    lk = dict(winSize=(15, 15), maxLevel=2,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
              flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    keys = np.floor(points / max(1, config.refine_tile)).astype(np.int64)
    _, groups = np.unique(keys, axis=0, return_inverse=True)
    groups = groups.reshape(-1)
    for g in range(int(groups.max()) + 1 if len(groups) else 0):
        idx = np.flatnonzero(groups == g)
        p, q = points[idx], predicted[idx]
        ax0, ay0 = np.maximum(np.floor(p.min(axis=0)).astype(int) - pad, 0)
        ax1, ay1 = np.ceil(p.max(axis=0)).astype(int) + pad
        ax1, ay1 = min(ax1, w), min(ay1, h)
        a = prev[ay0:ay1, ax0:ax1]
        off = np.round((q - p).mean(axis=0)).astype(int)
        bx0, by0 = ax0 + int(off[0]), ay0 + int(off[1])
        xs0, ys0 = max(bx0, 0), max(by0, 0)
        xs1, ys1 = min(bx0 + a.shape[1], w), min(by0 + a.shape[0], h)
        if xs1 - xs0 < 16 or ys1 - ys0 < 16:
            continue
        b = np.zeros_like(a)
        b[ys0 - by0:ys1 - by0, xs0 - bx0:xs1 - bx0] = cur[ys0:ys1, xs0:xs1]
        res, st, _ = cv2.calcOpticalFlowPyrLK(
            a, b, (p - np.float32([ax0, ay0])).astype(np.float32),
            (q - np.float32([bx0, by0])).astype(np.float32), **lk)
        out = res.reshape(-1, 2) + np.float32([bx0, by0])
        ok = st.reshape(-1).astype(bool) & np.all(np.isfinite(out), axis=1)
        inside = ((out[:, 0] >= xs0 + 2) & (out[:, 0] < xs1 - 2)
                  & (out[:, 1] >= ys0 + 2) & (out[:, 1] < ys1 - 2))
        tracked[idx] = out
        good[idx] = ok & inside
    return tracked, good


def estimate_homography(prev: np.ndarray, cur: np.ndarray, *,
                        config: RegistrationConfig | None = None,
                        prev_features: CoarseFeatures | None = None,
                        cur_features: CoarseFeatures | None = None) -> RegistrationResult:
    """Estimate the homography mapping the previous frame into the current one.

    Parameters
    ----------
    prev, cur : ndarray of shape (H, W), uint8
        Consecutive grey-level frames (row = y, column = x); both must have the same shape.
    config : RegistrationConfig, optional
        Feature type, coarse level, RANSAC threshold, minimum matches, refinement (defaults if None).
    prev_features, cur_features : CoarseFeatures, optional
        The frames' :func:`coarse_features` with the same ``config``, when already computed.

    Returns
    -------
    RegistrationResult
        ``cur_from_prev`` maps (x, y) of ``prev`` into ``cur``; ``ok=False`` with a reason when too
        few matches or inliers were found (a flat frame, no texture, no overlap).

    Raises
    ------
    ValueError
        When the frames are not uint8 (H, W) arrays of the same shape.
    """
    config = config or RegistrationConfig()
    prev = check_image(prev, "prev")
    cur = check_image(cur, "cur")
    if prev.shape != cur.shape:
        raise ValueError(f"frames must have the same shape to be registered, got {prev.shape} (previous) and "
                         f"{cur.shape} (current); resample or crop the sequence to one frame size")
    if min(prev.shape) < 32:
        return _failed(0, 0, f"frame {prev.shape} is too small to register (need at least 32x32 px)")
    prev_features = prev_features or coarse_features(prev, config=config)
    cur_features = cur_features or coarse_features(cur, config=config)
    for name, f in (("prev_features", prev_features), ("cur_features", cur_features)):
        if f.shape != prev.shape:
            raise ValueError(f"{name} were computed on a frame of shape {f.shape}, not {prev.shape}")
    scale = prev_features.scale
    xy_prev, des_prev = prev_features.xy, prev_features.descriptors
    xy_cur, des_cur = cur_features.xy, cur_features.descriptors
    if (des_prev is None or des_cur is None or len(xy_prev) < config.min_matches
            or len(xy_cur) < config.min_matches):
        n = 0 if des_prev is None or des_cur is None else min(len(xy_prev), len(xy_cur))
        return _failed(0, 0, f"too few feature points ({n}) for registration: the frame is flat or has no "
                             f"texture; lower registration.min_matches ({config.min_matches}) only if it is")
    pairs = _match(des_prev, des_cur, config)
    n_matches = len(pairs)
    if n_matches < config.min_matches:
        return _failed(n_matches, 0, f"only {n_matches} feature matches (need registration.min_matches = "
                                     f"{config.min_matches}): the frames do not overlap or lack texture")
    src = xy_prev[pairs[:, 0]] / scale
    dst = xy_cur[pairs[:, 1]] / scale
    coarse, mask = cv2.findHomography(src, dst, cv2.RANSAC, config.ransac_threshold_px / scale * 1.5,
                                      maxIters=2000, confidence=0.999)
    n_inliers = int(mask.sum()) if mask is not None else 0
    if coarse is None or n_inliers < config.min_matches:
        return _failed(n_matches, n_inliers, f"RANSAC found {n_inliers} inliers among {n_matches} matches "
                                             f"(need {config.min_matches}): no consistent camera motion")
    h = normalise_homography(coarse)
    if config.refine:
        points = _tile_points(prev, config)
        if len(points) >= config.min_matches:
            predicted = cv2.perspectiveTransform(points.reshape(-1, 1, 2), h).reshape(-1, 2)
            predicted = predicted.astype(np.float32)
            tracked, good = _track_points(prev, cur, points, predicted, config)
            if good.sum() >= config.min_matches:
                fine, fmask = cv2.findHomography(points[good], tracked[good], cv2.RANSAC,
                                                 config.ransac_threshold_px, maxIters=2000, confidence=0.999)
                if fine is not None and int(fmask.sum()) >= config.min_matches:
                    inl = fmask.reshape(-1).astype(bool)
                    # least squares on the inliers only (findHomography method 0 = all points)
                    fine_ls, _ = cv2.findHomography(points[good][inl], tracked[good][inl], 0)
                    h = normalise_homography(fine_ls if fine_ls is not None else fine)
                    n_inliers = int(inl.sum())
    if not np.all(np.isfinite(h)) or abs(np.linalg.det(h[:2, :2])) < 1e-6:
        return _failed(n_matches, n_inliers, "the estimated homography is degenerate (folds the frame)")
    return RegistrationResult(h, n_matches, n_inliers, True, "")


def compose(cur_from_prev: np.ndarray, prev_from_older: np.ndarray) -> np.ndarray:
    """``cur_from_older = cur_from_prev @ prev_from_older``, normalised to h33 = 1."""
    return normalise_homography(np.asarray(cur_from_prev, np.float64)
                                @ np.asarray(prev_from_older, np.float64))


def chain(cur_from_prev: np.ndarray, prev_from_olders: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Carry homographies into the current frame: ``[cur_from_prev @ h for h in prev_from_olders]``.

    Parameters
    ----------
    cur_from_prev : ndarray of shape (3, 3)
    prev_from_olders : sequence of ndarray of shape (3, 3)
        Each maps an older frame into the previous one.

    Returns
    -------
    list of ndarray of shape (3, 3)
        Each maps the same older frame into the current one (one registration per frame:
        h_t^{t-k} = h_t^{t-1} x h_{t-1}^{t-k}).
    """
    return [compose(cur_from_prev, h) for h in prev_from_olders]
