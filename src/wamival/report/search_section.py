"""The report's "Schedule search vs the grid" section (campaigns with ``mode = "search"``).

It answers, per norm x attack budget x threshold E, whether the search found every violation the grid
found with at most the grid's frames, lists the violations the grid missed, and the frames saved on
violations both found (:mod:`wamival.search.compare`); the table is also ``search_vs_grid.csv``.
"""

from __future__ import annotations

import html
from collections.abc import Callable, Sequence
from typing import Any

from wamival.report.html import _table
from wamival.search.compare import Comparison, summarise

__all__ = ["search_section"]


def _frames(value: int | None) -> str:
    return "-" if value is None else str(value)


def search_section(comparisons: Sequence[Comparison], *, method: str = "") -> Callable[[Any], None]:
    """The section as a function of the report's page (``write_report(sections=[...])``)."""

    def add(page: Any) -> None:
        page.add(f"<h2>Schedule search vs the grid{html.escape(f' ({method})' if method else '')}</h2>")
        page.add(
            "<p>The grid runs Test(s, k): k consecutive frames from step s, one strategy. The search "
            "looks for the fewest attacked frames anywhere in the grid's steps, one strategy per frame. "
            "A violation is a target whose verdict distance some attack pushes above E.</p>"
        )
        for s in summarise(comparisons):
            verdict = (
                "found every violation the grid found with at most the grid's frames"
                if s.search_at_most_grid
                else "missed a violation the grid found, or needed more frames"
            )
            saved = (
                "" if s.mean_frames_saved is None else f", {s.mean_frames_saved:.2f} frames saved on average"
            )
            page.add(
                f'<p class="answer">{html.escape(s.norm)} epsilon_0 = {s.attack_budget:g}, E = '
                f"{s.threshold:g}: over {s.targets} targets the grid found {s.grid} violations and the "
                f"search {s.search}; the search {verdict}. Violations the grid missed: {s.search_only}; "
                f"found by both: {s.both}{saved}.</p>"
            )
        header = [
            "target",
            "norm",
            "epsilon_0",
            "E",
            "grid runs",
            "grid frames",
            "grid Test(s,k)",
            "search frames",
            "search steps",
            "status",
            "frames saved",
        ]
        rows = [
            [
                c.target,
                c.norm,
                c.attack_budget,
                c.threshold,
                c.grid_runs,
                _frames(c.grid_frames),
                "-" if c.grid_test is None else f"Test({c.grid_test[0]},{c.grid_test[1]})",
                _frames(c.search_frames),
                "-" if c.search_steps is None else " ".join(map(str, c.search_steps)),
                c.status,
                _frames(c.frames_saved),
            ]
            for c in comparisons
        ]
        page.add(_table(header, rows, text_columns=(1, 6, 8, 9)))
        page.add(page.csv("search_vs_grid.csv", header, rows))

    return add
