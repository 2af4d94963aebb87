"""A replay cache built by other detector or tracker code is rebuilt, never silently reused."""

from __future__ import annotations

import types
from pathlib import Path

import numpy as np

import wamival
from wamival.campaign import campaign
from wamival.config import Config
from wamival.validate import replay


def _tree(root: Path) -> Path:
    for rel, text in {"__init__.py": "", "detect/a.py": "A = 1\n", "track/b.py": "B = 2\n",
                      "report/c.py": "C = 3\n"}.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root / "__init__.py"


def test_the_digest_follows_the_detector_and_tracker_sources_only(tmp_path, monkeypatch):
    monkeypatch.setattr(wamival, "__file__", str(_tree(tmp_path)))
    first = campaign.code_digest()
    assert campaign.code_digest() == first
    (tmp_path / "report/c.py").write_text("C = 4\n")
    assert campaign.code_digest() == first
    (tmp_path / "detect/a.py").write_text("A = 10\n")
    changed = campaign.code_digest()
    assert changed != first
    (tmp_path / "track/b.py").write_text("B = 20\n")
    assert campaign.code_digest() != changed
    monkeypatch.setattr(wamival, "__version__", "99.0")
    assert campaign.code_digest() != changed


def test_a_cache_of_other_code_is_rebuilt(tmp_path, monkeypatch):
    built: list[str] = []
    stored = {"key": None}

    def fake_build(frames, directory, *, key, **kwargs):
        built.append(key)
        stored["key"] = key
        return types.SimpleNamespace(key=key)

    def fake_load(cls, directory, *, config):
        if stored["key"] is None:
            raise FileNotFoundError(directory)
        return types.SimpleNamespace(key=stored["key"])

    monkeypatch.setattr(replay, "build_cache", fake_build)
    monkeypatch.setattr(replay.ReplayCache, "load", classmethod(fake_load))
    monkeypatch.setattr(campaign, "models_digest", lambda models: "weights")
    class Scene:
        def metadata(self):
            return {"seed": 1}

        def __iter__(self):
            return iter(())

    scene = Scene()
    cache_dir = tmp_path / "cache"
    cache_dir.mkdir()

    def get(code: str):
        monkeypatch.setattr(campaign, "code_digest", lambda: code)
        return campaign.replay_cache(scene, tmp_path, cache_dir, config=Config(), models=None,
                                     start_frame=5, steps=3, start_points={1: np.zeros(2)})

    get("old code")
    get("old code")
    assert len(built) == 1  # same inputs and code: reused
    get("new code")
    assert len(built) == 2 and built[0] != built[1]  # other code: rebuilt
