"""How often greedy and beam search find the exhaustive optimum, on short horizons of the demo scene.

For each of ``--targets`` vehicles (sampled as a campaign samples them, seeded), the three searches run
over the same attackable steps, K and strategies, sharing one perturbation cache per target (so they
differ only in which schedules they evaluate, not in what the adversary found for a window). Exhaustive
enumeration is the exact reference. Reported per method:

- ``optimum by frames``: the fraction of (target, m) where its best distance with m attacked frames
  equals exhaustive's (to 1e-6 px), over the m for which exhaustive found a schedule;
- ``min_frames``: the fraction of (target, E) where its fewest frames above E equal exhaustive's, for
  every threshold of ``--thresholds``; and the count of cases where it reported FEWER frames than
  exhaustive (must be 0: it would be a bug);
- its time per target (median and spread) beside exhaustive's.

Usage::

    PYTHONPATH=src nice -n 10 python bench/search_vs_exhaustive.py out/demo/scene --targets 6
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _search_setup import search_bench  # noqa: E402


def _rounded(values: dict) -> dict:
    return {m: None if v is None else round(v, 1) for m, v in values.items()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene")
    p.add_argument("--targets", type=int, default=6)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--start-frame", type=int, default=6)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--first-step", type=int, default=5)
    p.add_argument("--horizon", type=int, default=8, help="attackable steps (first-step .. +horizon-1)")
    p.add_argument("--max-frames", type=int, default=3)
    p.add_argument("--strategies", default="miss,decoy,shift")
    p.add_argument("--beam-width", type=int, default=4)
    p.add_argument("--thresholds", default="10,25,50,100")
    p.add_argument("--cache", default="/tmp/wamival_bench_search_exhaustive_cache")
    args = p.parse_args()

    from wamival import __version__
    from wamival.search.methods import run_search, schedule_count
    from wamival.search.schedule import PerturbationCache, ScheduleEvaluator
    from wamival.search.target import parse_strategies
    from wamival.validate.adversary import Adversary, make_strategy

    bench = search_bench(args.scene, args.cache, start_frame=args.start_frame, steps=args.steps,
                         sample={"targets": args.targets, "seed": args.seed})
    config, models, cache = bench.config, bench.models, bench.cache
    targets = bench.targets
    strategies = parse_strategies(args.strategies)
    steps = list(range(args.first_step, args.first_step + args.horizon))
    thresholds = [float(v) for v in args.thresholds.split(",")]
    k = args.max_frames
    print(
        f"wamival {__version__}; steps {steps[0]}..{steps[-1]}, K = {k}, strategies {','.join(strategies)}: "
        f"{schedule_count(steps=len(steps), max_frames=k, strategies=len(strategies))} schedules at most"
    )
    methods = ("exhaustive", "greedy", "beam")
    times: dict[str, list[float]] = {m: [] for m in methods}
    same_best = {m: [0, 0] for m in methods}
    same_min = {m: [0, 0] for m in methods}
    fewer = dict.fromkeys(methods, 0)
    for target in targets:
        perturbations = PerturbationCache(Adversary(models, config, "linf", 0.1))
        results = {}
        for method in methods:
            ev = ScheduleEvaluator(
                cache,
                target,
                {n: make_strategy(n) for n in strategies},
                perturbations,
                "max",
                config.validate.same_location_px,
            )
            t = time.perf_counter()
            results[method] = run_search(
                ev,
                steps,
                strategies,
                method=method,
                max_frames=k,
                threshold=thresholds[0],
                beam_width=args.beam_width,
            )
            times[method].append(time.perf_counter() - t)
        exact = results["exhaustive"].max_distance_by_frames()
        for method, r in results.items():
            found = r.max_distance_by_frames()
            for m, v in exact.items():
                if v is None:
                    continue
                same_best[method][1] += 1
                same_best[method][0] += found[m] is not None and abs(found[m] - v) <= 1e-6
            for e in thresholds:
                want = next((m for m, v in exact.items() if v is not None and v > e), None)
                got = next((m for m, v in found.items() if v is not None and v > e), None)
                same_min[method][1] += 1
                same_min[method][0] += got == want
                fewer[method] += got is not None and (want is None or got < want)
        print(
            f"target {target}: "
            + "; ".join(
                f"{m} {results[m].evaluations} schedules "
                f"{_rounded(results[m].max_distance_by_frames())}"
                for m in methods
            )
        )
    for method in methods:
        ts = times[method]
        b, n = same_best[method]
        a, c = same_min[method]
        print(
            f"{method:>10}: optimum by frames {b}/{n} ({100 * b / max(n, 1):.0f} %), min_frames {a}/{c} "
            f"({100 * a / max(c, 1):.0f} %), fewer than exhaustive {fewer[method]}; time per target "
            f"{statistics.median(ts):.2f} s ({min(ts):.2f}-{max(ts):.2f}, n={len(ts)})"
        )
    print(
        "(each search after exhaustive reuses its perturbations: the times of greedy and beam are the "
        "schedule evaluations alone; bench/search_speed.py times a search from an empty cache)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
