"""Chunked detection (``wamival detect --executor ray --workers N``) equals one process over the scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from wamival.config import Config
from wamival.detect.chunked import plan_chunks

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def single_process(scene_dir: Path) -> list:
    from wamival.detect.models import load_default_models
    from wamival.detect.pipeline import detect_scene
    from wamival.scene.directory import open_scene

    return detect_scene(open_scene(scene_dir), config=Config(), models=load_default_models(), progress=False)


def _assert_same(records: list, want: list) -> None:
    assert [r.frame for r in records] == [r.frame for r in want] == list(range(1, len(want) + 1))
    for got, ref in zip(records, want, strict=True):
        assert got.flags == ref.flags, got.frame
        np.testing.assert_array_equal(got.candidates.xy, ref.candidates.xy)
        np.testing.assert_array_equal(got.dr_prob, ref.dr_prob)
        np.testing.assert_array_equal(got.lp_heatmaps, ref.lp_heatmaps)
        assert got.detections.detections == ref.detections.detections, got.frame
        if ref.detections.cur_from_prev is None:
            assert got.detections.cur_from_prev is None
        else:
            np.testing.assert_array_equal(got.detections.cur_from_prev, ref.detections.cur_from_prev)
    assert sum(len(r.detections) for r in want) > 0


def test_plan_covers_every_frame_once_with_l_frames_of_overlap() -> None:
    for n, chunks in ((14, 2), (17, 5), (3, 8), (1, 1)):
        plan = plan_chunks(n, chunks=chunks, overlap=5)
        reported = [f for c in plan for f in range(c.first, c.last + 1)]
        assert reported == list(range(1, n + 1))
        assert all(c.start == max(1, c.first - 5) for c in plan)
    with pytest.raises(ValueError, match="at least one frame"):
        plan_chunks(0, chunks=2, overlap=5)


def test_chunks_in_this_process_equal_one_pass(scene_dir: Path, single_process: list) -> None:
    from wamival.campaign.executors import LocalExecutor
    from wamival.detect.chunked import detect_scene_chunked

    records = detect_scene_chunked(scene_dir, config=Config(), executor=LocalExecutor(1), chunks=3,
                                   show_progress=False)
    _assert_same(records, single_process)


def test_chunks_on_local_ray_equal_one_pass(scene_dir: Path, single_process: list, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("ray", reason="the ray extra is not installed")
    from wamival.cli import main
    from wamival.detect.detections_io import read_detections_csv

    out = tmp_path / "det.csv"
    assert main(["detect", str(scene_dir), "--out", str(out), "--executor", "ray", "--workers", "2"]) == 0
    assert "2 chunks" in capsys.readouterr().out
    frames = read_detections_csv(out)
    assert [f.frame for f in frames] == [r.frame for r in single_process]
    for got, ref in zip(frames, single_process, strict=True):
        np.testing.assert_allclose(got.xy, ref.detections.xy, atol=1e-9, rtol=0)
        assert [d.source for d in got.detections] == [d.source for d in ref.detections.detections]


def test_bad_executor_options_are_one_line_errors(scene_dir: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from wamival.cli import main

    out = str(tmp_path / "d.csv")
    assert main(["detect", str(scene_dir), "--out", out, "--workers", "0"]) == 2
    assert "--workers must be an integer >= 1" in capsys.readouterr().err
    assert main(["detect", str(scene_dir), "--out", out, "--ray-address", "auto"]) == 2
    assert "--ray-address needs --executor ray" in capsys.readouterr().err
    assert not (tmp_path / "d.csv").exists()
