"""A campaign with ``mode = "search"``: the grid and the schedule search side by side, and the report's
comparison of the two."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from wamival.campaign.store import load_store
from wamival.cli import main

CAMPAIGN = """
mode = "search"
targets = [11]
start_frame = 6
steps = 9
starts = [2, 3, 4]
lengths = [1, 2]
thresholds = [20.0, 40.0]
[search]
method = "greedy"
"""


def _toml(path: Path, scene: Path, text: str) -> Path:
    path.write_text(f'scene = "{scene}"\n{text}', encoding="utf-8")
    return path


@pytest.mark.slow
def test_a_search_campaign_compares_the_search_with_the_grid(scene_dir: Path, tmp_path: Path, capsys) -> None:
    cfg = _toml(tmp_path / "c.toml", scene_dir, CAMPAIGN)
    out = tmp_path / "out"
    assert main(["campaign", str(cfg), "--out", str(out), "--workers", "1"]) == 0
    printed = capsys.readouterr().out
    assert "6 runs done (0 failed)" in printed and "1 searches done" in printed
    docs = {p.name: json.loads(p.read_text()) for p in (out / "search").glob("*.json")}
    assert set(docs) == {"target11_linf_0.1.json"}
    for doc in docs.values():
        assert doc["attack_steps"] == [2, 5] and doc["max_frames"] == 2 and doc["method"] == "greedy"
        assert set(doc["min_frames_by_threshold"]) == {"20", "40"}
        assert doc["models_sha256"] and doc["config"]["validate"]["steps"] == 9
    with load_store(out / "results.sqlite") as store:
        records = store.records()
    # the aim, from the data: every grid violation is found by the search with at most the grid's k
    for doc in docs.values():
        for e, frames in doc["min_frames_by_threshold"].items():
            ks = [
                r.key.k
                for r in records
                if r.key.target == doc["target"] and r.violated[r.thresholds.index(float(e))]
            ]
            if ks:
                assert frames is not None and frames <= min(ks)

    assert main(["report", str(out)]) == 0
    capsys.readouterr()
    page = (out / "report" / "index.html").read_text()
    assert "Schedule search vs the grid" in page
    with (out / "report" / "search_vs_grid.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2  # 1 target x 2 thresholds
    assert {r["status"] for r in rows} <= {"both", "search only", "neither"}

    # resumed: the searches of the same settings are kept
    assert main(["campaign", str(cfg), "--out", str(out), "--workers", "1", "--resume"]) == 0
    assert "0 searches done, 1 already there" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (CAMPAIGN.replace('mode = "search"', 'mode = "hunt"'), "mode must be grid or search"),
        (CAMPAIGN.replace('mode = "search"\n', ""), 'a [search] table needs mode = "search"'),
        (CAMPAIGN.replace('method = "greedy"', 'method = "annealing"'), "search.method must be greedy, beam"),
        (
            CAMPAIGN.replace('method = "greedy"', "max_frames = 9"),
            "search.max_frames 9 is larger than the 4 steps left",
        ),
        (CAMPAIGN.replace('method = "greedy"', 'strategies = ["miss", "warp"]'), "unknown strategy 'warp'"),
        (CAMPAIGN.replace('method = "greedy"', "depth = 3"), "unknown key(s) search.depth"),
    ],
)
def test_bad_search_campaigns_are_one_line_before_any_work(
    scene_dir, tmp_path, capsys, text, message
) -> None:
    cfg = _toml(tmp_path / "c.toml", scene_dir, text)
    assert main(["campaign", str(cfg), "--out", str(tmp_path / "out"), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()
