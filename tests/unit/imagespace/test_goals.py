"""A window-model strategy's choices carried into image space: candidates and N_lp cells found by place.

The judge is a hand derivation on records of a few blobs: where each blob and window lies is set by
the test, so the index of the blob or cell at a given place in the perturbed record is known.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from wamival.config import Config
from wamival.imagespace.goals import (
    ABOVE,
    BELOW,
    carry_candidate,
    carry_lp_window,
    lp_cell_centres,
    miss_goals,
    strategy_goals,
)
from wamival.types import Candidates, LPPlacement
from wamival.validate.adversary import Strategy, WindowAttack


def _record(xy, bbox, lp_origins=(), lp_members=()):
    cands = Candidates(np.asarray(xy, np.float64).reshape(-1, 2), np.ones(len(xy), np.int64),
                       np.asarray(bbox, np.int64).reshape(-1, 4))
    lp = LPPlacement(np.asarray(lp_origins, np.int64).reshape(-1, 2),
                     tuple(np.asarray(m, np.int64) for m in lp_members))
    return SimpleNamespace(candidates=cands, lp=lp)


class _Fixed(Strategy):
    """A stand-in strategy: the same windows on every frame."""

    name = "fixed"

    def __init__(self, attacks):
        self.attacks = attacks

    def choose(self, record, step, *, config):
        return list(self.attacks)


def test_cell_centres_are_the_middle_of_each_three_pixel_cell() -> None:
    centres = lp_cell_centres(Config())
    # 45 px window, 15 x 15 cells of 3 px: cell (row 0, col 1) spans x 3..5, its centre is x = 4
    assert centres.shape == (225, 2)
    np.testing.assert_allclose(centres[1], [4.0, 1.0])
    np.testing.assert_allclose(centres[15], [1.0, 4.0])


def test_a_candidate_is_carried_to_the_blob_at_its_place_and_dropped_when_it_vanished() -> None:
    clean = _record([[10, 10], [50, 50]], [[8, 8, 5, 5], [48, 48, 5, 5]])
    # the perturbed record lists the blobs in another order, the second moved by a pixel
    moved = _record([[51, 50], [10, 10], [90, 90]], [[49, 48, 5, 5], [8, 8, 5, 5], [88, 88, 5, 5]])
    assert carry_candidate(clean, 0, moved) == 1
    assert carry_candidate(clean, 1, moved) == 0
    gone = _record([[90, 90]], [[88, 88, 5, 5]])
    assert carry_candidate(clean, 0, gone) is None
    assert carry_candidate(clean, 0, _record(np.zeros((0, 2)), np.zeros((0, 4)))) is None


def test_lp_cells_are_carried_by_place_into_a_shifted_window() -> None:
    config = Config()
    clean = _record([[30, 30]], [[28, 28, 5, 5]], [[10, 10]], [[0]])
    # the same window placed 3 px right and 6 px down: the cell at a place moves one column left, two rows up
    shifted = _record([[30, 30]], [[28, 28, 5, 5]], [[100, 100], [13, 16]], [[0], [0]])
    window, cells = carry_lp_window(clean, 0, [5 * 15 + 5, 0], shifted, config=config)
    assert window == 1
    assert cells == (3 * 15 + 4,)  # the clean cell (0, 0) falls outside the shifted window: dropped
    assert carry_lp_window(clean, 0, [0], shifted, config=config) is None


def test_strategy_goals_push_each_carried_output_to_its_side() -> None:
    config = Config()
    clean = _record([[10, 10], [30, 30]], [[8, 8, 5, 5], [28, 28, 5, 5]], [[10, 10]], [[1]])
    current = _record([[30, 31], [10, 10]], [[28, 29, 5, 5], [8, 8, 5, 5]], [[10, 10]], [[0]])
    strategy = _Fixed([
        WindowAttack("dr", 0, "not-vehicle"),
        WindowAttack("dr", 1, "vehicle"),
        WindowAttack("lp", 0, "peak-move", (16, 17), 48),
    ])
    goals = strategy_goals(strategy, clean, None, current, config=config)
    assert goals.dr == ((0, ABOVE), (1, BELOW))  # clean 1 is current 0, clean 0 is current 1
    assert goals.erase == (1,)  # only the "not a vehicle" blob is painted out
    assert goals.lp == ((0, (16, 17), (48,)),)
    assert goals.touched == (0, 1)
    assert goals.pushes_up


def test_miss_goals_take_every_candidate_and_lp_cell_inside_the_zone() -> None:
    config = Config()
    record = _record([[20, 20], [26, 20], [80, 80]], [[18, 18, 5, 5], [24, 18, 5, 5], [78, 78, 5, 5]],
                     [[0, 0], [60, 60]], [[0, 1], [2]])
    goals = miss_goals(record, np.array([22.0, 20.0]), 5.0, config=config)
    assert goals.dr == ((0, BELOW), (1, BELOW)) and goals.erase == (0, 1) == goals.touched
    (window, cells, up), = goals.lp
    centres = lp_cell_centres(config)
    expected = tuple(np.flatnonzero(np.hypot(*(centres - [22.0, 20.0]).T) <= 5.0).tolist())
    assert window == 0 and cells == expected and up == ()
    assert not goals.pushes_up
