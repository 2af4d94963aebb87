"""Candidate blobs: thresholded background difference, morphology, connected components.

P_bc = {(x, y) : |I_bg(x, y) - a_t(x, y)| > delta_bc} on valid pixels, then an opening (removes
isolated noise pixels) and optionally a closing (joins a vehicle split by a dark stripe), then 8-connected
components with OpenCV; blobs outside [min_area, max_area] pixels are dropped.
"""

from __future__ import annotations

import cv2
import numpy as np

from wamival.check import check_array, check_image
from wamival.config import CandidatesConfig
from wamival.types import Candidates

__all__ = ["difference_mask", "find_candidates"]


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
        mask[~valid] = 0
    if config.opening > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((config.opening, config.opening), np.uint8))
    if config.closing > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((config.closing, config.closing), np.uint8))
    return mask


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
    n, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
    stats, centroids = stats[1:n], centroids[1:n]
    area = stats[:, cv2.CC_STAT_AREA].astype(np.int64)
    keep = (area >= config.min_area) & (area <= config.max_area)
    bbox = stats[keep][:, [cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT]]
    return Candidates(centroids[keep].astype(np.float64).reshape(-1, 2), area[keep],
                      bbox.astype(np.int64).reshape(-1, 4))
