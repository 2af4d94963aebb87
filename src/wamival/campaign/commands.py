"""``wamival campaign CONFIG --out DIR``: run a reliability-validation campaign into DIR/results.sqlite."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from wamival.config import Config
from wamival.options import cpu_count
from wamival.options import workers as workers_option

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
    parser.add_argument("--workers", type=workers_option, default=None,
                        help="worker processes / Ray CPUs, at most the CPU count (default: the CPU count, "
                             f"at most 8); each holds PyTorch, the models and the cache: about "
                             f"{WORKER_MEMORY_MB} MB")
    parser.add_argument("--ray-address", metavar="ADDR", default=None,
                        help="address of a running Ray cluster (with --executor ray)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the campaign in DIR, skipping the runs already in its store")
    parser.add_argument("--retry-failed", action="store_true", help="with --resume, rerun the failed runs")
    parser.set_defaults(func=run)


#: Resident memory of one campaign worker process (PyTorch, both networks, the replay cache of a
#: default-preset scene), measured as the peak RSS the workers report; the campaign prints the figure
#: of each run too.
WORKER_MEMORY_MB = 500


def default_workers() -> int:
    return max(1, min(cpu_count(), 8))


def failure_summary(store_path: Path, limit: int = 3) -> tuple[int, list[str]]:
    """The number of failed runs in a store, and lines naming them: how many per error, a few keys."""
    from wamival.campaign.store import load_store

    with load_store(store_path) as store:
        failed = [r for r in store.records() if not r.ok]
    by_error: dict[str, list[str]] = {}
    for r in failed:
        by_error.setdefault((r.error or "unknown error").splitlines()[0][:160], []).append(r.key.label())
    return len(failed), [f"  {len(keys)} x {error} (e.g. {', '.join(keys[:limit])})"
                         for error, keys in sorted(by_error.items(), key=lambda kv: -len(kv[1]))]


def run(args: argparse.Namespace, config: Config) -> int:
    from wamival.campaign.campaign import (
        CACHE_DIRNAME,
        describe,
        pending_runs,
        prepare_campaign,
        run_campaign,
        tracker_runs,
    )
    from wamival.campaign.executors import check_ray_address, make_executor

    workers = default_workers() if args.workers is None else args.workers
    if args.ray_address is not None and args.executor != "ray":
        raise ValueError("--ray-address needs --executor ray")
    executor = make_executor(args.executor, workers=workers, ray_address=args.ray_address)
    if args.retry_failed and not args.resume:
        raise ValueError("--retry-failed continues a campaign: add --resume")
    from wamival.search.campaign import load_campaign

    # mode = "search": the grid, then the schedule search over the same cache (wamival.search.campaign)
    campaign, search = load_campaign(args.campaign, defaults=config.validate)
    if args.ray_address is not None:
        check_ray_address(args.ray_address)  # before any work: ray.init retries for minutes
    start = time.perf_counter()
    runs = tracker_runs(campaign, config=config, out=args.out)
    shared = Path(args.out) / CACHE_DIRNAME if len(runs) > 1 else None
    # every check (and every store's --resume check) before any work
    prepared = [prepare_campaign(c, config=cfg, out=out, resume=args.resume, cache_dir=shared)
                for c, cfg, out in runs]
    problems = []
    for p in prepared:
        tracker = p.config.track.tracker
        pending = pending_runs(p, retry_failed=args.retry_failed)
        run_executor = executor
        if executor.workers > max(pending, 1):  # no more workers than runs
            run_executor = make_executor(args.executor, workers=max(pending, 1), ray_address=args.ray_address)
        print(f"campaign ({tracker} tracker): {describe(p)}; {pending} to run on {run_executor.workers} "
              "worker(s)" + (f" of about {WORKER_MEMORY_MB} MB each" if run_executor.workers > 1 else ""))
        result = run_campaign(p, executor=run_executor, retry_failed=args.retry_failed)
        s = result.summary
        measured = s.worker_peak_mb and run_executor.workers > 1
        peak = f", workers peaked at {s.worker_peak_mb:.0f} MB" if measured else ""
        print(f"campaign ({tracker} tracker): {s.done} runs done ({s.failed} failed), {s.skipped} already in "
              f"the store, of {result.total}; clean run {result.cache_s:.1f} s, runs {result.runs_s:.1f} s"
              + peak)
        print(f"campaign ({tracker} tracker): results in {Path(result.store_path).resolve()}")
        if s.pending:
            problems.append(f"campaign ({tracker} tracker): {s.pending} runs have no result because their "
                            f"workers died ({s.pending_reason}); they are not stored: run the same command "
                            "with --resume")
        if search is not None:
            problems.extend(_search(p, search, args, executor))
        failed, failed_lines = failure_summary(result.store_path)
        if failed:
            problems.append(f"campaign ({tracker} tracker): {failed} runs in the store failed; fix the cause "
                            "and rerun them with --resume --retry-failed:\n" + "\n".join(failed_lines))
    print(f"campaign: total {time.perf_counter() - start:.1f} s; write the report with "
          f"`wamival report {args.out}`")
    if problems:
        print("\n".join(problems), file=sys.stderr)
        return 2
    return 0


def _search(prepared: Any, settings: Any, args: argparse.Namespace, executor: Any) -> list[str]:
    """The schedule search of a ``mode = "search"`` campaign, after its grid; the problems to report."""
    from wamival.campaign.executors import make_executor
    from wamival.search.campaign import run_search_campaign

    tracker = prepared.config.track.tracker
    c = prepared.campaign
    searches = len(prepared.targets) * len(c.norms) * len(c.attack_budgets)
    if executor.workers > searches:  # no more workers than searches
        executor = make_executor(args.executor, workers=searches, ray_address=args.ray_address)
    r = run_search_campaign(prepared, settings, executor=executor)
    print(f"campaign ({tracker} tracker): schedule search ({settings.method}, K = {settings.max_frames}, "
          f"{', '.join(settings.strategies)}, steps {settings.first_step}..{settings.last_step}): {r.done} "
          f"searches done, {r.kept} already there, {len(r.failed)} failed; {r.wall_s:.1f} s; results in "
          f"{r.directory.resolve()}")
    return [f"campaign ({tracker} tracker): search failed: {line}" for line in r.failed]
