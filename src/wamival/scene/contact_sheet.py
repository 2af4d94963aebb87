"""A contact sheet: one picture for a person to judge a scene's realism at a glance.

Layout (BGR uint8): the whole frame reduced to ``overview`` px wide with every ground-truth vehicle
marked (green = moving, blue = stationary) and the crop's outline in red; beside it the crop at full
resolution twice, as rendered (top) and with the ground truth drawn around each vehicle (bottom).
The crop is the window with the most vehicles.
"""

from __future__ import annotations

import cv2
import numpy as np

from wamival.check import check_image
from wamival.types import Frame

__all__ = ["busiest_window", "contact_sheet"]

_MOVING = (60, 220, 60)
_STILL = (230, 140, 40)
_CROP = (40, 40, 230)


def busiest_window(xy: np.ndarray, shape: tuple[int, int], size: int) -> tuple[int, int]:
    """Top-left (x, y) of the ``size``-px square window of a (H, W) frame holding most points (K, 2)."""
    h, w = shape
    size_y, size_x = min(size, h), min(size, w)
    if len(xy) == 0:
        return (w - size_x) // 2, (h - size_y) // 2
    step = max(8, size // 8)
    best, best_xy = -1, (0, 0)
    for y0 in range(0, h - size_y + 1, step):
        in_y = (xy[:, 1] >= y0) & (xy[:, 1] < y0 + size_y)
        for x0 in range(0, w - size_x + 1, step):
            count = int(np.count_nonzero(in_y & (xy[:, 0] >= x0) & (xy[:, 0] < x0 + size_x)))
            if count > best:
                best, best_xy = count, (x0, y0)
    return best_xy


def contact_sheet(frame: Frame, *, overview: int = 1024, crop: int = 512) -> np.ndarray:
    """The contact sheet of one frame.

    Parameters
    ----------
    frame : Frame
        Its image (H, W) uint8 and, when known, its ground truth.
    overview : int
        Width in pixels of the reduced whole frame.
    crop : int
        Side of the full-resolution crop in pixels.

    Returns
    -------
    ndarray of shape (max(overview_h, 2 * crop) + 28, overview + crop, 3), uint8, BGR
    """
    image = check_image(frame.image, "contact sheet frame")
    h, w = image.shape
    truth = frame.truth
    xy = truth.xy if truth is not None else np.zeros((0, 2))
    moving = truth.moving if truth is not None else np.zeros(0, bool)
    scale = overview / w
    small = cv2.resize(image, (overview, max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    left = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
    for (x, y), mov in zip(xy * scale, moving, strict=True):
        cv2.circle(left, (round(x), round(y)), 3, _MOVING if mov else _STILL, 1, cv2.LINE_AA)
    x0, y0 = busiest_window(xy, (h, w), crop)
    cw, ch = min(crop, w), min(crop, h)
    cv2.rectangle(left, (round(x0 * scale), round(y0 * scale)),
                  (round((x0 + cw) * scale), round((y0 + ch) * scale)), _CROP, 2)
    raw = cv2.cvtColor(image[y0:y0 + ch, x0:x0 + cw], cv2.COLOR_GRAY2BGR)
    marked = raw.copy()
    for (x, y), mov in zip(xy, moving, strict=True):
        if x0 <= x < x0 + cw and y0 <= y < y0 + ch:
            cv2.circle(marked, (round(x - x0), round(y - y0)), 8, _MOVING if mov else _STILL, 1, cv2.LINE_AA)
    band = 28
    height = max(left.shape[0], 2 * ch) + band
    sheet = np.full((height, left.shape[1] + cw, 3), 255, np.uint8)
    sheet[band:band + left.shape[0], :left.shape[1]] = left
    sheet[band:band + ch, left.shape[1]:] = raw
    sheet[band + ch:band + 2 * ch, left.shape[1]:] = marked
    n_moving = int(np.count_nonzero(moving))
    title = (f"frame {frame.index}  {w}x{h} px  {len(xy)} vehicles ({n_moving} moving: green, "
             f"{len(xy) - n_moving} stationary: blue)  right: {cw}x{ch} crop at full resolution")
    cv2.putText(sheet, title, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return sheet
