"""A user's CNN pair named as module:function: contract read from the networks and checked, errors that
name the network and the fix, and a models directory whose card names the function."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from wamival.config import CNNConfig
from wamival.detect.models import load_models, load_user_models, resolve_models, save_models

DATA = Path(__file__).parents[2] / "data"


@pytest.fixture(autouse=True)
def _user_module_on_path(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(DATA))


def test_a_user_pair_gets_the_contract_of_the_configuration() -> None:
    models = load_user_models("user_pair:make_pair", CNNConfig())
    assert models.card["architecture"] == {"n_previous": 3, "dr_window": 21, "lp_window": 45, "lp_output": 15,
                                           "source": "user_pair:make_pair"}
    assert (models.dr.window, models.lp.window, models.lp.output, models.n_previous) == (21, 45, 15, 3)
    assert not models.dr.training and not models.lp.training
    assert resolve_models("user_pair:make_pair").card == models.card


@pytest.mark.parametrize(("spec", "match"), [
    ("user_pair:make_wrong_channels", r"N_dr's first convolution takes 3 channels but a window has N \+ 1"),
    ("user_pair:make_wrong_output", r"N_lp maps windows of shape \(2, 4, 45, 45\) to \(2, 1849\).*\(B, 225"),
    ("user_pair:no_such_function", "user_pair has no function 'no_such_function'"),
    ("no_such_module:make_pair", "cannot import 'no_such_module'"),
])
def test_a_pair_that_breaks_the_contract_is_refused_clearly(spec: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        load_user_models(spec)


def test_the_trial_batch_checks_the_output_against_the_configuration() -> None:
    # SmallLP pools by 3: 33 px windows give an 11x11 map (fits), a 9x9 heat map for 45 px does not
    assert load_user_models("user_pair:make_pair", CNNConfig(lp_window=33, lp_output=11)).lp.output == 11
    with pytest.raises(ValueError, match=r"to \(2, 225\), but the detector needs \(B, 81\) logits"):
        load_user_models("user_pair:make_pair", CNNConfig(lp_output=9))


def test_a_models_directory_of_a_user_pair_round_trips(tmp_path: Path) -> None:
    models = load_user_models("user_pair:make_pair")
    with torch.no_grad():
        for p in models.dr.parameters():
            p.add_(0.01)  # "trained" weights differ from what the function builds
    save_models(tmp_path / "m", models.dr, models.lp, dict(models.card))
    again = load_models(tmp_path / "m")
    assert again.card["architecture"]["source"] == "user_pair:make_pair"
    assert type(again.dr).__name__ == "ResidualDR"
    fresh = load_user_models("user_pair:make_pair").dr.state_dict()
    for key, saved in models.dr.state_dict().items():
        got = again.dr.state_dict()[key]
        torch.testing.assert_close(got, saved.half().to(saved.dtype))  # float16 on disk
        if saved.is_floating_point() and "running" not in key:
            assert torch.all(torch.abs(got - fresh[key]) > 0.005), key  # the saved weights, not fresh ones
