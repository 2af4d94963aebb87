"""Figures of the report, drawn with Matplotlib's Agg canvas (no display, no pyplot global state).

Every function returns the PNG as bytes; the caller decides where they go (a file, a data URI).
"""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from wamival.check import check_array, check_image
from wamival.report.answers import setting_label
from wamival.validate.analysis import ConvergenceCase, HeatMap

__all__ = [
    "ATTACKED_COLOUR",
    "ORIGINAL_COLOUR",
    "cell_label",
    "convergence_png",
    "coverage_png",
    "heat_map_png",
    "legend_labels",
    "tracks_png",
]

ORIGINAL_COLOUR = "#1a9e3a"
ATTACKED_COLOUR = "#d62728"


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100, bbox_inches="tight", pad_inches=0.1)  # no blank margins
    return buffer.getvalue()


def cell_label(value: float) -> str:
    """A heat-map cell's label: whole numbers from 100 up (``2820``), else one decimal (``94.1``, ``0.2``)."""
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.1f}"


def heat_map_png(maps: Sequence[HeatMap], *, unit: str = "px") -> bytes:
    """Heat maps over the (s, k) grid, one panel per map (e.g. the four distances of a setting).

    In each panel columns are s (first attacked step), rows k (attacked steps), every cell is labelled
    with its mean (:func:`cell_label`: no exponent notation, one decimal below 100) and empty cells are
    blank. Grids wider than 8 starts get one panel per row, so the labels stay legible.
    """
    if not maps:
        raise ValueError("heat_map_png needs at least one heat map")
    cols = 1 if len(maps[0].starts) > 8 else min(2, len(maps))
    rows = (len(maps) + cols - 1) // cols
    width = max(4.0, 0.45 * len(maps[0].starts) + 2.2)
    height = max(2.4, 0.5 * len(maps[0].lengths) + 1.6)
    fig = Figure(figsize=(cols * width, rows * height))
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, hm in zip(axes, maps, strict=False):
        data = np.ma.masked_invalid(hm.mean)
        image = ax.imshow(data, cmap="viridis", aspect="auto", origin="lower")
        ax.set_xticks(range(len(hm.starts)), [str(s) for s in hm.starts])
        ax.set_yticks(range(len(hm.lengths)), [str(k) for k in hm.lengths])
        ax.set_xlabel("s (first attacked step)")
        ax.set_ylabel("k (attacked steps)")
        ax.set_title(f"{hm.distance} distance ({setting_label(hm.setting)})", fontsize=9)
        finite = hm.mean[np.isfinite(hm.mean)]
        middle = float(np.median(finite)) if finite.size else 0.0
        for i in range(len(hm.lengths)):
            for j in range(len(hm.starts)):
                value = hm.mean[i, j]
                if np.isfinite(value):
                    ax.text(
                        j,
                        i,
                        cell_label(float(value)),
                        ha="center",
                        va="center",
                        fontsize=8,
                        color="black" if value > middle else "white",
                    )
        cbar = fig.colorbar(image, ax=ax)
        cbar.set_label("steps" if hm.distance == "count" else unit)
    for ax in axes[len(maps) :]:
        ax.set_visible(False)
    fig.tight_layout()
    return _png(fig)


def legend_labels(n: int, labels: Sequence[str] | None = None) -> list[str | None]:
    """Legend labels of ``n`` attacked tracks drawn in one colour: ``labels`` when given and ``n <= 6``,
    else one entry for all (``attacked`` or ``attacked (N runs)``) on the first track."""
    if labels is not None and len(labels) != n:
        raise ValueError(f"labels must name each of the {n} attacked tracks, got {len(labels)}")
    if labels is not None and n <= 6:
        return list(labels)
    first = "attacked" if n == 1 else f"attacked ({n} runs)"
    return [first if i == 0 else None for i in range(n)]


def tracks_png(
    image: np.ndarray | None,
    original: np.ndarray,
    attacked: Sequence[np.ndarray],
    *,
    origin: tuple[float, float] = (0.0, 0.0),
    labels: Sequence[str] | None = None,
    title: str = "",
) -> bytes:
    """The original track (green) and attacked tracks (red) over an image crop.

    Parameters
    ----------
    image : ndarray of shape (H, W), uint8, or None
        The crop of the frame the tracks are drawn over; None draws them on a blank background.
    original : ndarray of shape (n, 2), float
        Locations (x = column, y = row) in pixels of the full frame.
    attacked : sequence of ndarray of shape (m_i, 2), float
        Attacked tracks, same coordinates.
    origin : (x0, y0)
        Full-frame pixel coordinates of the crop's top-left pixel centre, so that the pixel at row r,
        column c of ``image`` lies at (x0 + c, y0 + r).
    labels : sequence of str, optional
        One legend label per attacked track, shown when there are at most 6 tracks; more tracks get
        one legend entry, ``attacked (N runs)``, since they share one colour.
    title : str
    """
    original = check_array(original, "original", ndim=2, finite=True)
    tracks = [check_array(a, f"attacked[{i}]", ndim=2, finite=True) for i, a in enumerate(attacked)]
    fig = Figure(figsize=(6.0, 6.0))
    ax = fig.subplots()
    x0, y0 = origin
    if image is not None:
        image = check_image(image, "image")
        h, w = image.shape
        ax.imshow(
            image, cmap="gray", vmin=0, vmax=255, extent=(x0 - 0.5, x0 + w - 0.5, y0 + h - 0.5, y0 - 0.5)
        )
    for track, label in zip(tracks, legend_labels(len(tracks), labels), strict=True):
        ax.plot(track[:, 0], track[:, 1], "-", color=ATTACKED_COLOUR, lw=1.0, alpha=0.6, label=label)
        ax.plot(track[-1, 0], track[-1, 1], "x", color=ATTACKED_COLOUR, ms=5, alpha=0.8)
    ax.plot(original[:, 0], original[:, 1], "-o", color=ORIGINAL_COLOUR, lw=2.0, ms=2.5, label="original")
    ax.plot(original[0, 0], original[0, 1], "s", color=ORIGINAL_COLOUR, ms=7)
    if image is None:
        ax.invert_yaxis()
        ax.set_facecolor("#eeeeee")
    ax.set_aspect("equal")
    ax.set_xlabel("x (column, px)")
    ax.set_ylabel("y (row, px)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return _png(fig)


def convergence_png(
    cases: Sequence[ConvergenceCase], per_step: Sequence[Sequence[float]], *, same_location_px: float,
    title: str = "",
) -> bytes:
    """Per-step distance after the attack, one line per run (Q1), with the same-location line.

    The x axis is the step relative to the last attacked step (1 = the first step after the attack).
    """
    fig = Figure(figsize=(6.5, 3.5))
    ax = fig.subplots()
    for case, d in zip(cases, per_step, strict=True):
        d = np.asarray(d, float)
        rel = np.arange(1, d.size + 1) - case.key.last_attacked_step
        colour = ORIGINAL_COLOUR if case.converged else ATTACKED_COLOUR
        ax.plot(rel, d, "-", color=colour, lw=0.8, alpha=0.5)
    ax.axhline(same_location_px, color="black", ls="--", lw=1.0,
               label=f"same location: {same_location_px:g} px")
    ax.axvline(0.5, color="grey", ls=":", lw=1.0)
    ax.set_xlabel("steps after the last attacked step")
    ax.set_ylabel("distance to the original (px)")
    ax.set_title(title or "distance per step (green: converged back, red: not)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _png(fig)


def coverage_png(values: Sequence[float], *, title: str = "") -> bytes:
    """Histogram of the coverage the generated tests reached per run, in percent."""
    fig = Figure(figsize=(5.0, 3.0))
    ax = fig.subplots()
    ax.hist(100.0 * np.asarray(values, float), bins=np.linspace(0, 100, 21), color="#4c72b0")
    ax.set_xlabel("coverage reached (%)")
    ax.set_ylabel("runs")
    ax.set_title(title or "coverage of the generated tests", fontsize=9)
    fig.tight_layout()
    return _png(fig)
