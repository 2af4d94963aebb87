import numpy as np
import pytest

from wamival.campaign.campaign_config import (
    CampaignConfig,
    eligible_targets,
    resolve_targets,
    validate_campaign,
)
from wamival.config import ValidateConfig
from wamival.types import GroundTruth


@pytest.fixture
def dirs(tmp_path):
    (tmp_path / "scene").mkdir()
    (tmp_path / "models").mkdir()
    return tmp_path


def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


def test_defaults_are_the_papers_grid(dirs):
    config = CampaignConfig.from_dict({"scene": str(dirs / "scene"), "targets": 4})
    assert config.validate == ValidateConfig() and config.axes == ()
    assert config.validate.steps == 30
    assert config.validate.starts == tuple(range(5, 21)) and config.validate.lengths == (1, 2, 3, 4)
    assert config.strategies == ("miss",) and config.norms == ("linf",) and config.attack_budgets == (0.1,)
    assert config.sample_targets == 4 and config.targets == ()
    assert len(config.run_keys([7, 9])) == 2 * 16 * 4
    validate_campaign(config, n_frames=30)


def test_defaults_follow_the_validate_section(dirs):
    validate = ValidateConfig(steps=12, starts=(2, 3), lengths=(1,), threshold=7.0, norm="l2")
    config = CampaignConfig.from_dict({"scene": "s", "targets": [1]}, defaults=validate)
    v = config.validate
    assert (v.steps, v.starts, v.lengths, config.thresholds, config.norms) == (
        12, (2, 3), (1,), (7.0,), ("l2",))
    assert config.validate == validate


def test_full_file_with_relative_paths(dirs):
    path = _write(dirs / "campaign.toml", """
scene = "scene"
models = "models"
targets = [3, 8]
start_frame = 6
steps = 20
starts = [5, 9]
lengths = [1, 2, 3]
strategies = ["miss", "decoy", "shift"]
norms = ["linf", "l0"]
attack_budgets = [0.05, 0.1]
thresholds = [10.0, 50.0]
distance = "mean"
same_location_px = 8.0
seed = 3
criterion = "ss"
""")
    config = CampaignConfig.from_toml(path)
    assert config.scene == str(dirs / "scene") and config.models == str(dirs / "models")
    assert config.targets == (3, 8) and config.first_frame == 6
    assert config.attack_budgets == (0.05, 0.1) and config.validate.distance == "mean"
    assert config.axes == (("strategy", ("miss", "decoy", "shift")), ("norm", ("linf", "l0")),
                           ("attack_budget", (0.05, 0.1)), ("threshold", (10.0, 50.0)))
    assert config.validate == ValidateConfig(steps=20, starts=(5, 9), lengths=(1, 2, 3), distance="mean",
                                             same_location_px=8.0, criterion="ss")
    assert len(config.run_keys(config.targets)) == 2 * 3 * 2 * 2 * 2 * 3
    validate_campaign(config, n_frames=25)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('scene = "scene"\ntargets = 2\ncolour = "red"', r"unknown key\(s\) colour"),
        ('scene = "scene"\ntargets = 2\nattack_budgets = [-0.1]',
         r"campaign: attack_budgets = -0.1: validate.attack_budget \(epsilon_0\) must be > 0"),
        ('scene = "scene"\ntargets = 2\nattack_budgets = [0.0]', "must be > 0"),
        ('scene = "scene"\ntargets = 2\nnorms = ["l0"]\nattack_budgets = [0.1, 2.0]',
         r"norms x attack_budgets = l0, 2.0: validate.attack_budget must be <= 1 with the l0 norm"),
        ('scene = "scene"\ntargets = 2\nepsilons = [0.1]', "epsilons was renamed attack_budgets"),
        ('scene = "scene"\ntargets = 2\nepsilon = 0.1', "epsilon was renamed attack_budget"),
        ('scene = "scene"\ntargets = 2\nnorm = "l2"\nnorms = ["linf"]', "norms and norm are both given"),
        ('scene = "scene"\ntargets = 2\nnorms = "linf"', "norms must be a list of norm values"),
        ('scene = "scene"\ntargets = 2\nattack_budgets = ["a"]', "attack_budgets must be a number"),
        ('scene = "scene"\ntargets = 2\nstarts = [0, 5]', "campaign: starts must be >= 1"),
        ('scene = "scene"\ntargets = 2\nlengths = [0]', "campaign: lengths must be >= 1"),
        ('scene = "scene"\ntargets = 2\nstrategies = ["mis"]', "strategies = mis: validate.strategy must be"),
        ('scene = "scene"\ntargets = 2\nnorms = ["l1"]', "norms = l1: validate.norm must be linf, l2 or l0"),
        ('scene = "scene"\ntargets = 2\ndistance = "median"', "campaign: distance must be sum, mean, max"),
        ('scene = "scene"\ntargets = 2\nsteps = "30"', "steps must be an integer"),
        ('scene = "scene"\ntargets = 2\nthresholds = [-1.0]', r"validate.threshold \(E\) must be >= 0"),
        ('scene = "scene"\ntargets = 2\nengine = "pgd"', "campaign: engine must be auto or gradient"),
        ('scene = "scene"\ntargets = 2\ncriterion = "kmnc"', "campaign: criterion must be nc, ss"),
        ('scene = "scene"\ntargets = 2\nengine = "lp"\nnorms = ["linf", "l2"]',
         "engine = lp does not search under l2"),
        ('scene = "scene"\ntargets = 2\nseed = "x"', "seed must be an integer"),
        ('scene = "scene"\ntargets = 0', "must be >= 1"),
        ('scene = "scene"\ntargets = [4, 4]', "lists a vehicle id twice"),
        ('scene = "scene"', "targets is required"),
        ('targets = 3', "scene is required"),
        ('scene = "scene"\ntargets = 2\nstarts = []', "starts must not be empty"),
        ('scene = "scene"\ntargets = 2\nsample_targets = 2', "is written targets = N"),
        ('scene = "scene"\ntargets = 2\nstarts = [5, 5]', "lists a value twice"),
        ('scene = "scene"\ntargets = 2\nsteps = [', "not valid TOML"),
    ],
)
def test_bad_files(dirs, text, message):
    path = _write(dirs / "campaign.toml", text)
    with pytest.raises(ValueError, match=message) as info:
        CampaignConfig.from_toml(path)
    assert str(path) in str(info.value)


def test_missing_file(dirs):
    with pytest.raises(FileNotFoundError, match="campaign file .* does not exist"):
        CampaignConfig.from_toml(dirs / "nope.toml")


def test_s_plus_k_beyond_the_track(dirs):
    config = CampaignConfig.from_dict({"scene": str(dirs / "scene"), "targets": 1, "steps": 20})
    message = r"Test\(s=20, k=4\) attacks steps 20..23 but tracks have steps = 20"
    with pytest.raises(ValueError, match=message):
        validate_campaign(config, n_frames=100)
    ok = CampaignConfig.from_dict({"scene": str(dirs / "scene"), "targets": 1, "steps": 23})
    validate_campaign(ok, n_frames=100)


def test_track_beyond_the_scene(dirs):
    config = CampaignConfig.from_dict({"scene": str(dirs / "scene"), "targets": 1, "start_frame": 6})
    with pytest.raises(ValueError, match="needs frames up to 35 but the scene has 30"):
        validate_campaign(config, n_frames=30)
    validate_campaign(config, n_frames=35)
    late = CampaignConfig.from_dict({"scene": str(dirs / "scene"), "targets": 1, "start_frame": 50})
    with pytest.raises(ValueError, match="after the scene's last frame"):
        validate_campaign(late, n_frames=40)


def test_missing_directories(dirs):
    config = CampaignConfig.from_dict({"scene": str(dirs / "nope"), "targets": 1})
    with pytest.raises(FileNotFoundError, match="scene directory .*nope does not exist"):
        validate_campaign(config, n_frames=40)
    config = CampaignConfig.from_dict({"scene": str(dirs / "scene"), "models": str(dirs / "gone"),
                                       "targets": 1})
    with pytest.raises(FileNotFoundError, match="models directory .*gone does not exist"):
        validate_campaign(config, n_frames=40)
    (dirs / "file").write_text("x")
    config = CampaignConfig.from_dict({"scene": str(dirs / "file"), "targets": 1})
    with pytest.raises(NotADirectoryError, match="is not a directory"):
        validate_campaign(config, n_frames=40)


def _truths(n_frames):
    """Vehicle 1 moves through all frames, 2 is parked, 3 leaves after frame 4, 4 appears at frame 2."""
    out = {}
    for f in range(1, n_frames + 1):
        ids = [1, 2] + ([3] if f <= 4 else []) + ([4] if f >= 2 else [])
        moving = [True, False] + ([True] if f <= 4 else []) + ([True] if f >= 2 else [])
        k = len(ids)
        out[f] = GroundTruth(f, np.array(ids), np.zeros((k, 2)), np.zeros((k, 2)), np.array(moving),
                             np.ones(k), np.ones(k))
    return out


def test_eligible_and_sampled_targets(dirs):
    truths = _truths(8)
    assert eligible_targets(truths, start_frame=1, steps=8) == (1,)
    assert eligible_targets(truths, start_frame=2, steps=3) == (1, 3, 4)
    assert eligible_targets(truths, start_frame=5, steps=5) == ()  # frame 9 is missing
    base = {"scene": str(dirs / "scene"), "start_frame": 2, "steps": 3, "starts": [1], "lengths": [1]}
    sampled = resolve_targets(CampaignConfig.from_dict(dict(base, targets=2, seed=1)), truths)
    assert len(sampled) == 2 and set(sampled) <= {1, 3, 4}
    assert sampled == resolve_targets(CampaignConfig.from_dict(dict(base, targets=2, seed=1)), truths)
    assert resolve_targets(CampaignConfig.from_dict(dict(base, targets=3)), truths) == (1, 3, 4)
    with pytest.raises(ValueError, match="only 3 moving vehicles are visible in frames 2..4"):
        resolve_targets(CampaignConfig.from_dict(dict(base, targets=4)), truths)
    with pytest.raises(ValueError, match=r"\[2\] are not moving vehicles visible in frames 2..4"):
        validate_campaign(CampaignConfig.from_dict(dict(base, targets=[1, 2])), n_frames=8, truths=truths)
    assert validate_campaign(CampaignConfig.from_dict(dict(base, targets=[4, 1])), n_frames=8,
                             truths=truths) == (4, 1)
