"""The grid-vs-search comparison on hand-made records and search documents (known answers)."""

from __future__ import annotations

import numpy as np

from wamival.search.compare import compare, summarise
from wamival.validate.records import RunKey, RunRecord

CLEAN = np.zeros((10, 2))


def _run(target: int, s: int, k: int, distance: float, strategy: str = "miss") -> RunRecord:
    attacked = CLEAN.copy()
    attacked[-1, 0] = distance  # the max distance of the run
    return RunRecord.from_tracks(
        RunKey(target, s, k, strategy, "linf", 0.1),
        CLEAN,
        attacked,
        same_location_px=10.0,
        thresholds=(20.0, 50.0),
        distance="max",
    )


def _doc(target: int, by_threshold: dict[str, int | None], strategies=("miss",)) -> dict:
    return {
        "target": target,
        "norm": "linf",
        "attack_budget": 0.1,
        "strategies": list(strategies),
        "min_frames_by_threshold": by_threshold,
        "schedules_by_frames": {str(m): {"steps": list(range(5, 5 + m))} for m in (1, 2, 3)},
    }


def test_statuses_frames_saved_and_the_summary() -> None:
    records = [
        _run(1, 5, 3, 30.0),
        _run(1, 9, 2, 60.0),
        _run(1, 6, 1, 5.0),  # grid: E=20 at k=2, E=50 at k=2
        _run(2, 5, 1, 10.0),  # grid finds nothing for target 2
        _run(3, 5, 1, 25.0),  # grid: E=20 at k=1
        _run(3, 5, 2, 99.0, strategy="decoy"),  # a strategy the search did not use
    ]
    docs = [_doc(1, {"20": 1, "50": 2}), _doc(2, {"20": 3, "50": None}), _doc(3, {"20": None, "50": None})]
    by = {(c.target, c.threshold): c for c in compare(records, docs)}
    assert (by[1, 20.0].grid_frames, by[1, 20.0].grid_test, by[1, 20.0].status, by[1, 20.0].frames_saved) == (
        2,
        (9, 2),
        "both",
        1,
    )
    assert (by[1, 50.0].status, by[1, 50.0].frames_saved) == ("both", 0)
    assert (by[2, 20.0].status, by[2, 20.0].search_steps) == ("search only", (5, 6, 7))
    assert by[2, 50.0].status == "neither"
    assert (by[3, 20.0].status, by[3, 20.0].grid_runs) == ("grid only", 1)  # the decoy run is not compared
    assert by[3, 50.0].status == "neither"
    s20, s50 = summarise(list(by.values()))
    assert (s20.threshold, s20.targets, s20.grid, s20.search, s20.both, s20.search_only, s20.grid_only) == (
        20.0,
        3,
        2,
        2,
        1,
        1,
        1,
    )
    assert s20.frames_saved == 1 and not s20.search_at_most_grid  # target 3 was missed by the search
    assert (s50.grid, s50.search, s50.both, s50.frames_saved, s50.search_at_most_grid) == (1, 1, 1, 0, True)
