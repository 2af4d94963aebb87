"""Certification of single windows: time per window, and soundness against the attack engines.

1. Time (median of >= 5 repeats after a warm-up, min-max spread) of bounding one N_dr and one N_lp
   window of the demo scene at the budget epsilon = 0.01 (2 grey levels): interval bounds, and the
   window property as :class:`~wamival.certify.window.WindowCertifier` proves it (interval, then CROWN),
   each as a ratio to one forward pass of the network measured in the same run.
2. Soundness: on every N_dr window of ``--frames`` frames of each replay cache given, bounds over the
   continuous box of radius ``--eps`` (below a grey level, where CROWN proves many windows); each
   proved window is attacked by the gradient engine (``--restarts`` seeds) and the LP engine towards
   the goal the bounds proved unreachable. The count of windows broken must be 0.

Run (after ``make demo``)::

    nice -n 10 python bench/certify_windows.py --cache out/demo/campaign/cache --frames 3 --eps 1e-4
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from _timing import timed  # bench/
from wamival.certify.bounds import BoundedNetwork, input_box
from wamival.certify.window import WindowCertifier
from wamival.config import Config
from wamival.detect.models import load_default_models
from wamival.dnntest.engines import make_engine
from wamival.validate.adversary import Adversary, WindowAttack
from wamival.validate.replay import ReplayCache


def time_windows(cache: ReplayCache, models, config: Config, repeats: int) -> None:
    frame = cache.start_frame + 4
    record = cache.record(frame)
    certifier = WindowCertifier(models, config)
    levels = 2
    for net, windows in (("dr", record.dr_windows), ("lp", record.lp_windows)):
        window = windows[0]
        model = models.dr if net == "dr" else models.lp
        x = torch.from_numpy(window[None].astype(np.float32) / 255.0)
        with torch.no_grad():
            forward, _ = timed(lambda model=model, x=x: model(x), repeats=repeats)
        bounded = certifier.network(net)
        box = input_box(window, levels)
        interval, _ = timed(lambda b=bounded, box=box: b.bounds(*box, method="interval"), repeats=repeats)
        if net == "dr":
            prove, bound = timed(lambda w=window: certifier.dr(w, levels), repeats=repeats)
            proved = bound.decided
        else:
            peak = next((d.peak for d in record.detections.detections
                         if d.source == "regressed" and d.window == 0), 0)
            prove, bound = timed(lambda w=window, p=peak: certifier.lp(w, levels, (p,)), repeats=repeats)
            proved = all(bound.stays.values())
        print(f"N_{net} window, epsilon 0.01 ({levels} levels): forward {forward.format('ms', 1e3)}; "
              f"interval {interval.format('ms', 1e3)} ({interval.median / forward.median:.1f}x forward); "
              f"property (interval then CROWN) {prove.format('s')} ({prove.median / forward.median:.0f}x "
              f"forward); proved: {proved}")


def soundness(caches: list[ReplayCache], models, config: Config, *, frames: int, eps: float,
              restarts: int, limit: int) -> None:
    adversary = Adversary(models, config, "linf", 0.1)
    wrapper = adversary.wrapper("dr")
    bounded = BoundedNetwork(wrapper, refine_limit=128)
    spec = torch.tensor([[-1.0, 1.0]], dtype=torch.float64)
    c = config.refine.dr_threshold
    threshold = float(np.log(c / (1 - c)))
    engines = [make_engine("gradient", seed=seed, steps=50) for seed in range(restarts)]
    engines.append(make_engine("lp", time_limit=2.0))
    windows = proved = searches = found = broken = 0
    t0 = time.perf_counter()
    for cache in caches:
        for frame in list(cache.frames)[-frames:]:
            record = cache.record(frame)
            for i in range(len(record.dr_windows)):
                if windows >= limit:
                    break
                windows += 1
                clean = record.dr_windows[i].astype(np.float32) / 255.0
                box = (torch.from_numpy(np.clip(clean - eps, 0, 1)).double(),
                       torch.from_numpy(np.clip(clean + eps, 0, 1)).double())
                low, high = bounded.bounds(*box, spec)
                kept = record.dr_prob[i] >= c
                if not (low[0] > threshold if kept else high[0] < threshold):
                    continue
                proved += 1
                goal = adversary.goal(WindowAttack("dr", i, "not-vehicle" if kept else "vehicle"), clean, 0.0)
                for engine in engines:
                    searches += 1
                    result = engine.search(wrapper, goal, goal.conditions()[0], clean, norm="linf",
                                           epsilon=eps)
                    if result.candidate is None:
                        continue
                    found += 1
                    acts = wrapper.activations(torch.from_numpy(result.candidate[None]))
                    if goal.satisfied(goal.conditions()[0], acts)[0]:
                        broken += 1
    print(f"soundness at continuous epsilon {eps:g} ({eps * 255:.3f} grey levels): {windows} N_dr windows "
          f"from {len(caches)} scene(s), {proved} proved by the bounds, {searches} searches on them "
          f"({restarts} gradient restarts + LP), {found} candidates returned, {broken} broken "
          f"({time.perf_counter() - t0:.0f} s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cache", action="append", required=True, help="replay cache directory (repeatable)")
    parser.add_argument("--frames", type=int, default=3, help="frames per cache for the soundness part")
    parser.add_argument("--eps", type=float, default=1e-4, help="continuous budget of the soundness part")
    parser.add_argument("--restarts", type=int, default=5, help="gradient-engine seeds per window")
    parser.add_argument("--limit", type=int, default=5000, help="windows at most")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--skip-timing", action="store_true")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: a campaign worker's)")
    parser.add_argument("--skip-soundness", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = Config()
    models = load_default_models()
    caches = [ReplayCache.load(c, config=config) for c in args.cache]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    if not args.skip_timing:
        time_windows(caches[0], models, config, args.repeats)
    if not args.skip_soundness:
        soundness(caches, models, config, frames=args.frames, eps=args.eps, restarts=args.restarts,
                  limit=args.limit)


if __name__ == "__main__":
    main()
