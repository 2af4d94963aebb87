"""The schedule search over the tiny replay cache: cross-checked against Test(s, k), a brute force of
every schedule, and the exhaustive search as the exact reference for greedy and beam."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from wamival.search.methods import beam_search, exhaustive_search, run_search, schedule_count
from wamival.search.schedule import Action, PerturbationCache, ScheduleEvaluator
from wamival.validate.adversary import Adversary, make_strategy
from wamival.validate.distance import track_distances
from wamival.validate.replay import replay_frame, resume_target
from wamival.validate.test import run_test

STRATEGIES = ("miss", "decoy", "shift")
STEPS = tuple(range(2, 8))  # a short horizon: exhaustive over 6 steps, K = 2, 3 strategies
THRESHOLD = 40.0


@pytest.fixture(scope="module")
def shared(tiny_replay):
    """One perturbation cache per target, shared by every search of this module (as a campaign
    worker shares it), so all searches see the same perturbation of each window."""
    return {
        t: PerturbationCache(Adversary(tiny_replay.models, tiny_replay.config, "linf", 0.1)) for t in (10, 11)
    }


def _evaluator(tiny_replay, shared, target, strategies=STRATEGIES):
    return ScheduleEvaluator(
        tiny_replay.cache,
        target,
        {n: make_strategy(n) for n in strategies},
        shared[target],
        "max",
        tiny_replay.config.validate.same_location_px,
    )


@pytest.mark.parametrize(
    ("target", "s", "k", "strategy"),
    [(10, 3, 2, "miss"), (11, 2, 3, "miss"), (11, 4, 2, "shift"), (10, 2, 2, "decoy")],
)
def test_a_consecutive_schedule_is_test_s_k(tiny_replay, shared, target, s, k, strategy) -> None:
    """Test(s, k) of the campaign's code and the search's consecutive schedule give the same track."""
    node = _evaluator(tiny_replay, shared, target).consecutive(s, k, strategy)
    record = run_test(
        tiny_replay.cache,
        target,
        s,
        k,
        strategy=make_strategy(strategy),
        adversary=Adversary(tiny_replay.models, tiny_replay.config, "linf", 0.1),
        thresholds=(THRESHOLD,),
        distance="max",
    )
    np.testing.assert_allclose(node.track.xy, record.attacked, atol=1e-6)
    assert node.value == pytest.approx(record.distances.max, abs=1e-6)
    assert len({w.frame for w in node.windows}) == node.frames <= k
    assert (
        sum(
            len(f["attacks"]) and any(a["result"] == "ok" for a in f["attacks"])
            for f in record.extra["frames"]
        )
        == node.frames
    )


def test_the_empty_schedule_is_the_clean_track(tiny_replay, shared) -> None:
    ev = _evaluator(tiny_replay, shared, 10)
    root = ev.evaluate([])
    assert root.frames == 0 and root.value == 0.0
    assert np.array_equal(root.track.xy, tiny_replay.cache.track(10).xy)


def _brute_force(tiny_replay, shared, target, max_frames):
    """Every schedule, each applied from scratch step by step (as Test(s, k) does, but on any steps):
    the judge of the exhaustive search. Returns {frames: set of max distances (to 1e-6 px)}."""
    cache, config, models = tiny_replay.cache, tiny_replay.config, tiny_replay.models
    clean = cache.track(target)
    values: dict[int, set[float]] = {}
    for m in range(1, max_frames + 1):
        for steps in itertools.combinations(STEPS, m):
            for names in itertools.product(STRATEGIES, repeat=m):
                dets, attacked_frames, first = dict(cache.detections), 0, None
                for step, name in zip(steps, names, strict=True):
                    frame = cache.frame_of_step(step)
                    current, _ = resume_target(cache, target, dets, from_frame=first or frame, config=config)
                    at = [st for st in current.steps if st.frame == frame]
                    if not at:
                        continue
                    record = cache.record(frame)
                    windows: dict[str, dict[int, np.ndarray]] = {}
                    for attack in make_strategy(name).choose(record, at[0], config=config):
                        source = record.dr_windows if attack.net == "dr" else record.lp_windows
                        w, _ = shared[target].perturb(frame, attack, source[attack.index])
                        if w is not None:
                            windows.setdefault(attack.net, {})[attack.index] = w
                    if windows:
                        dets[frame] = replay_frame(record, windows, models=models, config=config)
                        attacked_frames += 1
                        first = first or frame
                if not attacked_frames:
                    continue
                track, _ = resume_target(cache, target, dets, from_frame=first, config=config)
                d = track_distances(
                    clean.xy,
                    track.xy,
                    same_location_px=config.validate.same_location_px,
                    attacked_halt_step=None if track.halted_at is None else track.halted_at + 1,
                )
                values.setdefault(attacked_frames, set()).add(round(d.max, 6))
    return values


@pytest.mark.slow
@pytest.mark.parametrize("target", [10, 11])
def test_exhaustive_enumerates_every_schedule_of_the_brute_force(tiny_replay, shared, target) -> None:
    seen: dict[int, set[float]] = {}
    result = exhaustive_search(
        _evaluator(tiny_replay, shared, target),
        STEPS,
        STRATEGIES,
        max_frames=2,
        threshold=THRESHOLD,
        on_schedule=lambda n: seen.setdefault(n.frames, set()).add(round(n.value, 6)),
    )
    truth = _brute_force(tiny_replay, shared, target, 2)
    assert seen == truth
    found = result.max_distance_by_frames()
    for m, values in truth.items():
        assert found[m] == pytest.approx(max(values), abs=1e-6)
    above = [m for m, v in truth.items() if max(v) > THRESHOLD]
    assert result.min_frames == (min(above) if above else None)


@pytest.mark.slow
@pytest.mark.parametrize("target", [10, 11])
@pytest.mark.parametrize("threshold", [20.0, THRESHOLD, 90.0])
def test_greedy_and_beam_never_report_fewer_frames_than_exhaustive(
    tiny_replay, shared, target, threshold
) -> None:
    exact = exhaustive_search(
        _evaluator(tiny_replay, shared, target), STEPS, STRATEGIES, max_frames=2, threshold=threshold
    )
    for method, width in (("greedy", 1), ("beam", 3)):
        ev = _evaluator(tiny_replay, shared, target)
        r = beam_search(ev, STEPS, STRATEGIES, max_frames=2, threshold=threshold, width=width, method=method)
        if r.min_frames is not None:
            assert exact.min_frames is not None and r.min_frames >= exact.min_frames
            # the reported schedule is real: replayed afresh it gives the distance reported
            again = _evaluator(tiny_replay, shared, target).evaluate(r.best.actions)
            assert again.value == pytest.approx(r.best.value) and again.value > threshold
        for m, v in r.max_distance_by_frames().items():
            if v is not None:
                assert v <= exact.max_distance_by_frames()[m] + 1e-9


def test_the_search_reaches_what_the_grid_reaches(tiny_replay, shared) -> None:
    """Every Test(s, k) of a grid over the search's steps that violates is matched by the beam search
    with at most k frames (the search seeds each round with the grid's consecutive schedules)."""
    ev = _evaluator(tiny_replay, shared, 11, strategies=("miss",))
    r = run_search(ev, STEPS, ("miss",), method="greedy", max_frames=3, threshold=THRESHOLD)
    for s in STEPS:
        for k in (1, 2, 3):
            if s + k - 1 > STEPS[-1]:
                continue
            grid = ev.consecutive(s, k, "miss")
            if grid.value > THRESHOLD:
                assert r.min_frames is not None and r.min_frames <= grid.frames


def test_schedules_are_applied_in_step_order_whatever_order_they_are_given(tiny_replay, shared) -> None:
    ev = _evaluator(tiny_replay, shared, 11)
    a = ev.evaluate([Action(5, "miss"), Action(3, "shift")])
    b = _evaluator(tiny_replay, shared, 11).evaluate([Action(3, "shift"), Action(5, "miss")])
    assert a.actions == b.actions and np.array_equal(a.track.xy, b.track.xy)
    with pytest.raises(ValueError, match="at most once"):
        ev.evaluate([Action(3, "miss"), Action(3, "shift")])


def test_the_adversary_runs_once_per_frame_window_and_goal(tiny_replay) -> None:
    perturbations = PerturbationCache(Adversary(tiny_replay.models, tiny_replay.config, "linf", 0.1))
    ev = ScheduleEvaluator(tiny_replay.cache, 10, {"miss": make_strategy("miss")}, perturbations, "max", 10.0)
    run_search(ev, STEPS, ("miss",), method="beam", max_frames=2, threshold=THRESHOLD, beam_width=2)
    searches = perturbations.searches
    assert searches <= 2 * len(STEPS)  # the windows the miss attack can name on these frames
    run_search(ev, STEPS, ("miss",), method="exhaustive", max_frames=2, threshold=THRESHOLD)
    assert perturbations.hits > 0
    assert perturbations.searches == len(perturbations)


def test_exhaustive_refuses_a_horizon_it_cannot_enumerate(tiny_replay, shared) -> None:
    assert schedule_count(steps=6, max_frames=2, strategies=3) == 6 * 3 + 15 * 9
    with pytest.raises(ValueError, match="use --method beam"):
        exhaustive_search(
            _evaluator(tiny_replay, shared, 10),
            tuple(range(1, 30)),
            STRATEGIES,
            max_frames=4,
            threshold=THRESHOLD,
        )
    with pytest.raises(ValueError, match="larger than the 6 steps left"):
        beam_search(_evaluator(tiny_replay, shared, 10), STEPS, STRATEGIES, max_frames=7, threshold=1.0)
