"""The store keeps the verdicts (schema 3), reads schema-2 stores as they are and upgrades them on resume."""

from __future__ import annotations

import dataclasses
import sqlite3

import numpy as np
import pytest

from wamival.campaign.campaign_config import CampaignConfig
from wamival.campaign.store import SCHEMA_VERSION, load_store, open_store
from wamival.errors import InputError
from wamival.validate.records import RunKey, RunRecord

CONFIG = {"scene": "scenes/a", "certify": True}


def _record(target: int = 1, verdicts: tuple[str, ...] = ("violated", "unknown")) -> RunRecord:
    xy = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    attacked = xy + [[0, 0], [0, 9], [0, 1]]
    record = RunRecord.from_tracks(RunKey(target, 2, 1, "miss", "linf", 0.1), xy, attacked,
                                   same_location_px=1.0, thresholds=(5.0, 50.0), distance="max")
    return dataclasses.replace(record, verdicts=verdicts)


def _as_schema_2(path) -> None:
    db = sqlite3.connect(path)
    with db:
        db.execute("ALTER TABLE runs DROP COLUMN verdict")
        db.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
    db.close()


def test_verdicts_round_trip(tmp_path):
    path = tmp_path / "results.sqlite"
    with open_store(path, CONFIG, resume=False) as store:
        store.put(_record())
        store.put(_record(2, ()))
    with load_store(path) as store:
        by_target = {r.key.target: r for r in store.records()}
        assert store.meta["schema_version"] == str(SCHEMA_VERSION) == "3"
    assert by_target[1].verdicts == ("violated", "unknown") and by_target[1].same_results(_record())
    assert by_target[2].verdicts == ()


def test_a_schema_2_store_is_read_and_upgraded_when_resumed(tmp_path):
    path = tmp_path / "results.sqlite"
    with open_store(path, CONFIG, resume=False) as store:
        store.put(_record(1, ()))
    _as_schema_2(path)
    with load_store(path) as store:
        assert [r.verdicts for r in store.records()] == [()]
        assert store.meta["schema_version"] == "2"  # reading changes nothing
    with open_store(path, CONFIG, resume=True) as store:
        store.put(_record(2))
    with load_store(path) as store:
        assert store.meta["schema_version"] == "3"
        assert {r.key.target: r.verdicts for r in store.records()} == {1: (), 2: ("violated", "unknown")}


def test_a_store_of_an_unknown_schema_is_refused_naming_the_schemas_read(tmp_path):
    path = tmp_path / "results.sqlite"
    with open_store(path, CONFIG, resume=False) as store:
        store.put(_record())
    db = sqlite3.connect(path)
    with db:
        db.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
    db.close()
    with pytest.raises(InputError, match=r"schema 1, this wamival reads 2, 3; rerun the campaign"):
        load_store(path)


def test_a_record_refuses_a_verdict_that_does_not_exist():
    with pytest.raises(ValueError, match="verdicts must be one of violated, certified, unknown"):
        _record(verdicts=("proved", "unknown"))
    with pytest.raises(ValueError, match="per threshold"):
        _record(verdicts=("violated",))


def test_certify_is_a_campaign_key():
    config = CampaignConfig.from_dict({"scene": "s", "targets": [1], "certify": True})
    assert config.certify
    assert not CampaignConfig.from_dict({"scene": "s", "targets": [1]}).certify
    with pytest.raises(ValueError, match="certify"):
        CampaignConfig.from_dict({"scene": "s", "targets": [1], "certify": "yes"})
