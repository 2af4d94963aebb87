"""The image-space attack keeps every frame it writes inside the budget, the region and uint8."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wamival.imagespace.attack import _FrameVar, _project, _quantise, _road_mask, _select_l0
from wamival.imagespace.threat import ImageThreat
from wamival.types import GroundTruth


def _var(seed: int, mask: np.ndarray | None = None) -> _FrameVar:
    rng = np.random.default_rng(seed)
    clean = torch.from_numpy(rng.integers(0, 256, (20, 30)).astype(np.float32))
    m = torch.ones(20, 30) if mask is None else torch.from_numpy(mask.astype(np.float32))
    return _FrameVar(
        5, (3, 4, 30, 20), m, clean, torch.from_numpy(rng.normal(0, 80, (20, 30)).astype(np.float32))
    )


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("norm, budget", [("linf", 25.5), ("linf", 1.0), ("l2", 90.0), ("l2", 3.0)])
def test_quantised_change_is_integer_inside_the_budget_and_uint8(seed: int, norm: str, budget: float) -> None:
    var = _var(seed)
    _project(var, norm, budget)
    change = _quantise(var, norm, budget)
    clean = var.clean.numpy().astype(np.float64)
    assert np.array_equal(change, np.rint(change))
    assert (clean + change).min() >= 0 and (clean + change).max() <= 255
    if norm == "linf":
        assert np.abs(change).max() <= np.floor(budget)
    else:
        assert np.linalg.norm(change) <= budget + 1e-9


def test_l0_changes_at_most_budget_pixels_and_only_where_selected() -> None:
    var = _var(1)
    grad = torch.from_numpy(np.random.default_rng(2).normal(size=(20, 30)).astype(np.float32))
    _select_l0(var, grad, 17)
    _project(var, "l0", 17)
    change = _quantise(var, "l0", 17)
    assert 0 < np.count_nonzero(change) <= 17
    assert np.all(var.support.numpy()[change != 0] == 1)


def test_region_mask_is_respected() -> None:
    mask = np.zeros((20, 30), bool)
    mask[5:10, 5:12] = True
    var = _var(3, mask)
    _project(var, "linf", 40)
    change = _quantise(var, "linf", 40)
    assert not change[~mask].any() and change[mask].any()


def test_road_mask_holds_the_cells_of_ground_truth_vehicles_grown_by_one() -> None:
    truth = GroundTruth(
        7,
        np.array([3]),
        np.array([[20.0, 12.0]]),
        np.zeros((1, 2)),
        np.array([True]),
        np.array([4.0]),
        np.array([2.0]),
    )
    mask = _road_mask(ImageThreat(region="road", road_cell_px=4), (10, 0, 24, 24), truth)
    # the vehicle at (20, 12) is in box cell (x 2, y 3); grown: cells x 1..3, y 2..4 -> px x 4..15, y 8..19
    rows, cols = np.nonzero(mask)
    assert (cols.min(), cols.max(), rows.min(), rows.max()) == (4, 15, 8, 19)


def test_road_mask_does_not_wrap_around_the_box() -> None:
    truth = GroundTruth(7, np.array([3]), np.array([[1.0, 1.0]]), np.zeros((1, 2)), np.array([True]),
                        np.array([4.0]), np.array([2.0]))
    mask = _road_mask(ImageThreat(region="road", road_cell_px=4), (0, 0, 40, 40), truth)
    assert mask[:8, :8].all() and not mask[:, 8:].any() and not mask[8:, :].any()
