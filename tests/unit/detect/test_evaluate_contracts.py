"""Detection scoring contracts beyond the 10 px default: the radius is inclusive and reaches every entry
point, matching maximises the number of pairs within the radius (not the total distance), empty frames,
checks naming their argument, warm-up frames left out, and the observable region of a moving camera.
"""

from __future__ import annotations

import numpy as np
import pytest

from wamival.detect.evaluate import (
    count_frame,
    evaluate_detections,
    evaluate_points,
    match_points,
    observable,
    observable_truths,
)
from wamival.types import Detection, FrameDetections, GroundTruth


def _truth(xy, frame: int = 2, moving=None) -> GroundTruth:
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = len(xy)
    moving = np.ones(n, bool) if moving is None else np.asarray(moving)
    return GroundTruth(frame, np.arange(1, n + 1), xy, np.zeros((n, 2)), moving, np.full(n, 8.0),
                       np.full(n, 4.0))


def _frame(frame: int, xy, flags=()) -> FrameDetections:
    return FrameDetections(frame, tuple(Detection(float(x), float(y), 0.9, "direct", i)
                                        for i, (x, y) in enumerate(xy)), flags=tuple(flags))


def test_a_detection_exactly_at_the_radius_matches() -> None:
    truth = np.array([[100.0, 100.0]])
    assert len(match_points(np.array([[106.0, 108.0]]), truth)) == 1  # 10 px exactly
    assert len(match_points(np.array([[106.0, 108.01]]), truth)) == 0


@pytest.mark.parametrize(("radius", "matched"), [(5.0, False), (8.0, True), (9.0, True)])
def test_the_radius_reaches_every_entry_point(radius: float, matched: bool) -> None:
    det = np.array([[100.0, 108.0]])  # 8 px from the vehicle
    c = count_frame(det, _truth([[100.0, 100.0]]), radius)
    assert c.tp == int(matched)
    result = evaluate_points({2: det}, {2: _truth([[100.0, 100.0]])}, radius)
    assert result["radius"] == radius and result["overall"]["tp"] == int(matched)
    result = evaluate_detections([_frame(2, det)], {2: _truth([[100.0, 100.0]])}, radius)
    assert result["overall"]["tp"] == int(matched)


def test_matching_maximises_pairs_within_the_radius_not_the_total_distance() -> None:
    """Here the assignment of least total distance, ungated, keeps one pair within 10 px; two exist."""
    det = np.array([[16.0, 7.0], [1.0, 0.0], [20.0, 23.0]])
    truth = np.array([[15.0, 18.0], [14.0, 23.0], [20.0, 0.0]])
    pairs = match_points(det, truth)
    assert len(pairs) == 2
    dist = np.hypot(*(det[pairs[:, 0]] - truth[pairs[:, 1]]).T)
    assert np.all(dist <= 10.0)
    assert len(set(pairs[:, 0])) == 2 and len(set(pairs[:, 1])) == 2


@pytest.mark.parametrize(("det", "truth"), [(np.zeros((0, 2)), np.array([[1.0, 1.0]])),
                                            (np.array([[1.0, 1.0]]), np.zeros((0, 2))),
                                            (np.zeros((0, 2)), np.zeros((0, 2)))])
def test_empty_sides_give_no_pairs(det, truth) -> None:
    pairs = match_points(det, truth)
    assert pairs.shape == (0, 2) and pairs.dtype == np.int64
    c = count_frame(det, _truth(truth))
    assert (c.tp, c.fp, c.fn) == (0, len(det), len(truth))


def test_pairs_are_int64_indices() -> None:
    pairs = match_points(np.array([[0.0, 0.0], [50.0, 50.0]]), np.array([[51.0, 50.0], [1.0, 0.0]]))
    assert pairs.dtype == np.int64 and sorted(map(tuple, pairs.tolist())) == [(0, 1), (1, 0)]


@pytest.mark.parametrize(("det", "truth", "name"), [
    (np.array([[np.nan, 1.0]]), np.array([[1.0, 1.0]]), "detections"),
    (np.array([[1.0, 1.0, 1.0]]), np.array([[1.0, 1.0]]), "detections"),
    (np.array([[1.0, 1.0]]), np.array([[np.inf, 1.0]]), "truth"),
    (np.array([[1.0, 1.0]]), np.array([1.0, 1.0, 1.0]), "truth"),
])
def test_bad_points_are_errors_naming_them(det, truth, name) -> None:
    with pytest.raises(ValueError, match=f"^{name} "):
        match_points(det, truth)


def test_detections_of_a_frame_without_truth_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="frame 3 has detections but no ground truth; evaluate against the "
                                         "scene the detections came from"):
        evaluate_points({3: np.zeros((1, 2))}, {2: _truth([[0.0, 0.0]])})


def test_per_frame_figures_and_warm_up_frames() -> None:
    truths = {2: _truth([[10.0, 10.0]], 2), 3: _truth([[10.0, 10.0], [50.0, 50.0]], 3),
              4: _truth([[10.0, 10.0]], 4)}
    frames = [_frame(2, [[10.0, 11.0]], flags=("warm-up",)), _frame(3, [[10.0, 12.0], [300.0, 300.0]]),
              _frame(4, [])]
    result = evaluate_detections(frames, truths)
    assert result["frames"] == 2 and [f["frame"] for f in result["per_frame"]] == [3, 4]
    f3, f4 = result["per_frame"]
    assert (f3["tp"], f3["fp"], f3["fn"]) == (1, 1, 1) and (f4["tp"], f4["fp"], f4["fn"]) == (0, 0, 1)
    assert (result["overall"]["tp"], result["overall"]["fp"], result["overall"]["fn"]) == (1, 1, 2)
    # a flat (2D,) list of points is read as D points
    flat = evaluate_points({3: np.array([10.0, 12.0, 300.0, 300.0])}, truths)
    assert flat["per_frame"][0]["tp"] == 1 and flat["per_frame"][0]["fp"] == 1


def _shift(dx: float, dy: float = 0.0) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def test_observable_region_against_a_hand_computed_footprint() -> None:
    """An older 100x80 frame shifted by (+30, +10) covers x in [31, 128], y in [11, 88] of the current
    frame (its 1 px margin in), clipped to the current frame [0, 99] x [0, 79]."""
    pts = np.array([[31.0, 40.0], [30.5, 40.0], [99.0, 79.0], [99.5, 40.0], [60.0, 11.0], [60.0, 10.5],
                    [60.0, 79.0], [60.0, 79.5], [-0.5, 40.0], [60.0, -1.0]])
    got = observable(pts, (80, 100), [_shift(30.0, 10.0)])
    assert got.tolist() == [True, False, True, False, True, False, True, False, False, False]
    # two older frames: the intersection of both footprints
    both = observable(np.array([[40.0, 40.0], [35.0, 40.0]]), (80, 100), [_shift(30.0), _shift(38.0)])
    assert both.tolist() == [True, False]
    # a wider margin shrinks the footprint
    assert observable(np.array([[33.0, 40.0]]), (80, 100), [_shift(30.0)], margin=4.0).tolist() == [False]
    # the winding of the mapped outline does not matter (a mirrored older frame)
    mirror = np.array([[-1.0, 0.0, 99.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert observable(np.array([[50.0, 40.0], [0.5, 40.0]]), (80, 100), [mirror]).tolist() == [True, False]


def test_observable_truths_chain_the_homographies_of_the_previous_frames() -> None:
    truths = {f: _truth([[5.0, 40.0], [50.0, 40.0]], f) for f in (1, 2, 3, 4)}
    homs = {2: _shift(10.0), 3: _shift(10.0), 4: _shift(10.0)}
    out = observable_truths(truths, homs, (80, 100), n_frames=2)
    # frames 1 and 2 lack two previous homographies: nothing observable
    assert len(out[1]) == 0 and len(out[2]) == 0
    # frame 3 sees frames 1 and 2 shifted by 20 and 10 px: x = 5 is outside, x = 50 inside
    assert out[3].xy.tolist() == [[50.0, 40.0]] and out[4].xy.tolist() == [[50.0, 40.0]]
    # with L = 3, frame 4 is the first with enough history; x > 31 is inside
    out3 = observable_truths(truths, homs, (80, 100), n_frames=3)
    assert len(out3[3]) == 0 and out3[4].xy.tolist() == [[50.0, 40.0]]
    # a missing homography in the chain leaves the frame without observable vehicles
    gap = observable_truths(truths, {2: _shift(10.0), 4: _shift(10.0)}, (80, 100), n_frames=2)
    assert len(gap[4]) == 0


def test_observable_in_frame_bounds_are_inclusive() -> None:
    """No older frame: only the current frame's own bounds [0, W-1] x [0, H-1] apply."""
    pts = np.array([[0.0, 5.0], [-0.01, 5.0], [5.0, 0.0], [5.0, -0.01], [99.0, 79.0], [99.01, 5.0],
                    [5.0, 79.01]])
    assert observable(pts, (80, 100), []).tolist() == [True, False, True, False, True, False, False]


def test_observable_corners_and_edges_of_an_unmoved_frame() -> None:
    """Identity, margin 1: the footprint is [1, 98] x [1, 78], edges and corners included."""
    inside = np.array([[1.0, 1.0], [98.0, 1.0], [98.0, 78.0], [1.0, 78.0], [50.0, 1.0], [98.0, 40.0],
                       [50.0, 78.0], [1.0, 40.0]])
    outside = inside + np.array([[-0.1, 0.0], [0.1, 0.0], [0.0, 0.1], [0.0, 0.1], [0.0, -0.1], [0.1, 0.0],
                                 [0.0, 0.1], [-0.1, 0.0]])
    assert observable(inside, (80, 100), [np.eye(3)]).all()
    assert not observable(outside, (80, 100), [np.eye(3)]).any()


@pytest.mark.parametrize("mirror", [False, True])
def test_observable_under_a_rotated_older_frame(mirror: bool) -> None:
    """The older frame turned by 30 degrees about the centre (and mirrored): the centre and points well
    inside its turned outline are observable, the current frame's corners (outside it) are not."""
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    centre = np.array([49.5, 39.5])
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    if mirror:
        rot = rot @ np.diag([-1.0, 1.0, 1.0])
    to = np.array([[1.0, 0, centre[0]], [0, 1.0, centre[1]], [0, 0, 1.0]])
    back = np.array([[1.0, 0, -centre[0]], [0, 1.0, -centre[1]], [0, 0, 1.0]])
    hom = to @ rot @ back
    pts = np.array([centre, centre + [20.0, 0.0], centre + [0.0, 20.0], [1.0, 1.0], [98.0, 78.0],
                    [98.0, 1.0]])
    assert observable(pts, (80, 100), [hom]).tolist() == [True, True, True, False, False, False]


@pytest.mark.parametrize("bad", [np.zeros((2, 3)), np.zeros(3)])
def test_observable_checks_its_points(bad) -> None:
    with pytest.raises(ValueError, match="^xy "):
        observable(bad, (80, 100), [np.eye(3)])
