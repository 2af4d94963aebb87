"""Square CNN input windows cut from the current frame and its aligned previous frames.

Convention: a window of size S centred on (x, y) covers columns ``round(x) - S//2 ... round(x) + S//2``
and the same rows; its origin is the (x0, y0) of its top-left pixel. Pixels outside the frame are 0,
the value of the aligned frames outside their footprint.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from wamival.check import check_array

__all__ = ["extract_windows", "window_origins"]


def window_origins(centres: np.ndarray, size: int) -> np.ndarray:
    """(K, 2) int64 top-left corners (x0, y0) of ``size`` px windows centred on ``centres`` (K, 2) (x, y)."""
    centres = check_array(centres, "centres", shape=(None, 2), finite=True)
    return np.round(centres).astype(np.int64) - size // 2


def extract_windows(channels: Sequence[np.ndarray], origins: np.ndarray, size: int) -> np.ndarray:
    """Cut windows from every channel of a frame stack.

    Parameters
    ----------
    channels : sequence of C ndarrays of shape (H, W), uint8
        Channel 0 the current frame, then the previous aligned frames, most recent first (a (C, H, W)
        array works too; separate frames avoid stacking full frames just to cut small windows).
    origins : ndarray of shape (K, 2), int
        Top-left corners (x0, y0) of the windows.
    size : int
        Window side S in pixels.

    Returns
    -------
    ndarray of shape (K, C, S, S), uint8
        Zero where a window leaves the frame.
    """
    chans = [check_array(c, f"channel {i}", ndim=2, dtype=np.uint8) for i, c in enumerate(channels)]
    if not chans:
        raise ValueError("extract_windows needs at least one channel")
    h, w = chans[0].shape
    if any(c.shape != (h, w) for c in chans):
        raise ValueError(f"all channels must have shape {(h, w)}, got {[c.shape for c in chans]}")
    origins = check_array(origins, "origins", shape=(None, 2)).astype(np.int64)
    out = np.zeros((len(origins), len(chans), size, size), dtype=np.uint8)
    for k, (x0, y0) in enumerate(origins):
        xs0, ys0 = max(x0, 0), max(y0, 0)
        xs1, ys1 = min(x0 + size, w), min(y0 + size, h)
        if xs1 <= xs0 or ys1 <= ys0:
            continue
        for i, c in enumerate(chans):
            out[k, i, ys0 - y0:ys1 - y0, xs0 - x0:xs1 - x0] = c[ys0:ys1, xs0:xs1]
    return out
