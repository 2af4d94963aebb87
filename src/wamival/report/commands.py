"""``wamival report DIR``: the HTML report (with PNG and CSV files) of a campaign's results store."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from wamival.config import Config
from wamival.options import number

__all__ = ["frame_source", "register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "report",
        help="write the HTML report of a campaign",
        description="Read the results store of a campaign (DIR/results.sqlite) and write a self-contained "
        "HTML page with its figures (PNG) and tables (CSV).",
    )
    parser.add_argument("dir", metavar="DIR", help="the campaign's output directory (or its results.sqlite)")
    parser.add_argument("--out", metavar="REPORT_DIR", help="report directory (default: DIR/report)")
    parser.add_argument("--force", action="store_true",
                        help="replace REPORT_DIR if an earlier `wamival report` wrote it")
    parser.add_argument(
        "--confidence", type=number(low=0, high=1, low_open=True, high_open=True),
        help="confidence of the intervals (default validate.confidence)"
    )
    parser.add_argument(
        "--interval",
        choices=("wilson", "clopper-pearson"),
        help="binomial interval (default validate.interval)",
    )
    parser.add_argument(
        "--q2-tolerance", type=number(low=0), default=None, metavar="X",
        help="Q2 counts Test(s,k+1) as deviating less only when below Test(s,k) by more than X (px; "
        "steps for the count distance; default 0.5)",
    )
    parser.add_argument(
        "--window", metavar="WINDOW_DIR", default=None,
        help="with an image-space campaign (threat = \"image\"): the window-model campaign of the same grid "
        "to compare it with in REPORT_DIR/threats.html",
    )
    parser.set_defaults(func=run)


def _campaign_section(config: Any) -> Mapping[str, Any]:
    if isinstance(config, Mapping):
        inner = config.get("campaign")
        return inner if isinstance(inner, Mapping) else config
    return {}


def frame_source(config: Any, records: list) -> Any:
    """``target -> frame image`` from the campaign's scene directory (``frames/frame%06d.png``), or None."""
    campaign = _campaign_section(config)
    scene = campaign.get("scene")
    if not scene or not (Path(scene) / "frames").is_dir():
        return None
    default_start = campaign.get("start_frame") or 1
    starts = {}
    for r in records:
        starts.setdefault(r.key.target, int(r.extra.get("start_frame", default_start)))

    def frame(target: int) -> Any:
        import cv2

        path = Path(scene) / "frames" / f"frame{starts.get(target, default_start):06d}.png"
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None
        return image

    return frame


def _window_records(window: str | None) -> list | None:
    """The runs of the window-model campaign named by ``--window`` (its DIR or its results.sqlite)."""
    from wamival.campaign.store import STORE_FILENAME, load_store

    if window is None:
        return None
    path = Path(window)
    path = path if path.is_file() else path / STORE_FILENAME
    if not path.exists():
        raise FileNotFoundError(f"--window: no results store at {path}; give the --out directory of the "
                                "window-model campaign")
    with load_store(path) as store:
        records = store.records()
    if any(r.extra.get("threat") == "image" for r in records):
        raise ValueError(f"--window {window} is an image-space campaign; give the window-model one")
    return records


def _realisable_rows(window: str | None) -> list | None:
    """The rows of ``wamival realise``'s CSV in the window campaign's directory, when it wrote one."""
    import csv

    from wamival.imagespace.commands import REALISABLE_CSV

    path = None if window is None else Path(window) / REALISABLE_CSV
    if path is None or not path.is_file():
        return None
    with path.open(encoding="utf-8", newline="") as fh:
        return list(csv.DictReader(fh))


def run(args: argparse.Namespace, config: Config) -> int:
    from wamival.campaign.campaign_config import TRACKERS
    from wamival.campaign.store import STORE_FILENAME, load_store
    from wamival.outputs import OutputPlan
    from wamival.report.html import write_report
    from wamival.validate.analysis import Q2_TOLERANCE, analyse

    target = Path(args.dir)
    store_path = target if target.is_file() else target / STORE_FILENAME
    per_tracker = {t: target / t / STORE_FILENAME for t in TRACKERS if (target / t / STORE_FILENAME).exists()}
    if not store_path.exists() and not per_tracker:
        raise FileNotFoundError(f"no results store at {store_path}; give the --out directory of a campaign")
    out = Path(args.out) if args.out else (store_path.parent if store_path.exists() else target) / "report"
    plan = OutputPlan("wamival report", force=args.force, inputs=[store_path, *per_tracker.values()])
    plan.directory(out)
    plan.check()
    confidence = config.validate.confidence if args.confidence is None else args.confidence
    if not 0 < confidence < 1:
        raise ValueError(f"--confidence must be in (0, 1), got {confidence}")
    method = args.interval or config.validate.interval
    tolerance = Q2_TOLERANCE if args.q2_tolerance is None else args.q2_tolerance
    if not tolerance >= 0 or tolerance == float("inf"):
        raise ValueError(f"--q2-tolerance must be a finite number >= 0 (px), got {tolerance}")
    stores = {"": store_path} if store_path.exists() else per_tracker
    written = {}
    for tracker, path in stores.items():
        with load_store(path) as store:
            records = store.records()
            campaign_config = store.config
        if not records:
            raise ValueError(f"the store {path} has no runs yet; run (or resume) the campaign first")
        analysis = analyse(records, confidence=confidence, method=method, q2_tolerance=tolerance)
        sections = _search_sections(path.parent, records)
        index = write_report(
            records,
            out / tracker if tracker else out,
            analysis=analysis,
            config=campaign_config,
            frames=frame_source(campaign_config, records),
            tests=config.validate.report_tests,
            confidence=confidence,
            method=method,
            title="wamival reliability report" + (f" ({tracker} tracker)" if tracker else ""),
            sections=sections,
        )
        written[tracker] = (records, analysis)
        window = getattr(args, "window", None)  # callers that build their own namespace (the demo) omit it
        if any(r.extra.get("threat") == "image" for r in records) or window:
            from wamival.report.threats import write_threat_comparison

            page = write_threat_comparison(records, _window_records(window),
                                           out / tracker if tracker else out,
                                           scene_dir=_campaign_section(campaign_config).get("scene"),
                                           realisable=_realisable_rows(window))
            print(f"threat models: {page.resolve()}")
    if "" not in written:
        from wamival.report.compare import write_comparison

        index = write_comparison(written, out)
    plan.mark()
    print(f"report: {index.resolve()}")
    return 0


def _search_sections(campaign_dir: Path, records: list) -> list:
    """The schedule search's section when the campaign ran in ``mode = "search"`` (its ``search`` folder)."""
    from wamival.search.campaign import SEARCH_DIRNAME
    from wamival.search.compare import compare, read_documents

    directory = campaign_dir / SEARCH_DIRNAME
    docs = read_documents(directory) if directory.is_dir() else []
    if not docs:
        return []
    from wamival.report.search_section import search_section

    return [search_section(compare(records, docs), method=str(docs[0].get("method", "")))]
