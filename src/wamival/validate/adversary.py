"""The adversary: which CNN input windows of one frame to perturb, towards what goal, and the perturbation.

A :class:`Strategy` looks at one frame's clean record and the tracker's step there (its prediction and
the detection it associates) and names the windows to attack, each with an :class:`OutputGoal` on the
network's output. The DNN test generator's engines (:mod:`wamival.dnntest.engines`) then search for a
perturbation of each window within the budget. Strategies see one frame only: choosing the frames is
Test(s, k)'s job (:mod:`wamival.validate.test`), which wraps any strategy.

Strategies
----------
``miss`` (the paper's default)
    The window that produced the associated detection: a direct detection's N_dr window is pushed to
    "not a vehicle" (probability below ``refine.dr_threshold``); a regressed detection's N_lp window is
    pushed so that its heat-map peak and the 8 cells around it fall below delta_lp
    (``refine.lp_threshold``), so no neighbouring cell becomes the new peak.
``decoy``
    The rejected candidate (N_dr probability below the threshold) nearest the tracker's prediction,
    other than the associated one, is pushed to "vehicle", so that a false detection appears where the
    tracker looks.
``shift``
    A regressed detection's N_lp window: the heat map is pushed so that the peak moves
    ``shift_cells`` cells (3 px each) away from the tracker's prediction: the old peak's neighbourhood
    below delta_lp and the new cell above it. Direct detections have no regression to shift: the frame
    is left alone.
``hijack``
    Lead the track onto a chosen neighbouring vehicle and keep it there (:class:`Hijack`, given the
    neighbour's position in every frame). Where the associated detection is already within
    ``validate.same_location_px`` of the neighbour the frame is left alone (the track is held). Else,
    when the associated detection is regressed and the neighbour lies in the same N_lp window (the
    merged blobs of vehicles close together), its peak is moved onto the neighbour's cell
    (``peak-move``); otherwise the associated detection is suppressed as under ``miss`` and the
    rejected candidate inside the tracker's gate nearest the neighbour (and nearer to it than the
    prediction) is pushed to "vehicle" as a lure. A frame with neither leaves the track coasting, so
    its gate grows towards the neighbour.

Budget and quantisation
-----------------------
The attack budget epsilon_0 (``validate.attack_budget``) is in the CNNs' normalised input space,
``window / 255`` in [0, 1]: L_inf and L_2 in those units, L_0 as the fraction of the window's elements
that may change (in (0, 1]; the engine gets ``max(1, floor(attack_budget * elements))`` elements), so
one budget is meaningful under every norm and the reported ``l0`` is that fraction too. The engine
returns a float window; it is re-quantised to uint8 grey levels (what an attacker of the 8-bit imagery
can write) by rounding, then projected back into the budget (L_inf: clipped to
``floor(255 * attack_budget)`` levels; L_2: rounded towards the clean value when rounding left the
ball). The goal is checked again on the quantised window
and the search repeated once with a larger margin when rounding undid it. The replay runs the CNNs on
the quantised windows, so what is measured is what the uint8 input does; the norms reported are those
of the quantised perturbation.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import torch

from wamival.config import Config
from wamival.detect.models import DetectorModels
from wamival.dnntest.coverage import Acts, Condition, Criterion, Requirement, make_criterion
from wamival.dnntest.engines import make_engine
from wamival.dnntest.engines.base import Engine, distance
from wamival.dnntest.model import ModelWrapper
from wamival.types import FrameRecord, TrackStep
from wamival.vocab import ADVERSARY_CRITERIA, SEARCH_STRATEGIES, auto_engine, engine_norms, one_of

__all__ = [
    "Adversary",
    "Decoy",
    "engine_for",
    "Hijack",
    "make_strategy",
    "Miss",
    "OutputGoal",
    "perturbation_norms",
    "Shift",
    "Strategy",
    "WindowAttack",
]


def _logit(p: float) -> float:
    return float(np.log(p / (1.0 - p)))


class OutputGoal(Criterion):
    """One test condition, ``goal``: bounds on output logits, ``low < logit <= high`` per unit.

    A criterion of the DNN test generator's interface, so every engine can search for it: gradient
    engines descend the surrogate loss of its requirements, the LP engine encodes them as constraints.

    Parameters
    ----------
    wrapper : ModelWrapper
    units : ndarray of shape (U,), int
        Output units (flat indices of the last layer).
    low, high : ndarray of shape (U,), float
        Bounds on their values (logits); infinite for none.
    difference : tuple of (int, int, float, str), optional
        Instead of per-unit bounds in :meth:`satisfied`: ``(a, b, c, sense)`` checks
        ``logit[a] - logit[b] <= c`` (sense ``"le"``) or ``>= c`` (``"ge"``), the exact two-class goal;
        the per-unit bounds are then a sufficient linear form of it for the engines.
    """

    name = "goal"
    pairwise = False

    def __init__(self, wrapper: ModelWrapper, units: np.ndarray, low: np.ndarray, high: np.ndarray,
                 difference: tuple[int, int, float, str] | None = None) -> None:
        super().__init__(wrapper, "neuron")
        self.out_layer = wrapper.layers[-1].name
        self.units = np.asarray(units, np.int64)
        self.low = np.asarray(low, np.float64)
        self.high = np.asarray(high, np.float64)
        self.difference = difference
        self._set_conditions([Condition("goal", self.name, self.out_layer, -1)])

    def _out(self, acts: Acts) -> np.ndarray:
        out = acts[self.out_layer]
        return out.detach().double().reshape(out.shape[0], -1).numpy()

    def satisfied(self, cond: Condition, acts: Acts, reference: Acts | None = None) -> np.ndarray:
        out = self._out(acts)
        if self.difference is not None:
            a, b, c, sense = self.difference
            d = out[:, a] - out[:, b]
            return d <= c if sense == "le" else d >= c
        v = out[:, self.units]
        return np.all((v > self.low) & (v <= self.high), axis=1)

    def covered_by(self, acts: Acts, reference: Acts | None = None) -> set[str]:
        return {"goal"} if self.satisfied(self._conditions[0], acts).any() else set()

    def requirements(self, cond: Condition, reference: Acts | None = None) -> list[Requirement]:
        return [Requirement(self.out_layer, self.units, self.low, self.high)]


@dataclass(frozen=True)
class WindowAttack:
    """One window a strategy chose, and the goal its output must reach.

    Attributes
    ----------
    net : {"dr", "lp"}
        N_dr (``index`` is a candidate) or N_lp (``index`` is an N_lp window of the frame).
    index : int
    goal : str
        ``not-vehicle``, ``vehicle``, ``peak-below`` or ``peak-move``.
    cells : tuple of int
        N_lp: the flat heat-map cells to push below delta_lp.
    new_cell : int
        N_lp ``peak-move``: the cell to push above delta_lp (-1 otherwise).
    """

    net: str
    index: int
    goal: str
    cells: tuple[int, ...] = ()
    new_cell: int = -1


class Strategy(ABC):
    """Decide which windows of one frame to attack (the one verb: :meth:`choose`)."""

    name: str = ""

    @abstractmethod
    def choose(self, record: FrameRecord, step: TrackStep, *, config: Config) -> list[WindowAttack]:
        """The windows to attack in ``record``'s frame.

        Parameters
        ----------
        record : FrameRecord
            The frame's clean record.
        step : TrackStep
            The tracker's step in that frame on the clean detections (its prediction and association).
        config : Config
        """


def _neighbourhood(cell: int, g: int, exclude_near: int | None = None) -> tuple[int, ...]:
    r, c = divmod(cell, g)
    out = []
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            rr, cc = r + dr, c + dc
            if not (0 <= rr < g and 0 <= cc < g):
                continue
            if exclude_near is not None:
                er, ec = divmod(exclude_near, g)
                if max(abs(rr - er), abs(cc - ec)) <= 1:
                    continue
            out.append(rr * g + cc)
    return tuple(out)


def _associated(record: FrameRecord, step: TrackStep):  # -> Detection | None
    if step.detection_index is None or step.detection_index >= len(record.detections.detections):
        return None
    return record.detections.detections[step.detection_index]


class Miss(Strategy):
    """Make the associated detection disappear (see the module notes)."""

    name = "miss"

    def choose(self, record: FrameRecord, step: TrackStep, *, config: Config) -> list[WindowAttack]:
        d = _associated(record, step)
        if d is None:
            return []
        if d.source == "direct":
            return [WindowAttack("dr", d.candidate, "not-vehicle")]
        return [WindowAttack("lp", d.window, "peak-below", _neighbourhood(d.peak, config.cnn.lp_output))]


class Decoy(Strategy):
    """Make the rejected candidate nearest the prediction a detection (see the module notes)."""

    name = "decoy"

    def choose(self, record: FrameRecord, step: TrackStep, *, config: Config) -> list[WindowAttack]:
        if len(record.candidates) == 0:
            return []
        rejected = record.dr_prob < config.refine.dr_threshold
        d = _associated(record, step)
        if d is not None:
            rejected[d.candidate] = False
        idx = np.flatnonzero(rejected)
        if idx.size == 0:
            return []
        dist = np.hypot(*(record.candidates.xy[idx] - step.predicted_mean[:2]).T)
        return [WindowAttack("dr", int(idx[int(np.argmin(dist))]), "vehicle")]


class Shift(Strategy):
    """Move the associated regressed detection's heat-map peak (see the module notes)."""

    name = "shift"

    def __init__(self, shift_cells: int = 2) -> None:
        if shift_cells < 2:
            raise ValueError(f"shift_cells must be >= 2 (a move of one cell stays in the peak's own "
                             f"neighbourhood), got {shift_cells}")
        self.shift_cells = int(shift_cells)

    def choose(self, record: FrameRecord, step: TrackStep, *, config: Config) -> list[WindowAttack]:
        d = _associated(record, step)
        if d is None or d.source != "regressed":
            return []
        g = config.cnn.lp_output
        r, c = divmod(d.peak, g)
        away = np.array([d.x, d.y]) - step.predicted_mean[:2]
        norm = float(np.hypot(*away))
        direction = away / norm if norm > 1e-9 else np.array([1.0, 0.0])
        nc = int(np.clip(round(c + self.shift_cells * direction[0]), 0, g - 1))
        nr = int(np.clip(round(r + self.shift_cells * direction[1]), 0, g - 1))
        new = nr * g + nc
        if max(abs(nr - r), abs(nc - c)) <= 1:
            return []
        return [WindowAttack("lp", d.window, "peak-move", _neighbourhood(d.peak, g, exclude_near=new), new)]


class Hijack(Strategy):
    """Lead the track onto a neighbouring vehicle and keep it there (see the module notes).

    Parameters
    ----------
    neighbour_xy : mapping of int to ndarray of shape (2,)
        Frame -> the neighbour's position (x, y) in pixels of that frame (its ground truth, or its
        clean track); frames without an entry are left alone.
    hold_px : float, optional
        The track holds the neighbour when its associated detection lies within this many pixels of it
        (default ``validate.same_location_px``).
    """

    name = "hijack"

    def __init__(self, neighbour_xy: Mapping[int, np.ndarray], *, hold_px: float | None = None) -> None:
        self.neighbour_xy = {int(f): np.asarray(xy, np.float64).reshape(2) for f, xy in neighbour_xy.items()}
        if hold_px is not None and not hold_px > 0:
            raise ValueError(f"hijack: hold_px must be > 0 pixels, got {hold_px}")
        self.hold_px = hold_px

    def choose(self, record: FrameRecord, step: TrackStep, *, config: Config) -> list[WindowAttack]:
        target = self.neighbour_xy.get(record.frame)
        if target is None:
            return []
        hold = config.validate.same_location_px if self.hold_px is None else self.hold_px
        d = _associated(record, step)
        if d is not None and float(np.hypot(d.x - target[0], d.y - target[1])) <= hold:
            return []
        if d is not None and d.source == "regressed":
            move = self._peak_onto(record, d, target, config)
            if move is not None:
                return [move]
        attacks = [] if d is None else Miss().choose(record, step, config=config)
        lure = self._lure(record, step, target, exclude=None if d is None else d.candidate, config=config)
        return attacks + ([] if lure is None else [WindowAttack("dr", lure, "vehicle")])

    @staticmethod
    def _peak_onto(record: FrameRecord, d, target: np.ndarray, config: Config) -> WindowAttack | None:
        """``peak-move`` of the detection's N_lp window onto the neighbour's cell, when the neighbour lies
        in that window at least two cells from the peak and on one of the window's blobs (a peak off every
        blob is no detection: :func:`wamival.detect.refine.detections_from_outputs`)."""
        members = record.lp.members[d.window]
        members = members[record.to_lp[members]]
        boxes = record.candidates.bbox[members].astype(np.float64)
        dx = np.maximum(np.maximum(boxes[:, 0] - target[0], target[0] - (boxes[:, 0] + boxes[:, 2] - 1)), 0)
        dy = np.maximum(np.maximum(boxes[:, 1] - target[1], target[1] - (boxes[:, 1] + boxes[:, 3] - 1)), 0)
        if not members.size or float(np.min(np.hypot(dx, dy))) > config.refine.peak_margin_px:
            return None
        g = config.cnn.lp_output
        cell = config.cnn.lp_window / g
        origin = record.lp.origins[d.window].astype(np.float64)
        c, r = np.floor((target - origin) / cell).astype(int)
        if not (0 <= r < g and 0 <= c < g):
            return None
        pr, pc = divmod(d.peak, g)
        if max(abs(r - pr), abs(c - pc)) <= 1:
            return None
        new = int(r * g + c)
        return WindowAttack("lp", d.window, "peak-move", _neighbourhood(d.peak, g, exclude_near=new), new)

    @staticmethod
    def _lure(record: FrameRecord, step: TrackStep, target: np.ndarray, *, exclude: int | None,
              config: Config) -> int | None:
        """The rejected candidate inside the gate nearest ``target`` and nearer to it than the prediction."""
        from wamival.track.kalman import mahalanobis_many, measurement_model

        if len(record.candidates) == 0:
            return None
        rejected = record.dr_prob < config.refine.dr_threshold
        if exclude is not None:
            rejected[exclude] = False
        idx = np.flatnonzero(rejected)
        if idx.size == 0:
            return None
        xy = record.candidates.xy[idx].astype(np.float64)
        h, r = measurement_model(config.track.sigma_r)
        inside = mahalanobis_many(step.predicted_mean, step.predicted_covariance, xy, H=h, R=r) \
            <= config.track.gate
        to_target = np.hypot(*(xy - target).T)
        closer = to_target < float(np.hypot(*(step.predicted_mean[:2] - target)))
        ok = np.flatnonzero(inside & closer)
        if ok.size == 0:
            return None
        return int(idx[ok[int(np.argmin(to_target[ok]))]])


def make_strategy(name: str, *, neighbour_xy: Mapping[int, np.ndarray] | None = None) -> Strategy:
    """A strategy by name: ``miss``, ``decoy``, ``shift``, or ``hijack`` (which needs ``neighbour_xy``:
    frame -> the neighbour's position, see :class:`Hijack`)."""
    if name == "hijack":
        if neighbour_xy is None:
            raise ValueError("the hijack strategy needs a neighbouring vehicle to lead the track onto; it "
                             "runs in `wamival search` (--neighbour ID, or the nearest vehicle by default) "
                             'and in campaigns with mode = "search"')
        return Hijack(neighbour_xy)
    strategies: dict[str, type[Strategy]] = {cls.name: cls for cls in (Miss, Decoy, Shift)}
    if name not in strategies:
        raise ValueError(f"unknown strategy {name!r}; choose {one_of(SEARCH_STRATEGIES)}")
    return strategies[name]()


def engine_for(norm: str, engine: str = "auto") -> str:
    """The engine name for a norm (``auto``: gradient for L_inf / L_2, l0 for L_0); checks they fit."""
    name = auto_engine(norm) if engine == "auto" else engine
    supported = engine_norms(name)
    if norm not in supported:
        raise ValueError(f"engine {name} does not search under the {norm} norm (it supports "
                         f"{', '.join(supported)}); pick another engine or engine = \"auto\"")
    return name


@dataclass
class Adversary:
    """The networks wrapped for the test generator, the engine, and the coverage criteria.

    Every setting left out (None) is the configuration's: ``norm``, ``attack_budget``, ``engine`` and
    ``criterion`` from ``config.validate``; ``steps``, ``time_limit``, ``margin`` and ``seed`` from
    ``config.adversary`` (:class:`~wamival.config.AdversaryConfig`). After construction they hold the
    values in use.

    Parameters
    ----------
    models : DetectorModels
    config : Config
    norm : str, optional
        ``linf``, ``l2`` or ``l0``.
    attack_budget : float, optional
        The budget epsilon_0 in the normalised input space (``window / 255``); under L_0 the fraction of
        a window's elements that may change (in (0, 1]).
    engine : str, optional
        ``auto``, ``gradient``, ``lp`` or ``l0``.
    criterion : str, optional
        The coverage criterion measured on the perturbed windows (``nc`` or an MC/DC kind).
    steps : int, optional
        Gradient steps per search.
    time_limit : float, optional
        Seconds per search of the LP engine. Its goals here constrain the output layer, so the LP
        encodes the whole network over the whole window and often does not finish within the limit;
        such a window is left clean with the engine's reason (BENCHMARKS.md gives the figures).
    margin : float, optional
        Logit margin by which the search aims to meet a goal (doubled on the one retry after
        quantisation); the quantised window must meet it by half this margin.
    seed : int, optional
    wrappers : dict of str to ModelWrapper, optional
        ``"dr"`` / ``"lp"`` -> the wrapper of that network of ``models`` (input shape from
        ``config.cnn``), filled on first use. Several adversaries of the same models and configuration
        may share one dict so the networks are wrapped once (a campaign worker does). The wrappers are
        read-only during a search; the engine, with its random state, is each adversary's own.
    """

    models: DetectorModels
    config: Config
    norm: str | None = None
    attack_budget: float | None = None
    engine: str | None = None
    criterion: str | None = None
    steps: int | None = None
    time_limit: float | None = None
    margin: float | None = None
    seed: int | None = None
    wrappers: dict[str, ModelWrapper] = field(default_factory=dict, repr=False, compare=False)
    _criteria: dict[str, Criterion] = field(default_factory=dict, init=False, repr=False)
    _engine: Engine | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        v, a = self.config.validate, self.config.adversary
        self.norm = v.norm if self.norm is None else self.norm
        self.attack_budget = float(v.attack_budget if self.attack_budget is None else self.attack_budget)
        self.engine = v.engine if self.engine is None else self.engine
        self.criterion = v.criterion if self.criterion is None else self.criterion
        self.steps = a.steps if self.steps is None else self.steps
        self.time_limit = a.time_limit_s if self.time_limit is None else self.time_limit
        self.margin = a.margin if self.margin is None else self.margin
        self.seed = a.seed if self.seed is None else self.seed
        if not self.attack_budget > 0:
            raise ValueError(f"attack budget must be > 0, got {self.attack_budget}")
        if self.norm == "l0" and self.attack_budget > 1:
            raise ValueError(f"under l0 the attack budget is the fraction of a window's elements that may "
                             f"change and must be <= 1, got {self.attack_budget}")
        if self.criterion not in ADVERSARY_CRITERIA:
            raise ValueError(f"coverage criterion must be one of {', '.join(ADVERSARY_CRITERIA)}, "
                             f"got {self.criterion!r}")
        self._engine = make_engine(engine_for(self.norm, self.engine), seed=self.seed, steps=self.steps,
                                   time_limit=self.time_limit)

    @property
    def engine_name(self) -> str:
        """The engine searching the perturbations (``gradient``, ``lp`` or ``l0``)."""
        return self._engine.name

    def wrapper(self, net: str) -> ModelWrapper:
        if net not in self.wrappers:
            cnn = self.config.cnn
            model = self.models.dr if net == "dr" else self.models.lp
            size = cnn.dr_window if net == "dr" else cnn.lp_window
            self.wrappers[net] = ModelWrapper(model, input_shape=(cnn.n_previous + 1, size, size),
                                              input_range=(0.0, 1.0))
        return self.wrappers[net]

    def coverage_criterion(self, net: str) -> Criterion:
        if net not in self._criteria:
            self._criteria[net] = make_criterion(self.criterion, self.wrapper(net), seed=self.seed)
        return self._criteria[net]

    def goal(self, attack: WindowAttack, clean: np.ndarray, margin: float) -> OutputGoal:
        """The output goal of ``attack`` for the clean window (N + 1, S, S) in [0, 1]."""
        wrapper = self.wrapper(attack.net)
        ref = wrapper.activations(torch.from_numpy(clean[None].astype(np.float32)))
        logits = ref[wrapper.layers[-1].name].double().reshape(-1).numpy()
        inf = np.inf
        if attack.net == "dr":
            c = _logit(self.config.refine.dr_threshold)
            mid = (logits[0] + logits[1]) / 2
            if attack.goal == "not-vehicle":
                return OutputGoal(wrapper, np.array([1, 0]), np.array([-inf, mid - c / 2 + margin]),
                                  np.array([mid + c / 2 - margin, inf]), (1, 0, c - margin, "le"))
            return OutputGoal(wrapper, np.array([1, 0]), np.array([mid + c / 2 + margin, -inf]),
                              np.array([inf, mid - c / 2 - margin]), (1, 0, c + margin, "ge"))
        t = _logit(self.config.refine.lp_threshold)
        units = list(attack.cells)
        low = [-inf] * len(units)
        high = [t - margin] * len(units)
        if attack.goal == "peak-move":
            units.append(attack.new_cell)
            low.append(t + margin)
            high.append(inf)
        return OutputGoal(wrapper, np.array(units), np.array(low), np.array(high))

    def _quantise(self, clean_u8: np.ndarray, candidate: np.ndarray) -> np.ndarray:
        clean = clean_u8.astype(np.float64)
        delta = np.rint(candidate.astype(np.float64) * 255.0 - clean)
        if self.norm == "linf":
            levels = np.floor(self.attack_budget * 255.0 + 1e-9)
            delta = np.clip(delta, -levels, levels)
        elif self.norm == "l2" and np.linalg.norm(delta) / 255.0 > self.attack_budget:
            delta = np.trunc(candidate.astype(np.float64) * 255.0 - clean)
        return np.clip(clean + delta, 0, 255).astype(np.uint8)

    def perturb(self, attack: WindowAttack, clean_u8: np.ndarray) -> tuple[np.ndarray | None, str]:
        """Search a perturbation of one uint8 window (N + 1, S, S) for ``attack``.

        Returns
        -------
        window : ndarray of shape (N + 1, S, S), uint8, or None
            The re-quantised perturbed window meeting the goal; None when the engine found none.
        reason : str
            ``"ok"`` or why not.
        """
        clean = clean_u8.astype(np.float32) / 255.0
        reason = ""
        margin = self.margin
        wrapper = self.wrapper(attack.net)
        for _ in range(2):
            goal = self.goal(attack, clean, margin)
            cond = goal.conditions()[0]
            budget = self.attack_budget
            if self.norm == "l0":
                budget = float(max(1, int(np.floor(self.attack_budget * clean.size + 1e-9))))
            result = self._engine.search(wrapper, goal, cond, clean, norm=self.norm, epsilon=budget)
            if result.candidate is None:
                return None, result.reason
            window = self._quantise(clean_u8, result.candidate)
            acts = wrapper.activations(torch.from_numpy(window[None].astype(np.float32) / 255.0))
            # met with half the margin, so float differences between batch sizes cannot undo it
            check = self.goal(attack, clean, self.margin / 2)
            if check.satisfied(check.conditions()[0], acts)[0]:
                return window, "ok"
            reason = "the goal was lost when the perturbation was re-quantised to grey levels"
            margin *= 2
        return None, reason

    def coverage(self, net: str, clean: np.ndarray, perturbed: np.ndarray) -> tuple[set[str], int]:
        """Conditions of the coverage criterion covered by perturbed windows (B, N + 1, S, S) uint8
        (pairwise criteria: each with its clean window as reference), and the criterion's total."""
        crit = self.coverage_criterion(net)
        wrapper = self.wrapper(net)
        acts = wrapper.activations(torch.from_numpy(perturbed.astype(np.float32) / 255.0))
        ref = None
        if crit.pairwise:
            ref = wrapper.activations(torch.from_numpy(clean.astype(np.float32) / 255.0))
        return crit.covered_by(acts, ref), len(crit.conditions())


def perturbation_norms(clean_u8: np.ndarray, perturbed_u8: np.ndarray) -> dict[str, float]:
    """L_inf, L_2 (in ``/255`` units) and L_0 (fraction of the window's elements changed) of one window's
    perturbation."""
    a = clean_u8.astype(np.float64) / 255.0
    b = perturbed_u8.astype(np.float64) / 255.0
    return {"linf": distance(a, b, "linf"), "l2": distance(a, b, "l2"), "l0": distance(a, b, "l0") / a.size}
