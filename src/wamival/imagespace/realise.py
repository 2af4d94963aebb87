"""Realisability: every image-space attack written as a scene directory the plain detector reproduces.

:func:`write_attack_scene` writes ``OUT/attacks/<target>_s<s>_k<k>/`` (with several strategies,
norms or budgets in the grid the name ends with the run's, :func:`attack_dirname`), a complete scene
directory (:mod:`wamival.scene.directory` layout) holding frames 1 .. the track's last frame: the
attacked ones as written PNGs, the clean ones as hard links to the scene's own files (copies when
linking is not possible), with ``scene.json``, ``ground_truth.csv`` and ``homographies.csv`` cut to
those frames, ``attacked_track.csv`` (the attacked track the campaign measured, in the ``wamival
track`` format, columns ``frame,x,y,...``) and ``reproduce.sh``, the two plain commands that reproduce it::

    wamival detect DIR --out DIR/detections.csv
    wamival track DIR --target-id T --frame F --steps N --detections DIR/detections.csv --out track.csv

(with ``--set`` for every detector or tracker value the campaign ran with that is not the package's
default). :func:`reproduce_track` runs the same two stages in this process, for tests and benchmarks.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wamival.config import Config
from wamival.io import atomic_directory, write_json_atomic
from wamival.types import Track

__all__ = ["ATTACKED_TRACK", "attack_dirname", "config_overrides", "reproduce_track", "write_attack_scene"]

#: The attacked track's file in an attack directory.
ATTACKED_TRACK = "attacked_track.csv"
#: The configuration sections the plain detector and tracker read.
_SECTIONS = ("registration", "background", "candidates", "cnn", "refine", "track")


def attack_dirname(target: int, s: int, k: int, setting: tuple[str, str, float] | None = None) -> str:
    """``<target>_s<s>_k<k>``: the directory of one run under ``OUT/attacks``; with ``setting`` =
    (strategy, norm, budget), for campaigns whose grid has several, ``<target>_s<s>_k<k>_<strategy>_
    <norm>_<budget>``.

    >>> attack_dirname(560, 9, 2), attack_dirname(560, 9, 2, ("decoy", "linf", 25.5))
    ('560_s9_k2', '560_s9_k2_decoy_linf_25.5')
    """
    name = f"{int(target)}_s{int(s)}_k{int(k)}"
    if setting is not None:
        strategy, norm, budget = setting
        name += f"_{strategy}_{norm}_{float(budget):g}"
    return name


def config_overrides(config: Config) -> list[str]:
    """``section.key=value`` for every detector and tracker value of ``config`` that is not the default."""
    ours, default = config.to_dict(), Config().to_dict()
    out = []
    for section in _SECTIONS:
        for key, value in ours.get(section, {}).items():
            if value != default.get(section, {}).get(key) and value is not None:
                out.append(f"{section}.{key}={json.dumps(value)}")
    return out


def _link_or_copy(source: Path, dest: Path) -> None:
    try:
        os.link(source, dest)
    except OSError:
        shutil.copyfile(source, dest)


def write_attack_scene(
    scene: Any,
    directory: str | os.PathLike[str],
    attacked: Mapping[int, np.ndarray],
    track: Track,
    *,
    config: Config,
    last_frame: int,
    start_frame: int,
    target: int,
    info: Mapping[str, Any],
) -> Path:
    """Write the scene directory of one attack (module notes); replaces an earlier one atomically.

    Parameters
    ----------
    scene : Scene
        The clean scene.
    directory : path
    attacked : mapping of int to ndarray of shape (H, W), uint8
        The attacked frames; every other frame 1 .. ``last_frame`` is the scene's.
    track : Track
        The attacked track, written as ``attacked_track.csv``.
    config : Config
        The run's configuration (its non-default detector and tracker values go into reproduce.sh).
    last_frame, start_frame, target : int
        The track's last and first frame and its ground-truth vehicle.
    info : mapping
        What the attack was (stored in scene.json under ``attack``).
    """
    from wamival.scene.directory import DirectoryScene, frame_path
    from wamival.scene.groundtruth import read_ground_truth_csv, write_ground_truth_csv
    from wamival.scene.homographies import Homographies, write_homographies_csv
    from wamival.track.track_io import write_track_csv

    directory = Path(directory)
    for f, image in attacked.items():
        if image.dtype != np.uint8 or image.shape != tuple(scene.shape):
            raise ValueError(
                f"attacked frame {f} must be uint8 of shape {tuple(scene.shape)}, got {image.dtype} "
                f"{image.shape}"
            )
    source_root = scene.root if isinstance(scene, DirectoryScene) else None
    with atomic_directory(directory, overwrite=True) as tmp:
        (tmp / "frames").mkdir()
        for f in range(1, last_frame + 1):
            dest = frame_path(tmp, f)
            if f in attacked:
                image = attacked[f]
            elif source_root is not None and frame_path(source_root, f).is_file():
                _link_or_copy(frame_path(source_root, f), dest)
                continue
            else:
                image = scene.frame(f).image
            if not cv2.imwrite(str(dest), image, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
                raise OSError(
                    f"could not write {dest}; check the free space and rights of {directory.parent}"
                )
        if source_root is not None and (source_root / "ground_truth.csv").is_file():
            truths = read_ground_truth_csv(source_root / "ground_truth.csv", n_frames=len(scene))
            rows = [truths[f] for f in sorted(truths) if f <= last_frame]
        else:
            rows = [t for t in (scene.frame(f).truth for f in range(1, last_frame + 1)) if t is not None]
        write_ground_truth_csv(tmp / "ground_truth.csv", rows)
        hom = scene.homographies
        if hom is not None:
            keep = np.asarray(hom.from_frames) < last_frame
            write_homographies_csv(
                tmp / "homographies.csv",
                Homographies(np.asarray(hom.from_frames)[keep], np.asarray(hom.matrices)[keep]),
            )
        meta = dict(scene.metadata())
        meta["frames"] = last_frame
        meta["shape"] = [int(v) for v in scene.shape]
        meta["attack"] = {
            **dict(info),
            "attacked_frames": sorted(int(f) for f in attacked),
            "target": int(target),
            "start_frame": int(start_frame),
            "steps": len(track.xy),
        }
        write_json_atomic(tmp / "scene.json", meta)
        write_track_csv(tmp / ATTACKED_TRACK, track)
        command = " ".join(["wamival", *(f"--set {shlex.quote(o)}" for o in config_overrides(config))])
        (tmp / "reproduce.sh").write_text(
            "#!/bin/sh\n# the plain detector and tracker on this directory reproduce attacked_track.csv\n"
            'set -e\ncd "$(dirname "$0")"\n'
            f"{command} detect . --out detections.csv --force\n"
            f"{command} track . --target-id {int(target)} --frame {int(start_frame)} "
            f"--steps {config.track.max_steps} --detections detections.csv --out track.csv --force\n"
            f"cmp track.csv {ATTACKED_TRACK} && echo reproduced\n",
            encoding="utf-8",
        )
    return directory


def reproduce_track(directory: str | os.PathLike[str], *, config: Config, models: Any) -> Track:
    """The plain detector over every frame of an attack directory, then the tracker from its start frame
    (as ``wamival detect`` + ``wamival track`` do; ``cnn.threads`` of ``config`` is set first, as the
    command line does). With ``track.tracker = "multi"`` the multi-target tracker runs from frame 1 and
    the track is the one holding the target's start point on the start frame, as ``wamival track
    --tracker multi`` follows it."""
    import torch

    from wamival.detect.pipeline import detect_scene
    from wamival.scene.directory import open_scene
    from wamival.track.multi import run_multi_tracker
    from wamival.track.tracker import run_tracker, start_from_truth

    if config.cnn.threads:
        torch.set_num_threads(config.cnn.threads)
    scene = open_scene(directory)
    attack = scene.metadata()["attack"]
    start, target = int(attack["start_frame"]), int(attack["target"])
    records = detect_scene(scene, config=config, models=models, progress=False)
    detections = [r.detections for r in records]
    start_xy = start_from_truth({start: scene.frame(start).truth}, target, start)
    t = config.track
    if t.tracker == "multi":
        result = run_multi_tracker(detections, config=t, last_frame=min(len(scene), start + t.max_steps - 1))
        holder = result.holder(start_xy, start, max_distance=t.hold_distance_px)
        if holder is None:
            raise ValueError(f"{directory}: no multi-target track holds target {target} on frame {start}")
        return result.track(holder, from_frame=start, max_steps=t.max_steps, target_id=target)
    return run_tracker(
        detections, start_xy=start_xy, start_frame=start, config=t, frame_shape=scene.shape, target_id=target
    )
