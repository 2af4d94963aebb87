"""A tiny synthetic scene, the shipped models and a replay cache, for the validate and campaign tests."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from wamival.config import Config

#: Scene seed 1 at 512x512: target 10 is detected directly on every step, target 11 mostly by N_lp.
SEED = 1
FRAMES = 14
START_FRAME = 6
STEPS = 9
TARGETS = (10, 11)


@dataclass
class TinyReplay:
    scene: object
    scene_dir: Path
    config: Config
    models: object
    cache: object


def tiny_scene(seed: int = SEED, frames: int = FRAMES):
    from wamival.scene.params import preset
    from wamival.scene.synthetic import make_scene

    params = preset("small").replace(height=512, width=512)
    return make_scene("small", seed=seed, frames=frames, params=params)


#: A directory in which the tiny replay fixture is kept between test sessions (``tools/mutation.py`` sets
#: it for modules whose code does not build it, so that each mutant's fresh session loads it instead of
#: rerunning the detector); unset, the fixture is built in a temporary directory per session.
REUSE_ENV = "WAMIVAL_TINY_REPLAY_DIR"


@pytest.fixture(scope="session")
def tiny_replay(tmp_path_factory: pytest.TempPathFactory) -> TinyReplay:
    import os
    import shutil

    import torch

    from wamival.detect.models import load_default_models
    from wamival.scene.directory import write_scene
    from wamival.validate.replay import ReplayCache, build_cache

    torch.set_num_threads(1)
    scene = tiny_scene()
    config = Config()
    models = load_default_models()
    kept = os.environ.get(REUSE_ENV)
    if kept and (Path(kept) / "ready").is_dir():
        root = Path(kept) / "ready"
        cache = ReplayCache.load(root / "cache", config=config)
        return TinyReplay(scene, root / "scene", config, models, cache)
    root = tmp_path_factory.mktemp("tiny_replay")
    write_scene(scene, root / "scene")
    truth = scene.frame(START_FRAME).truth
    points = {t: truth.position_of(t) for t in TARGETS}
    cache = build_cache(scene, root / "cache", config=config, models=models, start_frame=START_FRAME,
                        steps=STEPS, start_points=points, show_progress=False)
    if kept:  # keep a copy, complete before it appears
        Path(kept).mkdir(parents=True, exist_ok=True)
        part = Path(kept) / f"part-{os.getpid()}"
        shutil.copytree(root, part)
        try:
            part.rename(Path(kept) / "ready")
        except OSError:  # another session kept one first
            shutil.rmtree(part, ignore_errors=True)
    return TinyReplay(scene, root / "scene", config, models, cache)
