"""Attack schedules and their evaluation: which steps of a track to attack, with which strategy each.

A **schedule** is a set of actions ``(step, strategy)`` on distinct steps of one target's track (1-based
steps, as in Test(s, k)); the steps need not be consecutive. It is applied in step order exactly as
Test(s, k) applies its frames (:func:`wamival.validate.test.run_test`): at each attacked step the
tracker is run on the detections attacked so far, the step's strategy sees the frame's clean record and
that tracker step, the adversary perturbs the windows it names, and the frame's detections are
recomputed. The attacked track is the tracker resumed over all attacked frames, and the schedule's
value is its verdict distance to the clean track (``validate.distance``, with the halting rule of
:mod:`wamival.validate.distance`).

An action that perturbs nothing (the tracker coasted or halted there, the strategy found no window,
or the adversary found no perturbation within the budget) is no attack: it is dropped from the
schedule, so the number of frames of a schedule is the number of frames actually perturbed.

Costs: a schedule costs one tracker replay per action (:class:`ScheduleEvaluator` shares the replays of
common prefixes), never a detector pass. Perturbations are cached per (frame, window, goal)
(:class:`PerturbationCache`) and recomputed detections per (frame, set of perturbed windows), so the
searches of :mod:`wamival.search.methods` never run the adversary twice for the same window and goal.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wamival.types import FrameDetections, FrameRecord, Track
from wamival.validate.adversary import Adversary, Strategy, WindowAttack, perturbation_norms
from wamival.validate.distance import TrackDistances, track_distances
from wamival.validate.replay import ReplayCache, replay_frame, resume_target

__all__ = ["Action", "Node", "PerturbationCache", "ScheduledWindow", "ScheduleEvaluator"]


@dataclass(frozen=True, order=True)
class Action:
    """Attack step ``step`` (1-based step of the track) with the strategy named ``strategy``."""

    step: int
    strategy: str


@dataclass(frozen=True)
class ScheduledWindow:
    """One window a schedule perturbs: at which step and frame, which network and window, which goal.

    ``window`` is the candidate index for N_dr, the N_lp window index for N_lp (as in
    :class:`~wamival.validate.adversary.WindowAttack`); ``linf``, ``l2``, ``l0`` are the norms of the
    quantised perturbation; ``cells`` and ``new_cell`` the N_lp goal's heat-map cells (pushed below
    delta_lp, and for ``peak-move`` the one pushed above it; -1 otherwise).
    """

    step: int
    frame: int
    strategy: str
    net: str
    window: int
    goal: str
    linf: float
    l2: float
    l0: float
    cells: tuple[int, ...] = ()
    new_cell: int = -1

    @property
    def attack(self) -> tuple[str, int, str, tuple[int, ...], int]:
        """What identifies the perturbation (two schedules perturbing the same windows are the same)."""
        return self.net, self.window, self.goal, self.cells, self.new_cell

    def to_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "frame": self.frame,
            "net": self.net,
            "window": self.window,
            "goal": self.goal,
            "strategy": self.strategy,
            "linf": self.linf,
            "l2": self.l2,
            "l0": self.l0,
            "new_cell": self.new_cell,
        }


@dataclass(frozen=True, eq=False)
class Node:
    """An evaluated schedule.

    Attributes
    ----------
    actions : tuple of Action
        The effective actions in step order (each perturbed at least one window).
    windows : tuple of ScheduledWindow
        Every window perturbed, in step order.
    detections : dict of int to FrameDetections
        The recomputed detections of the attacked frames (the others are the clean ones).
    perturbed : dict
        ``{frame: {"dr"|"lp": {index: uint8 window}}}``, the perturbation as :func:`~wamival.validate.
        replay.replay` takes it.
    track : Track
        The attacked track (the clean one for the empty schedule).
    distances : TrackDistances
        Its distances to the clean track.
    value : float
        The verdict distance (``distances.value(distance)``).
    """

    actions: tuple[Action, ...]
    windows: tuple[ScheduledWindow, ...]
    detections: dict[int, FrameDetections]
    perturbed: dict[int, dict[str, dict[int, np.ndarray]]]
    track: Track
    distances: TrackDistances
    value: float

    @property
    def frames(self) -> int:
        """Number of attacked frames."""
        return len(self.actions)

    @property
    def steps(self) -> tuple[int, ...]:
        return tuple(a.step for a in self.actions)


class PerturbationCache:
    """The adversary's perturbation of each (frame, window attack), computed once.

    The key is the frame and the whole :class:`~wamival.validate.adversary.WindowAttack` (network,
    window, goal and, for N_lp, the cells), so a window attacked towards the same goal from two
    schedules is searched once; its result (a window, or None and the reason) is the same for both.
    """

    def __init__(self, adversary: Adversary) -> None:
        self.adversary = adversary
        self._results: dict[tuple[int, WindowAttack], tuple[np.ndarray | None, str]] = {}
        self.searches = 0
        self.hits = 0

    def __len__(self) -> int:
        """Number of (frame, window attack) pairs searched."""
        return len(self._results)

    def perturb(self, frame: int, attack: WindowAttack, clean: np.ndarray) -> tuple[np.ndarray | None, str]:
        key = (int(frame), attack)
        if key in self._results:
            self.hits += 1
            return self._results[key]
        self.searches += 1
        result = self.adversary.perturb(attack, clean)
        self._results[key] = result
        return result


@dataclass
class _Counters:
    replays: int = 0
    frame_replays: int = 0


@dataclass
class ScheduleEvaluator:
    """Evaluate schedules of one target over a replay cache (see the module notes).

    Parameters
    ----------
    cache : ReplayCache
    target : int
        Ground-truth vehicle id of the attacked track.
    strategies : mapping of str to Strategy
        The strategies an action may name.
    perturbations : PerturbationCache
        The adversary and its cache (several evaluators, or searches, may share one).
    distance : str
        The verdict distance (``sum``, ``mean``, ``max`` or ``count``).
    same_location_px : float
        Epsilon of the epsilon-count.
    memo_size : int
        How many evaluated schedules :meth:`evaluate` keeps to share prefixes.
    """

    cache: ReplayCache
    target: int
    strategies: Mapping[str, Strategy]
    perturbations: PerturbationCache
    distance: str
    same_location_px: float
    memo_size: int = 4096
    counters: _Counters = field(default_factory=_Counters, init=False)
    _records: dict[int, FrameRecord] = field(default_factory=dict, init=False, repr=False)
    _frame_dets: dict[tuple[int, tuple[WindowAttack, ...]], FrameDetections] = field(
        default_factory=dict, init=False, repr=False
    )
    _memo: OrderedDict[tuple[Action, ...], Node] = field(default_factory=OrderedDict, init=False, repr=False)
    _root: Node | None = field(default=None, init=False, repr=False)

    @property
    def config(self):  # -> Config
        return self.perturbations.adversary.config

    @property
    def clean(self) -> Track:
        return self.cache.track(self.target)

    def record(self, frame: int) -> FrameRecord:
        if frame not in self._records:
            self._records[frame] = self.cache.record(frame)
        return self._records[frame]

    def _node(
        self,
        actions: tuple[Action, ...],
        windows: tuple[ScheduledWindow, ...],
        detections: dict[int, FrameDetections],
        perturbed: dict[int, dict[str, dict[int, np.ndarray]]],
        track: Track,
    ) -> Node:
        clean = self.clean
        d = track_distances(
            clean.xy,
            track.xy if len(track) else track.start_xy.reshape(1, 2),
            same_location_px=self.same_location_px,
            original_halt_step=None if clean.halted_at is None else clean.halted_at + 1,
            attacked_halt_step=None if track.halted_at is None else track.halted_at + 1,
        )
        return Node(actions, windows, detections, perturbed, track, d, d.value(self.distance))

    def root(self) -> Node:
        """The empty schedule: the clean track."""
        if self._root is None:
            self._root = self._node((), (), {}, {}, self.clean)
        return self._root

    def extend(self, node: Node, action: Action) -> Node | None:
        """``node``'s schedule with ``action`` appended (its step after every step of ``node``), or None
        when the action perturbs nothing there (see the module notes)."""
        if node.actions and action.step <= node.actions[-1].step:
            raise ValueError(
                f"extend: step {action.step} is not after the schedule's last step "
                f"{node.actions[-1].step}; use evaluate() for schedules in any order"
            )
        if action.strategy not in self.strategies:
            raise ValueError(
                f"unknown strategy {action.strategy!r} in the schedule; the search has "
                f"{', '.join(self.strategies)}"
            )
        frame = self.cache.frame_of_step(action.step)
        at = [st for st in node.track.steps if st.frame == frame]
        if not at:
            return None  # the attacked track halted or ended before this step
        record = self.record(frame)
        chosen = self.strategies[action.strategy].choose(record, at[0], config=self.config)
        kept: list[WindowAttack] = []
        frame_windows: dict[str, dict[int, np.ndarray]] = {}
        new_windows: list[ScheduledWindow] = []
        for attack in chosen:
            source = record.dr_windows if attack.net == "dr" else record.lp_windows
            clean_w = source[attack.index]
            window, _ = self.perturbations.perturb(frame, attack, clean_w)
            if window is None:
                continue
            kept.append(attack)
            frame_windows.setdefault(attack.net, {})[attack.index] = window
            n = perturbation_norms(clean_w, window)
            new_windows.append(
                ScheduledWindow(
                    action.step,
                    frame,
                    action.strategy,
                    attack.net,
                    attack.index,
                    attack.goal,
                    n["linf"],
                    n["l2"],
                    n["l0"],
                    tuple(attack.cells),
                    attack.new_cell,
                )
            )
        if not kept:
            return None
        key = (frame, tuple(sorted(kept, key=lambda a: (a.net, a.index, a.goal, a.cells, a.new_cell))))
        if key not in self._frame_dets:
            self._frame_dets[key] = replay_frame(
                record, frame_windows, models=self.perturbations.adversary.models, config=self.config
            )
            self.counters.frame_replays += 1
        detections = {**node.detections, frame: self._frame_dets[key]}
        perturbed = {**node.perturbed, frame: frame_windows}
        track = self._replay(
            detections, from_frame=self.cache.frame_of_step((node.actions or (action,))[0].step)
        )
        return self._node(
            (*node.actions, action), (*node.windows, *new_windows), detections, perturbed, track
        )

    def _replay(self, detections: Mapping[int, FrameDetections], *, from_frame: int) -> Track:
        self.counters.replays += 1
        dets = {**self.cache.detections, **detections}
        track, _ = resume_target(self.cache, self.target, dets, from_frame=from_frame, config=self.config)
        return track

    def evaluate(self, actions: Iterable[Action]) -> Node:
        """The schedule of ``actions`` (any order, distinct steps) applied in step order; actions that
        perturb nothing are dropped from the result's ``actions``."""
        todo = tuple(sorted(actions))
        steps = [a.step for a in todo]
        if len(set(steps)) != len(steps):
            raise ValueError(f"a schedule attacks each step at most once, got steps {steps}")
        if todo in self._memo:
            self._memo.move_to_end(todo)
            return self._memo[todo]
        # the longest evaluated prefix
        node, done = self.root(), 0
        for n in range(len(todo) - 1, 0, -1):
            if todo[:n] in self._memo:
                node, done = self._memo[todo[:n]], n
                break
        for i in range(done, len(todo)):
            child = self.extend(node, todo[i])
            node = node if child is None else child
            self._remember(todo[: i + 1], node)
        return node

    def _remember(self, key: tuple[Action, ...], node: Node) -> None:
        self._memo[key] = node
        self._memo.move_to_end(key)
        while len(self._memo) > self.memo_size:
            self._memo.popitem(last=False)

    def consecutive(self, first: int, k: int, strategy: str) -> Node:
        """Test(first, k)'s schedule: steps first .. first+k-1, all with ``strategy``."""
        return self.evaluate(Action(s, strategy) for s in range(first, first + k))
