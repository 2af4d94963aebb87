"""``wamival train`` / ``detect`` / ``evaluate`` end to end on a tiny scene directory."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from wamival.cli import main


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("scene") / "small"
    assert main(["simulate", str(out), "--preset", "small", "--frames", "8", "--seed", "5",
                 "--no-contact-sheet"]) == 0
    return out


@pytest.mark.slow
def test_train_detect_evaluate(scene_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    models = tmp_path / "models"
    args = ["--set", "cnn.threads=1", "train", str(scene_dir), "--out", str(models), "--epochs", "1"]
    assert main(args) == 0
    card = json.loads((models / "model_card.json").read_text())
    assert card["architecture"]["n_previous"] == 3 and card["validation"]["dr"]["windows"] > 0
    assert card["scenes"][0]["path"] == str(scene_dir)
    assert main(["train", str(scene_dir), "--out", str(models)]) == 2  # exists, no --force
    assert "already exists" in capsys.readouterr().err

    csv = tmp_path / "det.csv"
    assert main(["detect", str(scene_dir), "--out", str(csv)]) == 0  # the shipped weights
    assert csv.is_file() and (tmp_path / "det_stages.npz").is_file()
    capsys.readouterr()
    assert main(["evaluate", str(scene_dir), str(csv), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result["stages"]) == {"background", "dr", "final"}
    assert result["stages"]["final"]["f1"] > result["stages"]["background"]["f1"]
    assert result["overall"]["f1"] > 0.8
    assert len(result["per_frame"]) == 3  # frames 6..8: the first 5 are warm-up
    assert main(["evaluate", str(scene_dir), str(csv)]) == 0
    text = capsys.readouterr().out
    assert "+ N_dr" in text and text.splitlines()[1].startswith("full frame: precision")


def test_detect_with_bad_models_dir(scene_dir: Path, tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "m").mkdir()
    out = str(tmp_path / "d.csv")
    assert main(["detect", str(scene_dir), "--models", str(tmp_path / "m"), "--out", out]) == 2
    assert "model_card.json is missing" in capsys.readouterr().err
