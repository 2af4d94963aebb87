"""The tracks CSV leaves out a deleted track's tail (its coasted steps after its last detection) unless
``tails=True`` (``track.multi_write_tails``); coasts inside a track are always written."""

from __future__ import annotations

import numpy as np

from wamival.config import TrackConfig
from wamival.track.multi import run_multi_tracker
from wamival.track.multi_io import confirmed_rows, read_tracks_csv, write_tracks_csv
from wamival.types import Detection, FrameDetections

CONFIG = TrackConfig(tracker="multi", delete_misses=3)


def _stream() -> list[FrameDetections]:
    """One vehicle along y = 50, detected on frames 1-9 but 6, then gone (it parked) on frames 10-16."""
    frames = []
    for t in range(1, 17):
        dets = (Detection(20.0 + 8 * t, 50.0, 1.0, "direct", 0),) if t < 10 and t != 6 else ()
        frames.append(FrameDetections(t, dets, None if t == 1 else np.eye(3)))
    return frames


def test_the_tail_is_left_out_and_the_inner_coast_kept(tmp_path):
    result = run_multi_tracker(_stream(), config=CONFIG)
    deleted_on = [ft.frame for ft in result.frames if ft.deleted.any()]
    assert deleted_on == [12]  # the third miss after frame 9
    rows = confirmed_rows(result, first_frame=1, last_frame=16)
    assert rows.frame.tolist() == list(range(1, 10))  # frame 6 (an inner coast) included, 10-12 not
    with_tails = confirmed_rows(result, first_frame=1, last_frame=16, tails=True)
    assert with_tails.frame.tolist() == list(range(1, 13))
    path = tmp_path / "tracks.csv"
    assert write_tracks_csv(path, result) == 1
    assert read_tracks_csv(path).frame.tolist() == list(range(1, 10))
    write_tracks_csv(path, result, tails=True)
    assert read_tracks_csv(path).frame.tolist() == list(range(1, 13))


def test_a_track_alive_at_the_end_keeps_its_coasts():
    result = run_multi_tracker(_stream()[:11], config=CONFIG)  # frames 1-11: coasting, not yet deleted
    assert confirmed_rows(result, first_frame=1, last_frame=11).frame.tolist() == list(range(1, 12))
