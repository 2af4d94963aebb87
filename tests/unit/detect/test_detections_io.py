"""Round trips and bad input of the detections file."""

from __future__ import annotations

import numpy as np
import pytest

from wamival.detect.detections_io import (
    frames_path,
    homographies_path,
    read_detections_csv,
    write_detections_csv,
)
from wamival.types import Detection, FrameDetections


def _frames(rng: np.random.Generator) -> list[FrameDetections]:
    out = []
    for frame in range(3, 8):
        dets = tuple(
            Detection(float(rng.uniform(0, 500)), float(rng.uniform(0, 400)), float(rng.uniform()),
                      "direct" if i % 2 else "regressed", candidate=i, window=-1 if i % 2 else i + 10,
                      peak=-1 if i % 2 else 7 * i)
            for i in range(int(rng.integers(0, 4)))
        )
        scale = np.array([[1, 1, 100], [1, 1, 100], [1e-3, 1e-3, 0]])
        h = None if frame in (3, 5) else np.eye(3) + rng.normal(0, 1e-3, (3, 3)) * scale
        flags = ("registration-failed",) if frame == 5 else ()
        out.append(FrameDetections(frame, dets, h, flags))
    out[2] = FrameDetections(5, (), None, ("registration-failed",))
    return out


def test_round_trip_keeps_every_field(tmp_path):
    frames = _frames(np.random.default_rng(4))
    path = tmp_path / "det.csv"
    write_detections_csv(path, frames)
    assert homographies_path(path).is_file() and frames_path(path).is_file()
    back = read_detections_csv(path)
    assert [f.frame for f in back] == [f.frame for f in frames]
    for a, b in zip(frames, back, strict=True):
        assert a.detections == b.detections
        assert a.flags == b.flags
        if a.cur_from_prev is None:
            assert b.cur_from_prev is None
        else:
            np.testing.assert_array_equal(a.cur_from_prev, b.cur_from_prev)
    assert len(back[2]) == 0 and back[2].flags == ("registration-failed",)


def test_hand_made_file_without_siblings_infers_frames(tmp_path):
    path = tmp_path / "d.csv"
    path.write_text("frame,x,y,source,score,candidate,window,peak,extra\n"
                    "1,10.5,20,direct,0.9,0,-1,-1,foo\n2,11,21,regressed,0.8,3,1,17,bar\n")
    back = read_detections_csv(path)
    assert [f.frame for f in back] == [1, 2]
    assert back[1].detections[0].key == "lp:w1:p17"
    assert back[0].cur_from_prev is None


def test_missing_frame_is_named(tmp_path):
    path = tmp_path / "d.csv"
    path.write_text("frame,x,y,source,score,candidate,window,peak\n1,1,1,direct,1,0,-1,-1\n"
                    "3,1,1,direct,1,0,-1,-1\n")
    with pytest.raises(ValueError, match="frame 2 missing"):
        read_detections_csv(path)


def test_writer_refuses_a_gap(tmp_path):
    with pytest.raises(ValueError, match="frame 2 missing"):
        write_detections_csv(tmp_path / "d.csv", [FrameDetections(1), FrameDetections(3)])


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("1,abc,1,direct,1,0,-1,-1", "line 2 is malformed"),
        ("1,1,1,direct,1,0.5,-1,-1", "line 2 is malformed"),
        ("1,1,1,sideways,1,0,-1,-1", "line 2: detection source"),
        ("1,nan,1,direct,1,0,-1,-1", "non-finite"),
        ("0,1,1,direct,1,0,-1,-1", "numbered from 1"),
        ("1,1,1,direct", "line 2 is malformed"),
    ],
)
def test_malformed_rows_are_named(tmp_path, row, message):
    path = tmp_path / "d.csv"
    path.write_text("frame,x,y,source,score,candidate,window,peak\n" + row + "\n")
    with pytest.raises(ValueError, match=message):
        read_detections_csv(path)


def test_missing_column_and_missing_file(tmp_path):
    path = tmp_path / "d.csv"
    path.write_text("frame,x,y\n1,2,3\n")
    with pytest.raises(ValueError, match="missing column"):
        read_detections_csv(path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_detections_csv(tmp_path / "absent.csv")


def test_count_disagreeing_with_frame_list(tmp_path):
    path = tmp_path / "d.csv"
    write_detections_csv(path, [FrameDetections(1, (Detection(1.0, 2.0, 1.0, "direct", 0),))])
    with path.open("a") as fh:
        fh.write("1,5,5,direct,1,1,-1,-1\n")
    with pytest.raises(ValueError, match="out of step"):
        read_detections_csv(path)


def test_singular_homography_in_sibling_is_refused(tmp_path):
    path = tmp_path / "d.csv"
    write_detections_csv(path, [FrameDetections(1), FrameDetections(2, (), np.eye(3))])
    homographies_path(path).write_text(
        "from_frame,to_frame,h11,h12,h13,h21,h22,h23,h31,h32,h33\n1,2,1,0,0,2,0,0,0,0,1\n"
    )
    with pytest.raises(ValueError, match="singular"):
        read_detections_csv(path)
