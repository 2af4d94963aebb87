"""A run's three-valued verdict: violated (an attack found), certified (proved), or unknown.

For a Test(s, k) run and each threshold E:

- **violated** when the run's attack, replayed, pushed the track distance above E (a real attack:
  uint8 windows within the budget);
- **certified** when the enumeration of every tracker path the attacker can cause on the frames of
  steps s .. s+k-1 (:mod:`wamival.certify.lift`, with the possible detections of each attacked frame
  from the window bounds of :mod:`wamival.certify.window`) keeps the distance at or below E: no
  perturbation within the budget, of any window of those frames, can push the track past E;
- **unknown** otherwise.

A run both violated and certified would be a soundness bug: it raises. Under L_0 no window is bounded
(the attacker may set a few elements to anything), so every candidate may appear or vanish and every
N_lp window may peak anywhere near its blobs; a run can still be certified when even that cannot push
the track past E. Only the paper's single-target tracker is enumerated; with the multi-target tracker a
run is violated or unknown. A user pair with an operation the bounds do not cover (GELU, ...) is
treated as under L_0: every window unbounded.

The record also gets, for each window the attack targeted, its certified radius (``certified_levels``,
in grey levels; -1 when the goal is not even met by the clean window) beside the attack found there
(``linf``), under ``extra["certify"]``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from wamival.certify.lift import LiftResult, PossibleDetection, clean_possibilities, worst_distance
from wamival.certify.realise import Realisation, Realiser
from wamival.certify.window import DRBound, LPBound, WindowCertifier, budget_levels
from wamival.config import Config
from wamival.detect.refine import large_blobs
from wamival.types import FrameRecord
from wamival.validate.records import RunKey, RunRecord
from wamival.validate.replay import ReplayCache

__all__ = ["RunCertifier"]

#: CROWN is tried on an N_dr window only when interval bounds this many times tighter would decide it
#: (CROWN's bounds are ~2-3x tighter than interval's on the shipped N_dr; trying it on hopeless windows
#: only costs time).
CROWN_REACH = 4.0


class RunCertifier:
    """Verdicts of the runs over one replay cache (window bounds memoised across runs).

    Parameters
    ----------
    cache : ReplayCache
    certifier : WindowCertifier
    config : Config
    max_branches : int
        Paths the enumeration may take per run (more: unknown).
    radii : bool
        Also compute the certified radius of each window the run's attack targeted (the report's).
    realise : bool
        Attack the frames of a run left unknown by the worst path of the enumeration and a schedule
        search (:mod:`wamival.certify.realise`); a replayed attack above E makes it violated.
    box_split : int
        An N_lp peak's box of possible locations enters the enumeration as ``box_split`` x
        ``box_split`` sub-boxes (1: whole): the gate prunes the sub-boxes it cannot accept and each
        branch carries a smaller deviation, so the bound tightens, at the cost of more paths.
    """

    def __init__(self, cache: ReplayCache, certifier: WindowCertifier, config: Config, *,
                 max_branches: int = 20000, radii: bool = True, realise: bool = True,
                 box_split: int = 3) -> None:
        self.cache, self.certifier, self.config = cache, certifier, config
        self.box_split = int(box_split)
        self.max_branches, self.radii = max_branches, radii
        self.realiser = Realiser(cache, certifier.models, config) if realise else None
        self._records: dict[int, FrameRecord] = {}
        self._dr: dict[tuple[int, int, int], DRBound] = {}
        self._lp: dict[tuple[int, int, int], LPBound] = {}

    def record(self, frame: int) -> FrameRecord:
        if frame not in self._records:
            self._records[frame] = self.cache.record(frame)
        return self._records[frame]

    # -- window bounds, memoised ---------------------------------------------------------------
    def dr_open(self, frame: int, i: int, levels: int | None) -> tuple[bool, bool]:
        """(may be kept, surely kept) of candidate i within ``levels`` (None: unbounded)."""
        rec = self.record(frame)
        kept = bool(rec.dr_prob[i] >= self.config.refine.dr_threshold)
        if levels == 0:
            return kept, kept
        if levels is None:
            return True, False
        key = (frame, i, levels)
        if key not in self._dr:
            self._dr[key] = self.certifier.dr(rec.dr_windows[i], levels, crown_reach=CROWN_REACH)
        b = self._dr[key]
        return not b.stays_rejected, b.keeps_vehicle

    def prefetch_dr(self, frame: int, indices: np.ndarray, levels: int | None) -> None:
        """Bound the N_dr windows of candidates ``indices`` of ``frame`` not bounded yet, in one batch."""
        if not levels:
            return
        todo = [int(i) for i in indices if (frame, int(i), levels) not in self._dr]
        if todo:
            windows = self.record(frame).dr_windows
            found = self.certifier.dr_many([windows[i] for i in todo], levels, crown_reach=CROWN_REACH)
            for i, bound in zip(todo, found, strict=True):
                self._dr[(frame, i, levels)] = bound

    def lp_peaks(self, frame: int, w: int, levels: int | None) -> np.ndarray:
        """Cells of N_lp window w that may peak above delta_lp within ``levels`` (None: any cell)."""
        rec = self.record(frame)
        side = self.config.cnn.lp_output
        if levels is None:
            return np.arange(side * side)
        if levels == 0:
            from wamival.detect.refine import heatmap_peaks

            return heatmap_peaks(rec.lp_heatmaps[w], self.config.refine.lp_threshold)[0]
        key = (frame, w, levels)
        if key not in self._lp:
            self._lp[key] = self.certifier.lp(rec.lp_windows[w], levels)
        return self._lp[key].possible_peaks()

    # -- the possible detections of an attacked frame ------------------------------------------
    def possibilities(self, frame: int, pred: np.ndarray, reach: float, levels: int | None
                      ) -> list[PossibleDetection]:
        """Every detection an attack of ``frame``'s windows may make near ``pred`` (see
        :mod:`wamival.certify.lift`); the clean ones when the budget is below one grey level."""
        rec = self.record(frame)
        flags = set(rec.flags)
        if levels == 0 or flags & {"warm-up", "registration-failed"}:
            return _near(clean_possibilities(rec.detections), pred, reach)
        cfg = self.config.refine
        size, side = self.config.cnn.lp_window, self.config.cnn.lp_output
        xy = rec.candidates.xy
        out: list[PossibleDetection] = []
        near = np.flatnonzero(np.all(np.abs(xy - pred) <= reach, axis=1))
        bbox = rec.candidates.bbox
        large = large_blobs(rec.candidates, config=cfg)
        # every N_dr window the loops below may ask about, bounded in one batch
        members = [m for (origin, ms) in zip(rec.lp.origins, rec.lp.members, strict=False)
                   if np.all(origin - size <= pred + reach) and np.all(origin + 2 * size >= pred - reach)
                   for m in ms]
        joined = np.flatnonzero(np.all(np.abs(xy - pred) <= reach + cfg.near_distance_px, axis=1))
        self.prefetch_dr(frame, np.unique(np.concatenate([near, joined, np.array(members, np.int64)])),
                         levels)
        zero = np.zeros(2)
        for i in near:
            may, sure = self.dr_open(frame, int(i), levels)
            if not may:
                continue
            certain = False
            if sure and not large[i]:
                close = np.flatnonzero(np.hypot(*(xy - xy[i]).T) <= cfg.near_distance_px)
                certain = all(j == i or not self.dr_open(frame, int(j), levels)[0] for j in close)
            out.append(PossibleDetection(xy[i].astype(np.float64), zero, certain, "candidate", int(i)))
        cell = size / side
        for w, (origin, members) in enumerate(zip(rec.lp.origins, rec.lp.members, strict=False)):
            lo_w = origin - cell  # a peak's centroid moves at most one cell from its cell
            hi_w = origin + size - 1 + cell
            if np.any(lo_w > pred + reach) or np.any(hi_w < pred - reach):
                continue
            active = [int(m) for m in members if self.dr_open(frame, int(m), levels)[0]]
            if not active:
                continue
            cells = self.lp_peaks(frame, w, levels)
            if cells.size == 0:
                continue
            r, c = np.divmod(cells, side)
            cx = origin[0] + cell * c + (cell - 1) / 2
            cy = origin[1] + cell * r + (cell - 1) / 2
            peak_lo = np.array([cx.min(), cy.min()]) - cell
            peak_hi = np.array([cx.max(), cy.max()]) + cell
            for m in active:
                x0, y0, bw, bh = (float(v) for v in bbox[m])
                lo = np.maximum(peak_lo, np.array([x0, y0]) - cfg.peak_margin_px)
                hi = np.minimum(peak_hi, np.array([x0 + bw - 1, y0 + bh - 1]) + cfg.peak_margin_px)
                if np.all(lo <= hi):
                    out += _split(lo, hi, self.box_split, w, m)
        return out

    # -- one run --------------------------------------------------------------------------------
    def levels(self, key: RunKey) -> int | None:
        """Grey levels the bounds cover for ``key``'s budget; None (windows unbounded) under L_0 or
        when the networks cannot be bounded."""
        return None if self.certifier.boundable() else budget_levels(key.norm, key.attack_budget)

    def lift(self, record: RunRecord, threshold: float) -> LiftResult:
        """The enumeration of every path of ``record``'s run (see :mod:`wamival.certify.lift`)."""
        key = record.key
        cache, config = self.cache, self.config
        levels = self.levels(key)
        attacked = {cache.frame_of_step(st) for st in range(key.s, key.s + key.k)}
        first = cache.frame_of_step(key.s)
        frames = list(range(first, cache.last_frame + 1))

        def possibilities(frame: int, pred: np.ndarray, reach: float) -> list[PossibleDetection]:
            if frame in attacked:
                return self.possibilities(frame, pred, reach, levels)
            return _near(clean_possibilities(cache.detections[frame]), pred, reach)

        return worst_distance(
            cache.track(key.target), first_step=key.s, frames=frames, possibilities=possibilities,
            config=config.track, threshold=threshold, distance=record.distance,
            same_location_px=record.distances.same_location_px,
            homographies=lambda f: cache.detections[f].cur_from_prev, max_branches=self.max_branches)

    def certify(self, record: RunRecord) -> RunRecord:
        """``record`` with its verdicts (one per threshold) and ``extra["certify"]``."""
        if not record.ok:
            return record
        t0 = time.perf_counter()
        notes: dict[str, Any] = {}
        if self.cache.multi is not None:
            result = LiftResult(False, np.inf, 0, "the multi-target tracker is not enumerated")
        else:
            result = self.lift(record, max(record.thresholds, default=0.0))
        measured = record.distances.value(record.distance) if record.distances is not None else 0.0
        proved = [result.reason == "" and result.bound <= t for t in record.thresholds]  # worst path <= E
        open_ = [t for t, v, p in zip(record.thresholds, record.violated, proved, strict=True)
                 if not (v or p)]
        realised = self._realise(record, result, max(open_)) if open_ else None
        if realised is not None:
            measured = max(measured, realised.value)
            notes["realised"] = realised.to_dict()
        verdicts = []
        for threshold, violated, sure in zip(record.thresholds, record.violated, proved, strict=True):
            violated = violated or (realised is not None and realised.value > threshold)
            if violated and sure:
                raise RuntimeError(f"{record.key.label()}: an attack reached distance {measured:g} > E = "
                                   f"{threshold:g} although every path was bounded by {result.bound:g}; "
                                   "the certification is unsound here, report it")
            verdicts.append("violated" if violated else "certified" if sure else "unknown")
        why = self.certifier.boundable()
        if why:
            notes["unbounded_networks"] = why
        notes.update(bound=None if not np.isfinite(result.bound) else result.bound, paths=result.paths,
                     reason=result.reason, worst_path=list(result.worst),
                     windows=self._radii(record) if self.radii else [],
                     seconds=time.perf_counter() - t0)
        extra = {**record.extra, "certify": notes}
        return dataclasses.replace(record, verdicts=tuple(verdicts), extra=extra)

    def _realise(self, record: RunRecord, result: LiftResult, threshold: float) -> Realisation | None:
        """A real attack on the run's frames above ``threshold``, or the strongest found (None: none
        tried or nothing perturbed); see :mod:`wamival.certify.realise`."""
        key = record.key
        if self.realiser is None or self.cache.multi is not None or self.levels(key) == 0:
            return None
        frames = {self.cache.frame_of_step(st) for st in range(key.s, key.s + key.k)}
        return self.realiser.realise(
            target=key.target, steps=range(key.s, key.s + key.k), norm=key.norm,
            attack_budget=key.attack_budget, choices=[c for c in result.choices if c.frame in frames],
            threshold=threshold, distance=record.distance, same_location_px=record.distances.same_location_px)

    def _radii(self, record: RunRecord) -> list[dict[str, Any]]:
        """Certified radius of every window the run's attack targeted, beside the attack found."""
        levels = self.levels(record.key)
        out = []
        for info in record.extra.get("frames", []):
            for attack in info.get("attacks", []):
                net, index, goal = attack["net"], int(attack["index"]), attack["goal"]
                rec = self.record(int(info["frame"]))
                entry: dict[str, Any] = {"frame": int(info["frame"]), "net": net, "index": index,
                                         "goal": goal, "attack_linf": attack.get("linf")}
                if levels is None:
                    entry["certified_levels"] = None
                elif net == "dr":
                    entry["certified_levels"] = self.certifier.radius(
                        "dr", rec.dr_windows[index], goal, max_levels=levels)
                else:
                    peak = next((d.peak for d in rec.detections.detections if d.window == index
                                 and d.source == "regressed"), -1)
                    entry["certified_levels"] = -1 if peak < 0 else self.certifier.radius(
                        "lp", rec.lp_windows[index], goal, max_levels=levels, peak=int(peak))
                out.append(entry)
        return out


def _split(lo: np.ndarray, hi: np.ndarray, n: int, w: int, m: int) -> list[PossibleDetection]:
    """The box [lo, hi] of an N_lp peak's locations as n x n sub-boxes covering it (their union is the
    box, so the enumeration stays sound; the gate then prunes the sub-boxes it cannot accept)."""
    xs, ys = np.linspace(lo[0], hi[0], n + 1), np.linspace(lo[1], hi[1], n + 1)
    out = []
    for i in range(n):
        for j in range(n):
            a, b = np.array([xs[i], ys[j]]), np.array([xs[i + 1], ys[j + 1]])
            out.append(PossibleDetection((a + b) / 2, (b - a) / 2, False, "lp", w, m))
    return out


def _near(dets: list[PossibleDetection], pred: np.ndarray, reach: float) -> list[PossibleDetection]:
    return [d for d in dets if np.all(np.abs(d.centre - pred) <= reach + d.half)]
