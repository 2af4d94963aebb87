"""Track CSV round trip, the homography chain of the picture, and the picture itself."""

from __future__ import annotations

import numpy as np
import pytest

from wamival.config import TrackConfig
from wamival.errors import InputError
from wamival.track.plot import plot_track, start_from_frame_chain
from wamival.track.track_io import COLUMNS, read_track_csv, write_track_csv
from wamival.track.tracker import run_tracker
from wamival.types import Detection, FrameDetections


def _track():
    dets = []
    for i in range(12):
        det = Detection(40.0 + 3 * i, 50.0 + 2 * i, 0.9, "regressed", 2, 1, 30 + i)
        found = () if i in (4, 5) else (det,)
        h = None if i in (0, 7) else np.array([[1.0, 0.0, 0.5], [0.0, 1.0, -0.25], [0.0, 0.0, 1.0]])
        dets.append(FrameDetections(i + 1, found, h))
    config = TrackConfig(update_at_start=True)
    return run_tracker(dets, start_xy=np.array([41.0, 49.0]), start_frame=1, config=config, target_id=5)


def test_track_csv_round_trip(tmp_path):
    track = _track()
    path = tmp_path / "track.csv"
    write_track_csv(path, track)
    header = path.read_text().splitlines()[0].split(",")
    assert tuple(header) == COLUMNS and header[:3] == ["frame", "x", "y"]
    back = read_track_csv(path, target_id=5)
    assert len(back) == len(track) and back.target_id == 5
    for a, b in zip(track.steps, back.steps, strict=True):
        assert a.frame == b.frame
        np.testing.assert_array_equal(a.mean, b.mean)
        np.testing.assert_array_equal(a.covariance, b.covariance)
        assert (a.detection_key, a.detection_index, a.coasted, a.halted, a.homography_missing) == (
            b.detection_key, b.detection_index, b.coasted, b.halted, b.homography_missing)
        np.testing.assert_equal(a.distance, b.distance)
    assert back.steps[4].coasted and back.steps[4].detection_key is None
    assert back.steps[7].homography_missing
    assert back.steps[0].detection_key == "lp:w1:p30"


def test_track_csv_bad_input(tmp_path):
    path = tmp_path / "t.csv"
    write_track_csv(path, _track())
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], lines[1].replace(",", ",x", 1)]) + "\n")
    with pytest.raises(ValueError, match="line 2 is malformed"):
        read_track_csv(path)
    path.write_text("\n".join([lines[0], lines[1], lines[3]]) + "\n")
    with pytest.raises(ValueError, match="consecutive"):
        read_track_csv(path)
    with pytest.raises(FileNotFoundError):
        read_track_csv(tmp_path / "none.csv")


@pytest.mark.parametrize(("column", "value", "message"), [
    ("x", "nan", "must be finite"), ("cov_x_x", "inf", "must be finite"), ("frame", "0", "below 1"),
    ("coasted", "2", "must be 0 or 1"), ("detection_index", "-2", "below -1"), ("distance", "-1", "negative"),
])
def test_track_csv_values_out_of_range_are_input_errors_naming_the_line(tmp_path, column, value, message):
    path = tmp_path / "t.csv"
    write_track_csv(path, _track())
    lines = path.read_text().splitlines()
    cells = lines[2].split(",")
    cells[COLUMNS.index(column)] = value
    path.write_text("\n".join([lines[0], lines[1], ",".join(cells)]) + "\n")
    with pytest.raises(InputError, match=f"{path}: line 3: .*{message}"):
        read_track_csv(path)


def test_start_from_frame_chain_inverts_the_composed_motion():
    shift = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, -1.0], [0.0, 0.0, 1.0]])
    chain = start_from_frame_chain({2: shift, 3: shift, 4: None}, 1, 4)
    np.testing.assert_allclose(chain[1], np.eye(3))
    np.testing.assert_allclose(chain[3][:2, 2], [-4.0, 2.0])
    np.testing.assert_allclose(chain[4], chain[3])


def test_plot_writes_a_png(tmp_path):
    import matplotlib.image

    track = _track()
    image = (np.arange(200 * 300) % 251).astype(np.uint8).reshape(200, 300)
    chain = start_from_frame_chain({}, 1, track.steps[-1].frame)
    truth = track.xy + 1.0
    truth[3] = np.nan
    path = tmp_path / "t.png"
    plot_track(path, image, track, start_from_frame=chain, truth_xy=truth)
    png = matplotlib.image.imread(path)
    assert png.ndim == 3 and png.shape[0] > 100 and png.shape[1] > 100
