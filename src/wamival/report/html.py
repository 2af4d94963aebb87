"""The campaign report: one self-contained HTML page, its figures as PNG and its tables as CSV.

The page embeds every figure as a base64 data URI (so it opens from disk, or as a mail attachment, with
every image loaded) and links the same PNG and CSV files beside it. The whole directory is written
atomically: it appears complete or not at all.

Layout of the directory::

    index.html
    runs.csv  violations.csv  heat_maps.csv  convergence.csv  monotonicity.csv  coverage.csv
    heat_<setting>.png  convergence_<setting>.png  tracks_<target>_<setting>.png  coverage.png
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from wamival import __version__
from wamival.io import atomic_directory
from wamival.report import plots
from wamival.report.answers import q1_sentence, q2_sentence, setting_label
from wamival.report.certified import certified_section
from wamival.validate.analysis import Analysis, Setting, analyse, distance_unit
from wamival.validate.records import RunRecord
from wamival.vocab import DISTANCES

__all__ = ["FrameSource", "write_report"]

#: A frame image (H, W) uint8 in whose pixels a target's tracks are drawn, or None when unavailable.
FrameSource = Callable[[int], np.ndarray | None]

_STYLE = """
body { font-family: sans-serif; max-width: 70em; margin: 1em auto; padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: .6em 0; font-size: .9em; }
th, td { border: 1px solid #ccc; padding: .2em .5em; text-align: right; }
th { background: #f0f0f0; } td.text { text-align: left; }
p.answer { background: #f6f8fa; border-left: 4px solid #4c72b0; padding: .5em .8em; }
figure { display: inline-block; margin: .4em; vertical-align: top; }
figcaption { font-size: .8em; color: #555; }
img { max-width: 100%; }
pre { background: #f6f8fa; padding: .6em; overflow-x: auto; font-size: .8em; }
"""


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower()


_FILE_NAME = re.compile(r"[a-z0-9][a-z0-9_.-]{0,150}")


def _file_name(name: str, suffix: str) -> str:
    """``name`` when it is a plain file name of the report (lower-case letters, digits, ``_.-``, no
    ``..``, ending in ``suffix``); a ``ValueError`` otherwise, so no store text ever leaves the
    report directory."""
    if not (_FILE_NAME.fullmatch(name) and ".." not in name and name.endswith(suffix)):
        raise ValueError(f"report: refusing the file name {name!r}; file names are built from checked ids")
    return name


def _target_id(target: Any) -> int:
    """A run's target as the integer vehicle id it must be (a store edited by hand may hold text)."""
    if isinstance(target, bool) or not isinstance(target, (int, np.integer)):
        raise ValueError(f"report: a run's target is {target!r}, not an integer vehicle id; the store was "
                         "edited or damaged, rerun the campaign")
    return int(target)


def _setting_slug(setting: Setting) -> str:
    strategy, norm, eps = setting
    return _slug(f"{strategy}-{norm}-{eps:g}")


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        if math.isnan(value):
            return "-"
        return f"{value:.{digits}g}"
    return str(value)


def _pct(value: float | None) -> str:
    return "-" if value is None or math.isnan(value) else f"{100 * value:.1f} %"


def _table(
    header: Sequence[str], rows: Iterable[Sequence[Any]], *, text_columns: Sequence[int] = (0,)
) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = []
    for row in rows:
        cells = "".join(
            f'<td class="text">{html.escape(_fmt(v))}</td>'
            if i in text_columns
            else f"<td>{html.escape(_fmt(v))}</td>"
            for i, v in enumerate(row)
        )
        body.append(f"<tr>{cells}</tr>")
    if not body:
        body.append(f'<tr><td class="text" colspan="{len(header)}">(none)</td></tr>')
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _csv(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow(["" if v is None else v for v in row])
    return buffer.getvalue()


class _Page:
    """Collects the figures and tables of the report while the HTML is assembled."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.parts: list[str] = []
        self.images = 0

    def add(self, text: str) -> None:
        self.parts.append(text)

    def figure(self, name: str, png: bytes, caption: str) -> str:
        (self.out / _file_name(name, ".png")).write_bytes(png)
        self.images += 1
        data = base64.b64encode(png).decode("ascii")
        alt = html.escape(caption)
        return (
            f'<figure><a href="{html.escape(name)}"><img src="data:image/png;base64,{data}" alt="{alt}">'
            f"</a><figcaption>{alt}</figcaption></figure>"
        )

    def csv(self, name: str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
        (self.out / _file_name(name, ".csv")).write_text(_csv(header, rows), encoding="utf-8")
        return f'<p>Table as CSV: <a href="{html.escape(name)}">{html.escape(name)}</a></p>'


def _crop(
    frame: np.ndarray, tracks: Sequence[np.ndarray], margin: int = 30
) -> tuple[np.ndarray, tuple[int, int]]:
    points = np.concatenate([np.asarray(t, float) for t in tracks])
    h, w = frame.shape
    x0 = int(np.clip(np.floor(points[:, 0].min()) - margin, 0, w - 1))
    x1 = int(np.clip(np.ceil(points[:, 0].max()) + margin, x0 + 1, w))
    y0 = int(np.clip(np.floor(points[:, 1].min()) - margin, 0, h - 1))
    y1 = int(np.clip(np.ceil(points[:, 1].max()) + margin, y0 + 1, h))
    return np.ascontiguousarray(frame[y0:y1, x0:x1]), (x0, y0)


def write_report(
    records: Sequence[RunRecord],
    out_dir: str | Path,
    *,
    analysis: Analysis | None = None,
    config: Mapping[str, Any] | None = None,
    frames: FrameSource | None = None,
    tests: Sequence[tuple[int, int]] = (),
    confidence: float = 0.95,
    method: str = "wilson",
    title: str = "wamival reliability report",
    overwrite: bool = True,
    sections: Sequence[Callable[[Any], None]] = (),
) -> Path:
    """Write the report of a campaign's records into ``out_dir``; return the path of ``index.html``.

    Parameters
    ----------
    records : sequence of RunRecord
        The campaign's runs (``store.records()``), failures included.
    out_dir : path
        The report directory (replaced as a whole when ``overwrite``).
    analysis : Analysis, optional
        Precomputed :func:`~wamival.validate.analysis.analyse` of ``records``.
    config : mapping, optional
        The campaign configuration, shown on the page.
    frames : callable, optional
        ``frames(target)`` gives the frame image (H, W) uint8 the target's tracks are drawn over (its
        track's first frame), or None; without it the tracks are drawn on a blank background.
    tests : sequence of (s, k)
        The Test(s, k) whose attacked tracks the per-target figures show; empty shows all.
    confidence, method
        Of the binomial confidence intervals (when ``analysis`` is computed here).
    sections : sequence of callable
        Further sections, each ``section(page)`` adding its HTML, figures and CSV files to the page
        after the runs (e.g. :func:`wamival.report.search_section.search_section`).
    """
    records = list(records)
    if analysis is None:
        analysis = analyse(records, confidence=confidence, method=method)
    out_dir = Path(out_dir)
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        page = _Page(tmp)
        _summary(page, analysis, title)
        _answers(page, analysis, records)
        _violations(page, analysis)
        _heat_maps(page, analysis)
        _monotonicity(page, analysis)
        _coverage(page, analysis, records)
        _tracks(page, analysis, records, frames, tests)
        page.add(certified_section(records, page.csv))
        _runs(page, records)
        for section in sections:
            section(page)
        if config is not None:
            page.add(
                "<h2>Campaign configuration</h2><pre>"
                + html.escape(json.dumps(config, indent=2, sort_keys=True))
                + "</pre>"
            )
        body = "\n".join(page.parts)
        document = (
            '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            '<link rel="icon" href="data:,">'
            f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head>\n<body>\n{body}\n"
            f"<footer><p><small>wamival {html.escape(__version__)}</small></p></footer>\n</body></html>\n"
        )
        (tmp / "index.html").write_text(document, encoding="utf-8")
    return out_dir / "index.html"


def _summary(page: _Page, a: Analysis, title: str) -> None:
    settings = ", ".join(setting_label(s) for s in a.settings) or "none"
    thresholds = ", ".join(f"{t:g}" for t in a.thresholds) or "none"
    page.add(f"<h1>{html.escape(title)}</h1>")
    page.add(
        f"<p>{a.runs} runs of Test(s, k) on {len(a.targets)} target(s) "
        f"({html.escape(', '.join(map(str, a.targets)))}); {a.failed} failed. Attack settings: "
        f"{html.escape(settings)}. The verdict uses the <b>{html.escape(a.distance)}</b> track distance "
        f"against the threshold(s) E = {html.escape(thresholds)}: a run violates reliability when "
        "distance &gt; E.</p>"
    )


def _answers(page: _Page, a: Analysis, records: Sequence[RunRecord]) -> None:
    page.add("<h2>Answers</h2>")
    if not a.settings:
        page.add('<p class="answer">No run succeeded, so Q1 and Q2 have no answer yet; see the failed runs.'
                 '</p>')
    by_key = {r.key: r for r in records if r.ok}
    for q1, q2 in zip(a.convergence, a.monotonicity, strict=True):
        page.add(f'<p class="answer">{html.escape(q1_sentence(q1))}</p>')
        page.add(f'<p class="answer">{html.escape(q2_sentence(q2))}</p>')
    for q1 in a.convergence:
        cases = [c for c in a.convergence_cases
                 if (c.key.strategy, c.key.norm, c.key.attack_budget) == q1.setting]
        png = plots.convergence_png(
            cases,
            [by_key[c.key].distances.per_step for c in cases],
            same_location_px=q1.same_location_px,
            title=f"Q1: distance per step ({setting_label(q1.setting)})",
        )
        page.add(
            page.figure(
                f"convergence_{_setting_slug(q1.setting)}.png",
                png,
                f"Q1, {setting_label(q1.setting)}: distance to the original per step, 0 = the last "
                "attacked step (green: converged back, red: did not)",
            )
        )
    header = [
        "setting",
        "runs",
        "deviated",
        "with steps after the attack",
        "converged back",
        "fraction",
        "CI low",
        "CI high",
        "median steps to converge",
        "max steps",
        "mean last/max",
        "attacked halted",
    ]
    rows = [
        [
            setting_label(c.setting),
            c.runs,
            c.deviated,
            c.judged,
            c.converged,
            _pct(c.fraction),
            _pct(c.low),
            _pct(c.high),
            c.median_steps,
            c.max_steps,
            c.mean_last_over_max,
            c.attacked_halted,
        ]
        for c in a.convergence
    ]
    page.add("<h3>Q1: convergence back to the original</h3>" + _table(header, rows))
    case_header = [
        "target",
        "s",
        "k",
        "strategy",
        "norm",
        "attack_budget",
        "deviated",
        "converged",
        "convergence step",
        "steps to converge",
        "last",
        "max",
    ]
    case_rows = [
        [
            c.key.target,
            c.key.s,
            c.key.k,
            c.key.strategy,
            c.key.norm,
            c.key.attack_budget,
            int(c.deviated),
            int(c.converged),
            c.convergence_step,
            c.steps_to_converge,
            c.last,
            c.max,
        ]
        for c in a.convergence_cases
    ]
    page.add(page.csv("convergence.csv", case_header, case_rows))


def _violations(page: _Page, a: Analysis) -> None:
    header = ["setting", "distance", "E", "violated", "cases", "fraction", "CI low", "CI high", "interval"]
    rows = [
        [
            setting_label(v.setting),
            v.distance,
            v.threshold,
            v.violated,
            v.cases,
            _pct(v.fraction),
            _pct(v.low),
            _pct(v.high),
            f"{v.method} {100 * v.confidence:g} %",
        ]
        for v in a.violations
    ]
    page.add(
        "<h2>Reliability violations</h2><p>Fraction of (target, s, k) cases whose verdict distance "
        "exceeds E, with a binomial confidence interval.</p>"
    )
    page.add(_table(header, rows, text_columns=(0, 1, 8)))
    csv_rows = [
        [
            *v.setting,
            v.distance,
            v.threshold,
            v.violated,
            v.cases,
            v.fraction,
            v.low,
            v.high,
            v.method,
            v.confidence,
        ]
        for v in a.violations
    ]
    page.add(
        page.csv(
            "violations.csv",
            [
                "strategy",
                "norm",
                "attack_budget",
                "distance",
                "threshold",
                "violated",
                "cases",
                "fraction",
                "ci_low",
                "ci_high",
                "method",
                "confidence",
            ],
            csv_rows,
        )
    )


def _heat_maps(page: _Page, a: Analysis) -> None:
    page.add(
        "<h2>Track distances over the (s, k) grid</h2><p>Mean over targets of each track distance; "
        "columns s (first attacked step), rows k (number of attacked steps).</p>"
    )
    rows = []
    for setting in a.settings:
        maps = [hm for hm in a.heat_maps if hm.setting == setting]
        caption = f"mean track distances over the (s, k) grid, {setting_label(setting)}"
        page.add(page.figure(f"heat_{_setting_slug(setting)}.png", plots.heat_map_png(maps), caption))
        for hm in maps:
            for i, k in enumerate(hm.lengths):
                for j, s in enumerate(hm.starts):
                    mean = float(hm.mean[i, j])
                    rows.append(
                        [
                            *hm.setting,
                            hm.distance,
                            s,
                            k,
                            None if math.isnan(mean) else mean,
                            int(hm.count[i, j]),
                        ]
                    )
    page.add(
        page.csv(
            "heat_maps.csv", ["strategy", "norm", "attack_budget", "distance", "s", "k", "mean", "targets"],
            rows,
        )
    )


def _monotonicity(page: _Page, a: Analysis) -> None:
    page.add("<h3>Q2: cases where attacking one more frame deviated less</h3>")
    unit = distance_unit(a.distance)
    for m in a.monotonicity:
        tol = f"{m.tolerance:g} {unit}"
        page.add(
            f"<p>{html.escape(setting_label(m.setting))}: a pair counts when Test(s,k+1) is below "
            f"Test(s,k) by more than {html.escape(tol)} (the {html.escape(a.distance)} distance; "
            f"smaller differences are float noise or a sub-pixel change, not a track that deviated "
            f"less); {m.ties} of {m.pairs} pairs were equal within {html.escape(tol)}. Values in "
            f"{unit}, largest drop first.</p>"
        )
    header = ["setting", "target", "s", "k", f"Test(s,k) {a.distance}", f"Test(s,k+1) {a.distance}", "drop"]
    ordered = sorted(((m, c) for m in a.monotonicity for c in m.cases),
                     key=lambda mc: (mc[1].value_k_plus_1 - mc[1].value_k, mc[1].target, mc[1].s, mc[1].k))
    rows = [
        [setting_label(m.setting), c.target, c.s, c.k, f"{c.value_k:.1f}", f"{c.value_k_plus_1:.1f}",
         f"{c.value_k - c.value_k_plus_1:.1f}"]
        for m, c in ordered
    ]
    page.add(_table(header, rows))
    grid_rows = [
        [setting_label(m.setting), s, k, f"{va:.1f}", f"{vb:.1f}", f"{va - vb:.1f}"]
        for m in a.monotonicity for s, k, va, vb in m.grid_less
    ]
    page.add(
        "<p>On the means over targets (same rule):</p>"
        + _table(["setting", "s", "k", "mean Test(s,k)", "mean Test(s,k+1)", "drop"], grid_rows)
    )
    csv_rows = [
        [*m.setting, c.target, c.s, c.k, c.distance, c.value_k, c.value_k_plus_1]
        for m in a.monotonicity
        for c in m.cases
    ]
    page.add(
        page.csv(
            "monotonicity.csv",
            ["strategy", "norm", "attack_budget", "target", "s", "k", "distance", "value_k",
             "value_k_plus_1"],
            csv_rows,
        )
    )


def _coverage(page: _Page, a: Analysis, records: Sequence[RunRecord]) -> None:
    if not a.coverage:
        return
    page.add("<h2>Coverage of the generated tests</h2>")
    page.add(
        "<p>Fraction of the coverage criterion's conditions that a run's perturbed windows cover, over "
        "the runs that perturbed at least one window (a run where the strategy found nothing to attack, "
        "or the search found no perturbation within the budget, has no coverage).</p>"
    )
    rows = [
        [setting_label(c.setting), c.runs, _pct(c.mean), _pct(c.minimum), _pct(c.maximum)] for c in a.coverage
    ]
    page.add(_table(["setting", "runs", "mean", "min", "max"], rows))
    values = [r.coverage for r in records if r.ok and r.coverage is not None]
    page.add(page.figure("coverage.png", plots.coverage_png(values), "coverage reached per run"))
    page.add(
        page.csv(
            "coverage.csv",
            ["strategy", "norm", "attack_budget", "runs", "mean", "min", "max"],
            [[*c.setting, c.runs, c.mean, c.minimum, c.maximum] for c in a.coverage],
        )
    )


def _tracks(
    page: _Page,
    a: Analysis,
    records: Sequence[RunRecord],
    frames: FrameSource | None,
    tests: Sequence[tuple[int, int]],
) -> None:
    page.add(
        "<h2>Tracks per target</h2><p>Original track in green (square: first step), attacked tracks "
        "in red (cross: last step).</p>"
    )
    chosen = set(tests)
    for target in a.targets:
        frame = frames(target) if frames is not None else None
        for setting in a.settings:
            mine = [
                r
                for r in records
                if r.ok
                and r.key.target == target
                and (r.key.strategy, r.key.norm, r.key.attack_budget) == setting
                and (not chosen or (r.key.s, r.key.k) in chosen)
            ]
            if not mine:
                continue
            original = mine[0].original
            attacked = [r.attacked for r in mine]
            labels = [f"Test({r.key.s},{r.key.k})" for r in mine]
            image, origin = (None, (0.0, 0.0))
            if frame is not None:
                image, origin = _crop(frame, [original, *attacked])
            png = plots.tracks_png(
                image,
                original,
                attacked,
                origin=origin,
                labels=labels,
                title=f"target {target}, {setting_label(setting)}, {len(mine)} attacked runs",
            )
            page.add(
                page.figure(
                    f"tracks_{_target_id(target)}_{_setting_slug(setting)}.png",
                    png,
                    f"target {target}, {setting_label(setting)}",
                )
            )


def _runs(page: _Page, records: Sequence[RunRecord]) -> None:
    header = [
        "target",
        "s",
        "k",
        "strategy",
        "norm",
        "attack_budget",
        "ok",
        *DISTANCES,
        "steps",
        "original_halt_step",
        "attacked_halt_step",
        "distance",
        "thresholds",
        "violated",
        "linf",
        "l2",
        "l0",
        "n_perturbed",
        "coverage",
        "wall_s",
        "error",
        "verdict",
    ]
    rows = []
    for r in sorted(records, key=lambda r: r.key):
        d = r.distances
        values = (
            [None] * 7
            if d is None
            else [d.sum, d.mean, d.max, d.count, d.steps, d.original_halt_step, d.attacked_halt_step]
        )
        rows.append(
            [
                r.key.target,
                r.key.s,
                r.key.k,
                r.key.strategy,
                r.key.norm,
                r.key.attack_budget,
                int(r.ok),
                *values,
                r.distance,
                " ".join(f"{t:g}" for t in r.thresholds),
                " ".join(str(int(v)) for v in r.violated),
                r.linf,
                r.l2,
                r.l0,
                r.n_perturbed,
                r.coverage,
                r.wall_s,
                r.error,
                " ".join(r.verdicts),
            ]
        )
    failures = [[r.key.label(), r.error] for r in records if not r.ok]
    page.add("<h2>Runs</h2>")
    if failures:
        page.add("<h3>Failed runs</h3>" + _table(["run", "error"], failures, text_columns=(0, 1)))
    page.add(page.csv("runs.csv", header, rows))
