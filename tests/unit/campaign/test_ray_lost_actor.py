"""A Ray actor lost in the middle of a campaign (its process killed while it runs a task): the task goes
to a fresh actor and the campaign fills the store an uninterrupted run fills; an actor lost every time
leaves that run pending for ``--resume`` with a reason naming the loss, and stores nothing as failed."""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import pytest

from wamival.campaign.executors import MAX_RESTARTS, RayExecutor
from wamival.campaign.runner import run_into_store
from wamival.campaign.store import open_store

sys.path.insert(0, str(Path(__file__).parent))
import _campaign_tasks as tasks_module  # noqa: E402
import _lost_actor_tasks  # noqa: E402
from test_failures import _rows_without_times, reference  # noqa: E402, F401  (the uninterrupted store)

pytestmark = pytest.mark.slow


def _ray_campaign(path: Path, marker: str):
    pytest.importorskip("ray", reason="the ray extra is not installed")
    run = functools.partial(_lost_actor_tasks.dying_contextual_run, marker)
    with open_store(path, tasks_module.CONFIG, resume=False) as store:
        summary = run_into_store(store, tasks_module.grid(), run, key_of=lambda k: k,
                                 setup=tasks_module.make_context, setup_arg=1.0, executor=RayExecutor(2),
                                 show_progress=False)
        errors = [r.error or "" for r in store.records() if not r.ok]
    return summary, errors


def test_a_lost_actor_is_replaced_and_the_campaign_completes(tmp_path: Path, reference: Path) -> None:  # noqa: F811
    import ray

    summary, errors = _ray_campaign(tmp_path / "r.sqlite", str(tmp_path))
    assert (tmp_path / "killed").is_file()  # an actor's process was killed mid-task
    assert (summary.done, summary.failed, summary.pending) == (27, 1, 0)  # the planted failure only
    assert errors == ["ValueError: synthetic failure for target 3, Test(4,2)"]
    assert _rows_without_times(tmp_path / "r.sqlite") == _rows_without_times(reference)
    assert not ray.is_initialized()  # the local instance started for the campaign is shut down


def test_an_actor_lost_every_time_leaves_its_run_pending(tmp_path: Path, reference: Path) -> None:  # noqa: F811
    summary, errors = _ray_campaign(tmp_path / "r.sqlite", "always")
    assert (summary.done, summary.failed, summary.pending) == (26, 1, 1)
    assert summary.pending_reason and "Ray lost the worker" in summary.pending_reason
    assert f"{MAX_RESTARTS + 1} times; the run is left pending" in summary.pending_reason
    assert errors == ["ValueError: synthetic failure for target 3, Test(4,2)"]  # the loss is not a failure
    with open_store(tmp_path / "r.sqlite", tasks_module.CONFIG, resume=True) as store:
        again = run_into_store(store, tasks_module.grid(), tasks_module.synthetic_run, key_of=lambda k: k,
                               show_progress=False)
    assert again.done == 1
    assert _rows_without_times(tmp_path / "r.sqlite") == _rows_without_times(reference)
