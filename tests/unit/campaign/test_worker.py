"""A campaign worker: state loaded once, records equal to those of fresh runs in any order."""

from __future__ import annotations

import pytest

from wamival.campaign.campaign import CampaignTask, WorkerSpec, load_worker, run_task
from wamival.validate.adversary import Adversary, make_strategy
from wamival.validate.records import RunKey
from wamival.validate.test import run_test


@pytest.mark.slow
def test_a_campaign_worker_gives_the_records_of_fresh_runs_in_any_order(tiny_replay) -> None:
    keys = [RunKey(10, 3, 2, "miss", "linf", 0.1), RunKey(11, 2, 3, "miss", "linf", 0.1),
            RunKey(10, 2, 1, "miss", "l2", 2.0)]
    fresh = {k: run_test(tiny_replay.cache, k.target, k.s, k.k, strategy=make_strategy(k.strategy),
                         adversary=Adversary(tiny_replay.models, tiny_replay.config, k.norm, k.attack_budget),
                         thresholds=(1.0, 20.0), distance="max") for k in keys}
    spec = WorkerSpec(str(tiny_replay.cache.directory), None, tiny_replay.config.to_dict(), threads=1)
    worker = load_worker(spec)
    assert set(worker.wrappers) == {"dr", "lp"}  # wrapped once, at load
    wrappers = dict(worker.wrappers)
    for order in (keys, keys[::-1]):
        for k in order:
            record = run_task(worker, CampaignTask(k, (1.0, 20.0)))
            assert record.same_results(fresh[k])
    assert all(worker.wrappers[n] is wrappers[n] for n in wrappers)


def test_a_worker_loads_under_any_engine_of_the_campaign(tiny_replay) -> None:
    config = tiny_replay.config.with_overrides(["validate.norm=l0", "validate.attack_budget=0.02",
                                                "validate.engine=l0"])
    worker = load_worker(WorkerSpec(str(tiny_replay.cache.directory), None, config.to_dict(), threads=1))
    assert set(worker.wrappers) == {"dr", "lp"}
    assert worker.adversary("l0", 0.02).engine_name == "l0"
