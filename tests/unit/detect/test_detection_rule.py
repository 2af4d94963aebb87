"""The published detector's scoring rule: a detection matches a moving vehicle within 10 px, by default.

Every entry point that scores detections is called WITHOUT a radius, so that a changed default
(say 20 px) shows: a detection 12 px from its vehicle is a false positive and the vehicle a miss; one
at 9.5 px is a true positive.
"""

from __future__ import annotations

import numpy as np
import pytest

from wamival.cli import build_parser
from wamival.detect.evaluate import count_frame, evaluate_detections, evaluate_points, match_points
from wamival.types import Detection, FrameDetections, GroundTruth

VEHICLE = np.array([200.0, 150.0])


def _truth(frame: int = 3) -> GroundTruth:
    return GroundTruth(frame, np.array([7]), VEHICLE[None], np.zeros((1, 2)), np.array([True]),
                       np.full(1, 8.0), np.full(1, 4.0))


def _at(distance: float) -> np.ndarray:
    # along a diagonal, so that neither coordinate alone is the distance
    return (VEHICLE + distance * np.array([0.6, 0.8]))[None]


@pytest.mark.parametrize(("distance", "matched"), [(12.0, False), (10.5, False), (9.5, True), (0.0, True)])
def test_default_radius_is_ten_pixels(distance: float, matched: bool) -> None:
    det = _at(distance)
    assert len(match_points(det, VEHICLE[None])) == int(matched)
    c = count_frame(det, _truth())
    assert (c.tp, c.fp, c.fn) == ((1, 0, 0) if matched else (0, 1, 1))
    overall = evaluate_points({3: det}, {3: _truth()})["overall"]
    assert (overall["tp"], overall["fp"], overall["fn"]) == (c.tp, c.fp, c.fn)
    fd = FrameDetections(3, (Detection(float(det[0, 0]), float(det[0, 1]), 0.9, "direct", 0),))
    result = evaluate_detections([fd], {3: _truth()})
    assert result["radius"] == 10.0
    assert result["overall"]["tp"] == int(matched) and result["overall"]["fp"] == int(not matched)


def test_twelve_pixels_from_a_vehicle_is_a_false_positive_and_a_miss() -> None:
    overall = evaluate_points({3: _at(12.0)}, {3: _truth()})["overall"]
    assert overall["precision"] == 0.0 and overall["recall"] == 0.0 and overall["f1"] == 0.0


def test_evaluate_command_scores_with_ten_pixels_by_default() -> None:
    args = build_parser().parse_args(["evaluate", "scene", "detections.csv"])
    assert args.radius == 10.0
