"""The campaign's ``threat`` key and ``[image]`` table: parsed, checked once, one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from wamival.campaign.campaign_config import CampaignConfig

BASE = {"scene": "s", "targets": [1], "steps": 9, "starts": [3], "lengths": [1]}


def test_default_threat_is_window_and_the_budget_keeps_its_window_meaning() -> None:
    c = CampaignConfig.from_dict({**BASE, "attack_budgets": [0.1]})
    assert c.threat == "window"
    with pytest.raises(ValueError, match="must be <= 1 with the l0 norm"):
        CampaignConfig.from_dict({**BASE, "norms": ["l0"], "attack_budgets": [25.0]})


def test_image_threat_takes_grey_level_budgets_and_its_table() -> None:
    c = CampaignConfig.from_dict(
        {
            **BASE,
            "threat": "image",
            "norms": ["linf", "l2"],
            "attack_budgets": [25.5, 255],
            "image": {"region": "frame", "rounds": 2},
        }
    )
    assert (c.threat, c.image.region, c.image.rounds, c.attack_budgets) == (
        "image",
        "frame",
        2,
        (25.5, 255.0),
    )
    assert CampaignConfig.from_dict(
        {**BASE, "threat": "image", "norms": ["l0"], "attack_budgets": [64]}
    ).norms == ("l0",)


def test_image_campaigns_take_every_strategy_and_both_trackers() -> None:
    c = CampaignConfig.from_dict(
        {**BASE, "threat": "image", "attack_budgets": [25.0], "strategies": ["miss", "decoy", "shift"],
         "trackers": ["paper", "multi"]}
    )
    assert (c.strategies, c.trackers) == (("miss", "decoy", "shift"), ("paper", "multi"))


@pytest.mark.parametrize(
    "extra, match",
    [
        ({"attack_budgets": [0]}, r"attack_budgets = 0 with threat = \"image\" is in grey levels"),
        ({"attack_budgets": [300]}, r"must be in \(0, 255\]"),
        ({"norms": ["l0"], "attack_budgets": [0.5]}, "an integer from 1 to 255"),
        ({"strategies": ["hijack"]}, "validate.strategy must be miss, decoy or shift, got 'hijack'"),
        ({"certify": True}, r"certify must be false with threat = \"image\""),
        ({"image": {"patch_px": 1}}, "image.patch_px must be an integer >= 3"),
        ({"image": "big"}, "image must be a table"),
    ],
)
def test_bad_image_campaigns_are_one_line_errors(extra: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match) as err:
        CampaignConfig.from_dict({**BASE, "threat": "image", "attack_budgets": [25.0], **extra})
    assert "\n" not in str(err.value)


def test_unknown_threat_is_refused() -> None:
    with pytest.raises(ValueError, match="campaign: threat must be window or image, got 'pixels'"):
        CampaignConfig.from_dict({**BASE, "threat": "pixels"})


def test_toml_file_errors_name_the_file(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(
        'scene = "s"\ntargets = [1]\nthreat = "image"\nattack_budgets = [256]\n', encoding="utf-8"
    )
    with pytest.raises(ValueError, match=f"{path}: campaign: attack_budgets = 256"):
        CampaignConfig.from_toml(path)
