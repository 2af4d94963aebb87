"""The record of one campaign run: its key (which Test(s, k) under which attack) and its results.

A run is Test(s, k) on one target track with one strategy, norm and attack budget epsilon_0. Its result holds
both tracks, the four track distances, the verdict for each threshold E, the perturbation norms, the
coverage the generated tests reached, its wall time, and, for a run that failed, the error text
instead of results. Steps s are 1-based steps of the target's track.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wamival.check import check_array
from wamival.validate.distance import TrackDistances, track_distances
from wamival.vocab import NORMS, STRATEGIES

__all__ = ["RunKey", "RunRecord", "VERDICTS"]

#: The three-valued verdicts of a certified run: an attack found, proved reliable, or neither.
VERDICTS = ("violated", "certified", "unknown")


@dataclass(frozen=True, order=True)
class RunKey:
    """What identifies a run: Test(s, k) on ``target`` with one attack setting.

    Attributes
    ----------
    target : int
        Ground-truth vehicle id whose track is attacked.
    s : int
        First attacked step of the track (1-based).
    k : int
        Number of successive attacked steps (s .. s+k-1).
    strategy : str
        ``miss``, ``decoy`` or ``shift``.
    norm : str
        ``linf``, ``l2`` or ``l0``: the norm of the perturbation budget.
    attack_budget : float
        The attack budget epsilon_0 (> 0) under ``norm``.
    """

    target: int
    s: int
    k: int
    strategy: str
    norm: str
    attack_budget: float

    def __post_init__(self) -> None:
        if self.s < 1 or self.k < 1:
            raise ValueError(f"run key: s and k must be >= 1, got s={self.s}, k={self.k}")
        if self.strategy not in STRATEGIES:
            raise ValueError(
                f"run key: strategy must be one of {', '.join(STRATEGIES)}, got {self.strategy!r}"
            )
        if self.norm not in NORMS:
            raise ValueError(f"run key: norm must be one of {', '.join(NORMS)}, got {self.norm!r}")
        if not self.attack_budget > 0:
            raise ValueError(f"run key: attack_budget must be > 0, got {self.attack_budget!r}")

    @property
    def last_attacked_step(self) -> int:
        return self.s + self.k - 1

    def label(self) -> str:
        """A short human-readable name, e.g. ``target 3 Test(9,2) miss linf 0.1``."""
        return (f"target {self.target} Test({self.s},{self.k}) {self.strategy} {self.norm} "
                f"{self.attack_budget:g}")


@dataclass(frozen=True, eq=False)
class RunRecord:
    """The results of one run (or its failure).

    Attributes
    ----------
    key : RunKey
    original, attacked : ndarray of shape (n, 2) and (m, 2), float64, or None
        The clean and the attacked track, locations (x, y) in pixels per step; None for a failure.
    distances : TrackDistances or None
        The four track distances (None for a failure).
    thresholds : tuple of float
        The thresholds E the verdicts are for.
    violated : tuple of bool
        Per threshold: the chosen distance exceeds E (empty for a failure).
    distance : str
        The distance the verdicts use (sum, mean, max or count).
    linf, l2, l0 : float or None
        Largest norm of the perturbations applied in the run (None when nothing was perturbed), in the
        normalised input space (window / 255); ``l0`` as the fraction of a window's elements changed.
    n_perturbed : int
        Number of CNN input windows perturbed.
    coverage : float or None
        Overall coverage the generated tests reached, in [0, 1] (None when not measured).
    wall_s : float
        Wall time of the run in seconds.
    error : str or None
        Error text of a failed run; None for a success.
    extra : dict
        Further JSON-serialisable results (e.g. per-layer coverage, timing breakdown, start frame).
    verdicts : tuple of str
        Per threshold, the three-valued verdict ``violated``, ``certified`` or ``unknown`` of a
        certifying campaign (:mod:`wamival.certify.run`); empty when the run was not certified.
    """

    key: RunKey
    original: np.ndarray | None = None
    attacked: np.ndarray | None = None
    distances: TrackDistances | None = None
    thresholds: tuple[float, ...] = ()
    violated: tuple[bool, ...] = ()
    distance: str = "max"
    linf: float | None = None
    l2: float | None = None
    l0: float | None = None
    n_perturbed: int = 0
    coverage: float | None = None
    wall_s: float = 0.0
    error: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    verdicts: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in ("original", "attacked"):
            value = getattr(self, name)
            if value is not None:
                arr = check_array(value, name, ndim=2, finite=True).astype(np.float64)
                if arr.shape[1] != 2:
                    raise ValueError(f"{name} must have shape (n, 2), got {arr.shape}")
                object.__setattr__(self, name, arr)
        if self.error is None and self.distances is None:
            raise ValueError("a successful run record needs its distances (or give error= for a failure)")
        if len(self.violated) not in (0, len(self.thresholds)):
            raise ValueError("violated must have one verdict per threshold")
        if len(self.verdicts) not in (0, len(self.thresholds)) or not set(self.verdicts) <= set(VERDICTS):
            raise ValueError(f"verdicts must be one of {', '.join(VERDICTS)} per threshold, got "
                             f"{list(self.verdicts)}")
        if self.coverage is not None and not 0.0 <= self.coverage <= 1.0:
            raise ValueError(f"coverage must be in [0, 1], got {self.coverage}")

    @property
    def ok(self) -> bool:
        return self.error is None

    @classmethod
    def failure(cls, key: RunKey, error: str, *, wall_s: float = 0.0) -> RunRecord:
        """The record of a run that raised ``error``."""
        return cls(key=key, error=error, wall_s=wall_s)

    @classmethod
    def from_tracks(
        cls,
        key: RunKey,
        original: np.ndarray,
        attacked: np.ndarray,
        *,
        same_location_px: float,
        thresholds: tuple[float, ...],
        distance: str,
        original_halt_step: int | None = None,
        attacked_halt_step: int | None = None,
        **results: Any,
    ) -> RunRecord:
        """Compute the distances and verdicts of two tracks; ``results`` fill the other fields."""
        d = track_distances(
            original, attacked, same_location_px=same_location_px,
            original_halt_step=original_halt_step, attacked_halt_step=attacked_halt_step,
        )
        return cls(
            key=key, original=np.asarray(original, np.float64), attacked=np.asarray(attacked, np.float64),
            distances=d, thresholds=tuple(float(t) for t in thresholds),
            violated=tuple(d.violates(t, distance=distance) for t in thresholds), distance=distance,
            **results,
        )

    def same_results(self, other: RunRecord) -> bool:
        """Equal in everything but the wall time (which differs between otherwise identical runs)."""
        mine = dataclasses.replace(self, wall_s=0.0)
        theirs = dataclasses.replace(other, wall_s=0.0)
        return _record_tuple(mine) == _record_tuple(theirs)


def _record_tuple(r: RunRecord) -> tuple[Any, ...]:
    return (
        r.key, None if r.original is None else r.original.tolist(),
        None if r.attacked is None else r.attacked.tolist(), r.distances, r.thresholds, r.violated,
        r.distance, r.linf, r.l2, r.l0, r.n_perturbed, r.coverage, r.wall_s, r.error, r.extra, r.verdicts,
    )
