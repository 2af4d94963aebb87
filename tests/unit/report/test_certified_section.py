"""The report's certified-verdicts section: fractions per setting and per (s, k), windows, CSVs."""

from __future__ import annotations

import dataclasses

import numpy as np

from wamival.report.certified import certified_section, verdict_fractions
from wamival.validate.records import RunKey, RunRecord


def _run(s: int, k: int, verdict: str, windows=()) -> RunRecord:
    xy = np.zeros((3, 2))
    r = RunRecord.from_tracks(RunKey(7, s, k, "miss", "linf", 0.1), xy, xy, same_location_px=1.0,
                              thresholds=(50.0,), distance="max")
    return dataclasses.replace(r, verdicts=(verdict,), extra={"certify": {"windows": list(windows)}})


def test_fractions_per_setting_and_cell_and_the_window_radii():
    w = {"frame": 9, "net": "dr", "index": 4, "goal": "not-vehicle", "certified_levels": 0,
         "attack_linf": 2 / 255}
    records = [_run(5, 1, "violated", [w]), _run(5, 1, "certified"), _run(5, 2, "unknown"),
               _run(6, 1, "certified", [{**w, "attack_linf": 5 / 255}])]
    counts = verdict_fractions(records)
    assert counts[("miss", "linf", 0.1, 50.0, 5, 1)] == {"violated": 1, "certified": 1, "unknown": 0}
    assert counts[("miss", "linf", 0.1, 50.0, 5, 2)] == {"violated": 0, "certified": 0, "unknown": 1}
    written = {}

    def csv(name, header, rows):
        written[name] = (list(header), [list(r) for r in rows])
        return f"<a>{name}</a>"

    page = certified_section(records, csv)
    assert "25 %" in page and "50 %" in page and "75 %" in page  # violated, certified, decided of 4
    assert "1 / 1 / 0" in page and "0 / 0 / 1" in page  # the (s, k) cells
    header, rows = written["certified_windows.csv"]
    assert rows == [[7, 9, "dr", 4, "not-vehicle", 0, 2]]  # the smallest attack radius over the runs
    assert len(written["verdicts.csv"][1]) == 3


def test_no_section_without_verdicts():
    xy = np.zeros((3, 2))
    plain = RunRecord.from_tracks(RunKey(7, 5, 1, "miss", "linf", 0.1), xy, xy, same_location_px=1.0,
                                  thresholds=(50.0,), distance="max")
    assert certified_section([plain], lambda *a: "") == ""
