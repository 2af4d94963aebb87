"""Candidate blobs: thresholded background difference, morphology, connected components.

P_bc = {(x, y) : |I_bg(x, y) - a_t(x, y)| > delta_bc} on valid pixels, then an opening (removes
isolated noise pixels) and optionally a closing (joins a vehicle split by a dark stripe), then 8-connected
components with OpenCV; blobs outside [min_area, max_area] pixels are dropped.

On large frames the foreground is sparse (a WPAFB-size mask had 71 blobs in 30 Mpx), and labelling the
whole frame writes a 4-byte label for every pixel: :func:`connected_components` labels only the rows
and columns that hold foreground, with each run of empty lines between them cut to one or two lines
(an even number removed, so OpenCV's 2x2-block scan meets the pixels in the same order), and maps
the blobs back. The blobs, their order and their statistics are those of labelling the full mask.
"""

from __future__ import annotations

import cv2
import numpy as np

from wamival.check import check_array, check_image
from wamival.config import CandidatesConfig
from wamival.types import Candidates

__all__ = ["connected_components", "difference_mask", "find_candidates"]


def difference_mask(image: np.ndarray, background: np.ndarray, valid: np.ndarray | None, *,
                    config: CandidatesConfig) -> np.ndarray:
    """The foreground mask after threshold and morphology.

    Parameters
    ----------
    image, background : ndarray of shape (H, W), uint8
    valid : ndarray of shape (H, W), bool, or None (all valid)
    config : CandidatesConfig

    Returns
    -------
    ndarray of shape (H, W), uint8
        1 on foreground pixels, 0 elsewhere.
    """
    diff = cv2.absdiff(image, background)
    _, mask = cv2.threshold(diff, config.threshold, 1, cv2.THRESH_BINARY)
    if valid is not None:
        mask = cv2.bitwise_and(mask, valid.view(np.uint8))  # one pass; boolean indexing took ~1 s per 120 Mpx
    if config.opening > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((config.opening, config.opening), np.uint8))
    if config.closing > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((config.closing, config.closing), np.uint8))
    return mask


def _kept_lines(occupied: np.ndarray) -> np.ndarray:
    """Indices of the lines to keep: every occupied one, and of each run of empty lines 1 (odd run) or 2."""
    n = occupied.size
    keep = occupied.copy()
    empty = np.flatnonzero(~occupied)
    if empty.size:
        starts = empty[np.concatenate([[True], np.diff(empty) > 1])]
        ends = empty[np.concatenate([np.diff(empty) > 1, [True]])] + 1
        keep[starts] = True
        even = (ends - starts) % 2 == 0
        keep[np.minimum(starts[even] + 1, n - 1)] = True
    return np.flatnonzero(keep)


def connected_components(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """8-connected foreground blobs of a mask, as ``cv2.connectedComponentsWithStats`` gives them.

    Parameters
    ----------
    mask : ndarray of shape (H, W), uint8
        Nonzero = foreground.

    Returns
    -------
    stats : ndarray of shape (B, 5), int32
        Per blob (background row dropped): left, top, width, height, area, in OpenCV's label order.
    centroids : ndarray of shape (B, 2), float64
        Per blob (x, y).
    """
    rows = _kept_lines(mask.any(axis=1))
    cols = _kept_lines(mask.any(axis=0))
    if rows.size * cols.size > mask.size // 4:  # dense foreground: cutting the empty lines saves little
        n, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
        return stats[1:n], centroids[1:n]
    small = np.ascontiguousarray(mask[np.ix_(rows, cols)])
    n, _, stats, centroids = cv2.connectedComponentsWithStats(small, connectivity=8, ltype=cv2.CV_32S)
    stats, centroids = stats[1:n].copy(), centroids[1:n]
    # no empty line lies inside a blob's extent, so each blob moves by one whole-pixel offset
    left = cols[stats[:, cv2.CC_STAT_LEFT]]
    top = rows[stats[:, cv2.CC_STAT_TOP]]
    area = stats[:, cv2.CC_STAT_AREA].astype(np.float64)
    # OpenCV's centroid is (sum of coordinates) / area; recover the integer sums and shift them
    sum_x = np.rint(centroids[:, 0] * area) + (left - stats[:, cv2.CC_STAT_LEFT]) * area
    sum_y = np.rint(centroids[:, 1] * area) + (top - stats[:, cv2.CC_STAT_TOP]) * area
    stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP] = left, top
    return stats, np.stack([sum_x / area, sum_y / area], axis=1).reshape(-1, 2)


def find_candidates(image: np.ndarray, background: np.ndarray, valid: np.ndarray | None = None, *,
                    config: CandidatesConfig | None = None) -> Candidates:
    """Candidate blobs where the frame differs from its background by more than delta_bc.

    Parameters
    ----------
    image : ndarray of shape (H, W), uint8
        The current frame a_t.
    background : ndarray of shape (H, W), uint8
        Its background I_bg (same shape).
    valid : ndarray of shape (H, W), bool, optional
        Pixels covered by every aligned frame; others never form candidates.
    config : CandidatesConfig, optional
        ``threshold`` (delta_bc, grey levels), ``opening``, ``closing``, ``min_area``, ``max_area``.

    Returns
    -------
    Candidates
        Blobs in order of OpenCV's labelling (row-major scan of their first pixel).
    """
    config = config or CandidatesConfig()
    image = check_image(image, "image")
    background = check_image(background, "background")
    if background.shape != image.shape:
        raise ValueError(f"background shape {background.shape} differs from the frame's {image.shape}")
    if valid is not None:
        valid = check_array(valid, "valid", shape=image.shape, dtype=bool)
    mask = difference_mask(image, background, valid, config=config)
    stats, centroids = connected_components(mask)
    area = stats[:, cv2.CC_STAT_AREA].astype(np.int64)
    keep = (area >= config.min_area) & (area <= config.max_area)
    bbox = stats[keep][:, [cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT]]
    return Candidates(centroids[keep].astype(np.float64).reshape(-1, 2), area[keep],
                      bbox.astype(np.int64).reshape(-1, 4))
