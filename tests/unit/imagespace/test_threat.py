"""The image-space threat model's settings: bad input is one clear error naming the key."""

from __future__ import annotations

import pytest

from wamival.imagespace.threat import ImageThreat, check_image_budget, check_patch_fits


@pytest.mark.parametrize(
    "norm, budget",
    [
        ("linf", 0),
        ("linf", 255.5),
        ("l2", -1),
        ("l2", 300),
        ("l0", 0),
        ("l0", 2.5),
        ("l0", 256),
        ("linf", float("nan")),
    ],
)
def test_bad_budgets_are_refused(norm: str, budget: float) -> None:
    with pytest.raises(ValueError, match="attack_budget") as err:
        check_image_budget(norm, budget)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("norm, budget", [("linf", 0.5), ("linf", 255), ("l2", 255), ("l0", 1), ("l0", 255)])
def test_budgets_at_the_edges_are_accepted(norm: str, budget: float) -> None:
    check_image_budget(norm, budget)


def test_patch_larger_than_the_frame_is_refused() -> None:
    with pytest.raises(ValueError, match=r"image.patch_px = 600 is larger than the frames \(512x480 px\)"):
        check_patch_fits(ImageThreat(patch_px=600), (480, 512))
    check_patch_fits(ImageThreat(patch_px=480), (480, 512))
    check_patch_fits(ImageThreat(region="frame", patch_px=600), (480, 512))


@pytest.mark.parametrize(
    "table, key",
    [
        ({"region": "sky"}, "image.region"),
        ({"patch_px": 2}, "image.patch_px"),
        ({"rounds": 0}, "image.rounds"),
        ({"steps": 1.5}, "image.steps"),
        ({"margin": -1.0}, "image.margin"),
        ({"colour": 1}, "image.colour"),
        ({"blob_weight": True}, "image.blob_weight"),
    ],
)
def test_bad_image_table_names_the_key(table: dict, key: str) -> None:
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        ImageThreat.from_dict(table)


def test_table_round_trip() -> None:
    threat = ImageThreat.from_dict({"region": "road", "patch_px": 40, "rounds": 2, "margin": 2})
    assert (threat.region, threat.patch_px, threat.rounds, threat.margin) == ("road", 40, 2, 2)
