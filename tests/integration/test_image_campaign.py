"""An image-space campaign end to end, and every attack it wrote reproduced by the plain commands.

The campaign (the 512x512 test scene, one target, Test(3, k) for k in {1, 2} under L_inf 40 grey
levels in a 48 px patch) runs through ``wamival campaign``; then, for every run, ``wamival detect`` and
``wamival track`` on its ``OUT/attacks/<target>_s<s>_k<k>/`` directory, with nothing but the commands
its ``reproduce.sh`` names, must give the attacked track the store holds, byte for byte in the track CSV.
"""

from __future__ import annotations

import shlex
from pathlib import Path

import numpy as np
import pytest

CAMPAIGN = """
targets = [10]
start_frame = 6
steps = 9
starts = [3]
lengths = [1, 2]
norms = ["linf"]
attack_budgets = [40.0]
thresholds = [5.0]
distance = "max"
threat = "image"

[image]
region = "patch"
patch_px = 48
rounds = 2
steps = 8
"""


@pytest.fixture(scope="module")
def image_campaign(scene_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    from wamival.cli import main

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("image_campaign")
    campaign = root / "campaign.toml"
    campaign.write_text(f'scene = "{scene_dir}"\n{CAMPAIGN}', encoding="utf-8")
    out = root / "out"
    assert main(["campaign", str(campaign), "--out", str(out), "--workers", "1"]) == 0
    return out


def _records(out: Path) -> list:
    from wamival.campaign.store import load_store

    with load_store(out / "results.sqlite") as store:
        return store.records()


def _commands(script: Path) -> list[list[str]]:
    """The ``wamival ...`` command lines of a reproduce.sh, as argument lists (program name dropped)."""
    return [
        shlex.split(line)[1:]
        for line in script.read_text(encoding="utf-8").splitlines()
        if line.startswith("wamival ")
    ]


def test_every_image_attack_is_reproduced_by_plain_detect_and_track(
    image_campaign: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from wamival.cli import main
    from wamival.track.track_io import read_track_csv

    records = _records(image_campaign)
    assert len(records) == 2 and all(r.ok for r in records), [r.error for r in records]
    perturbed = 0
    for r in records:
        directory = Path(r.extra["attack_dir"])
        assert directory.parent == image_campaign / "attacks"
        assert directory.name == f"{r.key.target}_s{r.key.s}_k{r.key.k}"
        perturbed += bool(r.extra["attacked_frames"])
        monkeypatch.chdir(directory)
        for argv in _commands(directory / "reproduce.sh"):
            assert main(argv) == 0
        assert (directory / "track.csv").read_bytes() == (directory / "attacked_track.csv").read_bytes()
        track = read_track_csv(directory / "track.csv")
        np.testing.assert_array_equal(track.xy, r.attacked)
    assert perturbed >= 1, "no run changed a pixel: the reproduction test would prove nothing"


def test_attacked_frames_stay_inside_the_budget_and_patch(image_campaign: Path, scene_dir: Path) -> None:
    import cv2

    for r in _records(image_campaign):
        directory = Path(r.extra["attack_dir"])
        for f in r.extra["attacked_frames"]:
            name = f"frames/frame{f:06d}.png"
            clean = cv2.imread(str(scene_dir / name), cv2.IMREAD_UNCHANGED).astype(int)
            attacked = cv2.imread(str(directory / name), cv2.IMREAD_UNCHANGED).astype(int)
            change = attacked - clean
            assert np.abs(change).max() <= 40
            rows, cols = np.nonzero(change)
            assert rows.max() - rows.min() < 48 and cols.max() - cols.min() < 48
        assert r.extra["pixels"]["linf_levels"] <= 40


def test_image_with_a_cache_of_other_models_is_one_clear_error(image_campaign: Path, scene_dir: Path) -> None:
    import copy

    import torch

    from wamival.config import Config
    from wamival.detect.models import resolve_models
    from wamival.imagespace.attack import warm_start
    from wamival.scene.directory import open_scene
    from wamival.validate.replay import ReplayCache

    config = Config()
    cache = ReplayCache.load(image_campaign / "cache", config=config)
    other = copy.deepcopy(resolve_models(None, config.cnn))
    with torch.no_grad():
        for p in other.lp.parameters():
            p.mul_(1.01)
    with pytest.raises(ValueError, match=r"replay cache .* was not built by these models") as err:
        warm_start(open_scene(scene_dir), 8, config=config, models=other, cache=cache)
    assert "\n" not in str(err.value)


def test_patch_larger_than_the_frame_fails_before_any_work(
    scene_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from wamival.cli import main

    campaign = tmp_path / "campaign.toml"
    campaign.write_text(
        f'scene = "{scene_dir}"\n{CAMPAIGN.replace("patch_px = 48", "patch_px = 600")}', encoding="utf-8"
    )
    assert main(["campaign", str(campaign), "--out", str(tmp_path / "out"), "--workers", "1"]) != 0
    err = capsys.readouterr().err
    assert "image.patch_px = 600 is larger than the frames (512x512 px)" in err
    assert not (tmp_path / "out" / "cache").exists()


def test_report_compares_the_threat_models_on_the_same_grid(
    image_campaign: Path, scene_dir: Path, tmp_path: Path
) -> None:
    import re

    import cv2

    from wamival.cli import main

    window = CAMPAIGN.split("threat =")[0].replace(
        "attack_budgets = [40.0]", f"attack_budgets = [{40 / 255!r}]"
    )
    campaign = tmp_path / "window.toml"
    campaign.write_text(f'scene = "{scene_dir}"\n{window}', encoding="utf-8")
    assert main(["campaign", str(campaign), "--out", str(tmp_path / "window"), "--workers", "1"]) == 0
    assert main(["realise", str(tmp_path / "window"), "--runs", "1"]) == 0
    rows = (tmp_path / "window" / "realisable.csv").read_text(encoding="utf-8").splitlines()
    assert rows[0].startswith("target,s,k,norm,attack_budget,perturbed_windows") and len(rows) == 2
    report = tmp_path / "report"
    assert (
        main(["report", str(image_campaign), "--out", str(report), "--window", str(tmp_path / "window")]) == 0
    )
    page = (report / "threats.html").read_text(encoding="utf-8")
    assert "The same (target, s, k) under both threat models" in page
    cells = re.search(
        r"<td class=\"text\">miss linf budget 0.156863 / miss linf budget 40</td>((?:<td>\d+</td>){4})", page
    )
    assert cells is not None, page
    assert sum(int(n) for n in re.findall(r"\d+", cells.group(1))) == 2
    assert re.search(r"Realised bit for bit: \d/1 \(\d+ %\); same verdict: \d/1", page), page
    figure = cv2.imread(str(report / "threats_frame.png"), cv2.IMREAD_UNCHANGED)
    assert figure is not None and figure.ndim == 2 and figure.shape[1] > 3 * figure.shape[0] // 2
    with pytest.raises(ValueError, match="is an image-space campaign; give the window-model one"):
        from wamival.report.commands import _window_records

        _window_records(str(image_campaign))


STRATEGY_CAMPAIGN = """
targets = [10, 11]
start_frame = 6
steps = 9
starts = [3]
lengths = [1]
strategies = ["decoy", "shift"]
trackers = ["paper", "multi"]
norms = ["linf"]
attack_budgets = [40.0]
thresholds = [5.0]
distance = "max"
threat = "image"

[image]
region = "patch"
patch_px = 48
rounds = 2
steps = 8
"""


@pytest.mark.slow
def test_decoy_and_shift_under_both_trackers_are_reproduced_by_plain_detect_and_track(
    scene_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    from wamival.campaign.store import load_store
    from wamival.cli import main
    from wamival.track.track_io import read_track_csv

    torch.set_num_threads(1)
    campaign = tmp_path / "campaign.toml"
    campaign.write_text(f'scene = "{scene_dir}"\n{STRATEGY_CAMPAIGN}', encoding="utf-8")
    out = tmp_path / "out"
    assert main(["campaign", str(campaign), "--out", str(out), "--workers", "1"]) == 0
    moved: dict[tuple[str, str], int] = {}
    for tracker in ("paper", "multi"):
        with load_store(out / tracker / "results.sqlite") as store:
            records = store.records()
        assert len(records) == 4 and all(r.ok for r in records), [r.error for r in records]
        for r in records:
            directory = Path(r.extra["attack_dir"])
            assert directory.parent == out / tracker / "attacks"
            assert directory.name == f"{r.key.target}_s3_k1_{r.key.strategy}_linf_40"
            assert ("multi" in r.extra) == (tracker == "multi")
            monkeypatch.chdir(directory)
            for argv in _commands(directory / "reproduce.sh"):
                assert main(argv) == 0
            assert (directory / "track.csv").read_bytes() == (directory / "attacked_track.csv").read_bytes()
            np.testing.assert_array_equal(read_track_csv(directory / "track.csv").xy, r.attacked)
            key = (tracker, r.key.strategy)
            moved[key] = moved.get(key, 0) + (r.distances.max > 0)
    # each strategy under each tracker moved the attacked track off the clean one on some run: the
    # reproduction above is of attacks that did something
    assert min(moved.values()) >= 1 and len(moved) == 4, moved


@pytest.mark.slow
def test_search_threat_image_writes_its_schedule_as_a_scene_the_plain_detector_reproduces(
    scene_dir: Path, tmp_path: Path
) -> None:
    import json

    import torch

    from wamival.cli import main
    from wamival.config import Config
    from wamival.detect.models import resolve_models
    from wamival.imagespace.realise import reproduce_track

    torch.set_num_threads(1)
    out = tmp_path / "search"
    argv = ["--set", "cnn.threads=1", "search", str(scene_dir), "--target-id", "10", "--start-frame", "6",
            "--steps", "9", "--first-step", "3", "--last-step", "4", "--max-frames", "2", "--method",
            "greedy", "--strategies", "miss", "--threat", "image", "--epsilon", "40", "--patch-px", "48",
            "--threshold", "5", "--out", str(out)]
    assert main(argv) == 0
    doc = json.loads((out / "search.json").read_text(encoding="utf-8"))
    assert (doc["threat"], doc["engine"], doc["attack_budget"], doc["image"]["patch_px"]) == (
        "image", "image-pgd", 40.0, 48)
    assert doc["min_frames"] == 1 and doc["schedule"][0]["net"] == "image"
    assert doc["schedule"][0]["linf"] <= 40 / 255
    assert doc["attack_dir"] == str(out / "attack")
    import dataclasses

    config = Config()
    config = dataclasses.replace(config, cnn=dataclasses.replace(config.cnn, threads=1),
                                 track=dataclasses.replace(config.track, max_steps=9))
    track = reproduce_track(out / "attack", config=config, models=resolve_models(None, config.cnn))
    np.testing.assert_array_equal(track.xy, np.asarray(doc["attacked_track"]))


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--epsilon", "0"], r"--epsilon = 0 with threat = \"image\" is in grey levels"),
        (["--epsilon", "300"], r"must be in \(0, 255\]"),
        (["--norm", "l0"], "--threat image --norm l0 needs --epsilon"),
        (["--patch-px", "600"], "--patch-px = 600 is larger than the frames"),
    ],
)
def test_search_threat_image_bad_input_is_one_line_before_any_work(
    scene_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list, match: str
) -> None:
    import re

    from wamival.cli import main

    out = tmp_path / "search"
    argv = ["search", str(scene_dir), "--target-id", "10", "--start-frame", "6", "--steps", "9",
            "--threat", "image", "--out", str(out), *extra]
    assert main(argv) != 0
    err = capsys.readouterr().err.strip()
    assert re.search(match, err) and "\n" not in err, err
    assert not out.exists()


@pytest.mark.parametrize("patience", [1, 2])
def test_rounds_end_by_the_rules_and_after_patience_rounds_without_gain(
    image_campaign: Path, scene_dir: Path, patience: int
) -> None:
    """The judge re-derives the stop rule from the recorded rounds: every round but the last meets no
    stop condition, the last meets one (all frames missed, the round limit, repeated goals, or
    ``patience`` rounds in a row without more frames missed or 1 px more distance than the best)."""
    import dataclasses

    import torch

    from wamival.config import Config
    from wamival.detect.models import resolve_models
    from wamival.imagespace.attack import run_image_test
    from wamival.imagespace.threat import ImageThreat
    from wamival.scene.directory import open_scene
    from wamival.validate.replay import ReplayCache

    torch.set_num_threads(1)
    config = Config()
    config = dataclasses.replace(config, track=dataclasses.replace(config.track, max_steps=9),
                                 validate=dataclasses.replace(config.validate, steps=9))
    cache = ReplayCache.load(image_campaign / "cache", config=config)
    threat = ImageThreat(region="patch", patch_px=48, rounds=4, steps=4, patience=patience)
    # two grey levels: too little to make the tracker leave the target, so the rounds run out of gain
    record = run_image_test(cache, open_scene(scene_dir), 10, 3, 2, models=resolve_models(None, config.cnn),
                            config=config, threat=threat, norm="linf", budget=2.0, thresholds=(5.0,),
                            distance="max")
    rounds = record.extra["rounds"]

    def stops(i: int, stalled: int) -> bool:
        r = rounds[i]
        return r["missed"] == 2 or r["round"] == threat.rounds or not r["changed"] or stalled >= patience

    best_missed, best_dist, stalled = rounds[0]["missed"], rounds[0]["distance_px"], 0
    for i, r in enumerate(rounds):
        if i:
            gained = r["missed"] > best_missed or r["distance_px"] > best_dist + 1.0
            stalled = 0 if gained else stalled + 1
            if (r["missed"], r["distance_px"]) > (best_missed, best_dist):
                best_missed, best_dist = r["missed"], r["distance_px"]
        assert stops(i, stalled) == (i == len(rounds) - 1), (i, rounds)
    assert any(r["missed"] < 2 for r in rounds)


def test_an_attack_on_frames_with_a_clean_frame_between_is_reproduced(image_campaign: Path, scene_dir: Path,
                                                                        tmp_path: Path) -> None:
    """Frames 8 and 10 attacked, 9 left clean (a schedule of the search): the detector runs over 9 too,
    and the written frames reproduce the attacked track bit for bit."""
    import dataclasses

    import torch

    from wamival.config import Config
    from wamival.detect.models import resolve_models
    from wamival.imagespace.attack import image_attack
    from wamival.imagespace.realise import reproduce_track, write_attack_scene
    from wamival.imagespace.threat import ImageThreat
    from wamival.scene.directory import open_scene
    from wamival.validate.replay import ReplayCache

    torch.set_num_threads(1)
    config = Config()
    config = dataclasses.replace(config, track=dataclasses.replace(config.track, max_steps=9),
                                 validate=dataclasses.replace(config.validate, steps=9),
                                 cnn=dataclasses.replace(config.cnn, threads=1))
    cache = ReplayCache.load(image_campaign / "cache", config=config)
    scene = open_scene(scene_dir)
    models = resolve_models(None, config.cnn)
    attack = image_attack(cache, scene, 10, [10, 8], models=models, config=config,
                          threat=ImageThreat(region="patch", patch_px=48, rounds=2, steps=8), norm="linf",
                          budget=40.0, strategy={8: "miss", 10: "decoy"})
    assert set(attack.frames) <= {8, 10} and attack.frames, attack.rounds
    assert 9 in attack.detections and set(attack.boxes) == {8, 10}
    directory = write_attack_scene(scene, tmp_path / "attack", attack.frames, attack.track, config=config,
                                   last_frame=cache.last_frame, start_frame=cache.start_frame, target=10,
                                   info={})
    reproduced = reproduce_track(directory, config=config, models=models)
    np.testing.assert_array_equal(reproduced.xy, attack.track.xy)
