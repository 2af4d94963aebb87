"""`trackers = ["paper", "multi"]`: one campaign grid on both trackers, and the report side by side."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from wamival.campaign.store import load_store
from wamival.cli import main

GRID = """
targets = [10]
start_frame = 6
steps = 9
starts = [3]
lengths = [1, 2]
thresholds = [5.0, 20.0]
"""


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from wamival.scene.directory import write_scene
    from wamival.scene.params import preset
    from wamival.scene.synthetic import make_scene

    root = tmp_path_factory.mktemp("trackers_scene") / "scene"
    params = preset("small").replace(height=512, width=512)
    write_scene(make_scene("small", seed=1, frames=14, params=params), root)
    return root


def _records(path: Path):
    with load_store(path) as store:
        return store.records(), store.config


@pytest.mark.slow
def test_both_trackers_run_the_same_grid_and_report_side_by_side(scene_dir: Path, tmp_path: Path) -> None:
    both = tmp_path / "both.toml"
    both.write_text(f'scene = "{scene_dir}"\n{GRID}trackers = ["paper", "multi"]\n', encoding="utf-8")
    alone = tmp_path / "paper.toml"
    alone.write_text(f'scene = "{scene_dir}"\n{GRID}', encoding="utf-8")
    assert main(["campaign", str(both), "--out", str(tmp_path / "both"), "--workers", "1"]) == 0
    assert main(["campaign", str(alone), "--out", str(tmp_path / "alone"), "--workers", "1"]) == 0

    paper, paper_config = _records(tmp_path / "both" / "paper" / "results.sqlite")
    multi, multi_config = _records(tmp_path / "both" / "multi" / "results.sqlite")
    reference, _ = _records(tmp_path / "alone" / "results.sqlite")
    assert paper_config["config"]["track"]["tracker"] == "paper"
    assert multi_config["config"]["track"]["tracker"] == "multi"
    # one clean detector run for both; the paper tracker's results are those of a paper-only campaign
    assert (tmp_path / "both" / "cache" / "meta.json").is_file()
    assert not (tmp_path / "both" / "paper" / "cache").exists()
    assert [r.key for r in paper] == [r.key for r in reference] == [r.key for r in multi]
    for a, b in zip(paper, reference, strict=True):
        np.testing.assert_array_equal(a.original, b.original)
        np.testing.assert_array_equal(a.attacked, b.attacked)
    # the multi-target runs follow each target's track and record what the attack did to identities
    assert all(r.ok and len(r.original) == 9 for r in multi)
    for r in multi:
        info = r.extra["multi"]
        assert info["target_switches"] >= 0 and info["other_damaged"] <= info["other_tracks"]
    assert any(not np.array_equal(a.original, b.original) for a, b in zip(paper, multi, strict=True))

    assert main(["report", str(tmp_path / "both")]) == 0
    report = tmp_path / "both" / "report"
    page = (report / "index.html").read_text(encoding="utf-8")
    assert (report / "paper" / "index.html").is_file() and (report / "multi" / "index.html").is_file()
    assert "Identities under attack (multi tracker)" in page and "Q1 converged back" in page
    assert 'src="paper/heat_' in page and 'src="multi/heat_' in page
