"""The trackers side by side: which system under test absorbs the CNN's deficits better.

A campaign with ``trackers = ["paper", "multi"]`` writes one store per tracker (``DIR/paper``,
``DIR/multi``). Each gets its full report (:func:`wamival.report.html.write_report`) in
``REPORT/<tracker>/``; :func:`write_comparison` writes ``REPORT/index.html`` beside them: per attack
setting, the two trackers' violation fractions, Q1 (converged back) and Q2 (one more attacked frame
deviating less), their heat maps next to each other, and for the multi-target tracker what the attacks
did to identities (target switches, other tracks damaged; :func:`wamival.validate.test.multi_damage`).
"""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence
from pathlib import Path

from wamival.io import atomic_path
from wamival.report.answers import setting_label
from wamival.validate.analysis import Analysis, Setting, setting_of
from wamival.validate.records import RunRecord

__all__ = ["identity_summary", "write_comparison"]

_STYLE = """
body { font-family: sans-serif; margin: 2em; max-width: 90em; }
table { border-collapse: collapse; margin: 1em 0; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th { background: #eee; } td.text { text-align: left; }
.pair { display: flex; gap: 1em; } .pair figure { margin: 0; } .pair img { max-width: 44em; }
"""


def _pct(num: int, den: int) -> str:
    return "-" if den == 0 else f"{num}/{den} ({100 * num / den:.0f} %)"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f'<td class="text">{html.escape(c)}</td>' if i == 0 else f"<td>{html.escape(c)}</td>"
                         for i, c in enumerate(row)) + "</tr>"
        for row in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def identity_summary(records: Sequence[RunRecord]) -> dict[Setting, dict[str, float]]:
    """Per setting, over the multi-target tracker's successful runs: how many switched the target's
    identity, the mean number of switches, how many damaged another track, and the worst displacement."""
    out: dict[Setting, dict[str, float]] = {}
    for r in records:
        multi = r.extra.get("multi") if r.ok else None
        if not multi:
            continue
        row = out.setdefault(setting_of(r.key), {"runs": 0, "switched": 0, "switches": 0, "damaged_runs": 0,
                                                 "damaged": 0, "others": 0, "other_max_px": 0.0})
        row["runs"] += 1
        row["switched"] += multi["target_switches"] > 0
        row["switches"] += multi["target_switches"]
        row["damaged_runs"] += multi["other_damaged"] > 0
        row["damaged"] += multi["other_damaged"]
        row["others"] += multi["other_tracks"]
        row["other_max_px"] = max(row["other_max_px"], float(multi["other_max_px"]))
    return out


def write_comparison(
    reports: Mapping[str, tuple[Sequence[RunRecord], Analysis]], out_dir: str | Path,
) -> Path:
    """Write ``out_dir/index.html`` comparing the trackers whose reports are in ``out_dir/<tracker>/``.

    Parameters
    ----------
    reports : mapping of tracker name to (records, analysis)
        Each tracker's runs and their :func:`~wamival.validate.analysis.analyse`.
    out_dir : path
        The report directory holding one sub-directory per tracker (written before).
    """
    from wamival.report.html import _setting_slug

    out = Path(out_dir)
    names = list(reports)
    settings = sorted({st for _, a in reports.values() for st in a.settings})
    parts = [f"<h1>wamival: the trackers side by side ({', '.join(names)})</h1>",
             "<p>The same campaign grid (targets, Test(s, k), attacks) on each tracker over the same clean "
             "detector run. Full reports: " + ", ".join(f'<a href="{n}/index.html">{n}</a>' for n in names)
             + ".</p>"]

    rows = []
    for st in settings:
        for name in names:
            for v in reports[name][1].violations:
                if v.setting == st:
                    rows.append([setting_label(st), name, f"{v.distance} > {v.threshold:g}",
                                 _pct(v.violated, v.cases), f"{100 * v.low:.0f}-{100 * v.high:.0f} %"])
    parts += ["<h2>Violations</h2>", _table(["setting", "tracker", "verdict", "violated", "interval"], rows)]

    rows = []
    for st in settings:
        row = [setting_label(st)]
        for name in names:
            q1 = next((c for c in reports[name][1].convergence if c.setting == st), None)
            q2 = next((m for m in reports[name][1].monotonicity if m.setting == st), None)
            row += ["-" if q1 is None else _pct(q1.deviated, q1.runs),
                    "-" if q1 is None else _pct(q1.converged, q1.judged),
                    "-" if q2 is None else _pct(q2.less, q2.pairs)]
        rows.append(row)
    header = ["setting"]
    for name in names:
        header += [f"{name}: deviated", f"{name}: Q1 converged back", f"{name}: Q2 k+1 deviates less"]
    parts += ["<h2>Q1 and Q2</h2>",
              "<p>Q1: of the attacked tracks that deviated and had steps left, how many converged back (the "
              "tracker absorbed the deficit). Q2: of the pairs Test(s, k), Test(s, k+1), how many deviated "
              "less with one more attacked frame.</p>", _table(header, rows)]

    for name in names:
        ids = identity_summary(reports[name][0])
        if not ids:
            continue
        rows = [[setting_label(st), str(int(v["runs"])), _pct(int(v["switched"]), int(v["runs"])),
                 f"{v['switches'] / v['runs']:.2f}", _pct(int(v["damaged_runs"]), int(v["runs"])),
                 _pct(int(v["damaged"]), int(v["others"])), f"{v['other_max_px']:.1f}"]
                for st, v in sorted(ids.items())]
        parts += [f"<h2>Identities under attack ({name} tracker)</h2>",
                  "<p>Target switches: changes of the track id on the target's clean path after the first "
                  "attacked frame. Other tracks: the confirmed tracks alive before the attack, damaged when "
                  "missing or farther than the same-location distance from their clean position.</p>",
                  _table(["setting", "runs", "runs with a target switch", "switches per run",
                          "runs damaging other tracks", "other tracks damaged", "largest displacement px"],
                         rows)]

    parts.append("<h2>Heat maps (mean distance per Test(s, k))</h2>")
    for st in settings:
        figures = []
        for name in names:
            png = out / name / f"heat_{_setting_slug(st)}.png"
            if png.is_file():
                src = html.escape(f"{name}/{png.name}")
                figures.append(f'<figure><img src="{src}" alt="{html.escape(name)}">'
                               f"<figcaption>{html.escape(name)}</figcaption></figure>")
        if figures:
            parts += [f"<h3>{html.escape(setting_label(st))}</h3>", '<div class="pair">' + "".join(figures)
                      + "</div>"]
    page = (f"<!doctype html><html><head><meta charset=\"utf-8\"><title>wamival trackers side by side"
            f"</title><style>{_STYLE}</style></head><body>{''.join(parts)}</body></html>")
    index = out / "index.html"
    with atomic_path(index) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return index
