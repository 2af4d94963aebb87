"""Analysis of a campaign's results: heat maps, violation rates with confidence intervals, Q1 and Q2.

The figures are computed here; their words (the Q1 / Q2 answers, the labels) are the report's
(:mod:`wamival.report.answers`).

Every figure is computed from the successful runs (failed runs are counted apart) and grouped by the
attack *setting* (strategy, norm, attack budget epsilon_0):

- **heat maps**: for each track distance, the mean over targets at each (s, k) of the grid;
- **violation rate**: the fraction of (target, s, k) cases whose verdict distance exceeds E, with a
  binomial confidence interval (Wilson score or Clopper-Pearson);
- **Q1, convergence**: an attacked track *deviated* when some step is farther than the same-location
  distance (``same_location_px``) from the original; it *converged* when, after the last attacked step
  s + k - 1, there is a step c from which every distance is <= same_location_px; ``c - (s + k - 1)`` is the
  number of steps it took. The distance at the last step is set against the maximum;
- **Q2, monotonicity in k**: for the same target, s and setting, how often Test(s, k+1) deviates
  less than Test(s, k) under the verdict distance (the paper found Test(9, 2) > Test(9, 3)). "Less"
  means lower by more than a tolerance (:data:`Q2_TOLERANCE`, 0.5 by default, in the distance's unit:
  px for sum, mean and max, steps for count): a pair whose values differ by at most the tolerance is a
  *tie* and counts as not deviating less. The max distance of a track that follows another vehicle
  often ends on the same value up to float noise (e.g. 120.0 px for both k), and a sub-pixel drop is
  no evidence that attacking one more frame helped the tracker; under count, whose values are whole
  steps, 0.5 lets every real decrease count.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from wamival.validate.records import RunKey, RunRecord
from wamival.vocab import DISTANCES, INTERVALS

__all__ = [
    "Q2_TOLERANCE",
    "analyse",
    "Analysis",
    "binomial_interval",
    "convergence_case",
    "ConvergenceCase",
    "ConvergenceSummary",
    "CoverageSummary",
    "distance_unit",
    "heat_map",
    "HeatMap",
    "monotonicity",
    "MonotonicityCase",
    "MonotonicitySummary",
    "Setting",
    "setting_of",
    "ViolationRate",
]

Setting = tuple[str, str, float]
"""(strategy, norm, attack budget epsilon_0) of a group of runs."""

#: Q2: Test(s, k+1) deviates less than Test(s, k) only when lower by more than this (px for sum, mean
#: and max; steps for count); see the module notes.
Q2_TOLERANCE = 0.5


def distance_unit(distance: str) -> str:
    """The unit of a track distance's values: ``steps`` for count, else ``px``."""
    return "steps" if distance == "count" else "px"


def binomial_interval(successes: int, trials: int, *, confidence: float = 0.95,
                      method: str = "wilson") -> tuple[float, float]:
    """Two-sided confidence interval of a binomial proportion.

    Parameters
    ----------
    successes, trials : int
        0 <= successes <= trials, trials >= 1.
    confidence : float
        In (0, 1).
    method : {"wilson", "clopper-pearson"}
        Wilson score interval, or the exact Clopper-Pearson interval (beta quantiles).

    Returns
    -------
    (low, high) : tuple of float in [0, 1]
    """
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials and trials >= 1, got {successes} of {trials}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    alpha = 1.0 - confidence
    if method == "wilson":
        z = float(stats.norm.ppf(1.0 - alpha / 2))
        p = successes / trials
        denominator = 1.0 + z * z / trials
        centre = (p + z * z / (2 * trials)) / denominator
        half = z / denominator * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials))
        return max(0.0, centre - half), min(1.0, centre + half)
    if method == "clopper-pearson":
        low = 0.0 if successes == 0 else float(stats.beta.ppf(alpha / 2, successes, trials - successes + 1))
        high = (1.0 if successes == trials
                else float(stats.beta.ppf(1 - alpha / 2, successes + 1, trials - successes)))
        return low, high
    raise ValueError(f"interval method must be one of {', '.join(INTERVALS)}, got {method!r}")


@dataclass(frozen=True, eq=False)
class HeatMap:
    """Mean of one distance over targets on the (s, k) grid of one setting.

    Attributes
    ----------
    mean : ndarray of shape (len(lengths), len(starts)), float64
        Row i is k = lengths[i], column j is s = starts[j]; NaN where no run succeeded.
    count : ndarray of shape (len(lengths), len(starts)), int64
        Number of targets averaged in each cell.
    """

    setting: Setting
    distance: str
    starts: tuple[int, ...]
    lengths: tuple[int, ...]
    mean: np.ndarray
    count: np.ndarray


@dataclass(frozen=True)
class ViolationRate:
    """Fraction of cases whose ``distance`` exceeds ``threshold``, with its confidence interval."""

    setting: Setting
    distance: str
    threshold: float
    violated: int
    cases: int
    low: float
    high: float
    confidence: float
    method: str

    @property
    def fraction(self) -> float:
        return self.violated / self.cases


@dataclass(frozen=True)
class ConvergenceCase:
    """Q1 for one run. Steps are 1-based track steps; distances in pixels.

    ``judged`` is False when the attack reaches the last compared step (nothing after it to converge).
    """

    key: RunKey
    deviated: bool
    judged: bool
    converged: bool
    convergence_step: int | None
    steps_to_converge: int | None
    last: float
    max: float

    @property
    def last_over_max(self) -> float:
        return self.last / self.max if self.max > 0 else 0.0


@dataclass(frozen=True)
class ConvergenceSummary:
    """Q1 over the runs of one setting."""

    setting: Setting
    same_location_px: float
    runs: int
    deviated: int
    judged: int
    converged: int
    low: float
    high: float
    median_steps: float | None
    max_steps: int | None
    mean_last_over_max: float | None
    attacked_halted: int
    confidence: float

    @property
    def fraction(self) -> float | None:
        return self.converged / self.judged if self.judged else None


@dataclass(frozen=True)
class MonotonicityCase:
    """Q2: Test(s, k+1) compared with Test(s, k) for one target and setting."""

    target: int
    setting: Setting
    s: int
    k: int
    distance: str
    value_k: float
    value_k_plus_1: float
    tolerance: float = Q2_TOLERANCE

    @property
    def less(self) -> bool:
        """Test(s, k+1) lower than Test(s, k) by more than ``tolerance``."""
        return self.value_k - self.value_k_plus_1 > self.tolerance

    @property
    def tie(self) -> bool:
        """The two values within ``tolerance`` of each other."""
        return abs(self.value_k - self.value_k_plus_1) <= self.tolerance


@dataclass(frozen=True)
class MonotonicitySummary:
    """Q2 over one setting: per-target pairs and pairs of grid means."""

    setting: Setting
    distance: str
    pairs: int
    less: int
    low: float
    high: float
    cases: tuple[MonotonicityCase, ...]
    grid_pairs: int
    grid_less: tuple[tuple[int, int, float, float], ...]
    confidence: float
    tolerance: float = Q2_TOLERANCE
    ties: int = 0

    @property
    def fraction(self) -> float | None:
        return self.less / self.pairs if self.pairs else None


@dataclass(frozen=True)
class CoverageSummary:
    """Coverage reached by the generated tests over the runs of one setting that measured it."""

    setting: Setting
    runs: int
    mean: float
    minimum: float
    maximum: float


@dataclass(frozen=True, eq=False)
class Analysis:
    """Everything the report shows."""

    runs: int
    failed: int
    targets: tuple[int, ...]
    settings: tuple[Setting, ...]
    distance: str
    thresholds: tuple[float, ...]
    heat_maps: tuple[HeatMap, ...]
    violations: tuple[ViolationRate, ...]
    convergence_cases: tuple[ConvergenceCase, ...]
    convergence: tuple[ConvergenceSummary, ...]
    monotonicity: tuple[MonotonicitySummary, ...]
    coverage: tuple[CoverageSummary, ...]
    failures: tuple[tuple[RunKey, str], ...]


def setting_of(key: RunKey) -> Setting:
    return (key.strategy, key.norm, float(key.attack_budget))


def heat_map(records: Sequence[RunRecord], *, setting: Setting, distance: str) -> HeatMap:
    """The mean over targets of ``distance`` on the (s, k) grid of ``setting`` (successful runs)."""
    if distance not in DISTANCES:
        raise ValueError(f"unknown track distance {distance!r}; use one of {', '.join(DISTANCES)}")
    mine = [r for r in records if r.ok and setting_of(r.key) == setting]
    starts = tuple(sorted({r.key.s for r in mine}))
    lengths = tuple(sorted({r.key.k for r in mine}))
    total = np.zeros((len(lengths), len(starts)))
    count = np.zeros((len(lengths), len(starts)), np.int64)
    for r in mine:
        i, j = lengths.index(r.key.k), starts.index(r.key.s)
        total[i, j] += r.distances.value(distance)
        count[i, j] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return HeatMap(setting, distance, starts, lengths, mean, count)


def convergence_case(record: RunRecord, *, same_location_px: float | None = None) -> ConvergenceCase:
    """Q1 for one successful run; ``same_location_px`` defaults to the run's own (its count's)."""
    if not record.ok:
        raise ValueError(f"{record.key.label()} failed; it has no tracks to judge")
    d = np.asarray(record.distances.per_step)
    eps = record.distances.same_location_px if same_location_px is None else same_location_px
    n = d.size
    end = record.key.last_attacked_step  # 1-based; steps after it are end+1 .. n
    deviated = bool(np.any(d > eps))
    judged = end < n
    step = None
    if judged and d[-1] <= eps:
        far = np.flatnonzero(d[end:] > eps)  # indices relative to step end+1
        step = end + 1 + (int(far[-1]) + 1 if far.size else 0)
    converged = step is not None
    return ConvergenceCase(
        key=record.key, deviated=deviated, judged=judged, converged=converged, convergence_step=step,
        steps_to_converge=None if step is None else step - end, last=float(d[-1]), max=float(d.max()),
    )


def _convergence_summary(setting: Setting, cases: list[ConvergenceCase], records: list[RunRecord],
                         same_location_px: float, confidence: float, method: str) -> ConvergenceSummary:
    deviated = [c for c in cases if c.deviated]
    judged = [c for c in deviated if c.judged]
    converged = [c for c in judged if c.converged]
    low, high = (binomial_interval(len(converged), len(judged), confidence=confidence, method=method)
                 if judged else (math.nan, math.nan))
    steps = [c.steps_to_converge for c in converged]
    return ConvergenceSummary(
        setting=setting, same_location_px=same_location_px, runs=len(cases), deviated=len(deviated),
        judged=len(judged),
        converged=len(converged), low=low, high=high,
        median_steps=float(np.median(steps)) if steps else None, max_steps=max(steps) if steps else None,
        mean_last_over_max=float(np.mean([c.last_over_max for c in deviated])) if deviated else None,
        attacked_halted=sum(1 for r in records if r.distances.attacked_halted), confidence=confidence,
    )


def monotonicity(records: Sequence[RunRecord], *, setting: Setting, distance: str,
                 confidence: float = 0.95, method: str = "wilson",
                 tolerance: float = Q2_TOLERANCE) -> MonotonicitySummary:
    """Q2 for one setting: compare Test(s, k+1) with Test(s, k) per target and on the grid means.

    A pair (per target, or of grid means) deviates less when Test(s, k+1) is lower than Test(s, k) by
    more than ``tolerance`` (>= 0, in the distance's unit); pairs within it are ties (module notes).
    """
    if not (isinstance(tolerance, (int, float)) and math.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"the Q2 tolerance must be a finite number >= 0 (px, or steps for count), got "
                         f"{tolerance!r}")
    tolerance = float(tolerance)
    values = {(r.key.target, r.key.s, r.key.k): r.distances.value(distance)
              for r in records if r.ok and setting_of(r.key) == setting}
    cases = []
    for (target, s, k), value in sorted(values.items()):
        nxt = values.get((target, s, k + 1))
        if nxt is not None:
            cases.append(MonotonicityCase(target, setting, s, k, distance, value, nxt, tolerance))
    less = tuple(c for c in cases if c.less)
    low, high = (binomial_interval(len(less), len(cases), confidence=confidence, method=method)
                 if cases else (math.nan, math.nan))
    hm = heat_map(records, setting=setting, distance=distance)
    grid_pairs = 0
    grid_less = []
    for i in range(len(hm.lengths) - 1):
        if hm.lengths[i + 1] != hm.lengths[i] + 1:
            continue
        for j, s in enumerate(hm.starts):
            a, b = hm.mean[i, j], hm.mean[i + 1, j]
            if np.isfinite(a) and np.isfinite(b):
                grid_pairs += 1
                if a - b > tolerance:
                    grid_less.append((s, hm.lengths[i], float(a), float(b)))
    return MonotonicitySummary(setting, distance, len(cases), len(less), low, high, less, grid_pairs,
                               tuple(grid_less), confidence, tolerance, sum(1 for c in cases if c.tie))


def analyse(
    records: Iterable[RunRecord],
    *,
    distance: str | None = None,
    thresholds: Sequence[float] | None = None,
    same_location_px: float | None = None,
    confidence: float = 0.95,
    method: str = "wilson",
    q2_tolerance: float = Q2_TOLERANCE,
) -> Analysis:
    """Analyse a campaign's run records (e.g. ``store.records()``).

    ``distance`` and ``thresholds`` default to those the runs' verdicts used; ``same_location_px``
    (Q1's same-location distance, pixels) to each run's own; ``q2_tolerance`` is the drop below which Q2
    does not count a pair as deviating less (see :func:`monotonicity`).
    """
    records = list(records)
    good = [r for r in records if r.ok]
    if distance is None:
        distance = good[0].distance if good else "max"
    if distance not in DISTANCES:
        raise ValueError(f"unknown track distance {distance!r}; use one of {', '.join(DISTANCES)}")
    if thresholds is None:
        thresholds = sorted({t for r in good for t in r.thresholds})
    thresholds = tuple(float(t) for t in thresholds)
    if method not in INTERVALS:
        raise ValueError(f"interval method must be one of {', '.join(INTERVALS)}, got {method!r}")
    settings = tuple(sorted({setting_of(r.key) for r in good}))
    by_setting: dict[Setting, list[RunRecord]] = defaultdict(list)
    for r in good:
        by_setting[setting_of(r.key)].append(r)

    heat_maps = tuple(heat_map(good, setting=st, distance=name) for st in settings for name in DISTANCES)
    violations = []
    for st in settings:
        values = [r.distances.value(distance) for r in by_setting[st]]
        for e in thresholds:
            hits = sum(1 for v in values if v > e)
            low, high = binomial_interval(hits, len(values), confidence=confidence, method=method)
            violations.append(
                ViolationRate(st, distance, e, hits, len(values), low, high, confidence, method)
            )
    cases = []
    summaries = []
    for st in settings:
        mine = [convergence_case(r, same_location_px=same_location_px) for r in by_setting[st]]
        cases.extend(mine)
        eps = (same_location_px if same_location_px is not None
               else by_setting[st][0].distances.same_location_px)
        summaries.append(_convergence_summary(st, mine, by_setting[st], eps, confidence, method))
    mono = tuple(monotonicity(good, setting=st, distance=distance, confidence=confidence, method=method,
                              tolerance=q2_tolerance)
                 for st in settings)
    coverage = []
    for st in settings:
        values = [r.coverage for r in by_setting[st] if r.coverage is not None]
        if values:
            coverage.append(
                CoverageSummary(st, len(values), float(np.mean(values)), min(values), max(values))
            )
    return Analysis(
        runs=len(records), failed=len(records) - len(good),
        targets=tuple(sorted({r.key.target for r in records})), settings=settings, distance=distance,
        thresholds=thresholds, heat_maps=heat_maps, violations=tuple(violations),
        convergence_cases=tuple(cases), convergence=tuple(summaries), monotonicity=mono,
        coverage=tuple(coverage),
        failures=tuple((r.key, r.error or "") for r in sorted(records, key=lambda r: r.key) if not r.ok),
    )
