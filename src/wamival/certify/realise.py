"""Undecided runs made violated by real attacks: the enumeration's worst path replayed, then a search.

When the enumeration of :mod:`wamival.certify.lift` finds a tracker path above E that the run's own
attack did not realise, the run is unknown: the path is an over-approximation (the window bounds say a
candidate *may* be promoted, an N_lp peak *may* move anywhere near its blobs) and may or may not be
reachable. :class:`Realiser` tries to reach it with real perturbations of the run's frames, within the
run's budget:

1. **The worst path, followed** (:class:`EffectAttack` with the path's choices, strategy ``path``): on
   each attacked frame where the path takes a choice, the windows that produce it are attacked through
   the adversary, exactly as the schedule search attacks them. A coast: every detection inside the
   actual tracker's gate is suppressed (N_dr ``not-vehicle``, N_lp ``peak-below``). A candidate taken as
   a direct detection: it is promoted (``vehicle``) where rejected, the kept blobs near it that would
   route it to N_lp are suppressed, and so is every detection the tracker would prefer (nearer in
   Mahalanobis distance). An N_lp peak near a candidate: that window's peak is moved (``peak-move``)
   onto one of its cells near the candidate inside the gate, the member promoted where rejected and the
   preferred detections suppressed. The path's location is the centre of a box of locations; its worst
   point is elsewhere in the box, so the cell is the one with the largest *outlook* (the distance the
   tracker continued on the clean frames reaches from it: a tracker pass per cell, no CNN).
2. **A schedule search over the run's frames** (:func:`wamival.search.methods.beam_search`), when the
   path alone does not reach E. It mixes per frame the path's attack, ``worst-effect`` (every effect
   the attacker may cause inside the gate, the one of the largest outlook attacked), each also in its
   second rank (``path-2``, ``worst-effect-2``), ``miss``, ``decoy`` and ``shift``. An effect attack
   takes the effects in outlook order and attacks the first whose goals the adversary meets.

Whatever is found is replayed as any attack is (the perturbed uint8 windows through the CNNs, the
detections recomputed, the tracker resumed: :class:`wamival.search.schedule.ScheduleEvaluator`), and
only the replayed distance counts: a run becomes violated when that distance exceeds E. A path that no
attack realises is never counted. Every run gets a fresh adversary (its engine seeded as the
configuration says), so a verdict does not depend on which runs came before it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from wamival.certify.lift import Choice
from wamival.config import Config
from wamival.detect.refine import heatmap_peaks, large_blobs
from wamival.search.methods import beam_search
from wamival.search.schedule import Action, Node, PerturbationCache, ScheduleEvaluator
from wamival.track.kalman import mahalanobis_many, measurement_model, update
from wamival.track.tracker import advance
from wamival.types import Detection, FrameDetections, FrameRecord, TrackStep
from wamival.validate.adversary import Adversary, Strategy, WindowAttack, make_strategy
from wamival.validate.replay import ReplayCache

__all__ = ["EFFECT_RANKS", "Effect", "EffectAttack", "REALISE_STRATEGIES", "Realisation", "Realiser"]

#: Mahalanobis distance beyond the gate within which a peak is still suppressed, and inside it where a
#: peak is made (an attack moves the value-weighted centroid of a peak's neighbourhood by a fraction of a
#: cell).
PEAK_SLACK = 0.25
#: The search's strategies beside the effect attacks (``hijack`` needs a neighbour's ground truth, which
#: a replay cache does not hold).
REALISE_STRATEGIES: tuple[str, ...] = ("miss", "decoy", "shift")
#: The effect attacks ``path`` and ``worst-effect`` come in this many ranks: ``path-2`` attacks the
#: second effect the adversary can make, by outlook.
EFFECT_RANKS = 2


def _neighbourhood(cell: int, g: int) -> set[int]:
    r, c = divmod(cell, g)
    return {(r + dr) * g + c + dc for dr in (-1, 0, 1) for dc in (-1, 0, 1)
            if 0 <= r + dr < g and 0 <= c + dc < g}


def _peaks(record: FrameRecord, config: Config) -> list[tuple[int, int, np.ndarray]]:
    """Every clean heat-map peak above delta_lp of the frame's N_lp windows: (window, cell, location)."""
    g = config.cnn.lp_output
    size = config.cnn.lp_window / g
    out = []
    for w, origin in enumerate(record.lp.origins):
        flat, offsets = heatmap_peaks(record.lp_heatmaps[w], config.refine.lp_threshold)
        for p, off in zip(flat, offsets, strict=True):
            r, c = divmod(int(p), g)
            out.append((w, int(p), np.array([origin[0] + size * (c + off[0]) + (size - 1) / 2,
                                              origin[1] + size * (r + off[1]) + (size - 1) / 2])))
    return out


@dataclass(frozen=True)
class Effect:
    """What an attack of one frame makes the tracker take: ``coast``, ``candidate`` ``index`` as a
    direct detection, or a peak of N_lp window ``index`` in cell ``cell`` near candidate ``member``;
    ``xy`` is where that detection lies (None when coasting)."""

    kind: str
    index: int = -1
    member: int = -1
    cell: int = -1
    xy: tuple[float, float] | None = None


class EffectAttack(Strategy):
    """Attack a frame so that the tracker takes one chosen :class:`Effect` (see the module notes).

    Where ``choices`` names a frame's choice, the effects are the ones of that choice (an N_lp choice:
    every cell of its window near its member that the actual tracker's gate accepts); otherwise (the
    ``worst-effect`` strategy, ``choices`` None) every effect the attacker may cause inside the gate.
    They are ranked by *outlook*: the largest distance to the clean track of the tracker continued from
    this frame on the clean detections, its update here taking the effect's detection (a tracker pass per
    effect, no CNN). With ``perturbations``, an effect counts only when the adversary meets every goal
    its attacks name (searched through that cache, so the schedule's own search of them is a cache hit),
    trying at most ``tries`` effects in outlook order; the one of rank ``rank`` among those is attacked.

    Parameters
    ----------
    cache : ReplayCache
        The clean detections and track of ``target`` (the outlook's).
    target : int
    choices : mapping of int to Choice, optional
        Frame -> the path's choice there (:class:`wamival.certify.lift.Choice`); frames without one are
        left alone.
    rank : int
        0: the best effect, 1: the second, ...
    perturbations : PerturbationCache, optional
    tries : int
    """

    def __init__(self, cache: ReplayCache, target: int, choices: Mapping[int, Choice] | None = None, *,
                 rank: int = 0, perturbations: PerturbationCache | None = None, tries: int = 6) -> None:
        self.cache, self.target, self.rank = cache, int(target), int(rank)
        self.perturbations, self.tries = perturbations, int(tries)
        self.choices = None if choices is None else {int(f): c for f, c in choices.items()}
        self.name = ("worst-effect" if choices is None else "path") + (f"-{rank + 1}" if rank else "")

    def choose(self, record: FrameRecord, step: TrackStep, *, config: Config) -> list[WindowAttack]:
        effects = self.effects(record, step, config=config)
        if len(effects) <= self.rank:
            return []
        h, r = measurement_model(config.track.sigma_r)
        keys = []
        for e in effects:
            z = None if e.xy is None else np.asarray(e.xy, np.float64)
            gate = 0.0 if z is None else float(
                mahalanobis_many(step.predicted_mean, step.predicted_covariance, z[None], H=h, R=r)[0])
            # the largest outlook first; among equal ones the effect deepest inside the gate
            keys.append((-round(self.outlook(step, z, config=config), 3), gate))
        order = sorted(range(len(effects)), key=keys.__getitem__)
        if self.perturbations is None:
            return self.attacks(record, step, effects[order[self.rank]], config=config)
        feasible = 0
        for i in order[: self.tries]:
            attacks = self.attacks(record, step, effects[i], config=config)
            if all(self._met(record, a) for a in attacks):
                if feasible == self.rank:
                    return attacks
                feasible += 1
        return []

    def _met(self, record: FrameRecord, attack: WindowAttack) -> bool:
        """The adversary meets ``attack``'s goal within the budget (searched once, through the cache)."""
        assert self.perturbations is not None
        source = record.dr_windows if attack.net == "dr" else record.lp_windows
        window, _ = self.perturbations.perturb(record.frame, attack, source[attack.index])
        return window is not None

    # -- the effects and their outlook -----------------------------------------------------------
    def effects(self, record: FrameRecord, step: TrackStep, *, config: Config) -> list[Effect]:
        """The effects considered on ``record``'s frame (see the class notes)."""
        if self.choices is not None:
            choice = self.choices.get(record.frame)
            if choice is None or choice.kind == "detection":
                return []
            if choice.kind == "coast":
                return [Effect("coast")]
            if choice.kind == "candidate":
                return [self._candidate(record, choice.index)]
            return self._cells(record, step, choice.index, choice.member, config=config)
        h, r = measurement_model(config.track.sigma_r)
        xy = record.candidates.xy.astype(np.float64)
        out = [Effect("coast")]
        if len(xy):
            inside = mahalanobis_many(step.predicted_mean, step.predicted_covariance, xy, H=h, R=r) \
                <= config.track.gate
            large = large_blobs(record.candidates, config=config.refine)
            out += [self._candidate(record, int(i)) for i in np.flatnonzero(inside & ~large)]
        for w, members in enumerate(record.lp.members):
            for m in members:
                out += self._cells(record, step, w, int(m), config=config)
        return out

    @staticmethod
    def _candidate(record: FrameRecord, i: int) -> Effect:
        x, y = (float(v) for v in record.candidates.xy[i])
        return Effect("candidate", i, xy=(x, y))

    @staticmethod
    def _cells(record: FrameRecord, step: TrackStep, w: int, m: int, *, config: Config) -> list[Effect]:
        """The cells of N_lp window ``w`` whose centre is inside the actual gate and near member ``m``'s
        box (a peak off every blob is no detection)."""
        g = config.cnn.lp_output
        size = config.cnn.lp_window / g
        origin = record.lp.origins[w].astype(np.float64)
        rr, cc = np.divmod(np.arange(g * g), g)
        centres = np.stack([origin[0] + size * cc + (size - 1) / 2,
                            origin[1] + size * rr + (size - 1) / 2], axis=1)
        h, r = measurement_model(config.track.sigma_r)
        # inside by a margin: the value-weighted centroid of a peak moves it by a fraction of a cell
        inside = mahalanobis_many(step.predicted_mean, step.predicted_covariance, centres, H=h, R=r) \
            <= config.track.gate - PEAK_SLACK
        x0, y0, bw, bh = (float(v) for v in record.candidates.bbox[m])
        dx = np.maximum(np.maximum(x0 - centres[:, 0], centres[:, 0] - (x0 + bw - 1)), 0)
        dy = np.maximum(np.maximum(y0 - centres[:, 1], centres[:, 1] - (y0 + bh - 1)), 0)
        near = np.hypot(dx, dy) <= config.refine.peak_margin_px - size / 2
        return [Effect("lp", w, m, int(q), (float(centres[q, 0]), float(centres[q, 1])))
                for q in np.flatnonzero(inside & near)]

    def outlook(self, step: TrackStep, z: np.ndarray | None, *, config: Config) -> float:
        """The largest distance to the clean track from ``step``'s frame on when the update there takes
        ``z`` (None: coasts) and every later frame its clean detections, except the later frames the
        path names: there the path's choice alone (no detection for a coast, one at the choice's
        location otherwise)."""
        tc = config.track
        h, r = measurement_model(tc.sigma_r)
        mean, cov = step.predicted_mean, step.predicted_covariance
        if z is not None:
            mean, cov = update(mean, cov, z, H=h, R=r)
        cur = dataclasses.replace(step, mean=mean, covariance=cov, coasted=z is None,
                                  halted=bool(np.trace(cov) > tc.trace_limit))
        clean = {st.frame: st.mean[:2] for st in self.cache.track(self.target).steps}
        worst = 0.0
        for frame in sorted(f for f in clean if f >= step.frame):
            if cur.frame < frame and not cur.halted and frame in self.cache.detections:
                cur = advance(cur, self._later(frame), tc)
            worst = max(worst, float(np.hypot(*(cur.mean[:2] - clean[frame]))))
        return worst

    def _later(self, frame: int) -> FrameDetections:
        """A later frame's detections in the outlook: the clean ones, or the path's choice there."""
        fd = self.cache.detections[frame]
        choice = None if self.choices is None else self.choices.get(frame)
        if choice is None or choice.kind == "detection":
            return fd
        dets = () if choice.xy is None else (Detection(choice.xy[0], choice.xy[1], 1.0, "direct", 0),)
        return FrameDetections(frame, dets, fd.cur_from_prev, fd.flags)

    # -- the window attacks that make an effect --------------------------------------------------
    @staticmethod
    def attacks(record: FrameRecord, step: TrackStep, effect: Effect, *,
                config: Config) -> list[WindowAttack]:
        """The window attacks that make the tracker take ``effect``: its detection made to appear, and
        every detection the tracker would prefer (inside the gate and nearer) suppressed."""
        refine, g = config.refine, config.cnn.lp_output
        dets = record.detections.detections
        h, r = measurement_model(config.track.sigma_r)
        mean, cov = step.predicted_mean, step.predicted_covariance
        kept = record.dr_prob >= refine.dr_threshold
        dr_goals: dict[int, str] = {}
        wanted = np.inf
        if effect.kind == "candidate":
            i = effect.index
            if not kept[i]:
                dr_goals[i] = "vehicle"
            xy = record.candidates.xy
            for j in np.flatnonzero(np.hypot(*(xy - xy[i]).T) <= refine.near_distance_px):
                if j != i and kept[j]:  # a kept blob near it would route it to N_lp
                    dr_goals[int(j)] = "not-vehicle"
        elif effect.kind == "lp" and not kept[effect.member]:
            dr_goals[effect.member] = "vehicle"
        if effect.xy is not None:
            wanted = float(mahalanobis_many(mean, cov, np.asarray([effect.xy], np.float64), H=h, R=r)[0])
        gate = config.track.gate
        for d in dets:
            if d.source != "direct" or (effect.kind == "candidate" and d.candidate == effect.index):
                continue
            m_d = float(mahalanobis_many(mean, cov, np.array([[d.x, d.y]]), H=h, R=r)[0])
            if m_d <= gate and m_d < wanted:
                dr_goals.setdefault(d.candidate, "not-vehicle")
        # every heat-map peak the tracker would prefer, in any window: a detection merged away by the
        # dedupe of overlapping windows takes its place when only the one kept is suppressed
        lp_cells: dict[int, set[int]] = {}
        for w, cell, at in _peaks(record, config):
            m_p = float(mahalanobis_many(mean, cov, at[None], H=h, R=r)[0])
            if m_p <= gate + PEAK_SLACK and m_p < wanted:
                lp_cells.setdefault(w, set()).update(_neighbourhood(cell, g))
        attacks = [WindowAttack("dr", i, goal) for i, goal in sorted(dr_goals.items())]
        if effect.kind == "lp":
            w, cell = effect.index, effect.cell
            cells = lp_cells.pop(w, set()) - _neighbourhood(cell, g)
            attacks.append(WindowAttack("lp", w, "peak-move", tuple(sorted(cells)), cell))
        attacks += [WindowAttack("lp", w, "peak-below", tuple(sorted(c)))
                    for w, c in sorted(lp_cells.items())]
        return attacks


@dataclass(frozen=True)
class Realisation:
    """The strongest real attack found on an undecided run's frames.

    Attributes
    ----------
    node : Node
        The replayed schedule (its windows, perturbation and attacked track).
    route : str
        ``"worst path"`` (the path followed on every frame) or ``"search"``.
    """

    node: Node
    route: str

    @property
    def value(self) -> float:
        return self.node.value

    def to_dict(self) -> dict[str, Any]:
        return {"distance": self.node.value, "route": self.route, "steps": list(self.node.steps),
                "strategies": [a.strategy for a in self.node.actions],
                "schedule": [w.to_dict() for w in self.node.windows]}


class Realiser:
    """Real attacks on an undecided run's frames (see the module notes).

    Parameters
    ----------
    cache : ReplayCache
    models : DetectorModels
    config : Config
    wrappers : dict, optional
        Shared model wrappers (as :class:`~wamival.validate.adversary.Adversary` takes them).
    beam_width : int
        The search's beam (0: follow the worst path only).
    """

    def __init__(self, cache: ReplayCache, models: Any, config: Config, *, wrappers: dict | None = None,
                 beam_width: int = 4) -> None:
        self.cache, self.models, self.config = cache, models, config
        self.wrappers = {} if wrappers is None else wrappers
        self.beam_width = int(beam_width)

    def realise(self, *, target: int, steps: Sequence[int], norm: str, attack_budget: float,
                choices: Sequence[Choice], threshold: float, distance: str,
                same_location_px: float) -> Realisation | None:
        """The strongest attack found on ``steps`` of ``target``'s track: the path of ``choices``
        followed first; the search only when that stays at or below ``threshold``. None when nothing
        perturbed anything."""
        adversary = Adversary(self.models, self.config, norm, float(attack_budget), wrappers=self.wrappers)
        path = {c.frame: c for c in choices}
        perturbations = PerturbationCache(adversary)
        strategies: dict[str, Strategy] = {}
        for rank in range(EFFECT_RANKS):
            for attack in (EffectAttack(self.cache, target, path, rank=rank, perturbations=perturbations),
                           EffectAttack(self.cache, target, rank=rank, perturbations=perturbations)):
                strategies[attack.name] = attack
        for name in REALISE_STRATEGIES:
            strategies[name] = make_strategy(name)
        evaluator = ScheduleEvaluator(self.cache, target, strategies, perturbations, distance,
                                      same_location_px)
        best: Realisation | None = None
        if choices:
            node = evaluator.evaluate(Action(st, "path") for st in steps)
            if node.frames:
                best = Realisation(node, "worst path")
        if (best is None or best.value <= threshold) and self.beam_width > 0:
            result = beam_search(evaluator, list(steps), list(strategies), max_frames=len(steps),
                                 threshold=threshold, width=self.beam_width)
            found = [n for n in result.best_by_frames.values() if n is not None]
            if found:
                node = max(found, key=lambda n: n.value)
                if best is None or node.value > best.value:
                    best = Realisation(node, "search")
        return best
