"""`wamival campaign` end to end on a tiny scene: store, report, resume, and bad input before any work."""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import pytest

from wamival.campaign.store import load_store
from wamival.cli import main

GRID = """
targets = [10, 11]
start_frame = 6
steps = 9
starts = [3]
lengths = [1, 2]
thresholds = [5.0, 20.0]
"""


def _toml(path: Path, scene: Path, extra: str = "") -> Path:
    path.write_text(f'scene = "{scene}"\n{GRID}{extra}', encoding="utf-8")
    return path


def _records(out: Path):
    with load_store(out / "results.sqlite") as store:
        return store.records()


@pytest.mark.slow
def test_campaign_report_and_resume(scene_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = _toml(tmp_path / "c.toml", scene_dir)
    out = tmp_path / "out"
    assert main(["campaign", str(cfg), "--out", str(out), "--workers", "1"]) == 0
    printed = capsys.readouterr().out
    assert "4 runs done (0 failed)" in printed and "results.sqlite" in printed
    records = _records(out)
    assert len(records) == 4 and all(r.ok for r in records)
    keys = {(r.key.target, r.key.s, r.key.k) for r in records}
    assert keys == {(t, 3, k) for t in (10, 11) for k in (1, 2)}
    assert all(r.extra["start_frame"] == 6 and len(r.original) == 9 for r in records)
    assert any(r.distances.max > 0 for r in records)

    # a killed campaign: drop two runs, resume through the command, get the same store back
    db = sqlite3.connect(out / "results.sqlite")
    with db:
        db.execute("DELETE FROM runs WHERE (target = 11 AND k = 2) OR (target = 10 AND k = 1)")
    db.close()
    assert len(_records(out)) == 2
    built = (out / "cache" / "meta.json").stat().st_mtime_ns
    assert main(["campaign", str(cfg), "--out", str(out), "--workers", "1", "--resume"]) == 0
    assert "2 runs done (0 failed), 2 already in the store" in capsys.readouterr().out
    again = _records(out)
    assert len(again) == 4
    assert (out / "cache" / "meta.json").stat().st_mtime_ns == built  # the replay cache was reused
    assert all(a.same_results(b) for a, b in zip(again, records, strict=True))

    assert main(["report", str(out)]) == 0
    index = Path(capsys.readouterr().out.split("report: ")[1].strip())
    html = index.read_text(encoding="utf-8")
    assert index.is_file() and "Q1" in html and "Q2" in html

    # failed runs fail the command (exit 2, with a summary) until they are rerun
    import wamival.campaign.campaign as campaign_module

    db = sqlite3.connect(out / "results.sqlite")
    with db:
        db.execute("DELETE FROM runs WHERE k = 2")
    db.close()
    real_run_task = campaign_module.run_task

    def failing(worker, task):
        if task.key.k == 2:
            raise RuntimeError("planted failure")
        return real_run_task(worker, task)

    monkeypatch.setattr(campaign_module, "run_task", failing)
    resume = ["campaign", str(cfg), "--out", str(out), "--workers", "1", "--resume"]
    assert main(resume) == 2
    err = capsys.readouterr().err
    assert "2 runs in the store failed" in err and "2 x RuntimeError: planted failure" in err
    monkeypatch.setattr(campaign_module, "run_task", real_run_task)
    assert main(resume) == 2  # still failed in the store: a plain resume does not hide them
    assert "2 runs in the store failed" in capsys.readouterr().err
    assert main([*resume, "--retry-failed"]) == 0
    assert "2 runs done (0 failed), 2 already in the store" in capsys.readouterr().out
    assert all(a.same_results(b) for a, b in zip(_records(out), records, strict=True))


def _fails(argv: list[str], capsys: pytest.CaptureFixture, *needles: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    for needle in needles:
        assert needle in err, err


@pytest.mark.parametrize(("extra", "needle"), [
    ("colour = 3\n", "colour"),
    ("attack_budgets = [-0.1]\n", "attack_budgets"),
    ("epsilons = [0.1]\n", "epsilons was renamed attack_budgets"),
    ("criterion = \"kmnc\"\n", "criterion"),
    ("engine = \"lp\"\nnorms = [\"l2\"]\n", "does not search under l2"),
    ("attack_budgets = [nan]\n", "attack_budgets must be a finite number"),
    ("attack_budgets = [0.1, inf]\n", "attack_budgets must be a finite number"),
    ("same_location_px = nan\n", "same_location_px must be a finite number"),
    ("seed = -1\n", "seed (of the target sampling) must be >= 0"),
])
def test_bad_campaign_files_fail_before_any_work(scene_dir: Path, tmp_path: Path, capsys, extra,
                                                 needle) -> None:
    out = tmp_path / "out"
    _fails(["campaign", str(_toml(tmp_path / "c.toml", scene_dir, extra)), "--out", str(out)], capsys, needle)
    assert not out.exists()


def test_a_ray_address_where_nothing_answers_fails_before_any_work(scene_dir: Path, tmp_path: Path,
                                                                   capsys) -> None:
    import socket

    with socket.socket() as probe:  # a local port that was free a moment ago: nothing listens there
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    out = tmp_path / "out"
    start = time.monotonic()
    _fails(["campaign", str(_toml(tmp_path / "c.toml", scene_dir)), "--out", str(out), "--executor", "ray",
            "--ray-address", f"127.0.0.1:{port}"], capsys, f"--ray-address 127.0.0.1:{port}: nothing answers")
    assert time.monotonic() - start < 10 and not out.exists()


def test_grid_outside_the_track_and_missing_directories(scene_dir: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    bad_grid = tmp_path / "g.toml"
    bad_grid.write_text(f'scene = "{scene_dir}"\n' + GRID.replace("starts = [3]", "starts = [9]"),
                        encoding="utf-8")
    _fails(["campaign", str(bad_grid), "--out", str(out)], capsys, "beyond the track")
    _fails(["campaign", str(_toml(tmp_path / "m.toml", tmp_path / "no-scene")), "--out", str(out)], capsys,
           "no-scene", "does not exist")
    no_models = _toml(tmp_path / "n.toml", scene_dir, 'models = "no-models"\n')
    _fails(["campaign", str(no_models), "--out", str(out)], capsys, "no-models", "does not exist")
    _fails(["campaign", str(_toml(tmp_path / "t.toml", scene_dir).with_name("t.toml")), "--out", str(out),
            "--workers", "0"], capsys, "--workers")
    assert not out.exists()


def test_resume_with_a_store_of_another_config_is_refused(scene_dir: Path, tmp_path: Path, capsys,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    from wamival.campaign.campaign import prepare_campaign
    from wamival.campaign.campaign_config import CampaignConfig
    from wamival.config import Config
    from wamival.detect import inference

    out = tmp_path / "out"
    first = CampaignConfig.from_toml(_toml(tmp_path / "a.toml", scene_dir))
    prepare_campaign(first, config=Config(), out=out).store.close()  # a store, no runs yet
    other = _toml(tmp_path / "b.toml", scene_dir, "distance = \"mean\"\n")
    _fails(["campaign", str(other), "--out", str(out), "--resume"], capsys, "different config", "distance")
    same = str(_toml(tmp_path / "a.toml", scene_dir))
    monkeypatch.setattr(inference, "cpu_has_bf16", lambda: True)  # the refusal comes before any CNN runs
    _fails(["--set", "cnn.precision=bf16", "campaign", same, "--out", str(out), "--resume"], capsys,
           "made with cnn.precision = fp32 and this run asks for bf16", "--set cnn.precision=fp32")
    _fails(["campaign", str(_toml(tmp_path / "a.toml", scene_dir)), "--out", str(out)], capsys, "--resume")
    assert not (out / "cache").exists()


@pytest.fixture(scope="module")
def in_process_records(scene_dir: Path, tmp_path_factory: pytest.TempPathFactory):
    """The campaign of GRID run in this process (one worker: the worker state is loaded here once)."""
    root = tmp_path_factory.mktemp("in_process")
    assert main(["campaign", str(_toml(root / "c.toml", scene_dir)), "--out", str(root / "out"),
                 "--workers", "1"]) == 0
    return _records(root / "out")


@pytest.mark.slow
@pytest.mark.parametrize("executor", ["local", "ray"])
def test_worker_processes_and_ray_actors_give_the_in_process_store(scene_dir: Path, tmp_path: Path,
                                                                   in_process_records, executor) -> None:
    if executor == "ray":
        pytest.importorskip("ray", reason="the ray extra is not installed")
    out = tmp_path / "out"
    assert main(["campaign", str(_toml(tmp_path / "c.toml", scene_dir)), "--out", str(out),
                 "--executor", executor, "--workers", "2"]) == 0
    records = _records(out)
    assert [r.key for r in records] == [r.key for r in in_process_records]
    assert all(r.ok for r in records)
    assert all(a.same_results(b) for a, b in zip(records, in_process_records, strict=True))
