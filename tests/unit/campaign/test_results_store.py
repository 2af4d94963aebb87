import sqlite3

import numpy as np
import pytest

from wamival.campaign.store import load_store, open_store
from wamival.io import canonical_json, config_hash
from wamival.validate.records import RunKey, RunRecord

CONFIG = {"scene": "scenes/a", "steps": 30, "starts": [5, 6], "thresholds": [50.0]}


def _record(target=1, s=5, k=2, shift=4.0):
    original = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 1.0], [3.0, 1.5]])
    attacked = original + np.array([[0.0, 0.0], [0.0, shift], [0.0, 2 * shift], [0.0, 0.5]])
    return RunRecord.from_tracks(
        RunKey(target, s, k, "miss", "linf", 0.1), original, attacked[:3], same_location_px=1.0,
        thresholds=(5.0, 50.0), distance="max", linf=0.1, l2=0.7, l0=12.0, n_perturbed=2, coverage=0.25,
        wall_s=1.5, extra={"start_frame": 7, "coverage_per_layer": [0.1, 0.4]},
    )


def test_round_trip_of_records(tmp_path):
    path = tmp_path / "results.sqlite"
    good = _record()
    bad = RunRecord.failure(RunKey(2, 5, 1, "decoy", "l2", 0.5), "ValueError: no window", wall_s=0.2)
    with open_store(path, CONFIG, resume=False) as store:
        store.put(good)
        store.put(bad)
        assert len(store) == 2 and store.count_failed() == 1
    with load_store(path) as store:
        records = store.records()
        assert store.config == CONFIG
        assert store.config_hash == config_hash(CONFIG)
        assert store.meta["wamival_version"]
    by_key = {r.key: r for r in records}
    assert by_key[good.key].same_results(good)
    assert by_key[good.key].wall_s == 1.5
    back_bad = by_key[bad.key]
    assert not back_bad.ok and back_bad.error == "ValueError: no window" and back_bad.distances is None
    assert by_key[good.key].distances.attacked_halt_step == 3
    assert by_key[good.key].violated == (True, False)


def test_columns_are_queryable_with_plain_sql(tmp_path):
    path = tmp_path / "r.sqlite"
    with open_store(path, CONFIG, resume=False) as store:
        store.put(_record(shift=4.0))
    db = sqlite3.connect(path)
    row = db.execute("SELECT dist_max, dist_count, attacked_halted, coverage, error FROM runs").fetchone()
    db.close()
    assert row == (8.0, 3, 1, 0.25, None)  # 4, 8, then about 7.6 px while halted


def test_existing_store_is_refused_without_resume(tmp_path):
    path = tmp_path / "r.sqlite"
    open_store(path, CONFIG, resume=False).close()
    with pytest.raises(FileExistsError, match="pass --resume"):
        open_store(path, CONFIG, resume=False)


def test_resume_with_a_different_config_is_refused_naming_the_difference(tmp_path):
    path = tmp_path / "r.sqlite"
    with open_store(path, CONFIG, resume=False) as store:
        store.put(_record())
    other = dict(CONFIG, steps=25)
    message = r"store was made by a different config: steps: 30 in the store, 25 now; use a new --out"
    with pytest.raises(ValueError, match=message):
        open_store(path, other, resume=True)
    with open_store(path, dict(reversed(list(CONFIG.items()))), resume=True) as store:
        assert len(store) == 1  # key order does not matter: the config is canonical JSON


def test_resume_with_another_precision_is_refused_naming_it(tmp_path):
    path = tmp_path / "r.sqlite"
    with open_store(path, CONFIG, resume=False, fixed={"cnn.precision": "bf16"}) as store:
        store.put(_record())
        assert store.meta["cnn.precision"] == "bf16"
    with pytest.raises(ValueError, match=r"made with cnn.precision = bf16 and this run asks for fp32.*"
                                         r"--set cnn.precision=bf16"):
        open_store(path, CONFIG, resume=True, fixed={"cnn.precision": "fp32"})
    with open_store(path, CONFIG, resume=True, fixed={"cnn.precision": "bf16"}) as store:
        assert len(store) == 1


def test_resume_of_a_missing_store_creates_it(tmp_path):
    with open_store(tmp_path / "sub" / "new.sqlite", CONFIG, resume=True) as store:
        assert len(store) == 0


def test_done_keys_and_retry_of_failures(tmp_path):
    with open_store(tmp_path / "r.sqlite", CONFIG, resume=False) as store:
        store.put(_record(target=1))
        failed_key = RunKey(2, 5, 2, "miss", "linf", 0.1)
        store.put(RunRecord.failure(failed_key, "RuntimeError: boom"))
        assert store.done_keys() == {RunKey(1, 5, 2, "miss", "linf", 0.1), failed_key}
        assert store.done_keys(include_failed=False) == {RunKey(1, 5, 2, "miss", "linf", 0.1)}
        store.put(_record(target=2))  # the retried run replaces the failure
        assert len(store) == 2 and store.count_failed() == 0


def test_not_a_store(tmp_path):
    path = tmp_path / "x.sqlite"
    path.write_bytes(b"this is not sqlite at all, just some bytes" * 10)
    with pytest.raises(ValueError, match="is not a wamival results store"):
        open_store(path, CONFIG, resume=True)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_store(tmp_path / "missing.sqlite")


def test_wal_mode_and_committed_without_close(tmp_path):
    path = tmp_path / "r.sqlite"
    store = open_store(path, CONFIG, resume=False)
    store.put(_record())
    # a second connection sees the committed row while the writer is still open
    db = sqlite3.connect(path)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert db.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 1
    db.close()
    store.close()


def test_canonical_json_is_order_free_and_compact():
    assert canonical_json({"b": (1, 2), "a": {"y": 1, "x": 2}}) == '{"a":{"x":2,"y":1},"b":[1,2]}'
    assert config_hash({"a": 1, "b": 2}) == config_hash({"b": 2, "a": 1})
    assert config_hash({"a": 1}) != config_hash({"a": 2})
