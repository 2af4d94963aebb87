"""A campaign worker's image-space state: the scene, the attacker's settings, warm detector starts.

:func:`load_image_worker` is called by :func:`wamival.campaign.campaign.load_worker` when the campaign
says ``threat = "image"``. It sets PyTorch to the thread count the replay cache was built with: the
CNNs' float results depend on it (by a few ulps), and an image-space run reruns the detector next to
the cache's clean detections, so both must come from the same arithmetic for the attacked track to be
the plain detector's bit for bit.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wamival.imagespace.threat import ImageThreat

__all__ = ["ImageWorker", "load_image_worker", "cache_threads"]

#: Warm starts kept per worker (each holds L frames): runs of one s with several k share one.
_WARM_KEPT = 2


def cache_threads(cache_dir: str | Path) -> int | None:
    """The PyTorch thread count a replay cache was built with (None for caches written before it was
    recorded)."""
    try:
        meta = json.loads((Path(cache_dir) / "meta.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    threads = meta.get("torch_threads")
    return int(threads) if isinstance(threads, int) and threads >= 1 else None


@dataclass
class ImageWorker:
    """What image-space runs need beyond the window model's worker state."""

    scene: Any
    threat: ImageThreat
    attacks_dir: str
    names_with_setting: bool = False
    warm: OrderedDict = field(default_factory=OrderedDict)

    def warm_start(self, worker: Any, frame: int):  # -> WarmStart
        from wamival.imagespace.attack import warm_start

        if frame not in self.warm:
            self.warm[frame] = warm_start(
                self.scene, frame, config=worker.config, models=worker.models, cache=worker.cache
            )
            while len(self.warm) > _WARM_KEPT:
                self.warm.popitem(last=False)
        return self.warm[frame]

    def run(self, worker: Any, task: Any):  # -> RunRecord
        """One image-space Test(s, k) of a campaign task (see :func:`~wamival.imagespace.attack.
        run_image_test`)."""
        from wamival.imagespace.attack import run_image_test

        k, v = task.key, worker.config.validate
        warm = self.warm_start(worker, worker.cache.frame_of_step(k.s))
        return run_image_test(
            worker.cache,
            self.scene,
            k.target,
            k.s,
            k.k,
            models=worker.models,
            config=worker.config,
            threat=self.threat,
            norm=k.norm,
            budget=k.attack_budget,
            thresholds=task.thresholds,
            distance=v.distance,
            same_location_px=v.same_location_px,
            strategy=k.strategy,
            attacks_dir=self.attacks_dir,
            warm=warm,
            name_with_setting=self.names_with_setting,
        )


def load_image_worker(spec: Any, cache: Any) -> ImageWorker:
    """The image-space state of a worker from its :class:`~wamival.campaign.campaign.WorkerSpec`."""
    import torch

    from wamival.scene.directory import open_scene

    threads = cache_threads(cache.directory)
    if threads is not None:
        torch.set_num_threads(threads)
    return ImageWorker(
        open_scene(spec.scene),
        ImageThreat(**spec.image),
        str(spec.attacks_dir),
        spec.attack_names_with_setting,
    )
