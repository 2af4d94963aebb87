"""``wamival track`` on a small scene directory with detections simulated from its ground truth."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from wamival.cli import main
from wamival.detect.detections_io import read_detections_csv, write_detections_csv
from wamival.scene.directory import open_scene, write_scene
from wamival.scene.params import preset
from wamival.scene.synthetic import make_scene
from wamival.track.commands import parse_point
from wamival.track.evaluate import detections_from_truth, visible_moving_targets
from wamival.track.track_io import read_track_csv

FRAMES = 12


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
    targets = visible_moving_targets(truths, start_frame=2, steps=10, frame_shape=scene.shape, margin=5.0)
    assert targets, "the test scene needs a vehicle moving for 10 frames"
    return root, targets[0], truths


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_track_a_ground_truth_vehicle_with_plot(scene_dir, tmp_path, capsys):
    root, vid, truths = scene_dir
    out, png = tmp_path / "track.csv", tmp_path / "track.png"
    rc = main(["track", str(root / "scene"), "--target-id", str(vid), "--frame", "2", "--steps", "10",
               "--detections", str(root / "det.csv"), "--out", str(out), "--plot", str(png)])
    assert rc == 0
    rows = _rows(out)
    assert [int(r["frame"]) for r in rows] == list(range(2, 12))
    assert list(rows[0])[:3] == ["frame", "x", "y"]
    track = read_track_csv(out)
    errors = [np.hypot(*(s.mean[:2] - truths[s.frame - 1].position_of(vid))) for s in track.steps]
    assert max(errors) < 5.0
    assert png.stat().st_size > 10_000
    assert "error mean" in capsys.readouterr().err


def test_track_from_a_point_and_config_override(scene_dir, tmp_path):
    root, vid, truths = scene_dir
    x, y = truths[3].position_of(vid)
    out = tmp_path / "t.csv"
    rc = main(["--set", "track.update_at_start=true", "track", str(root / "scene"),
               "--start", f"{x + 2},{y - 1}", "--frame", "4", "--detections", str(root / "det.csv"),
               "--out", str(out)])
    assert rc == 0
    rows = _rows(out)
    assert len(rows) == FRAMES - 3  # the detections end before 30 steps
    assert rows[0]["detection_key"].startswith("direct:c")


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--target-id", "987654", "--frame", "2"], "vehicle 987654 is not in frame 2"),
        (["--start", "5000,10", "--frame", "2"], "outside the frame"),
        (["--start", "5;10", "--frame", "2"], "not of the form X,Y"),
        (["--start", "5,10", "--frame", "99"], "--frame 99 does not exist"),
        (["--start", "5,10", "--frame", "2", "--steps", "0"], "--steps must be an integer >= 1"),
    ],
)
def test_bad_input_is_one_clear_line(scene_dir, tmp_path, capsys, extra, message):
    root, _, _ = scene_dir
    rc = main(["track", str(root / "scene"), *extra, "--detections", str(root / "det.csv"),
               "--out", str(tmp_path / "t.csv")])
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "t.csv").exists()


def test_detections_with_a_missing_frame_are_refused(scene_dir, tmp_path, capsys):
    root, vid, _ = scene_dir
    dets = read_detections_csv(root / "det.csv")
    write_detections_csv(tmp_path / "d.csv", dets)
    lines = (tmp_path / "d_frames.csv").read_text().splitlines()
    (tmp_path / "d_frames.csv").write_text("\n".join(lines[:4] + lines[5:]) + "\n")
    rc = main(["track", str(root / "scene"), "--target-id", str(vid), "--frame", "2",
               "--detections", str(tmp_path / "d.csv"), "--out", str(tmp_path / "t.csv")])
    assert rc == 2
    assert "frame 4" in capsys.readouterr().err


def test_parse_point():
    np.testing.assert_array_equal(parse_point("1.5,-2"), [1.5, -2.0])
    for bad in ("1", "1,2,3", "a,b", "nan,1"):
        with pytest.raises(ValueError, match="--start"):
            parse_point(bad)
