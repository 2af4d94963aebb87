"""Blob rules, N_lp placement, heat-map peaks, the pure detections step, and the evaluation rule."""

from __future__ import annotations

import numpy as np
import pytest

from wamival.config import CNNConfig, RefineConfig
from wamival.detect.candidates import Candidates
from wamival.detect.evaluate import Counts, count_frame, match_points, observable, observable_points
from wamival.detect.refine import (
    LPPlacement,
    detections_from_outputs,
    heatmap_peaks,
    place_lp_windows,
    route_blobs,
)
from wamival.detect.training import heat_target
from wamival.types import GroundTruth


def _cands(boxes: list[tuple[int, int, int, int]]) -> Candidates:
    b = np.array(boxes, np.int64).reshape(-1, 4)
    xy = np.stack([b[:, 0] + (b[:, 2] - 1) / 2, b[:, 1] + (b[:, 3] - 1) / 2], axis=1)
    return Candidates(xy.astype(float), (b[:, 2] * b[:, 3]).astype(np.int64), b)


def test_routing_rules() -> None:
    c = _cands([(100, 100, 8, 4), (110, 100, 8, 4), (300, 300, 8, 4), (500, 500, 25, 6), (700, 700, 8, 4)])
    kept = np.array([True, True, True, True, False])
    to_lp = route_blobs(c, kept, config=RefineConfig(near_distance_px=15, large_blob_px=20))
    np.testing.assert_array_equal(to_lp, [True, True, False, True, False])
    # a neighbour N_dr rejected does not make a blob "near"
    to_lp = route_blobs(c, np.array([True, False, True, True, False]), config=RefineConfig())
    np.testing.assert_array_equal(to_lp, [False, False, False, True, False])


def test_placement_covers_every_routed_blob_with_margin() -> None:
    c = _cands([(100, 100, 8, 4), (110, 100, 8, 4), (500, 500, 70, 6)])
    to_lp = np.array([True, True, True])
    cfg, cnn = RefineConfig(), CNNConfig()
    p = place_lp_windows(c, to_lp, config=cfg, cnn=cnn)
    assert len(p) == 1 + 3  # the near pair in one window; the 70 px blob needs ceil(70 / 33) = 3
    np.testing.assert_array_equal(p.members[0], [0, 1])
    for idx in (0, 1):
        x0, y0 = p.origins[0]
        bx, by, bw, bh = c.bbox[idx]
        assert x0 + cfg.lp_margin_px <= bx and bx + bw <= x0 + cnn.lp_window - cfg.lp_margin_px


def test_heatmap_peaks_local_maxima_above_threshold() -> None:
    heat = np.zeros((15, 15))
    heat[3, 4] = 0.9
    heat[3, 5] = 0.6  # a neighbour of a higher cell: not a peak
    heat[10, 10] = 0.7
    heat[10, 11] = 0.7  # a plateau gives one peak
    heat[12, 2] = 0.4  # under the threshold
    flat, off = heatmap_peaks(heat, 0.5)
    assert sorted(flat.tolist()) == [3 * 15 + 4, 10 * 15 + 10]
    k = list(flat).index(3 * 15 + 4)
    assert 0 < off[k, 0] < 0.5 and off[k, 1] == pytest.approx(0.0)


def test_heat_target_peaks_where_the_vehicle_is() -> None:
    origin = np.array([100, 200])
    vehicle = np.array([[100 + 3 * 7 + 1, 200 + 3 * 4 + 1]])  # centre of cell (row 4, col 7)
    t = heat_target(origin, vehicle, window=45, output=15, sigma=0.7)
    assert np.unravel_index(np.argmax(t), t.shape) == (4, 7) and t[4, 7] == pytest.approx(1.0)
    flat, off = heatmap_peaks(t, 0.5)
    assert flat.tolist() == [4 * 15 + 7]
    np.testing.assert_allclose(off[0], [0, 0], atol=1e-9)


def test_detections_from_outputs_direct_and_two_regressed() -> None:
    cfg, cnn = RefineConfig(), CNNConfig()
    # candidate 0 alone (direct); 1 is a merged blob of two touching vehicles (large); 2 rejected
    c = _cands([(50, 50, 8, 4), (200, 200, 22, 5), (400, 400, 6, 6)])
    dr_prob = np.array([0.9, 0.8, 0.1])
    to_lp = route_blobs(c, dr_prob >= 0.5, config=cfg)
    p = place_lp_windows(c, to_lp, config=cfg, cnn=cnn)
    assert len(p) == 1
    heat = np.stack([heat_target(p.origins[0], np.array([[205.0, 202.0], [216.0, 202.0]]), window=45,
                                 output=15, sigma=0.7)])
    fd = detections_from_outputs(7, c, dr_prob, p, heat, config=cfg, cnn=cnn)
    assert fd.frame == 7 and fd.flags == ()
    direct = [d for d in fd.detections if d.source == "direct"]
    reg = [d for d in fd.detections if d.source == "regressed"]
    assert len(direct) == 1 and direct[0].candidate == 0 and direct[0].score == pytest.approx(0.9)
    assert len(reg) == 2 and all(d.candidate == 1 and d.window == 0 for d in reg)
    got = sorted((d.x, d.y) for d in reg)
    np.testing.assert_allclose(got, [(205, 202), (216, 202)], atol=0.6)
    # the same heat map, but N_dr now rejects the merged blob: its regressed detections vanish
    fd2 = detections_from_outputs(7, c, np.array([0.9, 0.2, 0.1]), p, heat, config=cfg, cnn=cnn)
    assert [d.source for d in fd2.detections] == ["direct"]


def test_missing_lp_window_is_flagged() -> None:
    cfg, cnn = RefineConfig(), CNNConfig()
    c = _cands([(100, 100, 8, 4), (110, 100, 8, 4)])
    fd = detections_from_outputs(3, c, np.array([0.9, 0.9]), LPPlacement.empty(),
                                 np.zeros((0, 15, 15)), config=cfg, cnn=cnn)
    assert "lp-window-missing" in fd.flags and len(fd) == 2


def test_matching_is_one_to_one_and_maximal() -> None:
    det = np.array([[0.0, 0.0], [6.0, 0.0]])
    truth = np.array([[3.0, 0.0], [14.0, 0.0]])
    # greedy nearest on detection 0 would take truth 0 and leave detection 1 with truth 1 at 8 px
    pairs = match_points(det, truth, 10)
    assert len(pairs) == 2
    assert len(match_points(det, np.array([[3.0, 0.0]]), 10)) == 1
    assert len(match_points(det, np.array([[30.0, 0.0]]), 10)) == 0


def test_count_frame_ignores_stopped_vehicles_as_truth() -> None:
    gt = GroundTruth(4, np.array([1, 2, 3]), np.array([[10.0, 10], [50, 50], [90, 90]]), np.zeros((3, 2)),
                     np.array([True, True, False]), np.full(3, 8.0), np.full(3, 4.0))
    c = count_frame(np.array([[12.0, 11], [90, 91], [300, 300]]), gt, 10)
    assert (c.tp, c.fp, c.fn) == (1, 2, 1)
    assert Counts(1, 2, 1).f1 == pytest.approx(2 * (1 / 3) * 0.5 / (1 / 3 + 0.5))


def test_observable_region() -> None:
    shift = np.array([[1, 0, 30.0], [0, 1, 0], [0, 0, 1]])
    inside = observable(np.array([[10.0, 50], [60, 50], [99, 50]]), (100, 100), [shift])
    np.testing.assert_array_equal(inside, [False, True, True])


def test_observable_points_use_the_l_previous_frames() -> None:
    """Camera panning 30 px per frame: with L = 2, frame 3 saw points right of x = 60 in both frames
    before it (x >= 61 with the 1 px margin); frame 2 lacks two previous homographies."""
    shift = np.array([[1, 0, 30.0], [0, 1, 0], [0, 0, 1]])
    homs = {2: shift, 3: shift}
    pts = np.array([[10.0, 50], [45, 50], [70, 50]])
    got = observable_points({2: pts, 3: pts}, homs, (100, 100), 2)
    np.testing.assert_array_equal(got[3], pts[2:])
    assert got[2].shape == (0, 2)
