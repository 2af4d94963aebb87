"""A campaign directory with a results store of hand-made runs and a one-frame scene, for report tests."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from wamival.campaign.store import STORE_FILENAME, open_store
from wamival.validate.records import RunKey, RunRecord

STEPS = 12


def hand_made_records() -> list[RunRecord]:
    """Two targets moving right; each attack pushes the track down by 4 px per attacked step, after which
    it drifts back at 2 px per step (so a short attack converges); Test(3,3) of target 2 deviates less
    than its Test(3,2). One run failed."""
    records = []
    for target, (x0, y0) in ((1, (40.0, 50.0)), (2, (60.0, 120.0))):
        original = np.stack([x0 + 3.0 * np.arange(STEPS), np.full(STEPS, y0)], axis=1)
        for s in (3, 5):
            for k in (1, 2, 3):
                offsets = np.zeros(STEPS)
                for t in range(s - 1, STEPS):
                    offsets[t] = 4.0 * min(t - s + 2, k)
                    if t >= s + k - 1:
                        offsets[t] = max(0.0, offsets[s + k - 2] - 2.0 * (t - (s + k - 2)))
                if target == 2 and s == 3 and k == 3:
                    offsets *= 0.5
                attacked = original + np.stack([np.zeros(STEPS), offsets], axis=1)
                for strategy in ("miss", "decoy"):
                    key = RunKey(target, s, k, strategy, "linf", 0.1)
                    if target == 2 and s == 5 and k == 3 and strategy == "decoy":
                        error = "RuntimeError: no candidate near the prediction"
                        records.append(RunRecord.failure(key, error))
                        continue
                    records.append(RunRecord.from_tracks(
                        key, original, attacked, same_location_px=2.0, thresholds=(6.0, 10.0), distance="max",
                        linf=0.1, l2=1.2, l0=40.0, n_perturbed=k, coverage=0.1 + 0.05 * k, wall_s=0.5,
                        extra={"start_frame": 1},
                    ))
    return records


@pytest.fixture
def records():
    return hand_made_records()


@pytest.fixture
def campaign_dir(tmp_path):
    scene = tmp_path / "scene"
    (scene / "frames").mkdir(parents=True)
    rng = np.random.default_rng(0)
    frame = rng.integers(60, 200, (200, 240), dtype=np.uint8)
    assert cv2.imwrite(str(scene / "frames" / "frame000001.png"), frame)
    out = tmp_path / "campaign"
    config = {"scene": str(scene), "steps": STEPS, "starts": [3, 5], "lengths": [1, 2, 3],
              "thresholds": [6.0, 10.0], "distance": "max"}
    with open_store(out / STORE_FILENAME, config, resume=False) as store:
        for record in hand_made_records():
            store.put(record)
    return out
