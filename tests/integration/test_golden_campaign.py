"""Behaviour preservation: a small campaign's store, compared with a golden copy made before a refactor.

The campaign (a 512x512 synthetic scene, two targets, Test(s, k) for s in {3, 4}, k in {1, 2}, the
strategies miss, decoy and shift under L_inf, the gradient engine, the shipped models) runs through the
``wamival campaign`` command, and every result row of its store (tracks, the four distances, verdicts,
norms, coverage, what was attacked on each frame) is compared with ``tests/data/golden_campaign.json``:
exactly, except floats to 1e-9. Wall times and paths are not part of the dump.

A change that legitimately changes behaviour regenerates the fixture deliberately and says why in its
commit message::

    PYTHONPATH=src python tests/integration/test_golden_campaign.py --regenerate
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

import pytest

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "golden_campaign.json"
TOLERANCE = 1e-9

#: The campaign: keys only the file needs (the budget and the same-location distance take the defaults
#: of the package configuration, so renaming those keys does not change this file).
CAMPAIGN = """
targets = [10, 11]
start_frame = 6
steps = 9
starts = [3, 4]
lengths = [1, 2]
strategies = ["miss", "decoy", "shift"]
thresholds = [5.0, 20.0]
distance = "max"
engine = "gradient"
"""


def _write_scene(directory: Path) -> None:
    from wamival.scene.directory import write_scene
    from wamival.scene.params import preset
    from wamival.scene.synthetic import make_scene

    params = preset("small").replace(height=512, width=512)
    write_scene(make_scene("small", seed=1, frames=14, params=params), directory)


def _record_dump(record: Any) -> dict[str, Any]:
    """One store row as plain values, under names fixed here (not the code's field names)."""
    key = record.key
    d = record.distances
    return {
        "key": {"target": key.target, "s": key.s, "k": key.k, "strategy": key.strategy, "norm": key.norm,
                "budget": key.attack_budget},
        "error": record.error,
        "original": None if record.original is None else record.original.tolist(),
        "attacked": None if record.attacked is None else record.attacked.tolist(),
        "distances": None if d is None else {
            "sum": d.sum, "mean": d.mean, "max": d.max, "count": d.count, "epsilon": d.same_location_px,
            "steps": d.steps, "per_step": list(d.per_step), "original_halt_step": d.original_halt_step,
            "attacked_halt_step": d.attacked_halt_step},
        "thresholds": list(record.thresholds),
        "violated": list(record.violated),
        "distance": record.distance,
        "norms": {"linf": record.linf, "l2": record.l2, "l0": record.l0},
        "n_perturbed": record.n_perturbed,
        "coverage": record.coverage,
        "extra": record.extra,
    }


def run_golden_campaign(root: Path) -> list[dict[str, Any]]:
    """Run the campaign under ``root`` through the CLI; its store's rows, canonical and sorted."""
    import torch

    from wamival.cli import main

    torch.set_num_threads(1)
    _write_scene(root / "scene")
    campaign = root / "campaign.toml"
    campaign.write_text(f'scene = "{root / "scene"}"\n{CAMPAIGN}', encoding="utf-8")
    out = root / "out"
    if main(["campaign", str(campaign), "--out", str(out), "--workers", "1"]) != 0:
        raise RuntimeError("the golden campaign failed")
    rows = [_record_dump(r) for r in _store_records(out)]
    rows.sort(key=lambda r: json.dumps(r["key"], sort_keys=True))
    return json.loads(json.dumps(rows))  # tuples as lists, as in the fixture


def _store_records(out: Path) -> list[Any]:
    from wamival.campaign.store import load_store

    with load_store(out / "results.sqlite") as store:
        return store.records()


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def differences(expected: Any, actual: Any, where: str = "") -> list[str]:
    """Where ``actual`` departs from ``expected``: floats beyond 1e-9, anything else not equal."""
    if isinstance(expected, dict) and isinstance(actual, dict):
        out = [f"{where}.{k}: missing" for k in expected if k not in actual]
        out += [f"{where}.{k}: unexpected" for k in actual if k not in expected]
        for k in expected:
            if k in actual:
                out += differences(expected[k], actual[k], f"{where}.{k}")
        return out
    if isinstance(expected, list) and isinstance(actual, list):
        if len(expected) != len(actual):
            return [f"{where}: length {len(actual)}, expected {len(expected)}"]
        return [d for i, (e, a) in enumerate(zip(expected, actual, strict=True))
                for d in differences(e, a, f"{where}[{i}]")]
    if _is_number(expected) and _is_number(actual) and float in (type(expected), type(actual)):
        if math.isclose(expected, actual, rel_tol=TOLERANCE, abs_tol=TOLERANCE):
            return []
        return [f"{where}: {actual!r}, expected {expected!r}"]
    if type(expected) is not type(actual) or expected != actual:
        return [f"{where}: {actual!r}, expected {expected!r}"]
    return []


def test_differences_finds_what_departs() -> None:
    base = {"a": [1.0, 2.0], "b": {"c": "x", "d": True}, "e": None}
    assert differences(base, json.loads(json.dumps(base))) == []
    assert differences(base, {**base, "a": [1.0, 2.0 + 1e-12]}) == []
    assert differences(base, {**base, "a": [1.0, 2.0 + 1e-6]}) == [".a[1]: 2.000001, expected 2.0"]
    assert differences(base, {**base, "b": {"c": "x", "d": False}}) == [".b.d: False, expected True"]
    assert differences(base, {**base, "a": [1.0]}) == [".a: length 1, expected 2"]
    assert differences(base, {**base, "e": 0.0}) == [".e: 0.0, expected None"]


@pytest.mark.slow
def test_campaign_store_matches_the_golden_copy(tmp_path: Path) -> None:
    expected = json.loads(GOLDEN.read_text(encoding="utf-8"))
    actual = run_golden_campaign(tmp_path)
    found = differences(expected, actual)
    assert not found, (f"{len(found)} values differ from {GOLDEN.name} (first 20): " + "; ".join(found[:20])
                       + ". If the change is meant to alter behaviour, regenerate the fixture (see the "
                       "module notes) and say why in the commit message.")


if __name__ == "__main__":
    if sys.argv[1:] != ["--regenerate"]:
        sys.exit(f"usage: python {Path(__file__).name} --regenerate  (rewrites {GOLDEN})")
    with tempfile.TemporaryDirectory() as tmp:
        rows = run_golden_campaign(Path(tmp))
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    GOLDEN.write_text(json.dumps(rows, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    print(f"wrote {len(rows)} rows to {GOLDEN}")
