"""Candidate blobs: thresholded background difference, morphology, connected components.

P_bc = {(x, y) : |I_bg(x, y) - a_t(x, y)| > delta_bc} on valid pixels, then an opening (removes
isolated noise pixels) and optionally a closing (joins a vehicle split by a dark stripe), then 8-connected
components; blobs outside [min_area, max_area] pixels are dropped.

The foreground is a small fraction of a frame, and labelling the whole frame writes a 4-byte label
for every pixel. :func:`connected_components` gives exactly what ``cv2.connectedComponentsWithStats``
gives (the same statistics and centroids, the blobs in its order) in one of two ways:

- **sparse** masks (a WPAFB-size mask with a few hundred blobs): OpenCV labels only the rows and
  columns that hold foreground, with each run of empty lines between them cut to one or two lines (an
  even number removed, so OpenCV's 2x2-block scan meets the pixels in the same order), and the blobs
  are mapped back;
- **dense** ones (every row and column occupied: a default-preset frame, a dense WPAFB-size frame):
  the runs of foreground pixels along each row are joined to the runs of the row above that touch
  them (8-connectivity) and grouped as the connected components of that graph; the statistics come
  from the runs, and the blobs are ordered by their first 2x2 block in a raster scan of 2x2 blocks,
  the order of OpenCV's block-based labelling (3.4x faster on a default-preset mask, 3.5x on a dense
  12000x10000 one; BENCHMARKS.md, "Throughput, session 4").
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components as graph_components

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
        return _label_runs(mask)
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


def _label_runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`connected_components` of a whole mask from its runs of foreground pixels."""
    h, w = mask.shape
    # one zero byte before the first row and after every row, so that runs never join across rows
    line = w + 1
    flat = np.zeros(h * line + 1, np.int8)
    np.minimum(mask, 1, out=flat[1:].reshape(h, line)[:, :w].view(np.uint8))
    change = np.flatnonzero(np.diff(flat))
    if change.size == 0:
        return np.zeros((0, 5), np.int32), np.zeros((0, 2), np.float64)
    starts, ends = change[0::2], change[1::2]
    rows = starts // line
    x0 = starts - rows * line
    x1 = ends - rows * line - 1  # inclusive
    count, label = _join_runs(rows, x0, x1, w)
    length = (x1 - x0 + 1).astype(np.float64)
    area = np.bincount(label, weights=length, minlength=count)
    # sums of whole (or half-) numbers below 2^53: exact in float64, as OpenCV's sums of coordinates
    sum_x = np.bincount(label, weights=length * (x0 + x1) / 2.0, minlength=count)
    sum_y = np.bincount(label, weights=length * rows, minlength=count)
    left, right = np.full(count, w, np.int64), np.full(count, -1, np.int64)
    top, bottom = np.full(count, h, np.int64), np.full(count, -1, np.int64)
    first_block = np.full(count, np.iinfo(np.int64).max, np.int64)
    np.minimum.at(left, label, x0)
    np.maximum.at(right, label, x1)
    np.minimum.at(top, label, rows)
    np.maximum.at(bottom, label, rows)
    np.minimum.at(first_block, label, (rows // 2) * (w // 2 + 1) + x0 // 2)
    order = np.argsort(first_block)  # distinct: a 2x2 block's foreground pixels are all one blob
    stats = np.stack([left, top, right - left + 1, bottom - top + 1, area.astype(np.int64)], axis=1)
    return stats[order].astype(np.int32), np.stack([sum_x / area, sum_y / area], axis=1)[order]


def _join_runs(rows: np.ndarray, x0: np.ndarray, x1: np.ndarray, width: int) -> tuple[int, np.ndarray]:
    """Group runs (row, first column, last column; sorted by row then column) into 8-connected blobs.

    A run touches the runs of the row above whose columns reach within one of its own; in a row the
    runs are disjoint and sorted, so those form one contiguous range, found by binary search.
    Returns the number of blobs and each run's blob.
    """
    stride = width + 2
    below = np.flatnonzero(rows > 0)
    above_row = (rows[below] - 1) * stride
    first = np.searchsorted(rows * stride + x1, above_row + x0[below] - 1, side="left")
    stop = np.searchsorted(rows * stride + x0, above_row + x1[below] + 1, side="right")
    touching = np.maximum(stop - first, 0)
    src = np.repeat(below, touching)
    dst = np.repeat(first - np.cumsum(touching) + touching, touching) + np.arange(touching.sum())
    n = rows.size
    graph = coo_matrix((np.ones(src.size, np.int8), (src, dst)), shape=(n, n))
    return graph_components(graph, directed=False)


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
