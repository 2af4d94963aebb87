"""One target's schedule search end to end: its settings, the neighbour of ``hijack``, the result file.

:class:`SearchSpec` holds what a search is asked (target, threshold E, K, strategies, method, the
attackable steps, the neighbour); :func:`check_spec` refuses bad input with one line naming the option;
:func:`search_target` runs it over a replay cache; :func:`result_document` is ``search.json``::

    target                   the ground-truth vehicle id
    min_frames               the fewest attacked frames found above E (null: none within K)
    schedule                 [{step, frame, net, window, goal, strategy, linf, l2, l0}] of that schedule
    max_distance_by_frames   {"1": d_1, ..., "K": d_K}: the largest verdict distance found with exactly m
                             attacked frames (null where no schedule of m frames perturbed anything)
    schedules_by_frames      {"m": {distance, steps, schedule}} for every m
    threshold, distance, method, beam_width, max_frames, strategies, attack_steps, neighbour,
    norm, attack_budget, start_frame, steps, clean_track, attacked_track, evaluations,
    perturbation_searches, replays, wall_s
    config, inputs, models_sha256, wamival_version   what the result depends on (as a campaign's store)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from wamival import __version__
from wamival.search.methods import SearchResult, run_search
from wamival.search.schedule import Node, PerturbationCache, ScheduleEvaluator
from wamival.types import GroundTruth
from wamival.validate.adversary import Adversary, Strategy, make_strategy
from wamival.validate.replay import ReplayCache
from wamival.vocab import DISTANCES, SEARCH_METHODS, SEARCH_STRATEGIES, one_of

__all__ = [
    "SearchSpec",
    "check_spec",
    "choose_neighbour",
    "neighbour_path",
    "parse_strategies",
    "resolve_neighbour",
    "result_document",
    "search_target",
]


@dataclass(frozen=True)
class SearchSpec:
    """What one search is asked.

    Attributes
    ----------
    target : int
        Ground-truth vehicle id of the track.
    threshold : float
        E (in the unit of ``distance``).
    max_frames : int
        K, the most attacked frames.
    strategies : tuple of str
        Strategies an attacked frame may use (:data:`wamival.vocab.SEARCH_STRATEGIES`).
    first_step, last_step : int
        The attackable steps first_step .. last_step (1-based steps of the track).
    method : str
        ``greedy``, ``beam`` or ``exhaustive``.
    beam_width : int
    neighbour : int or None
        The vehicle ``hijack`` leads the track onto (None: the nearest, :func:`choose_neighbour`).
    distance : str
        The verdict distance.
    """

    target: int
    threshold: float
    max_frames: int
    strategies: tuple[str, ...]
    first_step: int
    last_step: int
    method: str = "beam"
    beam_width: int = 4
    neighbour: int | None = None
    distance: str = "max"

    @property
    def steps(self) -> tuple[int, ...]:
        return tuple(range(self.first_step, self.last_step + 1))


def parse_strategies(text: str | Sequence[str], option: str = "--strategies") -> tuple[str, ...]:
    """``miss,decoy`` (or a list) as a tuple of known, distinct strategy names."""
    names = [n.strip() for n in text.split(",")] if isinstance(text, str) else [str(n) for n in text]
    if not names or any(not n for n in names):
        raise ValueError(
            f"{option} must list strategies separated by commas (e.g. miss,hijack), got {text!r}"
        )
    unknown = [n for n in names if n not in SEARCH_STRATEGIES]
    if unknown:
        raise ValueError(
            f"{option}: unknown strategy {unknown[0]!r}; choose among {one_of(SEARCH_STRATEGIES)}"
        )
    if len(set(names)) != len(names):
        raise ValueError(f"{option} lists a strategy twice: {text!r}")
    return tuple(names)


def run_spec(evaluator: ScheduleEvaluator, spec: SearchSpec) -> SearchResult:
    """``spec``'s search (its method, steps, strategies, frame budget, threshold and beam width) run
    on ``evaluator``, under the window or the image threat model alike."""
    return run_search(
        evaluator,
        spec.steps,
        spec.strategies,
        method=spec.method,
        max_frames=spec.max_frames,
        threshold=spec.threshold,
        beam_width=spec.beam_width,
    )


def check_spec(spec: SearchSpec, *, track_steps: int, attack_budget: float) -> None:
    """Refuse bad settings with one line naming the option and the fix (before any work)."""
    if not (math.isfinite(attack_budget) and 0 < attack_budget <= 1):
        raise ValueError(
            f"--epsilon must be in (0, 1] (the attack budget in the CNNs' input units, "
            f"window / 255), got {attack_budget:g}"
        )
    if not (math.isfinite(spec.threshold) and spec.threshold >= 0):
        raise ValueError(f"--threshold (E) must be a finite number >= 0, got {spec.threshold:g}")
    parse_strategies(spec.strategies)
    if spec.method not in SEARCH_METHODS:
        raise ValueError(f"--method must be {one_of(SEARCH_METHODS)}, got {spec.method!r}")
    if spec.distance not in DISTANCES:
        raise ValueError(f"--distance must be {one_of(DISTANCES)}, got {spec.distance!r}")
    if spec.beam_width < 1:
        raise ValueError(f"--beam-width must be >= 1, got {spec.beam_width}")
    if spec.max_frames < 1:
        raise ValueError(f"--max-frames (K) must be >= 1, got {spec.max_frames}")
    if not 1 <= spec.first_step <= track_steps:
        raise ValueError(f"--first-step {spec.first_step} is outside the track's steps 1..{track_steps}")
    if not spec.first_step <= spec.last_step <= track_steps:
        raise ValueError(
            f"the last attackable step {spec.last_step} must lie in {spec.first_step}.."
            f"{track_steps} (the track has --steps {track_steps})"
        )
    left = spec.last_step - spec.first_step + 1
    if spec.max_frames > left:
        raise ValueError(
            f"--max-frames {spec.max_frames} is larger than the {left} steps left to attack (steps "
            f"{spec.first_step}..{spec.last_step} of the {track_steps}-step track); lower "
            "--max-frames or --first-step, or raise --steps"
        )


def check_target(truths: Mapping[int, GroundTruth], target: int, start_frame: int) -> np.ndarray:
    """The target's start point on ``start_frame``; a ``ValueError`` when it is not tracked there."""
    truth = truths.get(start_frame)
    if truth is None:
        raise ValueError(f"--start-frame {start_frame} has no ground truth; pick a frame with ground truth")
    xy = truth.position_of(target)
    if xy is None:
        ids = [int(i) for i in truth.ids[truth.moving]]
        some = ", ".join(str(i) for i in ids[:12]) + (" ..." if len(ids) > 12 else "")
        raise ValueError(
            f"--target-id {target} is not tracked at the start frame {start_frame}: no such vehicle "
            f"there (moving vehicles: {some or 'none'}); pick one of them or another frame"
        )
    return np.asarray(xy, np.float64)


def choose_neighbour(truths: Mapping[int, GroundTruth], target: int, frames: Sequence[int]) -> int | None:
    """The moving vehicle (other than ``target``) that comes closest to it over ``frames``, among those
    present in every one of them with the target and moving on the first (a parked car has no detections
    to hold a track); None when there is none."""
    best, best_d = None, math.inf
    present = [truths[f] for f in frames if f in truths and truths[f].position_of(target) is not None]
    if not present:
        return None
    common = set(present[0].ids[present[0].moving].tolist())
    for t in present[1:]:
        common &= set(t.ids.tolist())
    common.discard(target)
    for vid in sorted(common):
        d = min(float(np.hypot(*(t.position_of(vid) - t.position_of(target)))) for t in present)
        if d < best_d:
            best, best_d = int(vid), d
    return best


def neighbour_path(
    truths: Mapping[int, GroundTruth], neighbour: int, frames: Sequence[int]
) -> dict[int, np.ndarray]:
    """Frame -> the neighbour's ground-truth position, on the frames where it is present."""
    out = {}
    for f in frames:
        truth = truths.get(f)
        xy = None if truth is None else truth.position_of(neighbour)
        if xy is not None:
            out[int(f)] = np.asarray(xy, np.float64)
    return out


def make_strategies(
    names: Sequence[str], neighbour_xy: Mapping[int, np.ndarray] | None
) -> dict[str, Strategy]:
    return {n: make_strategy(n, neighbour_xy=neighbour_xy if n == "hijack" else None) for n in names}


def resolve_neighbour(
    truths: Mapping[int, GroundTruth], spec: SearchSpec, frames: Sequence[int]
) -> tuple[int | None, dict[int, np.ndarray] | None]:
    """The neighbour of ``hijack`` (``spec.neighbour``, or the nearest: :func:`choose_neighbour`) and its
    path over ``frames``; (None, None) when ``spec`` has no hijack."""
    if "hijack" not in spec.strategies:
        return None, None
    neighbour = (
        spec.neighbour if spec.neighbour is not None else choose_neighbour(truths, spec.target, frames)
    )
    if neighbour is None:
        raise ValueError(
            f"hijack: no other moving vehicle is in the scene with target {spec.target} over frames "
            f"{frames[0]}..{frames[-1]}; drop hijack from the strategies"
        )
    if neighbour == spec.target:
        raise ValueError(f"--neighbour {neighbour} is the target itself; name another vehicle")
    path = neighbour_path(truths, neighbour, frames)
    if not path:
        raise ValueError(
            f"--neighbour {neighbour} is in none of frames {frames[0]}..{frames[-1]}; name a "
            "vehicle near the target"
        )
    return neighbour, path


def search_target(
    cache: ReplayCache,
    spec: SearchSpec,
    *,
    adversary: Adversary,
    neighbour_xy: Mapping[int, np.ndarray] | None = None,
    same_location_px: float | None = None,
    perturbations: PerturbationCache | None = None,
) -> tuple[SearchResult, ScheduleEvaluator]:
    """Run ``spec``'s search on ``cache``; ``neighbour_xy`` (frame -> position, see
    :func:`resolve_neighbour`) is the path ``hijack`` leads the track onto. Returns the result and the
    evaluator (its counters and clean track)."""
    config = adversary.config
    same = config.validate.same_location_px if same_location_px is None else same_location_px
    if "hijack" in spec.strategies and not neighbour_xy:
        raise ValueError("hijack needs the neighbour's path (resolve_neighbour)")
    path = neighbour_xy
    evaluator = ScheduleEvaluator(
        cache,
        spec.target,
        make_strategies(spec.strategies, path),
        perturbations or PerturbationCache(adversary),
        spec.distance,
        same,
    )
    result = run_spec(evaluator, spec)
    return result, evaluator


def _schedule(node: Node | None) -> list[dict[str, Any]]:
    return [] if node is None else [w.to_dict() for w in node.windows]


def result_document(
    result: SearchResult,
    evaluator: ScheduleEvaluator,
    spec: SearchSpec,
    *,
    neighbour: int | None,
    provenance: Mapping[str, Any],
) -> dict[str, Any]:
    """The ``search.json`` document (see the module notes); ``provenance``: config, inputs, models."""
    best = result.best
    shown = best or next(
        (
            result.best_by_frames[m]
            for m in range(result.max_frames, 0, -1)
            if result.best_by_frames.get(m) is not None
        ),
        None,
    )
    adversary = evaluator.perturbations.adversary
    return {
        "target": spec.target,
        "min_frames": result.min_frames,
        "schedule": _schedule(best),
        "max_distance_by_frames": {str(m): v for m, v in result.max_distance_by_frames().items()},
        "schedules_by_frames": {
            str(m): None
            if (n := result.best_by_frames.get(m)) is None
            else {"distance": n.value, "steps": list(n.steps), "schedule": _schedule(n)}
            for m in range(1, result.max_frames + 1)
        },
        "threshold": spec.threshold,
        "distance": spec.distance,
        "method": result.method,
        "beam_width": spec.beam_width
        if result.method == "beam"
        else (1 if result.method == "greedy" else None),
        "max_frames": spec.max_frames,
        "strategies": list(spec.strategies),
        "attack_steps": [spec.first_step, spec.last_step],
        "neighbour": neighbour,
        "norm": adversary.norm,
        "attack_budget": adversary.attack_budget,
        "engine": adversary.engine_name,
        "start_frame": evaluator.cache.start_frame,
        "steps": evaluator.cache.steps,
        "clean_track": evaluator.clean.xy.tolist(),
        "attacked_track": None if shown is None else shown.track.xy.tolist(),
        "attacked_track_frames": None if shown is None else shown.frames,
        "evaluations": result.evaluations,
        "perturbation_searches": evaluator.perturbations.searches,
        "replays": evaluator.counters.replays,
        "wall_s": result.wall_s,
        **provenance,
        "wamival_version": __version__,
    }
