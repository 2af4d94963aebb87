"""`wamival dnntest --network dr|lp [--models ...]`: one network of the tracker's pair, loaded as
`detect --models` loads it (the shipped pair, a user's module:function, a models directory)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from wamival.cli import main

DATA = Path(__file__).parents[2] / "data"


def _inputs(tmp_path: Path, side: int) -> Path:
    path = tmp_path / f"w{side}.npy"
    np.save(path, np.random.default_rng(0).uniform(0.2, 0.8, (3, 4, side, side)).astype(np.float32))
    return path


def _dnntest(tmp_path: Path, name: str, *args: str, side: int = 21, engine: str = "lp") -> list[str]:
    return ["dnntest", *args, "--inputs", str(_inputs(tmp_path, side)), "--criterion", "nc", "--engine",
            engine, "--epsilon", "0.05", "--budget", "2", "--out", str(tmp_path / name)]


def _layers(out: Path) -> set[str]:
    return set(json.loads((out / "coverage.json").read_text())["per_layer"])


def test_dnntest_on_each_network_of_a_user_pair(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture) -> None:
    monkeypatch.syspath_prepend(str(DATA))
    assert main(_dnntest(tmp_path, "dr", "--models", "user_pair:make_pair", "--network", "dr")) == 0
    assert {"stem.0", "conv1", "add"} <= _layers(tmp_path / "dr")  # the residual N_dr's layers
    assert main(_dnntest(tmp_path, "lp", "--models", "user_pair:make_pair", "--network", "lp", side=45,
                         engine="gradient")) == 0
    assert _layers(tmp_path / "lp") == {"body.0"}  # the small N_lp's one hidden layer
    capsys.readouterr()
    # the pair's contract is checked against the cnn section, as the detector checks it
    assert main(["--set", "cnn.n_previous=2", *_dnntest(tmp_path, "bad", "--models", "user_pair:make_pair",
                                                         "--network", "dr")]) == 2
    err = capsys.readouterr().err
    assert "--models user_pair:make_pair" in err and "first convolution takes 4 channels" in err
    assert not (tmp_path / "bad").exists()


def test_dnntest_network_without_models_is_the_shipped_pair(tmp_path: Path) -> None:
    assert main(_dnntest(tmp_path, "ndr", "--network", "dr", engine="gradient")) == 0
    assert main(_dnntest(tmp_path, "ndr_model", "--model", "ndr", engine="gradient")) == 0
    assert _layers(tmp_path / "ndr") == _layers(tmp_path / "ndr_model")
    a = np.load(tmp_path / "ndr" / "tests.npz")["inputs"]
    b = np.load(tmp_path / "ndr_model" / "tests.npz")["inputs"]
    assert np.array_equal(a, b)


@pytest.mark.parametrize(("args", "message"), [
    (["--model", "ndr", "--network", "dr"], "either --model SPEC"),
    (["--models", "user_pair:make_pair"], "--models needs --network"),
    ([], "give the network to test"),
])
def test_dnntest_network_choice_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture, args: list[str], message: str) -> None:
    monkeypatch.syspath_prepend(str(DATA))
    assert main(_dnntest(tmp_path, "o", *args)) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_dnntest_inputs_of_the_wrong_window_name_the_file(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    assert main(_dnntest(tmp_path, "o", "--network", "lp", side=21)) == 2
    err = capsys.readouterr().err
    assert "w21.npy" in err and "(4, 45, 45)" in err
