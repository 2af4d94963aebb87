"""Location and track distances (DESIGN.md section 3).

dist_loc(l1, l2) is the Euclidean distance; two locations are *the same* when they are within the
same-location distance (``validate.same_location_px``, the paper's epsilon of dist_loc) of each other.
Between an original track r = l_1 .. l_n and an
attacked track r' = l'_1 .. l'_m four track distances are defined over the per-step distances
d_t = dist_loc(l_t, l'_t): their sum, their mean, their maximum, and the count (the number of steps
with d_t > same_location_px).

Rule for tracks that halt early
-------------------------------
The original track is the reference, so the comparison runs step by step over the original's steps
1 .. n, where n is its number of locations (cut at its halt step when one is given):

- an attacked track that halted (or simply ended) before step n is taken to *stay at its last
  location* for the remaining steps; the halt is reported separately (``attacked_halt_step``);
- an attacked track longer than the original is cut to n steps;
- when the ORIGINAL halted early, there is no reference location after its halt, so the comparison
  stops there: the distances cover its n steps only (``steps`` = n), and ``original_halt_step``
  records the halt. The attacked track is then padded or cut to those n steps as above.

So ``steps`` always equals the original's number of compared locations, the mean is sum / steps, and
when neither track halts and both have the same length every distance is symmetric in the two tracks.
Coordinates are (x, y) = (column, row) in pixels of each step's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wamival.check import check_array
from wamival.vocab import DISTANCES

__all__ = ["dist_loc", "track_distances", "TrackDistances"]


def dist_loc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance between locations.

    Parameters
    ----------
    a, b : array_like of shape (..., 2), float
        Locations (x, y) in pixels; broadcast against each other.

    Returns
    -------
    ndarray of shape (...), float64
        The distances in pixels (a 0-d array for two single locations).
    """
    a = check_array(a, "a", finite=True).astype(np.float64)
    b = check_array(b, "b", finite=True).astype(np.float64)
    if a.shape[-1:] != (2,) or b.shape[-1:] != (2,):
        raise ValueError(
            f"locations must have a last axis of length 2 (x, y), got shapes {a.shape} and {b.shape}"
        )
    return np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1])


@dataclass(frozen=True)
class TrackDistances:
    """The four track distances between an original and an attacked track, and their halts.

    Attributes
    ----------
    sum, mean, max : float
        Sum, mean and maximum of the per-step location distances, in pixels.
    count : int
        Number of steps whose location distance exceeds ``same_location_px``.
    same_location_px : float
        The same-location distance used for ``count``, in pixels.
    steps : int
        Number of compared steps (the original's locations up to its halt).
    per_step : tuple of float
        The per-step distances d_1 .. d_steps, in pixels.
    original_halt_step, attacked_halt_step : int or None
        1-based step of each track's last location when it was flagged as halted, or (attacked track
        only) when it ended before the comparison's end; None when it ran through.
    """

    sum: float
    mean: float
    max: float
    count: int
    same_location_px: float
    steps: int
    per_step: tuple[float, ...]
    original_halt_step: int | None
    attacked_halt_step: int | None

    @property
    def original_halted(self) -> bool:
        return self.original_halt_step is not None

    @property
    def attacked_halted(self) -> bool:
        return self.attacked_halt_step is not None

    def value(self, name: str) -> float:
        """The distance called ``name`` (one of :data:`wamival.vocab.DISTANCES`) as a float."""
        if name not in DISTANCES:
            raise ValueError(f"unknown track distance {name!r}; use one of {', '.join(DISTANCES)}")
        return float(getattr(self, name))

    def violates(self, threshold: float, *, distance: str) -> bool:
        """The reliability verdict: True when the chosen distance exceeds the threshold E."""
        return self.value(distance) > threshold


def _track(value: object, name: str, halt_step: int | None) -> np.ndarray:
    arr = check_array(value, name, ndim=2, finite=True)
    if arr.shape[1] != 2 or arr.shape[0] < 1:
        raise ValueError(f"{name} must have shape (n, 2) with n >= 1 locations (x, y), got {arr.shape}")
    if halt_step is not None:
        if isinstance(halt_step, bool) or not 1 <= int(halt_step) <= arr.shape[0]:
            raise ValueError(
                f"{name}_halt_step must be a step in 1..{arr.shape[0]} (the track's locations), "
                f"got {halt_step!r}"
            )
        arr = arr[: int(halt_step)]
    return arr.astype(np.float64)


def track_distances(
    original: np.ndarray,
    attacked: np.ndarray,
    *,
    same_location_px: float,
    original_halt_step: int | None = None,
    attacked_halt_step: int | None = None,
) -> TrackDistances:
    """Distances between an original and an attacked track, by the halting rule of the module doc.

    Parameters
    ----------
    original, attacked : array_like of shape (n, 2) and (m, 2), float
        The tracks' locations (x, y) in pixels, one row per step from step 1; n, m >= 1.
    same_location_px : float
        The distance within which two locations are the same, in pixels (> 0), for the count.
    original_halt_step, attacked_halt_step : int, optional
        1-based step at which the tracker halted (its last location); locations after it are ignored.
        A track with fewer rows than the original's compared steps counts as halted at its last row.

    Returns
    -------
    TrackDistances
    """
    if not same_location_px > 0:
        raise ValueError(f"same_location_px must be > 0 pixels, got {same_location_px!r}")
    ref = _track(original, "original", original_halt_step)
    att = _track(attacked, "attacked", attacked_halt_step)
    n = ref.shape[0]
    attacked_halt = attacked_halt_step
    if att.shape[0] < n:
        attacked_halt = att.shape[0] if attacked_halt is None else attacked_halt
        att = np.concatenate([att, np.repeat(att[-1:], n - att.shape[0], axis=0)])
    elif att.shape[0] > n:
        att = att[:n]
    d = dist_loc(ref, att)
    return TrackDistances(
        sum=float(d.sum()),
        mean=float(d.sum() / n),
        max=float(d.max()),
        count=int(np.count_nonzero(d > same_location_px)),
        same_location_px=float(same_location_px),
        steps=n,
        per_step=tuple(float(v) for v in d),
        original_halt_step=None if original_halt_step is None else int(original_halt_step),
        attacked_halt_step=None if attacked_halt is None else int(attacked_halt),
    )
