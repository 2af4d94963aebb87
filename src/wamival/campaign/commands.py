"""``wamival campaign CONFIG --out DIR``: run a reliability-validation campaign into DIR/results.sqlite."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

from wamival.config import Config

__all__ = ["default_workers", "register", "run"]


def register(subparsers: Any) -> None:
    """Add ``campaign`` to the ``wamival`` command."""
    parser = subparsers.add_parser(
        "campaign", help="run a reliability-validation campaign (Test(s, k) over targets and attacks)",
        description="Check the campaign file against its scene and models, run the detector once over the "
                    "scene into DIR/cache, then every Test(s, k) of the grid by replay, writing each run to "
                    "DIR/results.sqlite as it finishes. Write the report with `wamival report DIR`.",
    )
    parser.add_argument("campaign", metavar="CONFIG", help="the campaign TOML file")
    parser.add_argument("--out", metavar="DIR", required=True, help="output directory (store and cache)")
    parser.add_argument("--executor", choices=("local", "ray"), default="local",
                        help="local processes (default) or Ray (the ray extra)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes / Ray CPUs (default: the CPU count, at most 8)")
    parser.add_argument("--ray-address", metavar="ADDR", default=None,
                        help="address of a running Ray cluster (with --executor ray)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the campaign in DIR, skipping the runs already in its store")
    parser.add_argument("--retry-failed", action="store_true", help="with --resume, rerun the failed runs")
    parser.set_defaults(func=run)


def default_workers() -> int:
    return max(1, min(os.cpu_count() or 1, 8))


def run(args: argparse.Namespace, config: Config) -> int:
    from wamival.campaign.campaign import (
        CACHE_DIRNAME,
        describe,
        prepare_campaign,
        run_campaign,
        tracker_runs,
    )
    from wamival.campaign.campaign_config import CampaignConfig
    from wamival.campaign.executors import make_executor

    workers = default_workers() if args.workers is None else args.workers
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    if args.ray_address is not None and args.executor != "ray":
        raise ValueError("--ray-address needs --executor ray")
    executor = make_executor(args.executor, workers=workers, ray_address=args.ray_address)
    if args.retry_failed and not args.resume:
        raise ValueError("--retry-failed continues a campaign: add --resume")
    campaign = CampaignConfig.from_toml(args.campaign, defaults=config.validate)
    start = time.perf_counter()
    runs = tracker_runs(campaign, config=config, out=args.out)
    shared = Path(args.out) / CACHE_DIRNAME if len(runs) > 1 else None
    # every check (and every store's --resume check) before any work
    prepared = [prepare_campaign(c, config=cfg, out=out, resume=args.resume, cache_dir=shared)
                for c, cfg, out in runs]
    for p in prepared:
        tracker = p.config.track.tracker
        print(f"campaign ({tracker} tracker): {describe(p)}")
        result = run_campaign(p, executor=executor, retry_failed=args.retry_failed)
        s = result.summary
        print(f"campaign ({tracker} tracker): {s.done} runs done ({s.failed} failed), {s.skipped} already in "
              f"the store, of {result.total}; clean run {result.cache_s:.1f} s, runs {result.runs_s:.1f} s")
        print(f"campaign ({tracker} tracker): results in {Path(result.store_path).resolve()}")
    print(f"campaign: total {time.perf_counter() - start:.1f} s; write the report with "
          f"`wamival report {args.out}`")
    return 0
