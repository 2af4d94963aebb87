"""``wamival realise DIR``: how many of a window-model campaign's attacks some image realises.

For every successful ``miss`` run under L_inf in the campaign's store, the window attack is rerun, the
nearest image whose windows equal the perturbed ones is solved for within the same budget, and the plain
detector and tracker judge it (:func:`wamival.imagespace.realisable.realise_window_attack`). The rows go
to ``DIR/realisable.csv`` (or ``--out``); ``wamival report`` shows their counts in ``threats.html``.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import Any

from wamival.config import Config
from wamival.options import integer

__all__ = ["REALISABLE_CSV", "REALISABLE_COLUMNS", "register", "run"]

REALISABLE_CSV = "realisable.csv"
REALISABLE_COLUMNS = (
    "target",
    "s",
    "k",
    "norm",
    "attack_budget",
    "perturbed_windows",
    "changed_frames",
    "linf_levels",
    "realised",
    "same_verdict",
    "window_max_px",
    "image_max_px",
)


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "realise",
        help="which window-model attacks of a campaign some image realises",
        description="Rerun each L_inf miss attack of a window-model campaign, solve for the nearest image "
        "whose "
        "windows equal the perturbed ones within the same budget, and judge it with the plain "
        "detector and tracker; writes DIR/realisable.csv.",
    )
    parser.add_argument("dir", metavar="DIR", help="the window-model campaign's output directory")
    parser.add_argument("--out", metavar="CSV", default=None, help="output CSV (default: DIR/realisable.csv)")
    parser.add_argument(
        "--runs",
        type=integer(low=1),
        default=None,
        metavar="N",
        help="only the first N eligible runs (in the store's order)",
    )
    parser.add_argument("--force", action="store_true", help="replace the output CSV")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace, config: Config) -> int:
    import torch

    from wamival.campaign.campaign import CACHE_DIRNAME, load_campaign_models
    from wamival.campaign.store import STORE_FILENAME, load_store
    from wamival.imagespace.realisable import realise_window_attack
    from wamival.imagespace.worker import cache_threads
    from wamival.io import atomic_path
    from wamival.outputs import OutputPlan
    from wamival.scene.directory import open_scene
    from wamival.validate.adversary import Adversary
    from wamival.validate.replay import ReplayCache

    directory = Path(args.dir)
    store_path = directory / STORE_FILENAME
    if not store_path.exists():
        raise FileNotFoundError(f"no results store at {store_path}; give the --out directory of a campaign")
    out = Path(args.out) if args.out else directory / REALISABLE_CSV
    plan = OutputPlan("wamival realise", force=args.force, inputs=[store_path])
    plan.file(out)
    plan.check()
    with load_store(store_path) as store:
        records, stored = store.records(), store.config
    if any(r.extra.get("threat") == "image" for r in records):
        raise ValueError(f"{directory} is an image-space campaign: its attacks are frames already")
    run_config = Config.from_dict(stored["config"])
    campaign = stored["campaign"]
    threads = cache_threads(directory / CACHE_DIRNAME)
    if threads is not None:
        torch.set_num_threads(threads)
    cache = ReplayCache.load(directory / CACHE_DIRNAME, config=run_config)
    models = load_campaign_models(campaign.get("models"), run_config.cnn)
    scene = open_scene(campaign["scene"])
    eligible = [r for r in records if r.ok and r.key.strategy == "miss" and r.key.norm == "linf"]
    if args.runs is not None:
        eligible = eligible[: args.runs]
    rows = []
    for r in eligible:
        key = r.key
        result = realise_window_attack(
            cache,
            scene,
            key.target,
            key.s,
            key.k,
            adversary=Adversary(models, run_config, key.norm, key.attack_budget),
            config=run_config,
            thresholds=tuple(r.thresholds),
            distance=r.distance,
        )
        rows.append(
            [
                key.target,
                key.s,
                key.k,
                key.norm,
                key.attack_budget,
                result["perturbed_windows"],
                " ".join(str(f) for f in result["changed_frames"]),
                result["linf_levels"],
                int(result["realised"]),
                int(result["same_verdict"]),
                result["window"].distances.max,
                result["max_px"],
            ]
        )
        print(
            f"{key.label()}: realised {result['realised']}, same verdict {result['same_verdict']}",
            file=sys.stderr,
        )
    with atomic_path(out) as tmp, tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(REALISABLE_COLUMNS)
        writer.writerows(rows)
    plan.mark()
    realised = sum(row[8] for row in rows)
    same = sum(row[9] for row in rows)
    print(
        f"wrote {out}: {realised}/{len(rows)} window attacks realised bit for bit by an image, "
        f"{same}/{len(rows)} with the same verdict"
    )
    return 0
