"""`certify = true` end to end: every run gets a verdict, runs.csv its column, the report the section."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from wamival.campaign.store import load_store
from wamival.cli import main


@pytest.mark.slow
def test_a_certifying_campaign_gives_every_run_a_verdict(scene_dir: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'scene = "{scene_dir}"\ntargets = [10]\nstart_frame = 6\nsteps = 9\nstarts = [3]\n'
                   "lengths = [1, 2]\nthresholds = [5.0, 500.0]\nattack_budgets = [0.003, 0.1]\n"
                   "certify = true\n", encoding="utf-8")
    out = tmp_path / "out"
    assert main(["campaign", str(cfg), "--out", str(out), "--workers", "1"]) == 0
    with load_store(out / "results.sqlite") as store:
        records = store.records()
    assert len(records) == 4 and all(r.ok and len(r.verdicts) == 2 for r in records)
    for r in records:
        for violated, verdict in zip(r.violated, r.verdicts, strict=True):
            assert (verdict == "violated") == violated
        if r.key.attack_budget == 0.003:  # below one grey level: nothing can change
            assert r.verdicts == ("certified", "certified")
        assert all(w["certified_levels"] is not None for w in r.extra["certify"]["windows"])
    assert main(["report", str(out)]) == 0
    report = out / "report"
    with (report / "runs.csv").open(encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4 and all(len(row["verdict"].split()) == 2 for row in rows)
    page = (report / "index.html").read_text(encoding="utf-8")
    assert "Certified verdicts" in page and (report / "verdicts.csv").is_file()
