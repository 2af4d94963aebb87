"""Models directory: safetensors round trip, clear errors for missing or mismatched weights."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from wamival.config import Config
from wamival.detect.cnn import DetectionRefinementNet, LocationPredictionNet
from wamival.detect.models import CARD_FILE, DR_FILE, LP_FILE, load_models, save_models
from wamival.detect.pipeline import Detector, run_dr


def _pair(seed: int = 0, n_previous: int = 3) -> tuple[DetectionRefinementNet, LocationPredictionNet]:
    torch.manual_seed(seed)
    return DetectionRefinementNet(n_previous).eval(), LocationPredictionNet(n_previous).eval()


def test_round_trip_float16(tmp_path: Path) -> None:
    dr, lp = _pair()
    save_models(tmp_path, dr, lp, {"note": "test"})
    card = json.loads((tmp_path / CARD_FILE).read_text())
    assert card["architecture"] == {"n_previous": 3, "dr_window": 21, "lp_window": 45, "lp_output": 15}
    assert (tmp_path / LP_FILE).stat().st_size < 17_000_000
    m = load_models(tmp_path)
    x = np.random.default_rng(0).integers(0, 256, (5, 4, 21, 21), dtype=np.uint8)
    from wamival.detect.models import DetectorModels

    want = run_dr(DetectorModels(dr, lp, {}), x)
    np.testing.assert_allclose(run_dr(m, x), want, atol=2e-2)
    assert m.card["note"] == "test"
    assert not m.dr.training and not m.lp.training


def test_missing_directory_and_files(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_models(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="model_card.json is missing"):
        load_models(tmp_path)
    dr, lp = _pair()
    save_models(tmp_path, dr, lp, {})
    (tmp_path / LP_FILE).unlink()
    with pytest.raises(FileNotFoundError, match="lp.safetensors is missing"):
        load_models(tmp_path)


def test_mismatched_weights(tmp_path: Path) -> None:
    dr, lp = _pair()
    save_models(tmp_path, dr, lp, {})
    other, _ = _pair(n_previous=2)  # 3 input channels instead of 4
    save_file({k: v.contiguous() for k, v in other.state_dict().items()}, str(tmp_path / DR_FILE))
    with pytest.raises(ValueError, match="has shape .* the card and weights disagree"):
        load_models(tmp_path)
    save_file({"foo": torch.zeros(3)}, str(tmp_path / DR_FILE))
    with pytest.raises(ValueError, match="does not match the DetectionRefinementNet architecture"):
        load_models(tmp_path)
    (tmp_path / DR_FILE).write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load_models(tmp_path)
    (tmp_path / CARD_FILE).write_text("{}")
    with pytest.raises(ValueError, match="not a valid model card"):
        load_models(tmp_path)


def test_detector_rejects_models_of_another_geometry(tmp_path: Path) -> None:
    dr, lp = _pair(n_previous=2)
    save_models(tmp_path, dr, lp, {})
    with pytest.raises(ValueError, match="trained for"):
        Detector(Config(), load_models(tmp_path))


@pytest.mark.parametrize(
    ("key", "value"), [("n_previous", 2), ("dr_window", 19), ("lp_window", 75), ("lp_output", 9)]
)
def test_models_must_match_the_cnn_section(key: str, value: int) -> None:
    from wamival.config import CNNConfig
    from wamival.detect.models import DetectorModels, check_models_match

    dr, lp = _pair()
    models = DetectorModels(dr, lp, {})
    check_models_match(models, CNNConfig())
    cnn = CNNConfig(**{key: value})
    with pytest.raises(ValueError, match=rf"campaign: the models were trained for .*'{key}': {value}"):
        check_models_match(models, cnn, context="campaign: ")
    with pytest.raises(ValueError, match="set the cnn section to match"):
        Detector(Config(cnn=cnn), models)
