"""The report's certified-verdicts section: violated / certified / unknown fractions and window radii.

Shown only for a campaign run with ``certify = true`` (its runs carry verdicts). Per setting and
threshold E: the fraction of runs violated (an attack found), certified (proved: no perturbation within
the budget can push the track past E) and unknown, and the decided fraction; the same per (s, k) cell;
and per window the attack targeted, its certified radius (grey levels within which its goal is proved
unreachable) beside the smallest attack radius found on it: the gap between the two is what is still
unknown about that window. Writes ``verdicts.csv`` and ``certified_windows.csv``.
"""

from __future__ import annotations

import html
from collections import defaultdict
from collections.abc import Callable, Sequence
from typing import Any

from wamival.validate.records import VERDICTS, RunRecord

__all__ = ["certified_section", "verdict_fractions"]

CsvWriter = Callable[[str, Sequence[str], Sequence[Sequence[Any]]], str]


def verdict_fractions(records: Sequence[RunRecord]) -> dict[tuple[Any, ...], dict[str, int]]:
    """Counts of each verdict per (strategy, norm, attack budget, E, s, k) over the certified runs."""
    counts: dict[tuple[Any, ...], dict[str, int]] = defaultdict(lambda: dict.fromkeys(VERDICTS, 0))
    for r in records:
        k = r.key
        for threshold, verdict in zip(r.thresholds, r.verdicts, strict=False):
            counts[(k.strategy, k.norm, k.attack_budget, threshold, k.s, k.k)][verdict] += 1
    return dict(counts)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _pct(part: int, total: int) -> str:
    return f"{100 * part / total:.0f} %" if total else "-"


def certified_section(records: Sequence[RunRecord], csv: CsvWriter) -> str:
    """The section's HTML (empty when no run carries verdicts); ``csv(name, header, rows)`` writes a
    table beside the page and returns its link."""
    records = [r for r in records if r.ok and r.verdicts]
    if not records:
        return ""
    cells = verdict_fractions(records)
    by_setting: dict[tuple[Any, ...], dict[str, int]] = defaultdict(lambda: dict.fromkeys(VERDICTS, 0))
    for key, count in cells.items():
        for v, n in count.items():
            by_setting[key[:4]][v] += n
    parts = ["<h2>Certified verdicts</h2>",
             "<p>Each run is <b>violated</b> (the attack found pushed the track past E), <b>certified</b> "
             "(sound bounds on the CNNs over the whole budget, lifted to every tracker path the attacker "
             "can cause on the attacked frames, keep the distance at or below E) or <b>unknown</b>.</p>"]
    rows = []
    for (strategy, norm, budget, threshold), count in sorted(by_setting.items()):
        total = sum(count.values())
        decided = count["violated"] + count["certified"]
        rows.append([f"{strategy} {norm} budget {budget:g}", f"{threshold:g}", total,
                     *(_pct(count[v], total) for v in VERDICTS), _pct(decided, total)])
    parts.append(_table(["setting", "E", "runs", *VERDICTS, "decided"], rows))
    for (strategy, norm, budget, threshold), _ in sorted(by_setting.items()):
        mine = {key[4:]: c for key, c in cells.items() if key[:4] == (strategy, norm, budget, threshold)}
        ss = sorted({s for s, _ in mine})
        ks = sorted({k for _, k in mine})
        grid = []
        for s in ss:
            row: list[Any] = [s]
            for k in ks:
                c = mine.get((s, k))
                row.append("" if c is None else " / ".join(str(c[v]) for v in VERDICTS))
            grid.append(row)
        parts.append(f"<h3>Per Test(s, k): {html.escape(f'{strategy} {norm} budget {budget:g}')}, "
                     f"E = {threshold:g} (violated / certified / unknown runs)</h3>")
        parts.append(_table(["s \\ k", *ks], grid))
    parts.append(csv("verdicts.csv", ["strategy", "norm", "attack_budget", "threshold", "s", "k", *VERDICTS],
                     [[*key, *(c[v] for v in VERDICTS)] for key, c in sorted(cells.items())]))
    windows = _windows(records)
    if windows:
        parts.append("<h3>Windows attacked: certified radius and smallest attack radius found</h3>"
                     "<p>Radii in grey levels (L_inf; divide by 255 for the budget's units). Certified: "
                     "the goal is proved unreachable within that many levels (-1: the clean window does "
                     "not meet the property); attack: the smallest L_inf of an attack found on the "
                     "window (empty: none found).</p>")
        header = ["target", "frame", "net", "window", "goal", "certified_levels", "attack_levels"]
        parts.append(_table(header, windows[:60]))
        parts.append(csv("certified_windows.csv", header, windows))
    return "\n".join(parts)


def _windows(records: Sequence[RunRecord]) -> list[list[Any]]:
    seen: dict[tuple[Any, ...], list[Any]] = {}
    for r in records:
        for w in r.extra.get("certify", {}).get("windows", []):
            key = (r.key.target, w["frame"], w["net"], w["index"], w["goal"])
            attack = None if w.get("attack_linf") is None else round(255 * float(w["attack_linf"]))
            row = seen.setdefault(key, [*key, w.get("certified_levels"), attack])
            if row[6] is None or (attack is not None and attack < row[6]):
                row[6] = attack
    return [seen[k] for k in sorted(seen)]
