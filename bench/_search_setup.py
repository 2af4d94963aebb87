"""The setup the schedule-search benchmarks share: the configuration of their track span, the shipped
models, the scene and its replay cache for the chosen targets (built once, reused while the scene,
models, span and code are unchanged)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class SearchBench:
    """What a search benchmark runs on: the configuration, the models, the scene, the cache, the targets."""

    config: Any
    models: Any
    scene: Any
    cache: Any
    targets: tuple[int, ...]


def span_config(steps: int):  # -> Config
    """The default configuration with tracks of ``steps`` steps."""
    from wamival.config import Config

    config = Config()
    return dataclasses.replace(
        config,
        validate=dataclasses.replace(config.validate, steps=steps),
        track=dataclasses.replace(config.track, max_steps=steps),
    )


def search_bench(scene_dir: str, cache_dir: str, *, start_frame: int, steps: int,
                 targets: Iterable[int] | None = None, sample: dict[str, int] | None = None) -> SearchBench:
    """The bench's setup: ``targets`` by id, or ``sample`` (``{"targets": n, "seed": s}``) drawn as a
    campaign draws them; the replay cache's build time is printed (it is not part of any timing)."""
    from wamival.campaign.campaign import replay_cache
    from wamival.detect.models import load_default_models
    from wamival.scene.directory import open_scene

    config = span_config(steps)
    models = load_default_models()
    scene = open_scene(scene_dir)
    truths = {f: scene.frame(f).truth for f in range(start_frame, start_frame + steps)}
    if targets is None:
        from wamival.campaign.campaign_config import CampaignConfig, resolve_targets

        campaign = CampaignConfig.from_dict({"scene": scene_dir, "start_frame": start_frame, "steps": steps,
                                             **(sample or {})})
        targets = resolve_targets(campaign, truths)
    targets = list(targets)
    t0 = time.perf_counter()
    cache = replay_cache(scene, scene_dir, Path(cache_dir), config=config, models=models,
                         start_frame=start_frame, steps=steps,
                         start_points={t: truths[start_frame].position_of(t) for t in targets})
    print(f"replay cache of {len(targets)} target(s) {targets} ready in {time.perf_counter() - t0:.1f} s "
          "(built once, not timed)", flush=True)
    return SearchBench(config, models, scene, cache, tuple(int(t) for t in targets))
