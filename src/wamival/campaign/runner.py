"""Run the pending runs of a campaign into its results store, one committed record at a time.

This is the resumable loop of a campaign: skip the keys already in the store, run the rest with
:func:`wamival.campaign.executors.run_tasks`, and write each record (or the failure record of a task
that raised) as soon as it arrives. Killing the process at any point loses only the runs in flight; a
run whose worker died is not a result and stays pending (see :mod:`wamival.campaign.executors`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, TypeVar

from wamival.campaign.executors import Executor, TaskOutcome, run_tasks
from wamival.campaign.store import ResultsStore
from wamival.validate.records import RunKey, RunRecord

__all__ = ["run_into_store", "RunSummary"]

T = TypeVar("T")


@dataclass(frozen=True)
class RunSummary:
    """Counts of one pass: runs skipped (already in the store), done (written now), failed (of done),
    and pending: runs without a result because their worker died or was lost (not written, so that
    ``--resume`` runs them), with the reason and the workers' peak memory (MB, when measured)."""

    skipped: int
    done: int
    failed: int
    pending: int = 0
    pending_reason: str | None = None
    worker_peak_mb: float | None = None


def run_into_store(
    store: ResultsStore,
    tasks: Iterable[T],
    fn: Callable[..., RunRecord],
    *,
    key_of: Callable[[T], RunKey],
    setup: Callable[[Any], Any] | None = None,
    setup_arg: Any = None,
    executor: Executor | None = None,
    retry_failed: bool = False,
    show_progress: bool | None = None,
) -> RunSummary:
    """Run every task whose key is not yet in ``store`` and write each record as it completes.

    Parameters
    ----------
    store : ResultsStore
        The open store (the caller made it with the campaign's config).
    tasks : iterable
        Picklable tasks, one per run; ``key_of(task)`` must be unique.
    fn : callable
        Module-level function computing a task's :class:`RunRecord` (its key must be ``key_of(task)``):
        ``fn(task)``, or ``fn(context, task)`` with ``setup``.
    key_of : callable
        The run key of a task.
    setup, setup_arg
        A worker's context, built once per worker (see
        :meth:`~wamival.campaign.executors.Executor.map`); not built when nothing is pending.
    executor : Executor, optional
        Where the runs run (default: this process).
    retry_failed : bool
        Run again the tasks whose stored record is a failure (their row is replaced).
    """
    task_list = list(tasks)
    keys = [key_of(t) for t in task_list]
    if len(set(keys)) != len(keys):
        raise ValueError("campaign tasks must have distinct run keys; the grid lists a run twice")
    done = store.done_keys(include_failed=not retry_failed)
    pending = [t for t, k in zip(task_list, keys, strict=True) if k not in done]
    counts = {"done": 0, "failed": 0, "pending": 0}
    notes: dict[str, Any] = {"reason": None, "peak": None}

    def write(outcome: TaskOutcome[T, RunRecord]) -> None:
        key = key_of(outcome.task)
        if outcome.peak_rss_mb is not None:
            notes["peak"] = max(notes["peak"] or 0.0, outcome.peak_rss_mb)
        if outcome.infrastructure:  # no result: the run stays pending, never a stored failure
            counts["pending"] += 1
            notes["reason"] = outcome.error
            return
        if outcome.ok:
            record = outcome.value
            if not isinstance(record, RunRecord) or record.key != key:
                raise TypeError(
                    f"the run function must return the RunRecord of {key.label()}, got {record!r}"
                )
            if record.wall_s == 0.0:
                record = dataclasses.replace(record, wall_s=outcome.wall_s)
        else:
            record = RunRecord.failure(key, outcome.error or "unknown error", wall_s=outcome.wall_s)
        store.put(record)
        counts["done"] += 1
        counts["failed"] += 0 if record.ok else 1

    run_tasks(fn, pending, executor=executor, setup=setup, setup_arg=setup_arg, on_result=write,
              show_progress=show_progress)
    return RunSummary(skipped=len(task_list) - len(pending), done=counts["done"], failed=counts["failed"],
                      pending=counts["pending"], pending_reason=notes["reason"], worker_peak_mb=notes["peak"])
