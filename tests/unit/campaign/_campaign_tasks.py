"""Deterministic campaign-like tasks for the executor and resume tests (imported by worker processes)."""

from __future__ import annotations

import dataclasses
import os
import sys
import time
import uuid
import zlib

import numpy as np

from wamival.campaign.executors import LocalExecutor
from wamival.campaign.runner import run_into_store
from wamival.campaign.store import open_store
from wamival.validate.records import RunKey, RunRecord

CONFIG = {"campaign": "synthetic", "steps": 12, "thresholds": [5.0, 20.0], "distance": "max"}


def grid() -> list[RunKey]:
    return [RunKey(t, s, k, "miss", "linf", 0.1) for t in (1, 2, 3) for s in (2, 4, 6) for k in (1, 2, 3)]


def synthetic_run(key: RunKey) -> RunRecord:
    """Hand-made tracks: the attack pushes the track off by 3 px per attacked step, then it drifts back."""
    if key.target == 3 and key.s == 4 and key.k == 2:
        raise ValueError("synthetic failure for target 3, Test(4,2)")
    seed = zlib.crc32(repr((key.target, key.s, key.k)).encode())
    rng = np.random.default_rng(seed)
    steps = CONFIG["steps"]
    original = np.cumsum(rng.normal(0, 1, (steps, 2)), axis=0) + 100.0 * key.target
    offset = np.zeros(steps)
    for t in range(key.s - 1, steps):
        attacked_so_far = min(t - key.s + 2, key.k)
        offset[t] = 3.0 * attacked_so_far * 0.7 ** max(0, t - key.last_attacked_step + 1)
    attacked = original + np.stack([offset, np.zeros(steps)], axis=1)
    return RunRecord.from_tracks(
        key, original, attacked, same_location_px=1.0, thresholds=tuple(CONFIG["thresholds"]),
        distance=CONFIG["distance"], coverage=0.1 * key.k, n_perturbed=key.k, linf=0.1,
        extra={"seed": seed},
    )


def make_context(scale: float) -> dict[str, object]:
    """A worker context: a value the runs use, and a token naming this one build of it."""
    return {"scale": float(scale), "token": f"{os.getpid()}-{uuid.uuid4().hex}"}


def contextual_run(context: dict[str, object], key: RunKey) -> RunRecord:
    """:func:`synthetic_run` with its coverage scaled by the context's value, and the context's token."""
    record = synthetic_run(key)
    return dataclasses.replace(record, coverage=float(context["scale"]) * record.coverage,
                               extra={**record.extra, "token": context["token"]})


def slow_synthetic_run(key: RunKey) -> RunRecord:
    time.sleep(0.15)
    return synthetic_run(key)


def dying_run(marker_dir: str, key: RunKey) -> RunRecord:
    """:func:`synthetic_run`, except that the first worker to reach Test(4,1) of target 2 is killed
    (SIGKILL, as by the OOM killer) before it answers; a marker file makes it happen only once. With
    ``marker_dir`` "always", every worker that reaches that run is killed."""
    import signal
    from pathlib import Path

    if key.target == 2 and key.s == 4 and key.k == 1:
        marker = Path(marker_dir) / "killed"
        if marker_dir == "always" or not marker.exists():
            if marker_dir != "always":
                marker.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
    return synthetic_run(key)


def campaign(path: str, workers: int, resume: bool) -> None:
    with open_store(path, CONFIG, resume=resume) as store:
        run_into_store(store, grid(), slow_synthetic_run, key_of=lambda k: k, executor=LocalExecutor(workers),
                       show_progress=False)


if __name__ == "__main__":
    campaign(sys.argv[1], int(sys.argv[2]), sys.argv[3] == "resume")
