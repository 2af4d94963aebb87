"""A user's residual N_dr end to end: `wamival train --architecture module:function`, `detect` with
`--models`, and campaigns with `models = ...` (the trained directory, the function) with a report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from wamival.campaign.store import load_store
from wamival.cli import main

DATA = Path(__file__).parents[1] / "data"


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from wamival.scene.directory import write_scene
    from wamival.scene.params import preset
    from wamival.scene.synthetic import make_scene

    root = tmp_path_factory.mktemp("user_scene") / "scene"
    params = preset("small").replace(height=512, width=512)
    write_scene(make_scene("small", seed=1, frames=12, params=params), root)
    return root


@pytest.mark.slow
def test_a_user_residual_pair_through_train_detect_and_a_campaign(
    scene_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.syspath_prepend(str(DATA))
    models = tmp_path / "models"
    assert main(["--set", "cnn.threads=1", "train", str(scene_dir), "--out", str(models), "--epochs", "1",
                 "--architecture", "user_pair:make_pair"]) == 0
    card = json.loads((models / "model_card.json").read_text())
    assert card["architecture"]["source"] == "user_pair:make_pair"
    assert card["validation"]["dr"]["windows"] > 0

    csv = tmp_path / "det.csv"
    assert main(["detect", str(scene_dir), "--models", str(models), "--out", str(csv)]) == 0
    assert csv.is_file()
    assert main(["detect", str(scene_dir), "--models", "user_pair:make_wrong_channels",
                 "--out", str(tmp_path / "bad.csv")]) == 2
    assert "first convolution takes 3 channels" in capsys.readouterr().err

    toml = tmp_path / "c.toml"
    toml.write_text(f'scene = "{scene_dir}"\nmodels = "{models}"\ntargets = 1\nstart_frame = 6\nsteps = 6\n'
                    "starts = [2]\nlengths = [1, 2]\nthresholds = [5.0]\n", encoding="utf-8")
    out = tmp_path / "out"
    assert main(["campaign", str(toml), "--out", str(out), "--workers", "1"]) == 0
    assert "runs done (0 failed)" in capsys.readouterr().out
    with load_store(out / "results.sqlite") as store:
        records = store.records()
    assert len(records) == 2 and all(r.ok for r in records)
    assert main(["report", str(out)]) == 0
    index = Path(capsys.readouterr().out.split("report: ")[1].strip())
    assert index.is_file() and "Q1" in index.read_text(encoding="utf-8")

    # the function itself as the campaign's models (an untrained pair still runs)
    toml.write_text(toml.read_text().replace(f'models = "{models}"', 'models = "user_pair:make_pair"'))
    assert main(["campaign", str(toml), "--out", str(tmp_path / "out2"), "--workers", "1"]) == 0
