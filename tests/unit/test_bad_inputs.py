"""Bad inputs through the command line, one table: each gives exit status 2 and one line naming the file
or option, and no input is modified or deleted (issue 14: output safety, limits, file errors).

The scene is a hand-made 12-frame directory of 16x16 px frames: every command fails before any detector
or network work, so the table runs in a few seconds.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from wamival.cli import main
from wamival.detect.detections_io import COLUMNS as DET_COLUMNS
from wamival.detect.models import default_models_dir
from wamival.outputs import file_marker, written_by
from wamival.scene.groundtruth import COLUMNS as TRUTH_COLUMNS
from wamival.scene.homographies import COLUMNS as HOM_COLUMNS

N_FRAMES = 12
IDENTITY = "1,0,0,0,1,0,0,0,1"


def _homographies(rows: list[tuple[int, int]]) -> str:
    return ",".join(HOM_COLUMNS) + "\n" + "".join(f"{a},{b},{IDENTITY}\n" for a, b in rows)


def _make_scene(root: Path) -> Path:
    scene = root / "scene"
    (scene / "frames").mkdir(parents=True)
    for i in range(1, N_FRAMES + 1):
        cv2.imwrite(str(scene / "frames" / f"frame{i:06d}.png"), np.full((16, 16), 10 * i, np.uint8))
    truth = "".join(f"{f},1,{4 + 0.5 * f},8.0,0.5,0.0,1,4.0,2.0\n" for f in range(1, N_FRAMES + 1))
    (scene / "ground_truth.csv").write_text(",".join(TRUTH_COLUMNS) + "\n" + truth)
    (scene / "homographies.csv").write_text(_homographies([(f, f + 1) for f in range(1, N_FRAMES)]))
    meta = {"source": "synthetic", "frames": N_FRAMES, "shape": [16, 16]}
    (scene / "scene.json").write_text(json.dumps(meta))
    return scene


def _detections(path: Path, frames: range) -> Path:
    path.write_text(",".join(DET_COLUMNS) + "\n"
                    + "".join(f"{f},{4 + 0.5 * f},8.0,direct,0.9,0,0,-1\n" for f in frames))
    return path


def _digest(root: Path) -> dict[str, str]:
    """Content hash of every file under ``root``: what "no input modified or deleted" compares."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def world(tmp_path: Path) -> Path:
    _make_scene(tmp_path)
    _detections(tmp_path / "det.csv", range(1, N_FRAMES + 1))
    (tmp_path / "det_homographies.csv").write_text(_homographies([(f, f + 1) for f in range(1, N_FRAMES)]))
    (tmp_path / "campaign").mkdir()
    (tmp_path / "campaign" / "results.sqlite").write_bytes(b"SQLite format 3\x00 (stands for a store)")
    (tmp_path / "a_file").write_text("not a directory")
    return tmp_path


def _edit(path: str, text: str | bytes) -> Callable[[Path], None]:
    def apply(root: Path) -> None:
        target = root / path
        target.write_bytes(text) if isinstance(text, bytes) else target.write_text(text)
    return apply


def _into_directory(path: str) -> Callable[[Path], None]:
    def apply(root: Path) -> None:
        (root / path).unlink()
        (root / path).mkdir()
    return apply


def _weights(**card_changes: object) -> Callable[[Path], None]:
    """A models directory copied from the shipped one; int8 weights, or a changed card."""
    def apply(root: Path) -> None:
        models = root / "models"
        shutil.copytree(default_models_dir(), models)
        if card_changes:
            card = json.loads((models / "model_card.json").read_text())
            card["architecture"].update(card_changes)
            (models / "model_card.json").write_text(json.dumps(card))
        else:
            tensors = load_file(str(models / "dr.safetensors"))
            save_file({k: v.to(dtype=torch.int8) if v.is_floating_point() else v
                       for k, v in tensors.items()}, str(models / "dr.safetensors"))
    return apply


def _eight_of_twelve(root: Path) -> None:
    _detections(root / "det.csv", range(1, 9))
    (root / "det_homographies.csv").write_text(_homographies([(f, f + 1) for f in range(1, 8)]))


def _nothing(root: Path) -> None:
    return None


DETECT = ["detect", "{root}/scene", "--out"]
EVALUATE = ["evaluate", "{root}/scene", "{root}/det.csv"]
CASES: list[tuple[str, Callable[[Path], None], list[str], str]] = [
    # outputs
    ("report --out the campaign itself", _nothing, ["report", "{root}/campaign", "--out", "{root}/campaign",
                                                    "--force"], "holds {root}/campaign/results.sqlite"),
    ("report --out an existing directory", _nothing, ["report", "{root}/campaign", "--out", "{root}/scene"],
     "output {root}/scene already exists"),
    ("detect --out a scene input", _nothing, [*DETECT, "{root}/scene/ground_truth.csv"], "already exists"),
    ("detect --out a scene input --force", _nothing, [*DETECT, "{root}/scene/ground_truth.csv", "--force"],
     "has no wamival detect marker"),
    ("track --out an input --force", _nothing, ["track", "{root}/scene", "--start", "5,5", "--frame", "1",
                                               "--detections", "{root}/det.csv", "--out", "{root}/det.csv",
                                               "--force"], "output {root}/det.csv is an input"),
    ("simulate --force onto a file", _nothing, ["simulate", "{root}/a_file", "--force"],
     "exists and is not a directory"),
    ("dnntest --out holding --inputs", _edit("out/tests.npz", b"x"),
     ["dnntest", "--model", "ndr", "--inputs", "{root}/out/tests.npz", "--out", "{root}/out", "--force"],
     "holds {root}/out/tests.npz, which is an input"),
    ("train --out a scene", _nothing, ["train", "{root}/scene", "--out", "{root}/scene", "--force"],
     "is an input"),
    # numbers: flags, --set and TOML alike, before anything loads
    ("evaluate --radius nan", _nothing, [*EVALUATE, "--radius", "nan"],
     "--radius must be a finite number > 0"),
    ("evaluate --radius inf", _nothing, [*EVALUATE, "--radius", "inf"], "--radius must be a finite number"),
    ("evaluate --radius -1", _nothing, [*EVALUATE, "--radius", "-1"], "--radius must be a finite number > 0"),
    ("evaluate --radius 0", _nothing, [*EVALUATE, "--radius", "0"], "--radius must be a finite number > 0"),
    ("wpafb --moving-threshold-px nan", _nothing, ["wpafb", "{root}", "--moving-threshold-px", "nan"],
     "--moving-threshold-px must be a finite number >= 0"),
    ("dnntest --threshold nan", _nothing, ["dnntest", "--model", "ndr", "--inputs", "x.npy", "--out",
                                           "{root}/o", "--threshold", "nan"], "--threshold must be a finite"),
    ("simulate --seed -1", _nothing, ["simulate", "{root}/new", "--seed", "-1"],
     "--seed must be an integer >= 0"),
    ("--set scene.seed=-1", _nothing, ["--set", "scene.seed=-1", "simulate", "{root}/new"],
     "scene.seed must be"),
    ("--set validate.attack_budget=nan", _nothing, ["--set", "validate.attack_budget=nan"],
     "validate.attack_budget must be a finite"),
    ("--set cnn.threads=100000", _nothing, ["--set", "cnn.threads=100000"], "cnn.threads must be in 0.."),
    ("TOML seed = -1", _edit("c.toml", "[scene]\nseed = -1\n"), ["--config", "{root}/c.toml"],
     "{root}/c.toml: config: scene.seed must be >= 0"),
    ("TOML nan", _edit("c.toml", "[track]\nsigma_q = nan\n"), ["--config", "{root}/c.toml"],
     "track.sigma_q must be a finite number"),
    ("TOML not UTF-8", _edit("c.toml", b"[track]\nsigma_q = \xff\n"), ["--config", "{root}/c.toml"],
     "{root}/c.toml cannot be read"),
    # scene files
    ("scene.json a list", _edit("scene/scene.json", "[1, 2]"), EVALUATE, "scene.json holds a JSON list"),
    ("scene.json frames abc", _edit("scene/scene.json", '{"frames": "abc"}'), EVALUATE,
     "frames must be an integer >= 1"),
    ("scene.json frames 1e9", _edit("scene/scene.json", '{"frames": 1000000000}'), EVALUATE,
     "frame file {root}/scene/frames/frame000013.png is missing"),
    ("scene.json not UTF-8", _edit("scene/scene.json", b'{"frames": "\xff"}'), EVALUATE,
     "scene.json is not UTF-8 text"),
    ("ground truth not UTF-8", _edit("scene/ground_truth.csv", ",".join(TRUTH_COLUMNS).encode()
                                     + b"\n1,1,\xe9,2,0,0,1,4,2\n"), EVALUATE,
     "ground_truth.csv is not UTF-8"),
    ("ground truth a directory", _into_directory("scene/ground_truth.csv"), EVALUATE,
     "ground_truth.csv is a directory"),
    ("moving=7", _edit("scene/ground_truth.csv", ",".join(TRUTH_COLUMNS) + "\n1,1,5,5,0,0,7,4,2\n"),
     EVALUATE, "moving must be 0 or 1"),
    ("homographies a directory", _into_directory("scene/homographies.csv"), EVALUATE,
     "homographies.csv is a directory"),
    ("homography -1 -> 0 and none 2 -> 3", _edit("scene/homographies.csv", _homographies(
        [(-1, 0), (1, 2), *((f, f + 1) for f in range(3, N_FRAMES))])), EVALUATE, "maps frame -1 to 0"),
    ("homography 2 -> 3 missing", _edit("scene/homographies.csv", _homographies(
        [(1, 2), *((f, f + 1) for f in range(3, N_FRAMES))])), EVALUATE, "no homography into frame(s) 3"),
    ("homography beyond the last frame", _edit("scene/homographies.csv", _homographies(
        [(f, f + 1) for f in range(1, N_FRAMES + 1)])), EVALUATE, "beyond the last frame"),
    # detections and stages
    ("detections on 8 of 12 frames", _eight_of_twelve, EVALUATE,
     "holds frames 1..8 but the scene {root}/scene has frames 1..12"),
    ("detections not UTF-8", _edit("det.csv", b"frame,x\n\xff\n"), EVALUATE, "det.csv is not UTF-8"),
    ("truncated stages", _edit("det_stages.npz", b"PK\x03\x04\x14\x00\x00"), EVALUATE,
     "det_stages.npz is not a readable .npz archive"),
    ("dnntest --inputs garbage", _edit("x.npy", b"\x80\x04garbage"),
     ["dnntest", "--model", "ndr", "--inputs", "{root}/x.npy", "--out", "{root}/o"],
     "x.npy is not a NumPy .npy array file"),
    # models
    ("int8 weights", _weights(), [*DETECT, "{root}/d.csv", "--models", "{root}/models"],
     "dr.safetensors: tensor layers.0.weight is I8; weights must be float16 or float32"),
    ("dr_window 1000001", _weights(dr_window=1000001), [*DETECT, "{root}/d.csv", "--models", "{root}/models"],
     "architecture.dr_window must be an integer in 1..255"),
    ("lp_window 47 against the weights", _weights(lp_window=47, lp_output=47),
     [*DETECT, "{root}/d.csv", "--models", "{root}/models"], "the card and weights disagree"),
]


@pytest.mark.parametrize(("name", "prepare", "argv", "message"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_no_input_changes(
    world: Path, capsys: pytest.CaptureFixture[str], name: str, prepare: Callable[[Path], None],
    argv: list[str], message: str,
) -> None:
    (world / "out").mkdir()
    prepare(world)
    before = _digest(world)
    assert main([a.format(root=world) for a in argv]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and ": error: " in lines[0], captured.err
    assert message.format(root=world) in lines[0]
    assert _digest(world) == before  # nothing read was modified or deleted, nothing half-written left


def test_disk_full_is_one_line_naming_the_path(world: Path, capsys: pytest.CaptureFixture[str],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    import errno
    import os

    import wamival.io

    def full(src: str, dst: str) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(dst))

    monkeypatch.setattr(wamival.io.os, "replace", full)
    out = world / "track.csv"
    argv = ["track", str(world / "scene"), "--start", "5,8", "--frame", "2",
            "--detections", str(world / "det.csv"), "--out", str(out)]
    assert main(argv) == 2
    assert capsys.readouterr().err.strip() == f"wamival track: error: {out}: No space left on device"
    assert not out.exists() and not [p for p in world.iterdir() if p.name.endswith(".part")]


def test_force_replaces_only_its_own_output(world: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = world / "track.csv"
    argv = ["track", str(world / "scene"), "--start", "5,8", "--frame", "2",
            "--detections", str(world / "det.csv"), "--out", str(out)]
    assert main(argv) == 0
    assert written_by(out) == "wamival track" and file_marker(out).is_file()
    assert main(argv) == 2 and "already exists" in capsys.readouterr().err
    assert main([*argv, "--force"]) == 0
    out.write_text(out.read_text() + "edited by hand\n")  # no longer what track wrote
    assert main([*argv, "--force"]) == 2
    assert "was changed since" in capsys.readouterr().err
    assert out.read_text().endswith("edited by hand\n")
