"""Schedule search speed: a K-frame search for one target, against the grid for that target, in one run.

The aim (issue 10): a search over K = 4 frames for one target under 60 s on this 2-core machine. The
baseline, measured in the same run on the same replay cache, is the paper's grid for the same target:
every Test(s, k) of s in ``--starts``, k in 1..K (the demo's 16 x 4 = 64 runs), each with a fresh
adversary as a campaign runs it. Each timed search starts from an empty perturbation cache (a fresh
adversary), so no search profits from the one before; the clean detector run (the cache) is built once,
before the timings, and is not counted: a campaign builds it once for all its targets.

Usage (the demo scene: ``wamival demo`` writes it to out/demo/scene)::

    PYTHONPATH=src nice -n 10 python bench/search_speed.py out/demo/scene --target 560 --repeats 5
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _search_setup import search_bench  # noqa: E402
from _timing import Timing, ratio, timed  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene")
    p.add_argument(
        "--target", type=int, default=560, help="ground-truth vehicle (default 560: the demo's first)"
    )
    p.add_argument("--start-frame", type=int, default=6)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--starts", default="5-20", help="the grid's s range, also the search's first steps")
    p.add_argument("--max-frames", type=int, default=4)
    p.add_argument("--method", default="beam")
    p.add_argument("--strategies", default="miss")
    p.add_argument("--threshold", type=float, default=50.0)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--cache", default="/tmp/wamival_bench_search_cache")
    args = p.parse_args()

    import torch

    from wamival import __version__
    from wamival.search.target import SearchSpec, parse_strategies, search_target
    from wamival.validate.adversary import Adversary, make_strategy
    from wamival.validate.test import run_test

    lo, hi = (int(v) for v in args.starts.split("-"))
    k_max = args.max_frames
    bench = search_bench(args.scene, args.cache, start_frame=args.start_frame, steps=args.steps,
                         targets=[args.target])
    config, models, cache = bench.config, bench.models, bench.cache
    strategies = parse_strategies(args.strategies)
    spec = SearchSpec(
        args.target,
        args.threshold,
        k_max,
        strategies,
        lo,
        min(args.steps, hi + k_max - 1),
        method=args.method,
    )
    found: dict = {}
    cpu: dict[str, list[float]] = {"search": [], "grid": []}

    def search() -> None:
        c0 = time.process_time()
        result, evaluator = search_target(cache, spec, adversary=Adversary(models, config, "linf", 0.1))
        cpu["search"].append(time.process_time() - c0)
        print(f"  a search: {result.wall_s:.1f} s wall, {cpu['search'][-1]:.1f} s CPU", flush=True)
        found.update(
            min_frames=result.min_frames,
            evaluations=result.evaluations,
            searches=evaluator.perturbations.searches,
            replays=evaluator.counters.replays,
            by_frames=result.max_distance_by_frames(),
        )

    grid_found = {}

    def grid() -> None:
        c0 = time.process_time()
        best = None
        for strategy in strategies:
            for s in range(lo, hi + 1):
                for k in range(1, k_max + 1):
                    r = run_test(
                        cache,
                        args.target,
                        s,
                        k,
                        strategy=make_strategy(strategy),
                        adversary=Adversary(models, config, "linf", 0.1),
                        thresholds=(args.threshold,),
                        distance="max",
                    )
                    if r.violated[0] and (best is None or k < best):
                        best = k
        grid_found["min_k"] = best
        cpu["grid"].append(time.process_time() - c0)
        print(f"  a grid: {time.process_time() - c0:.1f} s CPU", flush=True)

    search_t, _ = timed(search, repeats=args.repeats)
    grid_t, _ = timed(grid, repeats=args.repeats)
    runs = len(strategies) * (hi - lo + 1) * k_max
    print(
        f"load average {os.getloadavg()[0]:.1f} (2 cores shared); wamival {__version__}, torch threads "
        f"{torch.get_num_threads()}, target {args.target}, steps "
        f"{spec.first_step}..{spec.last_step}, K = {k_max}, {args.method}, strategies {','.join(strategies)}"
    )
    print(
        f"search: {search_t.format()}; min_frames {found['min_frames']}, {found['evaluations']} schedules, "
        f"{found['searches']} perturbation searches, {found['replays']} replays; best distance by frames "
        f"{ {m: None if v is None else round(v, 1) for m, v in found['by_frames'].items()} }"
    )
    print(f"grid ({runs} Test(s,k) runs): {grid_t.format()}; smallest violating k {grid_found['min_k']}")
    for name, values in cpu.items():  # process CPU seconds (all threads): less sensitive to others' load
        timed_values = values[-args.repeats :]
        print(f"{name} CPU time: {Timing(tuple(timed_values)).format()}")
    print(f"the grid takes {ratio(grid_t, search_t)} the search's time (median, min-max)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
