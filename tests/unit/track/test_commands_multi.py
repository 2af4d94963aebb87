"""``wamival track --tracker multi`` (one target, --all), tracking without a scene, and its bad input."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest

from wamival.cli import main
from wamival.detect.detections_io import homographies_path, write_detections_csv
from wamival.scene.directory import open_scene, write_scene
from wamival.scene.params import preset
from wamival.scene.synthetic import make_scene
from wamival.track.evaluate import detections_from_truth, visible_moving_targets
from wamival.track.multi import run_multi_tracker
from wamival.track.multi_io import read_tracks_csv
from wamival.track.track_io import read_track_csv

FRAMES = 14


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    params = preset("small").replace(height=384, width=448)
    write_scene(make_scene("small", seed=3, frames=FRAMES, params=params), root / "scene",
                contact_sheet=False, show_progress=False)
    scene = open_scene(root / "scene")
    frames = [scene.frame(i) for i in range(1, FRAMES + 1)]
    truths = [f.truth for f in frames]
    homographies = {f.index: f.cur_from_prev for f in frames if f.cur_from_prev is not None}
    dets = detections_from_truth(truths, homographies, frame_shape=scene.shape, rng=np.random.default_rng(0),
                                 noise_px=0.5, miss_rate=0.0, clutter_per_mpx=0.0)
    write_detections_csv(root / "det.csv", dets)
    targets = visible_moving_targets(truths, start_frame=4, steps=10, frame_shape=scene.shape, margin=5.0)
    assert targets, "the test scene needs a vehicle moving for 10 frames"
    return root, targets[0], truths, dets


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_multi_follows_the_track_that_holds_the_target(scene_dir, tmp_path, capsys):
    root, vid, truths, _ = scene_dir
    out = tmp_path / "track.csv"
    assert main(["track", str(root / "scene"), "--target-id", str(vid), "--frame", "4", "--steps", "10",
                 "--tracker", "multi", "--detections", str(root / "det.csv"), "--out", str(out)]) == 0
    track = read_track_csv(out)
    assert [s.frame for s in track.steps] == list(range(4, 14))
    errors = [np.hypot(*(s.mean[:2] - truths[s.frame - 1].position_of(vid))) for s in track.steps]
    assert max(errors) < 3.0
    assert "multi-target track" in capsys.readouterr().err


def test_all_tracks_without_a_scene_directory(scene_dir, tmp_path):
    """--all with only a detections CSV and a homographies CSV given apart: the tracker's confirmed
    tracks on frames F..F+N-1, columns frame,track_id,x,y first."""
    root, _, _, dets = scene_dir
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(root / "det.csv", alone / "stream.csv")
    shutil.copy(homographies_path(root / "det.csv"), alone / "camera.csv")
    out = tmp_path / "tracks.csv"
    assert main(["track", "--all", "--tracker", "multi", "--frame", "3", "--steps", "8",
                 "--detections", str(alone / "stream.csv"), "--homographies", str(alone / "camera.csv"),
                 "--out", str(out)]) == 0
    rows = _rows(out)
    assert list(rows[0])[:4] == ["frame", "track_id", "x", "y"]
    got = read_tracks_csv(out)
    assert got.frame.min() == 3 and got.frame.max() == 10
    expected = run_multi_tracker(dets, last_frame=10, config=_multi())
    for f in (3, 10):
        ft = expected.frame(f)
        ids, xy = got.at(f)
        keep = np.isin(ft.ids, expected.confirmed_ids())
        np.testing.assert_array_equal(ids, ft.ids[keep])
        np.testing.assert_allclose(xy, ft.mean[keep, :2], rtol=0, atol=1e-9)


def _multi():
    from wamival.config import TrackConfig

    return TrackConfig(tracker="multi", max_steps=8)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--all"], "--all writes every track of the multi-target tracker; add --tracker multi"),
        (["--start", "10,10", "--tracker", "multi", "--homographies", "h.csv"], "--homographies goes with"),
    ],
)
def test_bad_combinations_are_one_line_errors(extra, message, scene_dir, tmp_path, capsys):
    root = scene_dir[0]
    assert main(["track", str(root / "scene"), "--frame", "3", *extra, "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_detections_without_homographies_name_the_file_and_the_fix(scene_dir, tmp_path, capsys):
    root = scene_dir[0]
    shutil.copy(root / "det.csv", tmp_path / "bare.csv")
    assert main(["track", "--all", "--tracker", "multi", "--frame", "3", "--detections",
                 str(tmp_path / "bare.csv"), "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "bare.csv has no homographies" in err and "pass --homographies CSV" in err
    assert not (tmp_path / "o.csv").exists()


def test_target_id_without_a_scene_is_an_error(scene_dir, tmp_path, capsys):
    root = scene_dir[0]
    assert main(["track", "--target-id", "1", "--frame", "3", "--detections", str(root / "det.csv"),
                 "--out", str(tmp_path / "o.csv")]) == 2
    assert "--target-id needs SCENE_DIR" in capsys.readouterr().err


def test_no_track_near_the_start_point(scene_dir, tmp_path, capsys):
    root = scene_dir[0]
    assert main(["track", str(root / "scene"), "--start", "1,1", "--frame", "4", "--tracker", "multi",
                 "--detections", str(root / "det.csv"), "--out", str(tmp_path / "o.csv")]) == 2
    assert "no multi-target track within 10 px" in capsys.readouterr().err
