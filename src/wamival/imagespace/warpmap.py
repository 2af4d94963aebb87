"""The windows of a frame as linear functions of frame pixels, through the registration warps.

Convention: frames are (H, W) uint8, pixel (x, y) is column x, row y; homographies map (x, y) and are
named by the frames they map (``cur_from_older``). A CNN window of frame t with origin (x0, y0) and side
S has channel 0 = frame t's pixels ``[y0:y0+S, x0:x0+S]`` and channel j = 1..N = frame t-j warped into
frame t (``cv2.warpPerspective`` with ``cur_from_older``, bilinear), read at the same pixels. A
perturbation ``delta`` of frame t-j therefore reaches channel j of every window of frame t as the
bilinear interpolation of ``delta`` at ``older_from_cur @ (x, y)``: a linear (and differentiable) map,
built here once per set of windows as a sparse matrix.

The detector's uint8 warp rounds its interpolation weights and its output; this map does not, so it is
the derivative of the detector's windows up to those roundings. The attack uses it only to choose a
direction: every attack is judged by running the detector itself on the perturbed frames.

>>> import numpy as np
>>> rows, cols, weights = bilinear_weights(np.array([[4.5, 3.0]]), (0, 0, 8, 8))
>>> sorted(zip(cols.tolist(), weights.tolist()))
[(28, 0.5), (29, 0.5)]
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from wamival.geometry import normalise_homography

__all__ = ["bilinear_weights", "chain_to", "window_operators"]

#: (x0, y0, w, h): the box of a frame whose pixels an attack may change.
Box = tuple[int, int, int, int]


def bilinear_weights(points: np.ndarray, box: Box) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bilinear interpolation of a box of a frame at ``points`` (P, 2) (x, y), as a sparse matrix.

    Returns ``(rows, cols, weights)``: point ``rows[i]`` takes ``weights[i]`` times the box's pixel of
    flat (row-major) index ``cols[i]``; neighbours outside the box are left out (they do not change).
    """
    x0, y0, w, h = box
    px, py = points[:, 0] - x0, points[:, 1] - y0
    fx0, fy0 = np.floor(px), np.floor(py)
    fx, fy = px - fx0, py - fy0
    ix, iy = fx0.astype(np.int64), fy0.astype(np.int64)
    index = np.arange(len(points))
    rows, cols, weights = [], [], []
    for dx, dy, wt in (
        (0, 0, (1 - fx) * (1 - fy)),
        (1, 0, fx * (1 - fy)),
        (0, 1, (1 - fx) * fy),
        (1, 1, fx * fy),
    ):
        xs, ys = ix + dx, iy + dy
        keep = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h) & (wt > 0)
        rows.append(index[keep])
        cols.append(ys[keep] * w + xs[keep])
        weights.append(wt[keep])
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)


def chain_to(frame: int, older: int, cur_from_prev: Mapping[int, np.ndarray | None]) -> np.ndarray | None:
    """``frame_from_older``: the product of the per-frame registrations ``cur_from_prev[f]`` (which maps
    frame f-1 into f) for f = frame down to older + 1; None when one of them is unknown."""
    h = np.eye(3)
    for f in range(frame, older, -1):
        step = cur_from_prev.get(f)
        if step is None:
            return None
        h = normalise_homography(h @ np.asarray(step, np.float64))
    return h


def window_operators(
    boxes: Mapping[int, Box],
    frame: int,
    origins: np.ndarray,
    size: int,
    channels: int,
    cur_from_prev: Mapping[int, np.ndarray | None],
) -> dict[int, torch.Tensor]:
    """The change of the windows of ``frame`` per unit change of the pixels of each perturbed frame.

    Parameters
    ----------
    boxes : mapping of int to (x0, y0, w, h)
        Frame number -> the box of it that may change; frames not given do not change.
    frame : int
        The frame whose windows are read.
    origins : ndarray of shape (K, 2), int
        Window origins (x0, y0) in ``frame``.
    size : int
        Window side S.
    channels : int
        N + 1: the current frame, then the N previous frames (channel j is frame ``frame - j``).
    cur_from_prev : mapping of int to (3, 3) ndarray or None
        The detector's registration of each frame (maps frame f - 1 into f).

    Returns
    -------
    dict of int to torch sparse tensor of shape (K * (N + 1) * S * S, h * w), float32
        For each perturbed frame that reaches a window: ``windows.reshape(-1) += op @ delta.reshape(-1)``
        (windows (K, N + 1, S, S), delta the (h, w) change of the frame's box, in grey levels).
    """
    k = len(origins)
    grid_y, grid_x = np.mgrid[0:size, 0:size]
    offsets = np.stack([grid_x.ravel(), grid_y.ravel()], axis=1).astype(np.float64)
    pixels = (np.asarray(origins, np.float64)[:, None, :] + offsets[None]).reshape(-1, 2)
    plane = size * size
    out: dict[int, torch.Tensor] = {}
    for j in range(channels):
        source = frame - j
        if source not in boxes or k == 0:
            continue
        if j == 0:
            points = pixels
        else:
            cur_from_older = chain_to(frame, source, cur_from_prev)
            if cur_from_older is None:
                continue
            homog = np.c_[pixels, np.ones(len(pixels))] @ np.linalg.inv(cur_from_older).T
            points = homog[:, :2] / homog[:, 2:3]
        rows, cols, weights = bilinear_weights(points, boxes[source])
        if not len(rows):
            continue
        window, pixel = np.divmod(rows, plane)
        flat_rows = (window * channels + j) * plane + pixel
        x0, y0, w, h = boxes[source]
        op = torch.sparse_coo_tensor(
            np.stack([flat_rows, cols]),
            torch.from_numpy(weights.astype(np.float32)),
            (k * channels * plane, w * h),
            check_invariants=True,
        )
        out[source] = op if source not in out else out[source] + op
    return {f: op.coalesce() for f, op in out.items()}
