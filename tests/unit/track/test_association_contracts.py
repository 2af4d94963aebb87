"""Gated nearest-neighbour association by hand-computed Mahalanobis distances (S = H P H^T + R).

With P = diag(9, 9, 1, 1) and R = 16 I the innovation covariance is 25 I, so a detection's distance
is its Euclidean distance to the predicted position divided by 5, exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from wamival.track.association import associate
from wamival.track.kalman import measurement_model

H, R = measurement_model(4.0)
MEAN = np.array([100.0, 50.0, 3.0, -1.0])
COV = np.diag([9.0, 9.0, 1.0, 1.0])


def _assoc(xy, gate: float = 2.0):
    return associate(MEAN, COV, np.asarray(xy, dtype=np.float64).reshape(-1, 2), H=H, R=R, gate=gate)


def test_a_detection_on_the_gate_is_accepted_and_beyond_it_is_not() -> None:
    on = _assoc([[106.0, 58.0]])  # 10 px: distance exactly 2
    assert on.index == 0 and on.accepted and on.distance == pytest.approx(2.0, abs=1e-12)
    assert on.nearest == 0 and on.n_in_gate == 1
    off = _assoc([[106.0, 58.5]])
    assert off.index is None and not off.accepted and off.nearest == 0 and off.n_in_gate == 0
    assert off.distance == pytest.approx(np.hypot(6.0, 8.5) / 5.0, rel=1e-12)


def test_the_nearest_is_taken_and_the_gate_counts_all_within_it() -> None:
    got = _assoc([[112.0, 50.0], [103.0, 54.0], [100.0, 58.0], [150.0, 50.0]])
    assert got.index == 1 and got.nearest == 1
    assert got.distance == pytest.approx(1.0, rel=1e-12)
    assert got.n_in_gate == 2  # 2.4 and 10 px away are out; 5 and 8 px are in


def test_ties_go_to_the_lower_index() -> None:
    got = _assoc([[104.0, 53.0], [96.0, 47.0]])
    assert got.index == 0 and got.n_in_gate == 2


def test_no_detections() -> None:
    got = _assoc(np.zeros((0, 2)))
    assert got.index is None and got.nearest is None and got.distance == float("inf")
    assert got.n_in_gate == 0 and not got.accepted


@pytest.mark.parametrize("gate", [0.0, -1.0])
def test_gate_must_be_positive(gate: float) -> None:
    with pytest.raises(ValueError, match="gate must be > 0"):
        _assoc([[100.0, 50.0]], gate=gate)


def test_a_small_positive_gate_and_the_default() -> None:
    assert _assoc([[101.0, 50.0]], gate=0.5).index == 0  # 0.2
    assert _assoc([[109.0, 50.0]], gate=1.0).index is None  # 1.8 > 1
    assert associate(MEAN, COV, np.array([[109.0, 50.0]]), H=H, R=R).index == 0  # default gate 2
    assert associate(MEAN, COV, np.array([[112.5, 50.0]]), H=H, R=R).index is None  # 2.5 > 2


@pytest.mark.parametrize("bad", [np.array([[1.0, np.nan]]), np.array([[1.0, 2.0, 3.0]])])
def test_bad_detections_are_an_error_naming_them(bad) -> None:
    with pytest.raises(ValueError, match="^detections_xy "):
        associate(MEAN, COV, bad, H=H, R=R)
