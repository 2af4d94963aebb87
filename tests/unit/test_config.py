"""The configuration tree: the paper's defaults, TOML round trip, overrides and their errors."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from wamival.config import Config, TrackConfig


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML for {value!r}")


def _to_toml(config: Config) -> str:
    """A TOML file of every value (None, which TOML cannot write, is left to its default)."""
    lines = []
    for section, values in config.to_dict().items():
        lines.append(f"[{section}]")
        lines += [f"{key} = {_toml_value(v)}" for key, v in values.items() if v is not None]
    return "\n".join(lines) + "\n"


def test_defaults_are_the_papers_values() -> None:
    c = Config()
    assert c.track.sigma_q == 3.0 and c.track.sigma_r == 5.0 and c.track.gate == 2.0
    p0 = np.diag(np.square(c.track.initial_std))
    np.testing.assert_array_equal(p0, np.diag([30.0, 30.0, 20.0, 20.0]) ** 2)
    assert c.cnn.n_previous == 3
    assert (c.cnn.dr_window, c.cnn.lp_window, c.cnn.lp_output) == (21, 45, 15)
    assert c.background.n_frames in (4, 5)
    assert c.validate.starts == tuple(range(5, 21))
    assert c.validate.lengths == (1, 2, 3, 4)
    assert c.validate.steps == 30 and c.track.max_steps == 30
    assert c.scene.frame_rate_hz == 1.25
    assert c.track.trace_limit > float(np.trace(p0))


def test_sections_are_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        Config().track.sigma_q = 1.0  # type: ignore[misc]


def test_toml_round_trip(tmp_path: Path) -> None:
    changed = Config().with_overrides([
        "track.sigma_q=4.5", "track.initial_std=[10, 10, 5, 5]", "scene.preset=small",
        "validate.starts=[5, 9]", "track.carry_velocity=false", "cnn.n_previous=2",
    ])
    for config in (Config(), changed):
        path = tmp_path / "config.toml"
        path.write_text(_to_toml(config))
        back = Config.from_toml(path)
        assert back == config
        assert back.to_dict() == config.to_dict()
    assert changed.track.initial_std == (10.0, 10.0, 5.0, 5.0)
    assert changed.validate.starts == (5, 9) and changed.scene.preset == "small"
    assert changed.track.carry_velocity is False


def test_partial_toml_keeps_the_other_defaults(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[track]\ngate = 3\n")
    config = Config.from_toml(path)
    assert config.track.gate == 3.0 and isinstance(config.track.gate, float)
    assert config.track == dataclasses.replace(TrackConfig(), gate=3.0)
    assert config.cnn == Config().cnn


def test_to_dict_is_plain_and_parsable() -> None:
    data = Config().to_dict()
    assert data["track"]["initial_std"] == [30.0, 30.0, 20.0, 20.0]
    assert tomllib.loads(_to_toml(Config()))["validate"]["lengths"] == [1, 2, 3, 4]


@pytest.mark.parametrize(("assignment", "message"), [
    ("track.sigma_q=-1", "config: track.sigma_q must be > 0"),
    ("track.gate=0", "config: track.gate (g) must be > 0"),
    ("track.multi_sigma_r=0", "config: track.multi_sigma_r must be > 0"),
    ("track.multi_cost=mahalanobis", "config: track.multi_cost must be likelihood or distance"),
    ("track.prob_detect=1", "config: track.prob_detect must be in (0, 1)"),
    ("track.clutter_per_mpx=0", "config: track.clutter_per_mpx must be > 0"),
    ("track.initial_std=[30, 30, 20, -1]", "config: track.initial_std must be four positive numbers"),
    ("track.trace_limit=10", "config: track.trace_limit must exceed trace(P0)"),
    ("cnn.dr_window=20", "config: cnn.dr_window must be odd"),
    ("cnn.lp_output=14", "config: cnn.lp_output must divide cnn.lp_window"),
    ("background.n_frames=1", "config: background.n_frames (L) must be >= 2"),
    ("validate.starts=[0, 5]", "config: validate.starts must be >= 1"),
    ("validate.epsilon=0.2", "config: validate.epsilon was renamed validate.attack_budget"),
    ("validate.attack_budget=0", "config: validate.attack_budget (epsilon_0) must be > 0"),
    ("validate.threshold=-1", "config: validate.threshold (E) must be >= 0"),
    ("validate.engine=pgd", "config: validate.engine must be auto or gradient, lp or l0, got 'pgd'"),
    ("validate.criterion=kmnc", "config: validate.criterion must be nc, ss, ds, sv or dv, got 'kmnc'"),
    ("validate.distance=median", "config: validate.distance must be sum, mean, max or count, got 'median'"),
    ("adversary.steps=0", "config: adversary.steps (gradient steps per search) must be >= 1"),
    ("adversary.time_limit_s=0", "config: adversary.time_limit_s must be > 0 seconds"),
    ("scene.preset=huge", "config: scene.preset must be small, default or wpafb"),
    ("track.sigma_q=abc", "config: track.sigma_q must be a number, got 'abc'"),
    ("track.sigma_q=true", "config: track.sigma_q must be a number, got True"),
    ("cnn.n_previous=2.5", "config: cnn.n_previous must be an integer, got 2.5"),
    ("track.carry_velocity=1", "config: track.carry_velocity must be true or false, got 1"),
    ("scene.preset=3", "config: scene.preset must be a string, got 3"),
    ("track.initial_std=5", "config: track.initial_std must be a list, got 5"),
    ("track.initial_std=[1, 2]", "config: track.initial_std must have 4 items, got 2"),
    ("track.sigma=3", "config: unknown key(s) track.sigma in track"),
    ("tracker.sigma_q=3", "config: tracker is not a section"),
    ("sigma_q=3", "config: sigma_q must name section.key"),
    ("track.sigma_q", "config: track.sigma_q is not of the form section.key=value"),
])
def test_bad_overrides_name_the_key(assignment: str, message: str) -> None:
    with pytest.raises(ValueError) as info:
        Config().with_overrides([assignment])
    assert str(info.value).startswith(message), str(info.value)


def test_overrides_apply_in_order_and_leave_the_original() -> None:
    base = Config()
    config = base.with_overrides(["track.sigma_q=4", "track.sigma_q=6", "scene.homographies=/data/h.csv"])
    assert config.track.sigma_q == 6.0 and config.scene.homographies == "/data/h.csv"
    assert base.track.sigma_q == 3.0 and base.scene.homographies is None


def test_bad_toml_names_the_file_and_key(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[track]\nsigma_r = -2\n")
    with pytest.raises(ValueError, match=r"c\.toml: config: track\.sigma_r must be > 0"):
        Config.from_toml(path)
    path.write_text("[track]\nfoo = 1\n")
    match = r"c\.toml: config: unknown key\(s\) track\.foo in track; known: .*sigma_q"
    with pytest.raises(ValueError, match=match):
        Config.from_toml(path)
    path.write_text("[nosuch]\nfoo = 1\n")
    with pytest.raises(ValueError, match=r"unknown key\(s\) nosuch in top level"):
        Config.from_toml(path)
    path.write_text("[track\n")
    with pytest.raises(ValueError, match=r"c\.toml is not valid TOML"):
        Config.from_toml(path)
    with pytest.raises(ValueError, match=r"absent\.toml does not exist"):
        Config.from_toml(tmp_path / "absent.toml")


def test_unreadable_config_files_are_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=rf"config file {tmp_path} cannot be read .*give a UTF-8 TOML file"):
        Config.from_toml(tmp_path)
    binary = tmp_path / "c.toml"
    binary.write_bytes(b"\xff\xfe[track]\n")
    with pytest.raises(ValueError, match=r"c\.toml cannot be read"):
        Config.from_toml(binary)
    binary.write_text("track = 5\n")
    with pytest.raises(ValueError, match=r"c\.toml: config: track must be a table, got int$"):
        Config.from_toml(binary)


def test_l0_budget_is_a_fraction() -> None:
    assert Config().with_overrides(["validate.norm=l0", "validate.attack_budget=0.02"]).validate.norm == "l0"
    with pytest.raises(ValueError, match="validate.attack_budget must be <= 1 with the l0 norm"):
        Config().with_overrides(["validate.norm=l0", "validate.attack_budget=2"])


def test_replace_section_checks_like_a_file() -> None:
    from wamival.config import ValidateConfig, parse_value, replace_section

    v = replace_section(ValidateConfig(), {"starts": [2, 3], "attack_budget": 1}, key="validate")
    assert v == ValidateConfig(starts=(2, 3), attack_budget=1.0) and isinstance(v.attack_budget, float)
    with pytest.raises(ValueError, match="config: validate.starts must be a list, got 2"):
        replace_section(ValidateConfig(), {"starts": 2}, key="validate")
    with pytest.raises(ValueError, match=r"config: unknown key\(s\) validate.colour"):
        replace_section(ValidateConfig(), {"colour": 2}, key="validate")
    assert parse_value(ValidateConfig, "lengths", [1, 2], key="lengths") == (1, 2)
    with pytest.raises(ValueError, match="config: norms must be a string, got 3"):
        parse_value(ValidateConfig, "norm", 3, key="norms")


def test_adversary_section_defaults() -> None:
    a = Config().adversary
    assert (a.steps, a.time_limit_s, a.margin, a.seed) == (50, 5.0, 0.25, 0)


def test_training_section_checks_and_reaches_the_trainer() -> None:
    import inspect

    from wamival.detect import training

    t = Config().with_overrides(["training.epochs_dr=2", "training.seed=5"]).training
    assert (t.epochs_dr, t.epochs_lp, t.seed) == (2, 6, 5)
    with pytest.raises(ValueError, match="config: training.validation_fraction must be in"):
        Config().with_overrides(["training.validation_fraction=0.7"])
    for fn in (training.collect_training_data, training.train_models):
        assert inspect.signature(fn).parameters["options"].default is None  # None: config.training


def test_one_frame_rate_default() -> None:
    from wamival.config import FRAME_RATE_HZ
    from wamival.scene import wpafb
    from wamival.scene.params import SceneParams

    rates = (Config().scene.frame_rate_hz, SceneParams().frame_rate_hz, wpafb.WPAFB_FRAME_RATE_HZ)
    assert rates == (FRAME_RATE_HZ,) * 3
