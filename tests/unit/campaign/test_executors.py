import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from wamival.campaign.executors import (
    Executor,
    LocalExecutor,
    RayExecutor,
    TaskOutcome,
    call_task,
    make_executor,
    run_tasks,
)
from wamival.campaign.runner import run_into_store
from wamival.campaign.store import load_store, open_store
from wamival.validate.records import RunKey

sys.path.insert(0, str(Path(__file__).parent))
import _campaign_tasks as tasks_module  # noqa: E402

HERE = Path(__file__).parent


def _by_key(outcomes):
    return {o.task: o for o in outcomes}


def _check_same(a, b):
    assert set(a) == set(b)
    for key in a:
        assert a[key].ok == b[key].ok
        if a[key].ok:
            assert a[key].value.same_results(b[key].value)
        else:
            assert a[key].error == b[key].error


def test_in_process_run_streams_results_and_records_failures():
    seen = []
    outcomes = run_tasks(tasks_module.synthetic_run, tasks_module.grid(), executor=LocalExecutor(1),
                         on_result=seen.append, show_progress=False)
    assert seen == outcomes and len(outcomes) == 27
    failures = [o for o in outcomes if not o.ok]
    assert [o.task for o in failures] == [RunKey(3, 4, 2, "miss", "linf", 0.1)]
    assert failures[0].error == "ValueError: synthetic failure for target 3, Test(4,2)"
    assert "Traceback" in failures[0].traceback


def test_process_pool_gives_the_in_process_results():
    grid = tasks_module.grid()[:10] + [RunKey(3, 4, 2, "miss", "linf", 0.1)]
    serial = run_tasks(tasks_module.synthetic_run, grid, executor=LocalExecutor(1), show_progress=False)
    pooled = run_tasks(tasks_module.synthetic_run, grid, executor=LocalExecutor(2), show_progress=False)
    _check_same(_by_key(serial), _by_key(pooled))


def test_on_result_error_stops_the_run():
    def refuse(outcome):
        raise RuntimeError("store full")

    with pytest.raises(RuntimeError, match="store full"):
        run_tasks(tasks_module.synthetic_run, tasks_module.grid()[:4], executor=LocalExecutor(2),
                  on_result=refuse, show_progress=False)


def test_bad_arguments():
    with pytest.raises(ValueError, match="executor must be one of local, ray"):
        make_executor("dask")
    for bad in (0, True, 1.5):
        with pytest.raises(ValueError, match="workers must be an integer >= 1"):
            LocalExecutor(bad)
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        RayExecutor(0)
    with pytest.raises(ValueError, match="ray_address is for executor='ray'"):
        make_executor("local", ray_address="10.0.0.1:6379")


def test_make_executor_builds_the_named_one():
    local = make_executor("local", workers=3)
    assert isinstance(local, LocalExecutor) and local.workers == 3
    ray_executor = make_executor("ray", workers=2, ray_address="10.0.0.1:6379")
    assert isinstance(ray_executor, RayExecutor) and (ray_executor.workers, ray_executor.address) == (
        2, "10.0.0.1:6379")


class _Reversed(Executor):
    """An executor of the role's one verb only: every task in this process, last first."""

    name = "reversed"

    def map(self, fn, tasks, deliver, *, setup=None, setup_arg=None):
        context = None if setup is None else setup(setup_arg)
        for task in reversed(tasks):
            deliver(call_task(fn if setup is None else lambda t: fn(context, t), task))


def test_any_executor_of_the_role_fills_the_same_store(tmp_path):
    with open_store(tmp_path / "a.sqlite", tasks_module.CONFIG, resume=False) as store:
        run_into_store(store, tasks_module.grid(), tasks_module.synthetic_run, key_of=lambda k: k,
                       show_progress=False)
    with open_store(tmp_path / "b.sqlite", tasks_module.CONFIG, resume=False) as store:
        summary = run_into_store(store, tasks_module.grid(), tasks_module.synthetic_run, key_of=lambda k: k,
                                 executor=_Reversed(), show_progress=False)
    assert (summary.done, summary.failed) == (27, 1)
    assert _rows_without_times(tmp_path / "a.sqlite") == _rows_without_times(tmp_path / "b.sqlite")
    outcomes = run_tasks(tasks_module.contextual_run, tasks_module.grid()[:3], executor=_Reversed(),
                         setup=tasks_module.make_context, setup_arg=0.5, show_progress=False)
    assert [o.task for o in outcomes] == tasks_module.grid()[:3][::-1]
    assert all(isinstance(o, TaskOutcome) and o.ok for o in outcomes)


def test_call_task_times_the_call():
    outcome = call_task(abs, -3)
    assert outcome.ok and outcome.value == 3 and outcome.wall_s >= 0.0


@pytest.mark.slow
def test_ray_gives_the_local_results():
    pytest.importorskip("ray", reason="the ray extra is not installed")
    import ray

    grid = tasks_module.grid()
    local = run_tasks(tasks_module.synthetic_run, grid, executor=LocalExecutor(1), show_progress=False)
    assert not ray.is_initialized()
    on_ray = run_tasks(tasks_module.synthetic_run, grid, executor=RayExecutor(2), show_progress=False)
    assert not ray.is_initialized()  # the instance started for the run is shut down again
    _check_same(_by_key(local), _by_key(on_ray))
    here = run_tasks(tasks_module.contextual_run, grid, setup=tasks_module.make_context, setup_arg=0.5,
                     executor=LocalExecutor(1), show_progress=False)
    actors = run_tasks(tasks_module.contextual_run, grid, setup=tasks_module.make_context, setup_arg=0.5,
                       executor=RayExecutor(2), show_progress=False)
    assert not ray.is_initialized()
    _check_same(_check_contextual(here, 1), _check_contextual(actors, 2))


def _without_tokens(outcomes):
    """Outcomes by key with the context token taken out of each record, and the tokens seen."""
    tokens, out = set(), {}
    for o in outcomes:
        if o.ok:
            extra = dict(o.value.extra)
            tokens.add(extra.pop("token"))
            o = dataclasses.replace(o, value=dataclasses.replace(o.value, extra=extra))
        out[o.task] = o
    return out, tokens


def _check_contextual(outcomes, most_contexts):
    by_key, tokens = _without_tokens(outcomes)
    assert 1 <= len(tokens) <= most_contexts  # one context per worker, not one per task
    for key, outcome in by_key.items():
        if outcome.ok:
            assert outcome.value.coverage == pytest.approx(0.05 * key.k)
    return by_key


def test_setup_builds_one_context_per_worker_with_the_same_results():
    grid = tasks_module.grid()
    plain = _by_key(run_tasks(tasks_module.synthetic_run, grid, show_progress=False))
    here = _check_contextual(run_tasks(tasks_module.contextual_run, grid, setup=tasks_module.make_context,
                                       setup_arg=0.5, executor=LocalExecutor(1), show_progress=False), 1)
    pooled = _check_contextual(run_tasks(tasks_module.contextual_run, grid, setup=tasks_module.make_context,
                                         setup_arg=0.5, executor=LocalExecutor(2), show_progress=False), 2)
    _check_same(here, pooled)
    assert set(here) == set(plain)
    for key, outcome in plain.items():
        assert outcome.ok == here[key].ok
        if outcome.ok:
            assert here[key].value.same_results(
                dataclasses.replace(outcome.value, coverage=0.5 * outcome.value.coverage))


def test_a_failing_setup_fails_the_tasks_of_its_worker():
    keys = tasks_module.grid()[:3]
    with pytest.raises(ValueError, match="could not convert"):
        run_tasks(tasks_module.contextual_run, keys, setup=tasks_module.make_context, setup_arg="x",
                  executor=LocalExecutor(1), show_progress=False)
    outcomes = run_tasks(tasks_module.contextual_run, keys, setup=tasks_module.make_context,
                         setup_arg="x", executor=LocalExecutor(2), show_progress=False)
    assert len(outcomes) == 3 and not any(o.ok for o in outcomes)


def _rows_without_times(path):
    with load_store(path) as store:
        rows = store.rows()
    for row in rows:
        row.pop("wall_s")
        row.pop("finished_at")
    return rows


@pytest.mark.slow
def test_killed_campaign_resumes_to_the_uninterrupted_store(tmp_path):
    reference = tmp_path / "reference.sqlite"
    with open_store(reference, tasks_module.CONFIG, resume=False) as store:
        summary = run_into_store(store, tasks_module.grid(), tasks_module.synthetic_run, key_of=lambda k: k,
                                 show_progress=False)
    assert (summary.skipped, summary.done, summary.failed) == (0, 27, 1)

    killed = tmp_path / "killed.sqlite"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    script = [sys.executable, str(HERE / "_campaign_tasks.py"), str(killed), "2"]
    proc = subprocess.Popen(script + ["new"], env=env, start_new_session=True)
    deadline = time.monotonic() + 60
    count = 0
    while time.monotonic() < deadline and proc.poll() is None:
        if killed.exists():
            try:
                with load_store(killed) as store:
                    count = len(store)
            except (ValueError, KeyError):
                count = 0  # the store is still being created
        if count >= 5:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the campaign ended before it could be killed; make its tasks slower"
    os.killpg(proc.pid, signal.SIGKILL)  # the campaign and its pool workers
    proc.wait()
    with load_store(killed) as store:
        kept = len(store)
    assert 5 <= kept < 27

    resumed = subprocess.run(script + ["resume"], env=env, timeout=120)
    assert resumed.returncode == 0
    assert _rows_without_times(killed) == _rows_without_times(reference)
    # a second resume has nothing left to do
    with open_store(killed, tasks_module.CONFIG, resume=True) as store:
        again = run_into_store(store, tasks_module.grid(), tasks_module.synthetic_run, key_of=lambda k: k,
                               show_progress=False)
    assert (again.skipped, again.done) == (27, 0)


def test_resume_can_retry_failures(tmp_path):
    path = tmp_path / "r.sqlite"
    with open_store(path, tasks_module.CONFIG, resume=False) as store:
        run_into_store(store, tasks_module.grid(), tasks_module.synthetic_run, key_of=lambda k: k,
                       show_progress=False)
        retry = run_into_store(store, tasks_module.grid(), tasks_module.synthetic_run, key_of=lambda k: k,
                               retry_failed=True, show_progress=False)
        assert (retry.skipped, retry.done, retry.failed) == (26, 1, 1)
        assert len(store) == 27


def test_duplicate_keys_are_refused(tmp_path):
    with open_store(tmp_path / "r.sqlite", tasks_module.CONFIG, resume=False) as store:
        key = tasks_module.grid()[0]
        with pytest.raises(ValueError, match="distinct run keys"):
            run_into_store(store, [key, key], tasks_module.synthetic_run, key_of=lambda k: k)
