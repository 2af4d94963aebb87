"""Failures that fail, and a store that can be trusted (issue 14): a killed worker is not a failed run,
a killed campaign leaves no process behind and resumes to the uninterrupted store, a second writer is
refused, a damaged or hand-edited store is an error, a changed scene is refused on resume."""

from __future__ import annotations

import functools
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from wamival.campaign.campaign import remove_stale_parts, scene_digests
from wamival.campaign.executors import LocalExecutor
from wamival.campaign.runner import run_into_store
from wamival.campaign.store import StoreLockedError, load_store, open_store
from wamival.errors import InputError

sys.path.insert(0, str(Path(__file__).parent))
import _campaign_tasks as tasks_module  # noqa: E402

HERE = Path(__file__).parent


def _rows_without_times(path: Path) -> list[dict]:
    with load_store(path) as store:
        rows = store.rows()
    for row in rows:
        row.pop("wall_s")
        row.pop("finished_at")
    return rows


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The store of the uninterrupted campaign, run in this process."""
    path = tmp_path_factory.mktemp("reference") / "reference.sqlite"
    with open_store(path, tasks_module.CONFIG, resume=False) as store:
        run_into_store(store, tasks_module.grid(), tasks_module.synthetic_run, key_of=lambda k: k,
                       show_progress=False)
    return path


@pytest.mark.slow
def test_a_killed_worker_is_run_again_not_stored_as_a_failure(tmp_path: Path, reference: Path) -> None:
    path = tmp_path / "r.sqlite"
    run = functools.partial(tasks_module.dying_run, str(tmp_path))
    with open_store(path, tasks_module.CONFIG, resume=False) as store:
        summary = run_into_store(store, tasks_module.grid(), run, key_of=lambda k: k,
                                 executor=LocalExecutor(2), show_progress=False)
    assert (tmp_path / "killed").is_file()  # a worker was killed
    assert (summary.done, summary.failed, summary.pending) == (27, 1, 0)  # the planted failure only
    assert _rows_without_times(path) == _rows_without_times(reference)


@pytest.mark.slow
def test_a_worker_that_keeps_dying_leaves_its_runs_pending_for_resume(tmp_path: Path,
                                                                     reference: Path) -> None:
    path = tmp_path / "r.sqlite"
    run = functools.partial(tasks_module.dying_run, "always")
    with open_store(path, tasks_module.CONFIG, resume=False) as store:
        summary = run_into_store(store, tasks_module.grid(), run, key_of=lambda k: k,
                                 executor=LocalExecutor(2), show_progress=False)
        assert summary.pending >= 1 and "BrokenProcessPool" in (summary.pending_reason or "")
        assert summary.done + summary.pending == 27
        errors = [r.error or "" for r in store.records() if not r.ok]
        assert not any("Broken" in e or "died" in e for e in errors)  # no run stored as failed by a kill
    with open_store(path, tasks_module.CONFIG, resume=True) as store:
        again = run_into_store(store, tasks_module.grid(), tasks_module.synthetic_run, key_of=lambda k: k,
                               show_progress=False)
    assert again.done == summary.pending
    assert _rows_without_times(path) == _rows_without_times(reference)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.slow
def test_killing_the_main_process_leaves_no_process_and_resumes_to_the_store(
    tmp_path: Path, reference: Path,
) -> None:
    killed = tmp_path / "killed.sqlite"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    script = [sys.executable, str(HERE / "_campaign_tasks.py"), str(killed), "2"]
    proc = subprocess.Popen(script + ["new"], env=env, start_new_session=True)
    deadline = time.monotonic() + 90
    count = 0
    while time.monotonic() < deadline and proc.poll() is None and count < 5:
        if killed.exists():
            try:
                with load_store(killed) as store:
                    count = len(store)
            except (ValueError, KeyError):
                count = 0  # the store is still being created
        time.sleep(0.05)
    assert proc.poll() is None, "the campaign ended before it could be killed; make its tasks slower"
    os.kill(proc.pid, signal.SIGKILL)  # the main process only: its workers must follow by themselves
    proc.wait()
    deadline = time.monotonic() + 20
    while _group_alive(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = _group_alive(proc.pid)
    if alive:
        os.killpg(proc.pid, signal.SIGKILL)
    assert not alive, "processes of the killed campaign (pool workers, resource tracker) are still running"

    resumed = subprocess.run(script + ["resume"], env=env, timeout=120)
    assert resumed.returncode == 0
    assert _rows_without_times(killed) == _rows_without_times(reference)


def test_a_second_writer_is_refused_at_once(tmp_path: Path) -> None:
    path = tmp_path / "r.sqlite"
    with open_store(path, tasks_module.CONFIG, resume=False):
        start = time.monotonic()
        with pytest.raises(StoreLockedError, match=f"is being written by wamival pid {os.getpid()}"):
            open_store(path, tasks_module.CONFIG, resume=True)
        assert time.monotonic() - start < 1.0
        with load_store(path) as reader:  # readers (the report) need no lock
            assert len(reader) == 0
    with open_store(path, tasks_module.CONFIG, resume=True):  # released on close
        pass


def test_a_damaged_store_is_an_error_not_a_short_store(tmp_path: Path, reference: Path) -> None:
    path = tmp_path / "damaged.sqlite"
    path.write_bytes(reference.read_bytes())
    data = bytearray(path.read_bytes())
    page = 4096
    assert len(data) >= 4 * page
    data[2 * page:3 * page] = bytes([0x5A]) * page  # one page of the table overwritten
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match="is damaged"):
        load_store(path)
    with pytest.raises(InputError, match="is damaged"):
        open_store(path, tasks_module.CONFIG, resume=True)


def test_a_text_value_in_a_numeric_column_names_the_run_and_column(tmp_path: Path, reference: Path) -> None:
    path = tmp_path / "edited.sqlite"
    path.write_bytes(reference.read_bytes())
    with sqlite3.connect(path) as db:
        db.execute("UPDATE runs SET dist_max = 'far' WHERE target = 1 AND s = 2 AND k = 1")
        db.execute("UPDATE runs SET target = '../../x' WHERE target = 2 AND s = 2 AND k = 1")
    with load_store(path) as store, pytest.raises(InputError, match="column (dist_max|target)"):
        store.records()


def test_a_store_path_that_is_a_directory(tmp_path: Path) -> None:
    (tmp_path / "results.sqlite").mkdir()
    with pytest.raises(InputError, match="is a directory"):
        load_store(tmp_path / "results.sqlite")
    with pytest.raises(InputError, match="is a directory"):
        open_store(tmp_path / "results.sqlite", tasks_module.CONFIG, resume=True)


def test_a_changed_scene_is_refused_on_resume_naming_the_file(tmp_path: Path) -> None:
    scene = tmp_path / "scene"
    (scene / "frames").mkdir(parents=True)
    (scene / "frames" / "frame000001.png").write_bytes(b"\x89PNG one")
    (scene / "scene.json").write_text('{"seed": 1}')
    (scene / "ground_truth.csv").write_text("frame,id\n1,1\n")
    before = scene_digests(scene)
    config = {"campaign": "c", "inputs": before}
    with open_store(tmp_path / "r.sqlite", config, resume=False):
        pass
    (scene / "ground_truth.csv").write_text("frame,id\n1,2\n")  # regenerated with another seed
    (scene / "frames" / "frame000001.png").write_bytes(b"\x89PNG other size")
    after = scene_digests(scene)
    assert after["files/scene.json"] == before["files/scene.json"]
    with pytest.raises(InputError) as refused:
        open_store(tmp_path / "r.sqlite", {"campaign": "c", "inputs": after}, resume=True)
    message = str(refused.value)
    assert "the scene's files/ground_truth.csv changed since the store was made" in message
    assert "the scene's frames (names and sizes) changed" in message and "scene.json" not in message


def test_stale_part_directories_are_removed(tmp_path: Path) -> None:
    (tmp_path / ".cache.x1y2.part").mkdir()
    (tmp_path / ".cache.x1y2.part" / "a.npz").write_bytes(b"half")
    (tmp_path / ".results.json.k3.part").write_text("half")
    (tmp_path / ".cache.old").mkdir()
    (tmp_path / "cache").mkdir()
    (tmp_path / ".wamival").write_text("{}")
    removed = remove_stale_parts(tmp_path)
    assert sorted(p.name for p in removed) == [".cache.old", ".cache.x1y2.part", ".results.json.k3.part"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".wamival", "cache"]
