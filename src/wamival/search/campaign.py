"""Campaigns with ``mode = "search"``: the grid and the schedule search side by side, over many targets.

A campaign file with ``mode = "search"`` runs its grid of Test(s, k) as any campaign does (the store,
resumable), then, over the same replay cache, one schedule search per target x norm x attack budget,
each written to ``OUT/search/target<ID>_<norm>_<budget>.json`` (the document of ``wamival search``,
plus ``min_frames_by_threshold`` for every threshold E of the campaign). ``wamival report`` then
compares the two (:mod:`wamival.search.compare`). Its ``[search]`` table (every key optional)::

    mode = "search"
    [search]
    method = "beam"        # greedy | beam | exhaustive
    beam_width = 4
    max_frames = 4         # K (default: the largest of lengths)
    strategies = ["miss"]  # what a frame may use, mixed per frame (default: the grid's strategies);
                           # hijack leads the track onto the vehicle passing closest to the target
    first_step = 5         # the attackable steps (default: the grid's, min(starts) ..
    last_step = 23         #   max(starts) + max(lengths) - 1), so the search sees what the grid sees

A search already in ``OUT/search`` with the same settings is kept (``--resume`` continues); one of other
settings is redone.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wamival.errors import InputError
from wamival.search.target import SearchSpec, check_spec, choose_neighbour, neighbour_path, parse_strategies
from wamival.vocab import SEARCH_METHODS, one_of

__all__ = [
    "MODES",
    "SEARCH_DIRNAME",
    "SearchSettings",
    "SearchTask",
    "load_campaign",
    "run_search_campaign",
    "search_file",
    "search_task",
]

#: Campaign modes: the paper's grid alone, or the grid and the schedule search side by side.
MODES: tuple[str, ...] = ("grid", "search")
SEARCH_DIRNAME = "search"


@dataclass(frozen=True)
class SearchSettings:
    """The ``[search]`` table of a campaign, resolved against its grid (see the module notes)."""

    method: str
    beam_width: int
    max_frames: int
    strategies: tuple[str, ...]
    first_step: int
    last_step: int

    @classmethod
    def from_dict(cls, table: Mapping[str, Any], campaign: Any) -> SearchSettings:
        """Read the table; ``campaign`` (a CampaignConfig) gives the defaults. Errors name the key."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ValueError(
                f"campaign: unknown key(s) search.{', search.'.join(unknown)}; known: "
                f"{', '.join(sorted(known))}"
            )
        v = campaign.validate
        values = {
            "method": "beam",
            "beam_width": 4,
            "max_frames": max(v.lengths),
            "strategies": campaign.strategies,
            "first_step": min(v.starts),
            "last_step": min(v.steps, max(v.starts) + max(v.lengths) - 1),
            **table,
        }
        for name in ("beam_width", "max_frames", "first_step", "last_step"):
            if isinstance(values[name], bool) or not isinstance(values[name], int):
                raise ValueError(f"campaign: search.{name} must be an integer, got {values[name]!r}")
        if values["method"] not in SEARCH_METHODS:
            raise ValueError(
                f"campaign: search.method must be {one_of(SEARCH_METHODS)}, got {values['method']!r}"
            )
        strategies = parse_strategies(values["strategies"], option="campaign: search.strategies")
        settings = cls(
            values["method"],
            values["beam_width"],
            values["max_frames"],
            strategies,
            values["first_step"],
            values["last_step"],
        )
        try:
            check_spec(settings.spec(0, 0.0), track_steps=v.steps, attack_budget=min(campaign.attack_budgets))
        except ValueError as exc:
            text = str(exc)
            for option, key in (
                ("--max-frames", "max_frames"),
                ("--first-step", "first_step"),
                ("--beam-width", "beam_width"),
                ("--epsilon", "attack_budgets"),
                ("--steps", "steps"),
            ):
                text = text.replace(
                    option, f"search.{key}" if key not in ("attack_budgets", "steps") else key
                )
            raise ValueError(f"campaign: {text}") from None
        return settings

    def spec(
        self, target: int, threshold: float, distance: str = "max", neighbour: int | None = None
    ) -> SearchSpec:
        return SearchSpec(
            target=target,
            threshold=threshold,
            max_frames=self.max_frames,
            strategies=self.strategies,
            first_step=self.first_step,
            last_step=self.last_step,
            method=self.method,
            beam_width=self.beam_width,
            neighbour=neighbour,
            distance=distance,
        )


def load_campaign(path: str | Path, *, defaults: Any = None) -> tuple[Any, SearchSettings | None]:
    """A campaign file: its CampaignConfig and, with ``mode = "search"``, its search settings (None for
    the grid alone). Errors name the file and the key."""
    from wamival.campaign.campaign_config import CampaignConfig, read_campaign_table

    path = Path(path)
    table = read_campaign_table(path)
    try:
        mode = table.pop("mode", "grid")
        search = table.pop("search", None)
        if mode not in MODES:
            raise ValueError(f"campaign: mode must be {one_of(MODES)}, got {mode!r}")
        if search is not None and not isinstance(search, dict):
            raise ValueError("campaign: search must be a table ([search] with method, max_frames, ...)")
        if mode == "grid" and search is not None:
            raise ValueError('campaign: a [search] table needs mode = "search"; add it or drop the table')
        campaign = CampaignConfig.from_dict(table, defaults=defaults, base_dir=path.parent)
        settings = SearchSettings.from_dict(search or {}, campaign) if mode == "search" else None
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from None
    return campaign, settings


@dataclass(frozen=True)
class SearchTask:
    """One target's search for a campaign worker (plain, picklable values)."""

    target: int
    norm: str
    attack_budget: float
    thresholds: tuple[float, ...]
    settings: SearchSettings
    neighbour: int | None
    neighbour_xy: tuple[tuple[int, float, float], ...] = ()


def search_file(out: Path, task: SearchTask) -> Path:
    return out / SEARCH_DIRNAME / f"target{task.target}_{task.norm}_{task.attack_budget:g}.json"


def search_task(worker: Any, task: SearchTask) -> dict[str, Any]:
    """Run one target's search on a campaign worker's loaded state; the search document."""
    import numpy as np

    from wamival.search.target import result_document, search_target
    from wamival.validate.adversary import Adversary

    config = worker.config
    spec = task.settings.spec(task.target, min(task.thresholds), config.validate.distance, task.neighbour)
    path = {f: np.array([x, y]) for f, x, y in task.neighbour_xy} or None
    adversary = Adversary(worker.models, config, task.norm, task.attack_budget, wrappers=worker.wrappers)
    result, evaluator = search_target(worker.cache, spec, adversary=adversary, neighbour_xy=path)
    doc = result_document(result, evaluator, spec, neighbour=task.neighbour, provenance={})
    values = result.max_distance_by_frames()
    doc["min_frames_by_threshold"] = {
        f"{e:g}": next((m for m, v in values.items() if v is not None and v > e), None)
        for e in task.thresholds
    }
    doc["thresholds"] = list(task.thresholds)
    doc["settings"] = dataclasses.asdict(task.settings)
    return doc


def _plain(value: Any) -> Any:
    """``value`` as it reads back from JSON (tuples become lists)."""
    return json.loads(json.dumps(value))


def _tasks(prepared: Any, settings: SearchSettings) -> list[SearchTask]:
    c = prepared.campaign
    first = c.first_frame
    frames = list(range(first + settings.first_step - 1, first + c.validate.steps))
    truths = {f: prepared.scene.frame(f).truth for f in frames}
    tasks = []
    for target in prepared.targets:
        neighbour, path = None, ()
        if "hijack" in settings.strategies:
            neighbour = choose_neighbour(truths, target, frames)
            if neighbour is None:
                raise ValueError(
                    f"campaign: search.strategies has hijack but target {target} has no moving "
                    f"neighbour in frames {frames[0]}..{frames[-1]}; drop hijack or that target"
                )
            path = tuple(
                (f, float(xy[0]), float(xy[1])) for f, xy in neighbour_path(truths, neighbour, frames).items()
            )
        for norm in c.norms:
            for budget in c.attack_budgets:
                tasks.append(
                    SearchTask(
                        int(target), norm, float(budget), tuple(c.thresholds), settings, neighbour, path
                    )
                )
    return tasks


@dataclass(frozen=True)
class SearchCampaignResult:
    done: int
    kept: int
    failed: list[str]
    wall_s: float
    directory: Path


def run_search_campaign(
    prepared: Any, settings: SearchSettings, *, executor: Any = None, show_progress: bool | None = None
) -> SearchCampaignResult:
    """Every target's search of a prepared campaign (after its grid: the cache is reused), each document
    written as it completes (see the module notes)."""
    from wamival.campaign.campaign import WorkerSpec, cache_for, load_worker, models_digest, scene_digests
    from wamival.campaign.executors import LocalExecutor, run_tasks
    from wamival.io import write_json_atomic

    t0 = time.perf_counter()
    executor = LocalExecutor(1) if executor is None else executor
    cache = cache_for(prepared, show_progress=show_progress)
    directory = prepared.out / SEARCH_DIRNAME
    directory.mkdir(parents=True, exist_ok=True)
    tasks, kept = [], 0
    for task in _tasks(prepared, settings):
        path = search_file(prepared.out, task)
        if path.is_file():
            try:
                old = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                old = {}
            if old.get("settings") == _plain(dataclasses.asdict(settings)) and old.get("thresholds") == list(
                task.thresholds
            ):
                kept += 1
                continue
        tasks.append(task)
    provenance = {
        "scene": str(Path(prepared.campaign.scene).resolve()),
        "models": prepared.campaign.models,
        "models_sha256": models_digest(prepared.models),
        "inputs": scene_digests(prepared.campaign.scene),
        "config": prepared.config.to_dict(),
    }
    failed: list[str] = []
    done = 0

    def write(outcome: Any) -> None:
        nonlocal done
        task = outcome.task
        if not outcome.ok or outcome.infrastructure:
            failed.append(f"target {task.target} {task.norm} {task.attack_budget:g}: {outcome.error}")
            return
        write_json_atomic(search_file(prepared.out, task), {**outcome.value, **provenance})
        done += 1

    if tasks:
        spec = WorkerSpec(
            str(cache.directory),
            prepared.campaign.models,
            prepared.config.to_dict(),
            threads=1 if executor.workers > 1 else 2,
        )
        run_tasks(
            search_task,
            tasks,
            executor=executor,
            setup=load_worker,
            setup_arg=spec,
            on_result=write,
            desc="searches",
            show_progress=show_progress,
        )
    return SearchCampaignResult(done, kept, failed, time.perf_counter() - t0, directory)
