"""Campaign tasks whose Ray actor dies (imported by the Ray workers): the worker context of
:mod:`_campaign_tasks` and a run that kills its own process (SIGKILL, as the OOM killer or a lost node
would) on target 2, Test(4,1)."""

from __future__ import annotations

import _campaign_tasks as tasks_module

from wamival.validate.records import RunKey, RunRecord


def dying_contextual_run(marker_dir: str, context: dict[str, object], key: RunKey) -> RunRecord:
    """:func:`_campaign_tasks.dying_run` on an actor that holds a worker context (the context is not
    used, so the records are those of the plain synthetic run)."""
    assert "token" in context
    return tasks_module.dying_run(marker_dir, key)
