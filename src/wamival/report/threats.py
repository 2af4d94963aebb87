"""The two threat models side by side: window perturbations against frame-pixel perturbations.

``wamival report IMAGE_DIR [--window WINDOW_DIR]`` writes, beside the image-space campaign's own
report, ``threats.html``: per setting of each store the violation fraction, Q1 and Q2; for the settings
paired at the same budget (a window budget epsilon_0 in ``/255`` units against an image budget of
``255 * epsilon_0`` grey levels, same norm) the runs of the same (target, s, k) cell against each other;
the pixel budget the violating attacks used (grey levels); what the attacked frames did to the frames
after them; and ``threats_frame.png``, an attacked frame beside the clean one with the perturbation
magnified.
"""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from wamival.io import atomic_path
from wamival.report.answers import q1_sentence, q2_sentence, setting_label
from wamival.report.compare import _pct, _table
from wamival.validate.analysis import Analysis, analyse, setting_of
from wamival.validate.records import RunRecord

__all__ = [
    "FRAME_FIGURE",
    "THREATS_PAGE",
    "budget_used",
    "frame_figure",
    "paired_settings",
    "write_threat_comparison",
]

THREATS_PAGE = "threats.html"
FRAME_FIGURE = "threats_frame.png"

_STYLE = """
body { font-family: sans-serif; margin: 2em; max-width: 90em; }
table { border-collapse: collapse; margin: 1em 0; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th { background: #eee; } td.text { text-align: left; }
"""


def budget_used(record: RunRecord) -> float | None:
    """The L_inf perturbation a run used, in grey levels (None when nothing was perturbed)."""
    pixels = record.extra.get("pixels")
    if pixels is not None:
        return float(pixels["linf_levels"]) if record.n_perturbed else None
    return None if record.linf is None else float(record.linf) * 255.0


def paired_settings(window: Analysis, image: Analysis) -> list[tuple[tuple, tuple]]:
    """(window setting, image setting) pairs of one strategy and norm at the same budget: ``255 *
    epsilon_0`` within half a grey level of the image budget."""
    return [
        (w, i)
        for w in window.settings
        for i in image.settings
        if w[0] == i[0] and w[1] == i[1] and abs(255.0 * w[2] - i[2]) <= 0.5
    ]


def frame_figure(
    records: Sequence[RunRecord], scene_dir: str | Path, path: str | Path, *, margin: int = 24, zoom: int = 3
) -> RunRecord | None:
    """Write a PNG of the attacked frame of the run that deviated most, beside its clean frame, and the
    change magnified (mid-grey = unchanged; the largest change is black or white). Returns that run."""
    import cv2

    runs = [r for r in records if r.ok and r.extra.get("attacked_frames") and r.extra.get("attack_dir")]
    if not runs:
        return None
    best = max(runs, key=lambda r: r.distances.max if r.distances else 0.0)
    frame = int(best.extra["attacked_frames"][0])
    name = f"frames/frame{frame:06d}.png"
    clean = cv2.imread(str(Path(scene_dir) / name), cv2.IMREAD_UNCHANGED)
    attacked = cv2.imread(str(Path(best.extra["attack_dir"]) / name), cv2.IMREAD_UNCHANGED)
    if clean is None or attacked is None or clean.shape != attacked.shape:
        return None
    change = attacked.astype(np.int32) - clean.astype(np.int32)
    rows, cols = np.nonzero(change)
    h, w = clean.shape
    y0, y1 = max(int(rows.min()) - margin, 0), min(int(rows.max()) + margin + 1, h)
    x0, x1 = max(int(cols.min()) - margin, 0), min(int(cols.max()) + margin + 1, w)
    gain = 127.0 / max(int(np.abs(change).max()), 1)
    magnified = np.clip(128 + change[y0:y1, x0:x1] * gain, 0, 255).astype(np.uint8)
    panels = [clean[y0:y1, x0:x1], attacked[y0:y1, x0:x1], magnified]
    big = [cv2.resize(p, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST) for p in panels]
    gap = np.full((big[0].shape[0], 6), 255, np.uint8)
    strip = np.hstack([big[0], gap, big[1], gap, big[2]])
    caption = np.full((28, strip.shape[1]), 255, np.uint8)
    labels = ("clean", "attacked", f"change x{gain:.1f}")
    for i, text in enumerate(labels):
        cv2.putText(caption, text, (i * (big[0].shape[1] + 6) + 4, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, 0, 1)
    ok, encoded = cv2.imencode(".png", np.vstack([caption, strip]))
    if not ok:
        raise OSError(f"could not encode {path} as PNG")
    with atomic_path(path) as tmp:
        tmp.write_bytes(encoded.tobytes())
    return best


def _settings_rows(label: str, analysis: Analysis) -> list[list[str]]:
    rows = []
    for st in analysis.settings:
        v = next((x for x in analysis.violations if x.setting == st), None)
        q1 = next((c for c in analysis.convergence if c.setting == st), None)
        q2 = next((m for m in analysis.monotonicity if m.setting == st), None)
        rows.append(
            [
                label,
                setting_label(st),
                "-" if v is None else f"{v.distance} > {v.threshold:g}",
                "-" if v is None else _pct(v.violated, v.cases),
                "-" if v is None else f"{100 * v.low:.0f}-{100 * v.high:.0f} %",
                "-" if q1 is None else _pct(q1.converged, q1.judged),
                "-" if q2 is None else _pct(q2.less, q2.pairs),
            ]
        )
    return rows


def _answers(label: str, analysis: Analysis) -> list[str]:
    out = []
    for c in analysis.convergence:
        out.append(
            f"<p><b>{html.escape(label)}, {html.escape(setting_label(c.setting))}</b>: Q1: "
            f"{html.escape(q1_sentence(c))}</p>"
        )
    for m in analysis.monotonicity:
        out.append(
            f"<p><b>{html.escape(label)}, {html.escape(setting_label(m.setting))}</b>: Q2: "
            f"{html.escape(q2_sentence(m))}</p>"
        )
    return out


def _budget_text(values: list[float]) -> str:
    if not values:
        return "-"
    return f"median {np.median(values):.1f}, max {max(values):.1f} ({len(values)} runs)"


def write_threat_comparison(
    image: Sequence[RunRecord],
    window: Sequence[RunRecord] | None,
    out_dir: str | Path,
    *,
    scene_dir: str | Path | None,
    realisable: Sequence[Mapping[str, str]] | None = None,
) -> Path:
    """Write ``out_dir/threats.html`` (and the frame figure); see the module notes. ``realisable``: the
    rows of a window campaign's ``realisable.csv`` (``wamival realise``), when there is one."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    a_image = analyse(image)
    a_window = analyse(window) if window else None
    parts = [
        "<h1>wamival: the threat models side by side</h1>",
        "<p><b>window</b>: the paper's threat model, each CNN input window perturbed on its own "
        "(budget epsilon_0 in /255 units). <b>image</b>: the attacker writes the pixels of the attacked "
        "frames (budget in grey levels), the plain detector reruns on them, and every attack is written "
        "as a scene directory that <code>wamival detect</code> + <code>wamival track</code> reproduce.</p>",
    ]
    rows = _settings_rows("image", a_image) + ([] if a_window is None else _settings_rows("window", a_window))
    parts += [
        "<h2>Violations, Q1 and Q2</h2>",
        _table(
            [
                "threat",
                "setting",
                "verdict",
                "violated",
                "interval",
                "Q1 converged back",
                "Q2 k+1 deviates less",
            ],
            rows,
        ),
    ]
    parts += _answers("image", a_image) + ([] if a_window is None else _answers("window", a_window))
    if a_window is not None:
        rows = []
        by_cell = {}
        for r in window:
            if r.ok:
                by_cell[(setting_of(r.key), r.key.target, r.key.s, r.key.k)] = r
        for w_st, i_st in paired_settings(a_window, a_image):
            both = only_w = only_i = neither = 0
            for r in image:
                other = by_cell.get((w_st, r.key.target, r.key.s, r.key.k))
                if not r.ok or other is None:
                    continue
                vi, vw = r.violated[0], other.violated[0]
                both += vi and vw
                only_w += vw and not vi
                only_i += vi and not vw
                neither += not (vi or vw)
            rows.append(
                [
                    f"{setting_label(w_st)} / {setting_label(i_st)}",
                    str(both),
                    str(only_w),
                    str(only_i),
                    str(neither),
                ]
            )
        parts += [
            "<h2>The same (target, s, k) under both threat models</h2>",
            "<p>Settings paired at the same budget (255 epsilon_0 grey levels); the first threshold's "
            "verdict.</p>",
            _table(["window / image setting", "both violated", "window only", "image only", "neither"], rows)
            if rows
            else "<p>No setting of the two stores has the same norm and budget.</p>",
        ]
    if realisable:
        n = len(realisable)
        done = sum(int(row["realised"]) for row in realisable)
        same = sum(int(row["same_verdict"]) for row in realisable)
        parts += ["<h2>Can the window model's attacks be realised by an image?</h2>",
                  "<p>For each window attack (<code>wamival realise</code>): the nearest image whose windows "
                  "equal the perturbed ones, in the same budget, judged by the plain detector and tracker. "
                  f"Realised bit for bit: {_pct(done, n)}; same verdict: {_pct(same, n)}.</p>"]
    used_image = [
        b for r in image if r.ok and r.violated and r.violated[0] and (b := budget_used(r)) is not None
    ]
    used_window = (
        []
        if not window
        else [
            b for r in window if r.ok and r.violated and r.violated[0] and (b := budget_used(r)) is not None
        ]
    )
    parts += [
        "<h2>Pixel budget the violating attacks used (L_inf, grey levels)</h2>",
        _table(
            ["threat", "L_inf used by violating runs"],
            [["image", _budget_text(used_image)]]
            + ([] if window is None else [["window", _budget_text(used_window)]]),
        ),
    ]
    later = [r for r in image if r.ok and r.extra.get("later_frames")]
    changed = sum(any(f["detections_changed"] for f in r.extra["later_frames"]) for r in later)
    parts += [
        "<h2>What an attacked frame does to the frames after it</h2>",
        f"<p>An attacked frame stays in the background median and the previous-frame channels of the next "
        f"frames. In {_pct(changed, len(later))} of the image-space runs that changed pixels, the "
        "detections of some later, unattacked frame differ from the clean run's (the detector was rerun "
        "on them; the attacked track includes it).</p>",
    ]
    if scene_dir is not None:
        best = frame_figure(image, scene_dir, out / FRAME_FIGURE)
        if best is not None:
            parts += [
                "<h2>An attacked frame</h2>",
                f"<p>{html.escape(best.key.label())}, frame {best.extra['attacked_frames'][0]} "
                f"(max track distance {best.distances.max:.1f} px); attack directory "
                f"<code>{html.escape(str(best.extra['attack_dir']))}</code>.</p>",
                f'<img src="{FRAME_FIGURE}" alt="clean, attacked and magnified change">',
            ]
    page = out / THREATS_PAGE
    with atomic_path(page) as tmp:
        tmp.write_text(
            "<!doctype html><html><head><meta charset='utf-8'><title>threat models</title>"
            f"<style>{_STYLE}</style></head><body>{''.join(parts)}</body></html>",
            encoding="utf-8",
        )
    return page
