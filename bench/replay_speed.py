#!/usr/bin/env python3
"""An attacked Test(s, k) by replay against the same run recomputed from the frames, side by side.

Both sides apply the same perturbed windows (a ``miss`` attack on steps s .. s+k-1 of one target,
generated once beforehand) and give the same attacked track (checked: the same associations, locations
equal up to the CNNs' float differences between batch sizes, ~1e-7 px):

- **replay**: :func:`wamival.validate.replay.replay` over the replay cache: the perturbed windows'
  CNN outputs, the perturbed frames' detections, the tracker from step s on;
- **recompute**: the detector over every frame from frame 1 (registration, background, candidates,
  both CNNs), the perturbed windows substituted on their frames, then the tracker from the start.

It also times a whole Test(s, k) as a campaign runs it (:func:`wamival.validate.test.run_test`:
strategy, perturbation search, replay, distances, coverage) against the search plus the recompute, since
the search is common to both; and a campaign task as a worker runs it
(:func:`wamival.campaign.campaign.run_task`) with the worker's state loaded once
(:func:`~wamival.campaign.campaign.load_worker`: models, replay cache, wrapped networks) against the
same task loading that state for every run, as campaigns did before per-worker setup (same record).

    python bench/replay_speed.py [--preset small|default] [--steps 20] [--s 5] [--k 3] [--repeat 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from _timing import Timing, ratio, timed  # bench/


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="small", choices=("small", "default"))
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--start-frame", type=int, default=6)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--s", type=int, default=5)
    ap.add_argument("--k", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    import torch

    from wamival.campaign.campaign import CampaignTask, WorkerSpec, load_worker, run_task
    from wamival.campaign.campaign_config import eligible_targets
    from wamival.config import Config
    from wamival.detect.models import load_default_models
    from wamival.detect.pipeline import Detector, replay_detections, run_dr, run_lp
    from wamival.scene.synthetic import make_scene
    from wamival.track.tracker import run_tracker
    from wamival.validate.adversary import Adversary, make_strategy
    from wamival.validate.records import RunKey
    from wamival.validate.replay import build_cache, replay, replay_frame
    from wamival.validate.test import run_test

    torch.set_num_threads(args.threads)
    base = Config()
    config = dataclasses.replace(base, track=dataclasses.replace(base.track, max_steps=args.steps))
    last = args.start_frame + args.steps - 1
    scene = make_scene(args.preset, seed=args.seed, frames=last)
    frames = [scene.frame(i) for i in range(1, last + 1)]
    models = load_default_models()
    truths = {f.index: f.truth for f in frames}
    eligible = eligible_targets(truths, start_frame=args.start_frame, steps=args.steps)
    points = {t: truths[args.start_frame].position_of(t) for t in eligible}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        cache = build_cache(frames, Path(tmp) / "cache", config=config, models=models,
                            start_frame=args.start_frame, steps=args.steps, start_points=points,
                            show_progress=False)
        build_s = time.perf_counter() - t0
        # the target: the one whose clean track associates on the most attacked steps
        attacked_steps = range(args.s, args.s + args.k)
        target = max(cache.tracks, key=lambda t: sum(
            cache.track(t).steps[i - 1].detection_key is not None for i in attacked_steps
            if i - 1 < len(cache.track(t))))
        adversary = Adversary(models, config, "linf", config.validate.attack_budget)
        strategy = make_strategy("miss")
        perturbed: dict[int, dict[str, dict[int, np.ndarray]]] = {}
        dets = dict(cache.detections)
        for i in attacked_steps:
            frame = cache.frame_of_step(i)
            track = replay(cache, perturbed, models=models, config=config, target=target, s=args.s)
            step = next((st for st in track.steps if st.frame == frame), None)
            if step is None:
                break
            record = cache.record(frame)
            for attack in strategy.choose(record, step, config=config):
                windows = record.dr_windows if attack.net == "dr" else record.lp_windows
                window, _ = adversary.perturb(attack, windows[attack.index])
                if window is not None:
                    perturbed.setdefault(frame, {}).setdefault(attack.net, {})[attack.index] = window
            if frame in perturbed:
                dets[frame] = replay_frame(record, perturbed[frame], models=models, config=config)
        n_windows = sum(len(w) for p in perturbed.values() for w in p.values())

        def by_replay():
            return replay(cache, perturbed, models=models, config=config, target=target, s=args.s)

        def by_recompute():
            detector = Detector(config, models)
            out = []
            for f in frames:
                r = detector.step(f.image, f.index)
                if r.frame < args.start_frame:
                    continue
                fd = r.detections
                if r.frame in perturbed:
                    p = perturbed[r.frame]
                    dr_prob = lp_heat = None
                    if p.get("dr"):
                        w = r.dr_windows.copy()
                        for idx, win in p["dr"].items():
                            w[idx] = win
                        dr_prob = run_dr(models, w)
                    if p.get("lp"):
                        w = r.lp_windows.copy()
                        for idx, win in p["lp"].items():
                            w[idx] = win
                        lp_heat = run_lp(models, w)
                    fd = replay_detections(r, config=config, dr_prob=dr_prob, lp_heatmaps=lp_heat)
                out.append(fd)
            return run_tracker(out, start_xy=cache.start_points[target], start_frame=args.start_frame,
                               config=config.track, target_id=target)

        replay_t, a = timed(by_replay, repeats=args.repeat)
        recompute_t, b = timed(by_recompute, repeats=args.repeat)
        # equal associations; locations up to float differences of the CNNs between batch sizes (the
        # recompute runs a frame's windows in one batch, the replay the perturbed windows alone)
        keys = [st.detection_key for st in a.steps] == [st.detection_key for st in b.steps]
        same = len(a) == len(b) and keys and np.allclose(a.xy, b.xy, rtol=0, atol=1e-3)
        gap = float(np.abs(a.xy - b.xy).max()) if len(a) == len(b) else float("inf")

        def whole_test():
            return run_test(cache, target, args.s, args.k, strategy=make_strategy("miss"),
                            adversary=adversary, thresholds=(config.validate.threshold,), distance="max")

        test_t, record = timed(whole_test, repeats=args.repeat)
        # the search is common to both sides: the whole test with the recompute in place of the replay
        search_s = max(test_t.median - replay_t.median, 0.0)
        with_recompute = Timing(tuple(search_s + r for r in recompute_t.runs))

        spec = WorkerSpec(str(cache.directory), None, config.to_dict(), threads=args.threads)
        task = CampaignTask(RunKey(target, args.s, args.k, "miss", "linf", config.validate.attack_budget),
                            (config.validate.threshold,))
        t = time.perf_counter()
        worker = load_worker(spec)
        load_s = time.perf_counter() - t
        loaded_t, r_loaded = timed(lambda: run_task(worker, task), repeats=args.repeat)
        per_run_t, r_per_run = timed(lambda: run_task(load_worker(spec), task), repeats=args.repeat)
        same_task = r_loaded.same_results(r_per_run)
    h, w = scene.shape
    print(f"scene: {args.preset} {w}x{h} px, frames 1..{last}; target {target}, Test({args.s},{args.k}), "
          f"{n_windows} perturbed windows, miss linf {config.validate.attack_budget:g}; "
          f"{args.threads} threads")
    print(f"replay cache built in {build_s:.1f} s (one clean detector pass, once per scene)")
    print(f"median of {args.repeat} runs after a warm-up run (min-max); ratios from the medians, their "
          "spread from the extremes")
    print(f"attacked track, replay:    {replay_t.format('ms', 1e3, 1)}")
    print(f"attacked track, recompute: {recompute_t.format('ms', 1e3, 1)}   "
          f"ratio {ratio(recompute_t, replay_t)}")
    print(f"same attacked track on both sides: {same} (same associations, locations within {gap:.1e} px); "
          f"the attack moved it by up to {record.distances.max:.1f} px")
    print(f"whole Test(s,k) (search + replay + distances + coverage): {test_t.format('ms', 1e3, 1)}; with "
          f"the recompute instead of the replay: {with_recompute.format('ms', 1e3, 1)}   ratio "
          f"{ratio(with_recompute, test_t)}")
    print(f"campaign task, worker state loaded once ({load_s * 1000:.0f} ms per worker): "
          f"{loaded_t.format('ms', 1e3, 1)}; loaded for every run: {per_run_t.format('ms', 1e3, 1)}   "
          f"ratio {ratio(per_run_t, loaded_t)}; same record: {same_task}")
    return 0 if same and same_task else 1


if __name__ == "__main__":
    raise SystemExit(main())
