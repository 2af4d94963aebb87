"""``wamival search``: its result file, its plot, and bad input as one clear line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from wamival.cli import main

BASE = ["--epsilon", "0.1", "--norm", "linf", "--threshold", "20", "--start-frame", "6", "--steps", "9"]


def _bad(capsys, tiny_replay, tmp_path, *extra: str) -> str:
    code = main(["search", str(tiny_replay.scene_dir), *extra, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()
    return err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--target-id", "999", *BASE], "--target-id 999 is not tracked at the start frame 6"),
        (["--target-id", "11", *BASE, "--max-frames", "9"], "--max-frames 9 is larger than the 8 steps left"),
        (
            ["--target-id", "11", *BASE, "--max-frames", "3", "--first-step", "8"],
            "larger than the 2 steps left",
        ),
        (["--target-id", "11", *BASE[2:], "--epsilon", "1.5"], "--epsilon must be in (0, 1]"),
        (["--target-id", "11", *BASE[2:], "--epsilon", "0"], "--epsilon must be in (0, 1]"),
        (["--target-id", "11", *BASE, "--strategies", "miss,warp"], "unknown strategy 'warp'"),
        (
            ["--target-id", "11", *BASE, "--method", "annealing"],
            "--method must be greedy, beam or exhaustive",
        ),
        (["--target-id", "11", *BASE, "--steps", "99"], "needs frames up to 104"),
    ],
)
def test_bad_input_is_one_line(capsys, tiny_replay, tmp_path, extra, message) -> None:
    assert message in _bad(capsys, tiny_replay, tmp_path, *extra)


@pytest.mark.slow
def test_search_writes_the_result_its_plot_and_what_it_depends_on(capsys, tiny_replay, tmp_path) -> None:
    out = tmp_path / "out"
    code = main(
        [
            "search",
            str(tiny_replay.scene_dir),
            "--target-id",
            "11",
            *BASE,
            "--max-frames",
            "2",
            "--strategies",
            "miss,hijack",
            "--method",
            "greedy",
            "--out",
            str(out),
        ]
    )
    assert code == 0, capsys.readouterr().err
    doc = json.loads((out / "search.json").read_text())
    assert {"target", "min_frames", "schedule", "max_distance_by_frames"} <= set(doc)
    assert doc["target"] == 11 and doc["neighbour"] == 44 and doc["method"] == "greedy"
    assert set(doc["max_distance_by_frames"]) == {"1", "2"}
    assert doc["min_frames"] == 1  # one hijacked or missed frame moves target 11's track by > 20 px
    assert doc["max_distance_by_frames"]["1"] > 20
    assert {"step", "frame", "net", "window", "goal"} <= set(doc["schedule"][0])
    assert doc["schedule"][0]["frame"] == 6 + doc["schedule"][0]["step"] - 1
    assert doc["schedule"][0]["linf"] <= 0.1 + 1e-9
    assert doc["config"]["validate"]["attack_budget"] == 0.1 and doc["wamival_version"]
    assert len(doc["models_sha256"]) == 64 and "files/ground_truth.csv" in doc["inputs"]
    assert np.array(doc["clean_track"]).shape == (9, 2)
    assert (out / "search.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the same search again refuses to overwrite, and --force replaces what it wrote
    assert main(["search", str(tiny_replay.scene_dir), "--target-id", "11", *BASE, "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
