"""Windows per network call (``cnn.batch_size`` for N_dr, ``cnn.lp_batch_size`` for N_lp)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wamival.config import CNNConfig, Config
from wamival.detect import inference
from wamival.detect.cnn import DetectionRefinementNet, LocationPredictionNet
from wamival.detect.inference import InferenceNets
from wamival.detect.models import DetectorModels
from wamival.detect.pipeline import run_dr, run_lp


def _models() -> DetectorModels:
    torch.manual_seed(0)
    return DetectorModels(DetectionRefinementNet().eval(), LocationPredictionNet().eval(), {})


@pytest.mark.parametrize("key", ["batch_size", "lp_batch_size"])
def test_a_batch_size_below_one_is_refused_by_name(key: str) -> None:
    with pytest.raises(ValueError, match=f"cnn.{key} must be >= 1"):
        Config().with_overrides([f"cnn.{key}=0"])


def test_each_network_is_called_with_its_own_batch_size(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[str, int]] = []
    for name in ("dr", "lp"):
        original = getattr(InferenceNets, "dr_prob" if name == "dr" else "lp_heatmaps")

        def spy(self, windows, batch_size, original=original, name=name):
            calls.append((name, batch_size))
            return original(self, windows, batch_size)

        monkeypatch.setattr(InferenceNets, "dr_prob" if name == "dr" else "lp_heatmaps", spy)
    cnn = CNNConfig(batch_size=5, lp_batch_size=3)
    rng = np.random.default_rng(0)
    models = _models()
    run_dr(models, rng.integers(0, 256, (7, 4, 21, 21), dtype=np.uint8), cnn)
    run_lp(models, rng.integers(0, 256, (4, 4, 45, 45), dtype=np.uint8), cnn)
    assert calls == [("dr", 5), ("lp", 3)]


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_splitting_into_batches_changes_nothing_beyond_rounding(precision: str) -> None:
    if precision == "bf16" and not inference.cpu_has_bf16():
        pytest.skip("this CPU has no native bf16 (the refusal is test_inference.py's)")
    models = _models()
    rng = np.random.default_rng(1)
    x = rng.integers(0, 256, (11, 4, 45, 45), dtype=np.uint8)
    whole = run_lp(models, x, CNNConfig(precision=precision, device="cpu", lp_batch_size=64))
    split = run_lp(models, x, CNNConfig(precision=precision, device="cpu", lp_batch_size=4))
    np.testing.assert_allclose(split, whole, atol=1e-6 if precision == "fp32" else 2e-2)
