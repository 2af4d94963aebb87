"""The detection rule beyond the paper: blobs routed to N_lp by their area, and N_lp's twin peaks merged.

Judges: hand-computed blob areas and peak positions (the cell-centre formula of
:mod:`wamival.detect.refine`, the value-weighted centroid worked out by hand), and for the certifier
the detector's own rule (:func:`wamival.detect.refine.detections_from_outputs`): a detection the
certifier calls certain at a blob's centroid must be one the detector makes there.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from wamival.certify.run import RunCertifier
from wamival.config import CNNConfig, Config, RefineConfig
from wamival.detect.refine import detections_from_outputs, large_blobs, place_lp_windows, route_blobs
from wamival.types import (
    Candidates,
    FrameDetections,
    FrameRecord,
    RegistrationResult,
)


def _cands(boxes: list[tuple[int, int, int, int]], areas: list[int] | None = None) -> Candidates:
    b = np.array(boxes, np.int64).reshape(-1, 4)
    xy = np.stack([b[:, 0] + (b[:, 2] - 1) / 2, b[:, 1] + (b[:, 3] - 1) / 2], axis=1)
    area = np.array(areas if areas is not None else b[:, 2] * b[:, 3], np.int64)
    return Candidates(xy.astype(float), area, b)


def test_the_default_area_rule_sends_a_merged_pair_below_twenty_pixels_to_lp() -> None:
    # isolated kept blobs: one vehicle (8x5 = 40 px), two merged vehicles (12x8 = 96 px, under 20x20)
    # and a blob of exactly the threshold's 75 px (15x5; not more: stays direct)
    c = _cands([(100, 100, 8, 5), (300, 300, 12, 8), (500, 500, 15, 5)])
    kept = np.ones(3, bool)
    assert RefineConfig().large_blob_area_px == 75
    np.testing.assert_array_equal(route_blobs(c, kept, config=RefineConfig()), [False, True, False])
    np.testing.assert_array_equal(large_blobs(c, config=RefineConfig()), [False, True, False])
    # 0 is the paper's rule alone (the 20x20 box): every one of them is direct
    paper = RefineConfig(large_blob_area_px=0)
    np.testing.assert_array_equal(route_blobs(c, kept, config=paper), [False, False, False])
    # a blob N_dr rejected is never routed, however large
    np.testing.assert_array_equal(route_blobs(c, np.array([True, False, True]), config=RefineConfig()),
                                  [False, False, False])


def test_area_counts_pixels_not_the_box() -> None:
    """An L-shaped blob of 12x12 box has 44 pixels: its area, not its box's 144, is the rule's."""
    c = _cands([(100, 100, 12, 12), (300, 300, 12, 12)], areas=[44, 80])
    np.testing.assert_array_equal(large_blobs(c, config=RefineConfig()), [False, True])


def _one_window(peaks: list[tuple[int, int, float]], cfg: RefineConfig
                ) -> tuple[FrameDetections, tuple[int, int], tuple[int, int]]:
    """One 25x12 blob (routed by the 20 px rule) under one N_lp window whose heat map holds ``peaks``
    (row and column offsets from the cell under the blob's centroid, value); returns the detections,
    the window origin and that base cell."""
    cnn = CNNConfig()
    c = _cands([(200, 195, 25, 12)])
    placement = place_lp_windows(c, np.array([True]), config=cfg, cnn=cnn)
    assert len(placement) == 1
    ox, oy = (int(v) for v in placement.origins[0])
    base = (round((c.xy[0, 1] - oy - 1) / 3), round((c.xy[0, 0] - ox - 1) / 3))
    heat = np.zeros((15, 15))
    for dr, dc, value in peaks:
        heat[base[0] + dr, base[1] + dc] = value
    fd = detections_from_outputs(4, c, np.array([0.9]), placement, heat[None], config=cfg, cnn=cnn)
    return fd, (ox, oy), base


TWINS = [(0, -1, 0.8), (0, 0, 0.05), (0, 1, 0.6)]  # two peaks two cells apart on one row, a dip between


def test_twin_peaks_six_pixels_apart_on_one_blob_are_merged_by_default() -> None:
    fd, (ox, oy), (r, c) = _one_window(TWINS, RefineConfig())
    # by hand: the 0.8 peak's centroid moves 0.05 / 0.85 cell right, the 0.6 one's 0.05 / 0.65 cell
    # left; a cell is 3 px and its centre 1 px in
    x_hi = ox + 3 * (c - 1 + 0.05 / 0.85) + 1
    x_lo = ox + 3 * (c + 1 - 0.05 / 0.65) + 1
    assert 4.0 < x_lo - x_hi < 6.0  # the twin-peak distance that the old 4 px radius left as two
    assert [(d.source, d.score) for d in fd.detections] == [("regressed", 0.8)]
    assert fd.detections[0].x == pytest.approx(x_hi) and fd.detections[0].y == pytest.approx(oy + 3 * r + 1)
    # at the old radius both stay: the duplicate the merge removes
    old = _one_window(TWINS, RefineConfig(dedupe_px=4.0))[0]
    assert sorted(d.x for d in old.detections) == pytest.approx([x_hi, x_lo])


def test_peaks_a_diagonal_two_cells_apart_are_two_vehicles() -> None:
    """Peaks two cells apart on a diagonal: 3 * 2 * sqrt(2) = 8.49 px, beyond the merge radius."""
    fd, (ox, oy), (r, c) = _one_window([(-1, -1, 0.8), (1, 1, 0.6)], RefineConfig())
    got = sorted((d.x, d.y) for d in fd.detections)
    want = [(ox + 3 * (c + k) + 1, oy + 3 * (r + k) + 1) for k in (-1, 1)]
    np.testing.assert_allclose(got, want)


@pytest.mark.parametrize("value", [-1, -75])
def test_a_negative_area_is_refused_naming_the_key(value: int) -> None:
    with pytest.raises(ValueError, match="refine.large_blob_area_px must be >= 0"):
        Config().with_overrides([f"refine.large_blob_area_px={value}"])


def _record(c: Candidates, dr_prob: np.ndarray, config: Config) -> FrameRecord:
    k = len(c)
    cnn = config.cnn
    ch = cnn.n_previous + 1
    to_lp = route_blobs(c, dr_prob >= config.refine.dr_threshold, config=config.refine)
    placement = place_lp_windows(c, to_lp, config=config.refine, cnn=cnn)
    m, g = len(placement), cnn.lp_output
    heat = np.zeros((m, g, g), np.float32)
    dets = detections_from_outputs(3, c, dr_prob, placement, heat, config=config.refine, cnn=cnn,
                                   cur_from_prev=np.eye(3))
    return FrameRecord(3, RegistrationResult(np.eye(3), 100, 100, True), c, np.zeros((k, 2), np.int64),
                       np.zeros((k, ch, cnn.dr_window, cnn.dr_window), np.uint8), dr_prob.astype(np.float32),
                       to_lp, placement, np.zeros((m, ch, cnn.lp_window, cnn.lp_window), np.uint8), heat,
                       dets, {})


def test_the_certifier_calls_a_centroid_certain_only_where_the_detector_puts_a_direct_detection() -> None:
    """Two blobs surely kept, each alone, both under 20x20 px: the 40 px one is a direct detection in
    every outcome (certain); the 96 px one goes to N_lp, which may find no peak (the heat maps of the
    record: all zero), so no detection is certain at its centroid."""
    c = _cands([(100, 100, 8, 5), (300, 300, 12, 8)])
    dr_prob = np.ones(2)
    config = Config()
    rec = _record(c, dr_prob, config)
    surely_kept = SimpleNamespace(stays_rejected=False, keeps_vehicle=True)
    no_peak = SimpleNamespace(possible_peaks=lambda: np.zeros(0, np.int64))
    certifier = SimpleNamespace(dr=lambda *a, **k: surely_kept, lp=lambda *a, **k: no_peak,
                                dr_many=lambda windows, *a, **k: [surely_kept] * len(windows))
    cache = SimpleNamespace(record=lambda frame: rec)
    run = RunCertifier(cache, certifier, config, radii=False, realise=False)  # type: ignore[arg-type]
    for i in range(2):
        claims = run.possibilities(3, c.xy[i], 5.0, levels=3)
        made = np.hypot(*(rec.detections.xy - c.xy[i]).T) < 1e-9 if len(rec.detections) else np.zeros(0, bool)
        # the judge: the detector's own outcome (no peak); a certain claim must be a detection it made
        for p in claims:
            if p.certain:
                assert made.any(), (i, p)
        assert any(p.certain for p in claims) == bool(made.any())
    assert [d.candidate for d in rec.detections.detections] == [0]
