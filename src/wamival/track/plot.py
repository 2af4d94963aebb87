"""A picture of one track: over a crop of its start frame, with the ground-truth path and 2-sigma ellipses.

Every step lives in the pixels of its own frame; the picture maps them into the start frame through
``start_from_frame`` homographies (the chain of frame-to-frame homographies inverted), so a moving
camera does not smear the path. Ellipses are drawn as polygons in the step's frame and mapped point by
point, which is exact for any homography.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np

from wamival.check import check_array, check_image
from wamival.geometry import apply_homography
from wamival.io import atomic_path
from wamival.types import Track

__all__ = ["plot_track", "start_from_frame_chain"]


def start_from_frame_chain(
    cur_from_prev: Mapping[int, np.ndarray | None], start_frame: int, end_frame: int
) -> dict[int, np.ndarray]:
    """``{f: start_from_f}`` for f in start_frame..end_frame from the frame-to-frame homographies.

    A frame without a homography (None or absent) is taken as the identity.
    """
    out = {start_frame: np.eye(3)}
    f_from_start = np.eye(3)
    for f in range(start_frame + 1, end_frame + 1):
        h = cur_from_prev.get(f)
        f_from_start = (np.eye(3) if h is None else np.asarray(h, dtype=np.float64)) @ f_from_start
        out[f] = np.linalg.inv(f_from_start)
    return out


def _ellipse(mean: np.ndarray, cov: np.ndarray, n_sigma: float = 2.0, n: int = 48) -> np.ndarray:
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    t = np.linspace(0, 2 * np.pi, n)
    circle = np.column_stack([np.cos(t), np.sin(t)])
    return mean + n_sigma * circle * np.sqrt(np.maximum(vals, 0)) @ vecs.T


def plot_track(
    path: str | os.PathLike[str],
    image: np.ndarray,
    track: Track,
    *,
    start_from_frame: Mapping[int, np.ndarray],
    truth_xy: np.ndarray | None = None,
    margin_px: float = 40.0,
    title: str = "",
) -> None:
    """Write a PNG of ``track`` over the crop of ``image`` (its start frame) that holds it.

    Parameters
    ----------
    path : path-like
        Output PNG, written atomically.
    image : ndarray of shape (H, W), uint8
        The start frame.
    track : Track
    start_from_frame : mapping frame -> ndarray of shape (3, 3)
        Maps each step's frame into the start frame (see :func:`start_from_frame_chain`).
    truth_xy : ndarray of shape (n, 2), optional
        The ground-truth vehicle's position per step, in each step's frame (NaN rows where absent).
    margin_px : float
        Border around the path in the crop.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    image = check_image(image)
    n = len(track)
    to_start = [start_from_frame[s.frame] for s in track.steps]
    path_xy = np.array([apply_homography(h, s.mean[:2]) for h, s in zip(to_start, track.steps, strict=True)])
    pts = [path_xy]
    truth_start = None
    if truth_xy is not None:
        truth_xy = check_array(truth_xy, "truth_xy", shape=(n, 2))
        truth_start = np.array([apply_homography(h, p) if np.all(np.isfinite(p)) else [np.nan, np.nan]
                                for h, p in zip(to_start, truth_xy, strict=True)])
        pts.append(truth_start[np.all(np.isfinite(truth_start), axis=1)])
    allpts = np.vstack(pts)
    height, width = image.shape
    x0 = int(max(0, np.floor(allpts[:, 0].min() - margin_px)))
    x1 = int(min(width, np.ceil(allpts[:, 0].max() + margin_px) + 1))
    y0 = int(max(0, np.floor(allpts[:, 1].min() - margin_px)))
    y1 = int(min(height, np.ceil(allpts[:, 1].max() + margin_px) + 1))

    fig, ax = plt.subplots(figsize=(7, 7 * max(y1 - y0, 1) / max(x1 - x0, 1) + 0.5), dpi=110)
    try:
        extent = (x0 - 0.5, x1 - 0.5, y1 - 0.5, y0 - 0.5)
        ax.imshow(image[y0:y1, x0:x1], cmap="gray", vmin=0, vmax=255, extent=extent)
        for h, s in zip(to_start, track.steps, strict=True):
            ring = apply_homography(h, _ellipse(s.mean[:2], s.covariance[:2, :2]))
            ax.plot(ring[:, 0], ring[:, 1], color="orange" if s.coasted else "deepskyblue", lw=0.7, alpha=0.8)
        if truth_start is not None:
            ax.plot(truth_start[:, 0], truth_start[:, 1], "-", color="lime", lw=1.2, label="ground truth")
        ax.plot(path_xy[:, 0], path_xy[:, 1], "-o", color="red", ms=2.5, lw=1.0, label="track")
        coasted = np.array([s.coasted for s in track.steps])
        if coasted.any():
            ax.plot(path_xy[coasted, 0], path_xy[coasted, 1], "x", color="orange", ms=5, label="coasted")
        if track.halted_at is not None:
            ax.plot(*path_xy[track.halted_at], "s", color="magenta", ms=7, mfc="none", label="halted")
        ax.set_xlim(x0 - 0.5, x1 - 0.5)
        ax.set_ylim(y1 - 0.5, y0 - 0.5)
        ax.set_xlabel("x (column, pixels of the start frame)")
        ax.set_ylabel("y (row)")
        ax.set_title(title or f"track from frame {track.start_frame}, {n} steps; ellipses: 2 sigma")
        ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)
