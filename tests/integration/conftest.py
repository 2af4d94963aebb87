"""Fixtures shared by the end-to-end tests."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic scene directory (512x512, seed 1, 14 frames with ground truth), read-only."""
    from wamival.scene.directory import write_scene
    from wamival.scene.params import preset
    from wamival.scene.synthetic import make_scene

    root = tmp_path_factory.mktemp("small_scene") / "scene"
    params = preset("small").replace(height=512, width=512)
    write_scene(make_scene("small", seed=1, frames=14, params=params), root)
    return root
