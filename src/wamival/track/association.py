"""Gated nearest-neighbour association of one predicted track state with a frame's detections.

The paper takes "the nearest detection to H s_{t|t-1}" and accepts it when its Mahalanobis distance
under the innovation covariance ``S = H P H^T + R`` is at most the gate g. Here *nearest* is by that
same Mahalanobis distance, so the detection taken is the one the gate would rank first; the Euclidean
ordering is the same whenever S is isotropic (a multiple of I), which holds in this tracker unless a
camera-motion carry with a non-similarity Jacobian made P anisotropic. Ties (equal distances) go to
the lower detection index.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wamival.check import check_array
from wamival.track.kalman import mahalanobis_many

__all__ = ["associate", "Association"]


@dataclass(frozen=True)
class Association:
    """What association decided for one frame.

    Attributes
    ----------
    index : int or None
        Index of the accepted detection in the frame's list, None when none was accepted.
    distance : float
        Mahalanobis distance of the nearest detection (accepted or not); ``inf`` without detections.
    nearest : int or None
        Index of the nearest detection whether or not it passed the gate; None without detections.
    n_in_gate : int
        How many detections lay within the gate.
    """

    index: int | None
    distance: float
    nearest: int | None
    n_in_gate: int

    @property
    def accepted(self) -> bool:
        return self.index is not None


def associate(
    pred_mean: np.ndarray,
    pred_cov: np.ndarray,
    detections_xy: np.ndarray,
    *,
    H: np.ndarray,
    R: np.ndarray,
    gate: float = 2.0,
) -> Association:
    """Pick the detection nearest (Mahalanobis) to the predicted measurement, if within the gate.

    Parameters
    ----------
    pred_mean : ndarray of shape (4,)
        Predicted state ``s_{t|t-1}``.
    pred_cov : ndarray of shape (4, 4)
        Predicted covariance ``P_{t|t-1}``.
    detections_xy : ndarray of shape (D, 2)
        Detection positions (x = column, y = row) in pixels; D may be 0.
    H, R : ndarray of shape (2, 4) and (2, 2)
    gate : float
        Accept when the distance is ``<= gate`` (> 0).

    Returns
    -------
    Association
    """
    if not gate > 0:
        raise ValueError(f"gate must be > 0, got {gate}")
    xy = check_array(detections_xy, "detections_xy", shape=(None, 2), finite=True).astype(np.float64)
    if len(xy) == 0:
        return Association(None, float("inf"), None, 0)
    d = mahalanobis_many(pred_mean, pred_cov, xy, H=H, R=R)
    nearest = int(np.argmin(d))
    distance = float(d[nearest])
    return Association(
        index=nearest if distance <= gate else None,
        distance=distance,
        nearest=nearest,
        n_in_gate=int(np.count_nonzero(d <= gate)),
    )
