"""Certification of windows: time per window, float64 against float32 and batched, and soundness.

1. Time (median of >= 5 repeats after a warm-up, min-max spread) of deciding the window property as
   :class:`~wamival.certify.window.WindowCertifier` decides it (interval, then CROWN), on N_dr and N_lp
   windows of the demo scene at the budget epsilon = 0.01 (2 grey levels): in float64 one window at a
   time (session 3's, the baseline) and in float32 (one window, and per window of a batch of
   ``--batch``), each as a ratio to the baseline measured in the same run; beside them the full refined
   CROWN bound of one N_dr window in both precisions, and one forward pass.
2. Soundness of the bounds: the N_dr windows (``--limit``; N_lp windows: 1/32 of that) of the frames
   of each replay cache given, in batches, bounded in float32 (interval and CROWN) over a tiny continuous
   box (``--eps``, where CROWN is nearly exact, so a missing term or rounding shows) and over the box of
   2 grey levels (the demo's epsilon 0.01); in each box random points and PGD attacks on the bounded
   functions (:func:`wamival.certify.soundness.check_bounds`, the torch network in float64 as the judge)
   must never leave the bounds. Then every N_dr window of the last ``--frames`` frames proved by the
   bounds at ``--engine-eps`` is attacked by the gradient engine (``--restarts`` seeds) towards the goal
   the bounds exclude: the count broken must be 0.

Run (after ``make demo``; the second cache is any other scene's, e.g. the tests' tiny scene)::

    nice -n 10 python bench/certify_windows.py --cache out/demo/campaign/cache --skip-soundness
    nice -n 10 python bench/certify_windows.py --cache out/demo/campaign/cache --cache OTHER --skip-timing
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from _timing import ratio, timed  # bench/
from wamival.certify.bounds import BoundedNetwork, input_box
from wamival.certify.soundness import check_bounds
from wamival.certify.window import WindowCertifier
from wamival.config import Config
from wamival.detect.models import load_default_models
from wamival.dnntest.engines import make_engine
from wamival.validate.adversary import Adversary, WindowAttack
from wamival.validate.replay import ReplayCache


def time_windows(cache: ReplayCache, models, config: Config, repeats: int, batch: int) -> None:
    frame = cache.start_frame + 4
    record = cache.record(frame)
    levels = 2
    old = WindowCertifier(models, config, dtype=torch.float64, refine_reach=np.inf)  # session 3's
    new = WindowCertifier(models, config, dtype=torch.float32)
    for net, windows in (("dr", record.dr_windows), ("lp", record.lp_windows)):
        window = windows[0]
        model = models.dr if net == "dr" else models.lp
        x = torch.from_numpy(window[None].astype(np.float32) / 255.0)
        with torch.no_grad():
            forward, _ = timed(lambda model=model, x=x: model(x), repeats=repeats)
        if net == "dr":
            base, bound = timed(lambda w=window: old.dr(w, levels), repeats=repeats)
            one, _ = timed(lambda w=window: new.dr(w, levels), repeats=repeats)
            many = list(windows[:batch])
            per, found = timed(lambda m=many: new.dr_many(m, levels), repeats=repeats)
            per = per.scaled(1 / len(many))
            proved = f"{sum(b.decided for b in found)}/{len(found)} of the batch decided"
        else:
            peak = next((d.peak for d in record.detections.detections
                         if d.source == "regressed" and d.window == 0), 0)
            base, bound = timed(lambda w=window, p=peak: old.lp(w, levels, (p,)), repeats=repeats)
            one, found = timed(lambda w=window, p=peak: new.lp(w, levels, (p,)), repeats=repeats)
            per = None
            proved = f"proved: {all(found.stays.values())}"
        batched = "" if per is None else (f"; float32 per window of a batch of {min(batch, len(windows))} "
                                          f"{per.format('s')} ({ratio(base, per)} faster)")
        print(f"N_{net} window, epsilon 0.01 ({levels} levels): forward {forward.format('ms', 1e3)}; "
              f"the property in float64, refined stage always (session 3's, the baseline) "
              f"{base.format('s')}; float32, refined stage gated {one.format('s')} ({ratio(base, one)} "
              f"faster){batched}; {proved}", flush=True)
    box = input_box(record.dr_windows[0], levels)
    spec = torch.tensor([[-1.0, 1.0]], dtype=torch.float64)
    full = {}
    for dtype in (torch.float64, torch.float32):
        bounded = BoundedNetwork(old.wrappers["dr"], refine_limit=128, dtype=dtype)
        full[dtype], bound = timed(lambda b=bounded: b.bounds(*box, spec, method="crown"), repeats=repeats)
        print(f"N_dr full refined CROWN bound, {dtype}: {full[dtype].format('s')}, bounds "
              f"[{bound[0][0]:.2f}, {bound[1][0]:.2f}]", flush=True)
    print(f"float32 refined CROWN is {ratio(full[torch.float64], full[torch.float32])} faster than float64")


def _batches(n: int, size: int):
    for start in range(0, n, size):
        yield slice(start, min(n, start + size))


def bounds_soundness(caches: list[ReplayCache], models, config: Config, *, limit: int, eps: float,
                     batch: int, samples: int, pgd_steps: int) -> None:
    """Random points and PGD inside every box never leave the float32 bounds (see the module notes)."""
    cert = WindowCertifier(models, config, dtype=torch.float32)
    side = config.cnn.lp_output
    rng = np.random.default_rng(0)
    for net in ("dr", "lp"):
        bounded = cert.network(net)
        model = models.dr if net == "dr" else models.lp
        share = max((limit if net == "dr" else max(limit // 32, 1)) // len(caches), 1)
        windows = []
        for cache in caches:  # an equal share from each scene, spread over its frames
            frames = list(cache.frames)
            per_frame = max(share // len(frames), 1)
            mine = []
            for f in frames:
                rec = cache.record(f)
                mine += list((rec.dr_windows if net == "dr" else rec.lp_windows)[:per_frame])
            windows += mine[:share]
        if net == "dr":
            spec = np.array([[-1.0, 1.0]])
        else:  # four cells of the heat map (the centre and three random ones): PGD per row is the cost
            rows = [side * side // 2, *rng.choice(side * side, 3, replace=False)]
            spec = np.eye(side * side)[rows]
        # a tiny continuous box, where CROWN is nearly exact (a missing term shows), and the demo's 0.01
        for budget, methods in ((f"{eps:g} continuous", ("interval", "crown")), ("2 levels", ("crown",))):
            for method in methods:
                t0 = time.perf_counter()
                totals = np.zeros(3)
                worst, reached = -np.inf, []
                for part in _batches(len(windows), batch):
                    clean = np.stack(windows[part]).astype(np.float64) / 255.0
                    if budget.endswith("continuous"):
                        lower, upper = np.clip(clean - eps, 0, 1), np.clip(clean + eps, 0, 1)
                    else:
                        boxes = [input_box(w, int(budget[0])) for w in windows[part]]
                        lower = torch.stack([b[0] for b in boxes]).numpy()
                        upper = torch.stack([b[1] for b in boxes]).numpy()
                    lower, upper = torch.from_numpy(lower), torch.from_numpy(upper)
                    low, high = bounded.bounds_batch(lower, upper, torch.from_numpy(spec), method=method,
                                                     refine_limit=0)
                    rep = check_bounds(model, lower, upper, spec, low, high, samples=samples,
                                       pgd_steps=pgd_steps, seed=part.start)
                    totals += (rep.boxes, rep.values, rep.violations)
                    worst = max(worst, rep.worst_excess)
                    reached.append(rep.reached)
                print(f"N_{net}, {budget}, float32 {method}: {int(totals[0])} windows, {int(totals[1])} "
                      f"values checked ({samples} points + PGD {pgd_steps} steps per function and "
                      f"direction), {int(totals[2])} outside the bounds (must be 0), the closest "
                      f"{-worst:.3g} inside; attacks reached {np.median(reached):.3f} of the bound "
                      f"interval (median); {time.perf_counter() - t0:.0f} s", flush=True)


def engine_soundness(caches: list[ReplayCache], models, config: Config, *, frames: int, eps: float,
                     restarts: int, limit: int) -> None:
    adversary = Adversary(models, config, "linf", 0.1)
    wrapper = adversary.wrapper("dr")
    bounded = BoundedNetwork(wrapper, refine_limit=128, dtype=torch.float32)
    spec = torch.tensor([[-1.0, 1.0]], dtype=torch.float64)
    c = config.refine.dr_threshold
    threshold = float(np.log(c / (1 - c)))
    engines = [make_engine("gradient", seed=seed, steps=50) for seed in range(restarts)]
    windows = proved = searches = found = broken = 0
    t0 = time.perf_counter()
    for cache in caches:
        for frame in list(cache.frames)[-frames:]:
            record = cache.record(frame)
            n = min(len(record.dr_windows), limit - windows)
            if n <= 0:
                break
            clean = record.dr_windows[:n].astype(np.float64) / 255.0
            low, high = bounded.bounds_batch(torch.from_numpy(np.clip(clean - eps, 0, 1)),
                                             torch.from_numpy(np.clip(clean + eps, 0, 1)), spec,
                                             refine_limit=0)
            windows += n
            for i in range(n):
                kept = record.dr_prob[i] >= c
                if not (low[i, 0] > threshold if kept else high[i, 0] < threshold):
                    continue
                proved += 1
                x = clean[i].astype(np.float32)
                goal = adversary.goal(WindowAttack("dr", i, "not-vehicle" if kept else "vehicle"), x, 0.0)
                for engine in engines:
                    searches += 1
                    result = engine.search(wrapper, goal, goal.conditions()[0], x, norm="linf", epsilon=eps)
                    if result.candidate is None:
                        continue
                    found += 1
                    acts = wrapper.activations(torch.from_numpy(result.candidate[None]))
                    if goal.satisfied(goal.conditions()[0], acts)[0]:
                        broken += 1
    print(f"engines at continuous epsilon {eps:g} ({eps * 255:.3f} grey levels): {windows} N_dr windows "
          f"from {len(caches)} scene(s), {proved} proved by float32 CROWN (output only), {searches} "
          f"gradient searches on them ({restarts} seeds), {found} candidates returned, {broken} broken "
          f"({time.perf_counter() - t0:.0f} s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cache", action="append", required=True, help="replay cache directory (repeatable)")
    parser.add_argument("--frames", type=int, default=3, help="frames per cache for the engines' part")
    parser.add_argument("--eps", type=float, default=1e-5, help="continuous budget of the bounds check")
    parser.add_argument("--engine-eps", type=float, default=3e-5, help="continuous budget of the engines")
    parser.add_argument("--restarts", type=int, default=3, help="gradient-engine seeds per proved window")
    parser.add_argument("--limit", type=int, default=2000, help="N_dr windows at most (N_lp: 1/32)")
    parser.add_argument("--batch", type=int, default=64, help="windows per batch")
    parser.add_argument("--samples", type=int, default=16, help="random points per box")
    parser.add_argument("--pgd-steps", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--skip-timing", action="store_true")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: a campaign worker's)")
    parser.add_argument("--skip-soundness", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = Config()
    models = load_default_models()
    caches = [ReplayCache.load(c, config=config) for c in args.cache]
    import os

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, load average "
          f"{os.getloadavg()[0]:.1f}", flush=True)
    if not args.skip_timing:
        time_windows(caches[0], models, config, args.repeats, args.batch)
    if not args.skip_soundness:
        bounds_soundness(caches, models, config, limit=args.limit, eps=args.eps, batch=args.batch,
                         samples=args.samples, pgd_steps=args.pgd_steps)
        engine_soundness(caches, models, config, frames=args.frames, eps=args.engine_eps,
                         restarts=args.restarts, limit=args.limit)


if __name__ == "__main__":
    main()
