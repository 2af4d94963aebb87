"""The schedule searches: the fewest attacked frames that push a track's verdict distance above E.

All three search the same space: schedules of at most K actions ``(step, strategy)`` on distinct steps
among the attackable ones (:mod:`wamival.search.schedule`), each with one strategy of the given set.

``exhaustive``
    Every schedule of 1..K effective actions, depth first in step order, so that each schedule costs one
    tracker replay on top of its prefix's. Exact for this space: its ``min_frames`` is the true minimum
    and ``max_distance_by_frames[m]`` the true maximum over schedules of m attacked frames. The number of
    schedules is sum_m C(n, m) |strategies|^m for n attackable steps: short horizons only.
``beam`` (width B)
    Round m keeps the B best schedules of m frames: it extends each schedule of the beam by one action
    on any step not yet attacked (before or after the others: the schedule is re-applied in step order),
    and adds the consecutive schedules Test(s, m) of every single strategy (the paper's grid cells, so
    the search never misses what the grid finds). Values are compared as the verdict distance, ties
    broken by the earlier schedule.
``greedy``
    The beam of width 1.

A schedule reaching the threshold is recorded under its number of frames; ``min_frames`` is the smallest
number of frames of any schedule found with a verdict distance above E (None when none is found within
K), ``best`` the schedule of that many frames with the largest distance. Greedy and beam search only
evaluate schedules the exhaustive search enumerates too, so with the same perturbations (a shared
:class:`~wamival.search.schedule.PerturbationCache`) they never report fewer frames than it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from wamival.search.schedule import Action, Node, ScheduleEvaluator
from wamival.vocab import SEARCH_METHODS, one_of

__all__ = [
    "EXHAUSTIVE_LIMIT",
    "SearchResult",
    "beam_search",
    "exhaustive_search",
    "run_search",
    "schedule_count",
]

#: The most schedules an exhaustive search takes on (about a minute of replays on this project's 2-core
#: machine at 1-2 ms each, plus the perturbations); beyond it the search refuses and names beam.
EXHAUSTIVE_LIMIT = 50_000


def schedule_count(*, steps: int, max_frames: int, strategies: int) -> int:
    """Schedules of 1..``max_frames`` actions on distinct steps among ``steps``, each with one of
    ``strategies``: sum_m C(steps, m) strategies^m (an upper bound on what exhaustive evaluates, as
    actions that perturb nothing are pruned)."""
    return sum(math.comb(steps, m) * strategies**m for m in range(1, max_frames + 1))


@dataclass
class SearchResult:
    """What a schedule search found for one target.

    Attributes
    ----------
    method : str
    threshold : float
        E: a schedule violates when its verdict distance exceeds it.
    max_frames : int
        K.
    steps : tuple of int
        The attackable steps searched.
    strategies : tuple of str
    min_frames : int or None
        The fewest attacked frames of a schedule found above E; None when none within K.
    best : Node or None
        The schedule of ``min_frames`` frames with the largest distance (None with ``min_frames``).
    best_by_frames : dict of int to Node or None
        For each m in 1..K the schedule of exactly m attacked frames with the largest distance found
        (None when no schedule of m effective frames was found).
    evaluations : int
        Schedules evaluated.
    wall_s : float
    """

    method: str
    threshold: float
    max_frames: int
    steps: tuple[int, ...]
    strategies: tuple[str, ...]
    best_by_frames: dict[int, Node | None] = field(default_factory=dict)
    evaluations: int = 0
    wall_s: float = 0.0

    @property
    def min_frames(self) -> int | None:
        for m in range(1, self.max_frames + 1):
            node = self.best_by_frames.get(m)
            if node is not None and node.value > self.threshold:
                return m
        return None

    @property
    def best(self) -> Node | None:
        m = self.min_frames
        return None if m is None else self.best_by_frames[m]

    def max_distance_by_frames(self) -> dict[int, float | None]:
        return {
            m: None if (n := self.best_by_frames.get(m)) is None else n.value
            for m in range(1, self.max_frames + 1)
        }

    def offer(self, node: Node) -> None:
        """Keep ``node`` when it beats the best schedule of its number of frames."""
        self.evaluations += 1
        m = node.frames
        if not 1 <= m <= self.max_frames:
            return
        current = self.best_by_frames.get(m)
        if current is None or node.value > current.value:
            self.best_by_frames[m] = node


def _check(steps: Sequence[int], strategies: Sequence[str], max_frames: int) -> None:
    if not steps:
        raise ValueError("the search needs at least one attackable step")
    if not strategies:
        raise ValueError("the search needs at least one strategy")
    if max_frames < 1:
        raise ValueError(f"--max-frames must be >= 1, got {max_frames}")
    if max_frames > len(steps):
        raise ValueError(
            f"--max-frames {max_frames} is larger than the {len(steps)} steps left to attack "
            f"(steps {steps[0]}..{steps[-1]}); lower --max-frames or attack from an earlier step"
        )


def exhaustive_search(
    evaluator: ScheduleEvaluator,
    steps: Sequence[int],
    strategies: Sequence[str],
    *,
    max_frames: int,
    threshold: float,
    on_schedule: Callable[[Node], None] | None = None,
) -> SearchResult:
    """Every schedule of 1..``max_frames`` frames (see the module notes); ``on_schedule`` is called
    with each one.

    Raises
    ------
    ValueError
        When there are more than :data:`EXHAUSTIVE_LIMIT` schedules (:func:`schedule_count`).
    """
    _check(steps, strategies, max_frames)
    count = schedule_count(steps=len(steps), max_frames=max_frames, strategies=len(strategies))
    if count > EXHAUSTIVE_LIMIT:
        raise ValueError(
            f"--method exhaustive would enumerate up to {count} schedules ({len(steps)} steps, K = "
            f"{max_frames}, {len(strategies)} strategies; the limit is {EXHAUSTIVE_LIMIT}); use "
            "--method beam, or fewer steps, frames or strategies"
        )
    t0 = time.perf_counter()
    result = SearchResult("exhaustive", float(threshold), int(max_frames), tuple(steps), tuple(strategies))
    order = sorted(steps)

    def visit(node: Node, start: int) -> None:
        if node.frames == max_frames:
            return
        for i in range(start, len(order)):
            seen: set[tuple] = set()
            for name in strategies:
                child = evaluator.extend(node, Action(order[i], name))
                if child is None:
                    continue
                # two strategies perturbing the same windows of this frame make the same schedule
                same = tuple(w.attack for w in child.windows[len(node.windows) :])
                if same in seen:
                    continue
                seen.add(same)
                result.offer(child)
                if on_schedule is not None:
                    on_schedule(child)
                visit(child, i + 1)

    visit(evaluator.root(), 0)
    result.wall_s = time.perf_counter() - t0
    return result


def beam_search(
    evaluator: ScheduleEvaluator,
    steps: Sequence[int],
    strategies: Sequence[str],
    *,
    max_frames: int,
    threshold: float,
    width: int = 4,
    method: str = "beam",
) -> SearchResult:
    """The beam search of width ``width`` (``greedy``: width 1; see the module notes)."""
    _check(steps, strategies, max_frames)
    if width < 1:
        raise ValueError(f"--beam-width must be >= 1, got {width}")
    t0 = time.perf_counter()
    result = SearchResult(method, float(threshold), int(max_frames), tuple(steps), tuple(strategies))
    order = sorted(steps)
    beam: list[Node] = [evaluator.root()]
    for m in range(1, max_frames + 1):
        candidates: dict[tuple[Action, ...], Node] = {}

        def consider(node: Node, into: dict[tuple[Action, ...], Node] = candidates, size: int = m) -> None:
            result.offer(node)
            if node.frames == size:
                into.setdefault(node.actions, node)

        for node in beam:
            taken = set(node.steps)
            for step in order:
                if step in taken:
                    continue
                for name in strategies:
                    consider(evaluator.evaluate((*node.actions, Action(step, name))))
        for name in strategies:
            for first in order:
                run = range(first, first + m)
                if all(s in order for s in run):
                    consider(evaluator.consecutive(first, m, name))
        if not candidates:
            break
        ranked = sorted(candidates.values(), key=lambda n: -n.value)
        beam = ranked[:width]
    result.wall_s = time.perf_counter() - t0
    return result


def run_search(
    evaluator: ScheduleEvaluator,
    steps: Sequence[int],
    strategies: Sequence[str],
    *,
    method: str,
    max_frames: int,
    threshold: float,
    beam_width: int = 4,
) -> SearchResult:
    """The search named ``method`` (``greedy``, ``beam`` or ``exhaustive``)."""
    if method == "exhaustive":
        return exhaustive_search(evaluator, steps, strategies, max_frames=max_frames, threshold=threshold)
    if method == "greedy":
        return beam_search(
            evaluator, steps, strategies, max_frames=max_frames, threshold=threshold, width=1, method="greedy"
        )
    if method == "beam":
        return beam_search(
            evaluator, steps, strategies, max_frames=max_frames, threshold=threshold, width=beam_width
        )
    raise ValueError(f"unknown search method {method!r}; choose {one_of(SEARCH_METHODS)}")
