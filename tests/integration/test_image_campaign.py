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
