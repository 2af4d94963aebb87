"""The figure of a schedule search: the best distance per number of attacked frames, and the tracks."""

from __future__ import annotations

import io
from collections.abc import Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from wamival.report.plots import ATTACKED_COLOUR, ORIGINAL_COLOUR
from wamival.search.methods import SearchResult
from wamival.validate.analysis import distance_unit

__all__ = ["search_png"]


def search_png(
    result: SearchResult,
    clean_xy: np.ndarray,
    *,
    target: int,
    distance: str,
    neighbour_xy: Mapping[int, np.ndarray] | None = None,
    start_frame: int = 1,
) -> bytes:
    """Two panels: the largest verdict distance found per number of attacked frames 1..K against E; and
    the clean track beside the attacked track of the reported schedule (the attacked steps marked), with
    the neighbour's path under ``hijack``.

    Parameters
    ----------
    clean_xy : ndarray of shape (n, 2)
        The clean track (x, y) in pixels, one row per step.
    neighbour_xy : mapping of int to ndarray of shape (2,), optional
        Frame -> the neighbour's position.
    """
    fig = Figure(figsize=(11.0, 4.6))
    ax_d, ax_t = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.2]})
    ms = np.arange(1, result.max_frames + 1)
    values = result.max_distance_by_frames()
    heights = [values[m] if values[m] is not None else 0.0 for m in ms]
    colours = ["#d62728" if values[m] is not None and values[m] > result.threshold else "#4c72b0" for m in ms]
    ax_d.bar(ms, heights, color=colours, width=0.6)
    for m in ms:
        if values[m] is None:
            ax_d.text(m, 0, "none", ha="center", va="bottom", fontsize=8)
    ax_d.axhline(result.threshold, color="k", ls="--", lw=1, label=f"E = {result.threshold:g}")
    ax_d.set_xticks(ms)
    ax_d.set_xlabel("attacked frames")
    ax_d.set_ylabel(f"largest {distance} distance found ({distance_unit(distance)})")
    found = "none within K" if result.min_frames is None else f"{result.min_frames} frame(s)"
    ax_d.set_title(f"target {target}, {result.method}: fewest frames above E: {found}", fontsize=9)
    ax_d.legend(fontsize=8)
    clean_xy = np.asarray(clean_xy, np.float64)
    ax_t.plot(clean_xy[:, 0], clean_xy[:, 1], "-o", color=ORIGINAL_COLOUR, ms=2, lw=1.2, label="clean track")
    shown = result.best or next(
        (
            result.best_by_frames[m]
            for m in range(result.max_frames, 0, -1)
            if result.best_by_frames.get(m) is not None
        ),
        None,
    )
    if neighbour_xy:
        path = np.array([neighbour_xy[f] for f in sorted(neighbour_xy)])
        ax_t.plot(path[:, 0], path[:, 1], ":", color="#9467bd", lw=1.2, label="neighbour (hijack)")
    if shown is not None:
        xy = shown.track.xy
        ax_t.plot(
            xy[:, 0],
            xy[:, 1],
            "-o",
            color=ATTACKED_COLOUR,
            ms=2,
            lw=1.0,
            label=f"attacked ({shown.frames} frames)",
        )
        hit = [s - 1 for s in shown.steps if s - 1 < len(xy)]
        ax_t.plot(xy[hit, 0], xy[hit, 1], "x", color="k", ms=7, label="attacked steps")
    ax_t.invert_yaxis()
    ax_t.set_aspect("equal", adjustable="datalim")
    ax_t.set_xlabel("x (px)")
    ax_t.set_ylabel("y (px)")
    ax_t.set_title(f"tracks from frame {start_frame}", fontsize=9)
    ax_t.legend(fontsize=8)
    FigureCanvasAgg(fig)
    out = io.BytesIO()
    fig.savefig(out, format="png", dpi=100, bbox_inches="tight")
    return out.getvalue()
