import base64
import csv
import dataclasses
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from wamival.campaign.store import STORE_FILENAME, load_store, open_store
from wamival.cli import main
from wamival.report import plots
from wamival.report.html import write_report
from wamival.validate.analysis import analyse, heat_map

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _decode(png: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    return image


def _dominant(bgr: np.ndarray, channel: str, margin: int = 40) -> int:
    """Pixels where ``channel`` ("r" or "g") exceeds both other channels by ``margin``."""
    b, g, r = (bgr[..., i].astype(int) for i in range(3))
    main, others = (r, (g, b)) if channel == "r" else (g, (r, b))
    return int(np.count_nonzero((main > others[0] + margin) & (main > others[1] + margin)))


@pytest.mark.slow
def test_report_command_writes_page_figures_and_tables(campaign_dir, capsys):
    assert main(["report", str(campaign_dir)]) == 0
    index = campaign_dir / "report" / "index.html"
    assert f"report: {index.resolve()}" in capsys.readouterr().out
    text = index.read_text(encoding="utf-8")
    # every image is embedded and is a PNG, and every linked file exists beside the page
    sources = re.findall(r'<img src="([^"]+)"', text)
    assert len(sources) == 2 + 2 + 1 + 4  # heat maps and Q1 per setting, coverage, tracks
    for src in sources:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1]).startswith(PNG_MAGIC)
    for href in re.findall(r'href="([^":]+)"', text):
        assert (index.parent / href).is_file(), href
    assert "Q1 (miss linf budget 0.1)" in text and "Q2 (miss linf budget 0.1)" in text
    assert "target 2, Test(3,2) = 8.0 px &gt; Test(3,3) = 6.0 px" in text
    # the Q2 table: its rule, and the pair with one decimal and its drop
    assert "a pair counts when Test(s,k+1) is below Test(s,k) by more than 0.5 px" in text
    assert "<td>2</td><td>3</td><td>2</td><td>8.0</td><td>6.0</td><td>2.0</td>" in text
    assert "no candidate near the prediction" in text
    with load_store(campaign_dir / STORE_FILENAME) as store:
        records = store.records()
    a = analyse(records)
    with (index.parent / "violations.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(a.violations) == 4
    for row, v in zip(rows, a.violations, strict=True):
        assert (row["strategy"], float(row["threshold"]), int(row["violated"]), int(row["cases"])) == (
            v.setting[0], v.threshold, v.violated, v.cases)
        assert float(row["ci_low"]) == pytest.approx(v.low)
    with (index.parent / "runs.csv").open(newline="") as fh:
        runs = list(csv.DictReader(fh))
    assert len(runs) == 24 and sum(r["ok"] == "0" for r in runs) == 1
    with (index.parent / "monotonicity.csv").open(newline="") as fh:
        q2 = list(csv.DictReader(fh))
    assert [(r["strategy"], r["target"], r["s"], r["k"]) for r in q2] == [
        ("decoy", "2", "3", "2"), ("miss", "2", "3", "2")]
    with (index.parent / "heat_maps.csv").open(newline="") as fh:
        cells = list(csv.DictReader(fh))
    assert len(cells) == 2 * 4 * 2 * 3


@pytest.mark.slow
def test_report_replaces_the_old_one_only_when_complete(campaign_dir, monkeypatch, capsys):
    out = campaign_dir / "rep"
    assert main(["report", str(campaign_dir / STORE_FILENAME), "--out", str(out)]) == 0
    before = (out / "index.html").read_text(encoding="utf-8")

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(plots, "coverage_png", broken)
    assert main(["report", str(campaign_dir), "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    # an unexpected error is one line naming a written traceback file (exit 3), the old report intact
    assert main(["report", str(campaign_dir), "--out", str(out), "--force"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "internal error: RuntimeError: disk full" in err[0]
    traceback_file = Path(err[0].split("traceback in ")[1].split(";")[0])
    assert "coverage_png" in traceback_file.read_text(encoding="utf-8")
    traceback_file.unlink()
    assert (out / "index.html").read_text(encoding="utf-8") == before
    assert sorted(p.name for p in out.parent.iterdir() if p.name.startswith(".")) == []


def test_report_errors(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "no results store at" in capsys.readouterr().err
    with open_store(tmp_path / STORE_FILENAME, {"a": 1}, resume=False):
        pass
    assert main(["report", str(tmp_path)]) == 2
    assert "has no runs yet" in capsys.readouterr().err
    assert main(["report", str(tmp_path), "--confidence", "1.5"]) == 2


@pytest.mark.slow
def test_clopper_pearson_option(campaign_dir):
    assert main(["--set", "validate.interval=\"clopper-pearson\"", "report", str(campaign_dir)]) == 0
    text = (campaign_dir / "report" / "index.html").read_text(encoding="utf-8")
    assert "clopper-pearson 95 %" in text


def test_chosen_tests_limit_the_track_figures(records, tmp_path):
    records = [r for r in records if r.key.strategy == "miss"]
    write_report(records, tmp_path / "some", tests=[(3, 2)])
    assert len(list((tmp_path / "some").glob("tracks_*.png"))) == 2  # one per target
    write_report(records, tmp_path / "none", tests=[(9, 1)])
    assert list((tmp_path / "none").glob("tracks_*.png")) == []


def test_tracks_figure_draws_green_original_and_red_attacked_over_the_crop():
    image = np.full((80, 100), 128, np.uint8)
    original = np.stack([np.linspace(510, 580, 10), np.full(10, 240.0)], axis=1)
    attacked = original + np.array([0.0, 15.0])
    png = plots.tracks_png(image, original, [attacked], origin=(500, 200), labels=["Test(3,2)"], title="t")
    assert png.startswith(PNG_MAGIC)
    bgr = _decode(png)
    assert _dominant(bgr, "g") > 100  # the original, green
    assert _dominant(bgr, "r") > 50  # the attacked track, red
    grey = np.all(np.abs(bgr.astype(int) - 128) <= 3, axis=2)
    assert np.count_nonzero(grey) > 1000  # the crop is visible
    without = _decode(plots.tracks_png(image, original, [], origin=(500, 200)))
    assert _dominant(without, "r") == 0 and _dominant(without, "g") > 100
    with pytest.raises(ValueError, match="dtype uint8"):
        plots.tracks_png(image.astype(np.float32), original, [attacked])


def test_heat_map_figure(campaign_dir):
    with load_store(campaign_dir / STORE_FILENAME) as store:
        records = store.records()
    hm = heat_map(records, setting=("miss", "linf", 0.1), distance="max")
    bgr = _decode(plots.heat_map_png([hm]))
    assert bgr.shape[0] > 150 and bgr.shape[1] > 300
    four = _decode(plots.heat_map_png([hm] * 4))
    assert four.shape[0] > 1.8 * bgr.shape[0] and four.shape[1] > 1.8 * bgr.shape[1]
    with pytest.raises(ValueError, match="at least one"):
        plots.heat_map_png([])
    # the paper's 16-start grid: one panel per row, so four maps are four times as tall, not twice as wide
    wide = dataclasses.replace(hm, starts=tuple(range(5, 21)), mean=np.tile(hm.mean[:, :1], (1, 16)))
    one, stacked = _decode(plots.heat_map_png([wide])), _decode(plots.heat_map_png([wide] * 4))
    assert abs(stacked.shape[1] - one.shape[1]) <= 2 and stacked.shape[0] > 3.5 * one.shape[0]


@pytest.mark.parametrize(("value", "label"), [(2823.4, "2823"), (100.0, "100"), (94.14, "94.1"),
                                              (0.0449, "0.0"), (0.25, "0.2"), (-3.06, "-3.1")])
def test_heat_map_cell_labels_have_no_exponents(value, label):
    assert plots.cell_label(value) == label


def test_report_of_failed_runs_only(tmp_path):
    from wamival.validate.records import RunKey, RunRecord

    records = [RunRecord.failure(RunKey(1, 2, 1, "miss", "linf", 0.1), "RuntimeError: no window")]
    text = write_report(records, tmp_path / "r").read_text(encoding="utf-8")
    assert "No run succeeded" in text and "RuntimeError: no window" in text
    assert "<img" not in text


def test_legend_names_a_few_tracks_or_counts_many():
    assert plots.legend_labels(2, ["Test(3,1)", "Test(3,2)"]) == ["Test(3,1)", "Test(3,2)"]
    many = plots.legend_labels(64, [f"Test({s},1)" for s in range(64)])
    assert many[0] == "attacked (64 runs)" and many[1:] == [None] * 63
    assert plots.legend_labels(1) == ["attacked"]
    with pytest.raises(ValueError, match="each of the 2"):
        plots.legend_labels(2, ["Test(3,1)"])


def test_report_q2_tolerance_option(campaign_dir, tmp_path, capsys):
    out = tmp_path / "rep"
    # the fixture's only drop is 8.0 -> 6.0 px: counted under the default 0.5 px, not under 3 px
    assert main(["report", str(campaign_dir), "--out", str(out), "--q2-tolerance", "3"]) == 0
    text = (out / "index.html").read_text(encoding="utf-8")
    assert "by more than 3 px" in text and "Test(3,2) = 8.0 px" not in text
    with (out / "monotonicity.csv").open(newline="") as fh:
        assert list(csv.DictReader(fh)) == []
    capsys.readouterr()
    assert main(["report", str(campaign_dir), "--out", str(out), "--q2-tolerance", "-1"]) == 2
    assert "--q2-tolerance must be a finite number >= 0" in capsys.readouterr().err
