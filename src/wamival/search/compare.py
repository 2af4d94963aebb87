"""The schedule search beside the grid: violations the grid missed, frames saved on those both found.

One comparison per target x norm x attack budget x threshold E of a ``mode = "search"`` campaign:

- the grid's verdict: violated when some Test(s, k) of a strategy the search may use exceeds E; its
  frames are the smallest such k (the Test(s, k) named);
- the search's: ``min_frames_by_threshold[E]`` of the target's search document (None: none within K).

``status`` is ``both``, ``search only`` (a violation the grid missed), ``grid only`` (one the search
missed) or ``neither``; ``frames_saved`` is the grid's k minus the search's frames where both found one.

>>> c = Comparison(target=3, norm="linf", attack_budget=0.1, threshold=50.0, strategies=("miss",),
...                grid_runs=64, grid_frames=3, grid_test=(9, 3), search_frames=1, search_steps=(12,))
>>> c.status, c.frames_saved
('both', 2)
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wamival.errors import InputError
from wamival.validate.records import RunRecord

__all__ = ["Comparison", "SettingSummary", "compare", "read_documents", "summarise"]


@dataclass(frozen=True)
class Comparison:
    """The grid and the search on one target, setting and threshold (see the module notes)."""

    target: int
    norm: str
    attack_budget: float
    threshold: float
    strategies: tuple[str, ...]
    grid_runs: int
    grid_frames: int | None
    grid_test: tuple[int, int] | None
    search_frames: int | None
    search_steps: tuple[int, ...] | None

    @property
    def status(self) -> str:
        grid, search = self.grid_frames is not None, self.search_frames is not None
        return {
            (True, True): "both",
            (False, True): "search only",
            (True, False): "grid only",
            (False, False): "neither",
        }[(grid, search)]

    @property
    def frames_saved(self) -> int | None:
        if self.grid_frames is None or self.search_frames is None:
            return None
        return self.grid_frames - self.search_frames


def read_documents(directory: str | Path) -> list[dict[str, Any]]:
    """The search documents (``*.json``) of a campaign's ``search`` directory, by file name."""
    docs = []
    for path in sorted(Path(directory).glob("*.json")):
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            int(doc["target"]), str(doc["norm"]), float(doc["attack_budget"])
            dict(doc["min_frames_by_threshold"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InputError(
                f"{path} is not a search document of a campaign ({exc!r}); delete it and rerun "
                "the campaign with --resume"
            ) from None
        docs.append(doc)
    return docs


def compare(records: Sequence[RunRecord], documents: Iterable[Mapping[str, Any]]) -> list[Comparison]:
    """One :class:`Comparison` per document and threshold (see the module notes)."""
    out = []
    for doc in documents:
        target, norm, budget = int(doc["target"]), str(doc["norm"]), float(doc["attack_budget"])
        strategies = tuple(doc["strategies"])
        runs = [
            r
            for r in records
            if r.ok
            and r.key.target == target
            and r.key.norm == norm
            and r.key.attack_budget == budget
            and r.key.strategy in strategies
        ]
        for label, frames in doc["min_frames_by_threshold"].items():
            e = float(label)
            violated = [r for r in runs if e in r.thresholds and r.violated[r.thresholds.index(e)]]
            first = min(violated, key=lambda r: (r.key.k, r.key.s), default=None)
            schedule = None if frames is None else (doc.get("schedules_by_frames") or {}).get(str(frames))
            out.append(
                Comparison(
                    target,
                    norm,
                    budget,
                    e,
                    strategies,
                    len(runs),
                    None if first is None else first.key.k,
                    None if first is None else (first.key.s, first.key.k),
                    None if frames is None else int(frames),
                    None if schedule is None else tuple(schedule["steps"]),
                )
            )
    return sorted(out, key=lambda c: (c.norm, c.attack_budget, c.threshold, c.target))


@dataclass(frozen=True)
class SettingSummary:
    """The comparisons of one norm x attack budget x threshold."""

    norm: str
    attack_budget: float
    threshold: float
    targets: int
    grid: int
    search: int
    both: int
    search_only: int
    grid_only: int
    frames_saved: int
    search_at_most_grid: bool

    @property
    def mean_frames_saved(self) -> float | None:
        return self.frames_saved / self.both if self.both else None


def summarise(comparisons: Sequence[Comparison]) -> list[SettingSummary]:
    """Per norm x attack budget x threshold: how many violations each found, and the frames saved.
    ``search_at_most_grid``: every grid violation was found by the search with at most the grid's k."""
    groups: dict[tuple[str, float, float], list[Comparison]] = {}
    for c in comparisons:
        groups.setdefault((c.norm, c.attack_budget, c.threshold), []).append(c)
    out = []
    for (norm, budget, e), cs in sorted(groups.items()):
        both = [c for c in cs if c.status == "both"]
        out.append(
            SettingSummary(
                norm,
                budget,
                e,
                len(cs),
                sum(c.grid_frames is not None for c in cs),
                sum(c.search_frames is not None for c in cs),
                len(both),
                sum(c.status == "search only" for c in cs),
                sum(c.status == "grid only" for c in cs),
                sum(c.frames_saved or 0 for c in both),
                all(
                    c.status == "both" and (c.frames_saved or 0) >= 0 for c in cs if c.grid_frames is not None
                ),
            )
        )
    return out
