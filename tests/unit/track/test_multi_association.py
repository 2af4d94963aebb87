"""``track.multi_association``: confirmed tracks first (Stone Soup's order) or one joint assignment."""

from __future__ import annotations

import numpy as np

from wamival.config import TrackConfig
from wamival.track.multi import run_multi_tracker
from wamival.types import Detection, FrameDetections

#: the scenario below is laid out for one constant-velocity model, the distance cost, gate 2 and
#: sigma_q 3 / sigma_r 5
KEYS = {"tracker": "multi", "multi_motion": "cv", "multi_cost": "distance", "multi_gate": 2.0,
        "multi_sigma_q": 3.0, "multi_sigma_r": 5.0}


def _two_vehicles() -> list[FrameDetections]:
    """Vehicle A drives along y = 100 from frame 1 (a confirmed track by frame 3); vehicle B appears
    beside it, 6 px off, on frame 5 (a tentative track). On frame 7 A is not detected."""
    frames = []
    for t in range(1, 9):
        xy = []
        if t != 7:
            xy.append((100.0 + 10 * t, 100.0))
        if t >= 5:
            xy.append((103.0 + 10 * t, 106.0))
        dets = tuple(Detection(x, y, 1.0, "direct", j) for j, (x, y) in enumerate(xy))
        frames.append(FrameDetections(t, dets, None if t == 1 else np.eye(3)))
    return frames


def test_confirmed_first_lets_a_coasting_track_take_the_neighbours_detection():
    first = TrackConfig(**KEYS, multi_association="confirmed_first")
    result = run_multi_tracker(_two_vehicles(), config=first)
    ft = result.frame(7)
    b_id = result.born_from(5, result.detections[4].detections[1].key)
    a, b = (int(np.flatnonzero(ft.ids == i)[0]) for i in (1, b_id))
    assert ft.confirmed[a] and not ft.confirmed[b]
    assert ft.detection_index[a] == 0 and ft.detection_index[b] == -1  # A took B's only detection


def test_joint_assignment_leaves_the_neighbour_its_detection():
    joint = TrackConfig(**KEYS, multi_association="joint")
    result = run_multi_tracker(_two_vehicles(), config=joint)
    ft = result.frame(7)
    b_id = result.born_from(5, result.detections[4].detections[1].key)
    a, b = (int(np.flatnonzero(ft.ids == i)[0]) for i in (1, b_id))
    assert ft.detection_index[a] == -1 and ft.detection_index[b] == 0  # A coasts, B keeps its own
    # and every track is the one of its vehicle on the frames after
    last = result.frame(8)
    for track_id, y in ((1, 100.0), (b_id, 106.0)):
        k = int(np.flatnonzero(last.ids == track_id)[0])
        assert abs(last.mean[k, 1] - y) < 1.0


def test_without_tentative_tracks_both_orders_are_the_same():
    rng = np.random.default_rng(0)
    start = rng.uniform(0, 400, (6, 2))
    vel = rng.normal(0, 4, (6, 2))
    frames = []
    for t in range(1, 13):
        xy = start + vel * t + rng.normal(0, 1, (6, 2))
        dets = tuple(Detection(float(x), float(y), 1.0, "direct", j) for j, (x, y) in enumerate(xy))
        frames.append(FrameDetections(t, dets, None if t == 1 else np.eye(3)))
    runs = [run_multi_tracker(frames, config=TrackConfig(**KEYS, multi_association=a))
            for a in ("confirmed_first", "joint")]
    for x, y in zip(*(r.frames for r in runs), strict=True):
        assert x.ids.tolist() == y.ids.tolist()
        np.testing.assert_array_equal(x.detection_index, y.detection_index)
        np.testing.assert_allclose(x.mean, y.mean, rtol=0, atol=0)
