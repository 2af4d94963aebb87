"""Homographies between frames.

Convention: a homography is a (3, 3) float64 matrix acting on homogeneous pixel coordinates
``[x, y, 1]^T`` with x = column and y = row; its name says which frame it maps to which:
``cur_from_prev`` maps pixel coordinates of the previous frame into the current one. Composition follows
the names: ``cur_from_older = cur_from_prev @ prev_from_older``.
"""

from __future__ import annotations

import numpy as np

from wamival.check import check_array

__all__ = [
    "apply_homography",
    "check_homography",
    "corner_error",
    "homography_jacobian",
    "normalise_homography",
]

#: Smallest |det| of the normalised 2x2 block accepted for a homography (a fold or collapse below it).
_MIN_ABS_DET = 1e-8


def check_homography(value: object, name: str = "homography") -> np.ndarray:
    """Return ``value`` as a (3, 3) float64 homography, or raise ``ValueError`` naming the problem.

    A homography must be 3x3, finite, have a non-zero h33 after normalisation by its scale, and be
    non-singular.
    """
    h = check_array(value, name, shape=(3, 3), finite=True).astype(np.float64)
    scale = np.abs(h).max()
    # the determinant of h / scale (= det(h) / scale^3): no overflow for matrices of huge entries
    det = np.linalg.det(h / scale) if scale > 0 else 0.0
    if scale == 0 or abs(det) <= _MIN_ABS_DET:
        raise ValueError(
            f"{name} is singular (det = {det:.3g}); a frame-to-frame homography must be invertible"
        )
    return h


def apply_homography(dst_from_src: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Map points through a homography.

    Parameters
    ----------
    dst_from_src : ndarray of shape (3, 3)
        Maps pixel coordinates of frame ``src`` into frame ``dst``.
    xy : ndarray of shape (K, 2) or (2,)
        Points (x = column, y = row) in frame ``src``.

    Returns
    -------
    ndarray of shape (K, 2) or (2,), float64
        The points in frame ``dst``.
    """
    h = np.asarray(dst_from_src, dtype=np.float64)
    pts = np.asarray(xy, dtype=np.float64)
    flat = pts.reshape(-1, 2)
    hom = flat @ h[:, :2].T + h[:, 2]
    out = hom[:, :2] / hom[:, 2:3]
    return out.reshape(pts.shape)


def homography_jacobian(dst_from_src: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """The (2, 2) Jacobian d(dst)/d(src) of the homography at the point ``xy`` of shape (2,)."""
    h = np.asarray(dst_from_src, dtype=np.float64)
    x, y = float(xy[0]), float(xy[1])
    u = h[0, 0] * x + h[0, 1] * y + h[0, 2]
    v = h[1, 0] * x + h[1, 1] * y + h[1, 2]
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    return np.array(
        [
            [(h[0, 0] * w - u * h[2, 0]) / w**2, (h[0, 1] * w - u * h[2, 1]) / w**2],
            [(h[1, 0] * w - v * h[2, 0]) / w**2, (h[1, 1] * w - v * h[2, 1]) / w**2],
        ]
    )


def normalise_homography(h: np.ndarray) -> np.ndarray:
    """Scale a homography so that h33 = 1 (when h33 is not ~0)."""
    h = np.asarray(h, dtype=np.float64)
    return h / h[2, 2] if abs(h[2, 2]) > 1e-12 else h


def corner_error(estimated: np.ndarray, true: np.ndarray, shape: tuple[int, int]) -> float:
    """Maximum distance in pixels between the four image corners mapped by two homographies.

    ``shape`` is the (H, W) of the source frame. This is the usual accuracy figure for registration.
    """
    h, w = shape
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)
    d = apply_homography(estimated, corners) - apply_homography(true, corners)
    return float(np.max(np.hypot(d[:, 0], d[:, 1])))
