"""Image-space Test(s, k) against the window model's on the same track: time, outcome, reproduction.

For one target and Test(s, k) the two threat models run side by side in this process, alternately
(warm-up first, then ``--repeats`` timed runs of each): the window model's
:func:`wamival.validate.test.run_test` (the ``miss`` strategy, L_inf epsilon_0 = ``--budget`` / 255) and
the image model's :func:`wamival.imagespace.attack.run_image_test` (L_inf ``--budget`` grey levels,
the ``--region`` around the target). The ratio of the medians is the figure; each image run's attack
directory is then run through the plain detector and tracker
(:func:`wamival.imagespace.realise.reproduce_track`) and must give its attacked track bit for bit.

Usage (the scene defaults to the 512x512 test scene, written to a temporary directory)::

    PYTHONPATH=src nice -n 10 python bench/image_threat.py --s 3 --k 4 --repeats 5
    PYTHONPATH=src nice -n 10 python bench/image_threat.py --scene out/demo/scene --start-frame 6 \\
        --steps 30 --target 560 --s 9 --k 4 --repeats 5 --patch-px 64 --budget 25.5 --threads 1
        # --patience 99: every round runs (session 3's search), the baseline of image.patience
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import MIN_REPEATS, Timing, ratio  # noqa: E402


def _small_scene(directory: Path) -> Path:
    from wamival.scene.directory import write_scene
    from wamival.scene.params import preset
    from wamival.scene.synthetic import make_scene

    params = preset("small").replace(height=512, width=512)
    write_scene(make_scene("small", seed=1, frames=14, params=params), directory, show_progress=False)
    return directory


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", type=Path, default=None)
    parser.add_argument("--start-frame", type=int, default=6)
    parser.add_argument("--steps", type=int, default=9)
    parser.add_argument("--target", type=int, default=10)
    parser.add_argument("--s", type=int, default=3)
    parser.add_argument("--k", type=int, default=4)
    parser.add_argument("--budget", type=float, default=40.0, help="grey levels (window: budget / 255)")
    parser.add_argument("--region", default="patch")
    parser.add_argument("--patch-px", type=int, default=48)
    parser.add_argument("--patience", type=int, default=None,
                        help="image.patience (default ImageThreat's; above image.rounds: every round runs)")
    parser.add_argument("--repeats", type=int, default=MIN_REPEATS)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    import torch

    from wamival.config import Config
    from wamival.detect.models import resolve_models
    from wamival.imagespace.attack import run_image_test, warm_start
    from wamival.imagespace.realise import reproduce_track
    from wamival.imagespace.threat import ImageThreat
    from wamival.scene.directory import open_scene
    from wamival.validate.adversary import Adversary, make_strategy
    from wamival.validate.replay import build_cache
    from wamival.validate.test import run_test

    torch.set_num_threads(args.threads)
    work = Path(tempfile.mkdtemp(prefix="image_threat_"))
    scene_dir = args.scene or _small_scene(work / "scene")
    config = Config()
    config = dataclasses.replace(
        config,
        track=dataclasses.replace(config.track, max_steps=args.steps),
        validate=dataclasses.replace(config.validate, steps=args.steps),
    )
    scene = open_scene(scene_dir)
    models = resolve_models(None, config.cnn)
    start = scene.frame(args.start_frame).truth.position_of(args.target)
    t0 = time.perf_counter()
    cache = build_cache(
        iter(scene),
        work / "cache",
        config=config,
        models=models,
        start_frame=args.start_frame,
        steps=args.steps,
        start_points={args.target: start},
        show_progress=False,
    )
    cache_s = time.perf_counter() - t0
    threat = ImageThreat(region=args.region, patch_px=args.patch_px)
    if args.patience is not None:
        threat = dataclasses.replace(threat, patience=args.patience)
    first = cache.frame_of_step(args.s)

    def window_run():
        return run_test(
            cache,
            args.target,
            args.s,
            args.k,
            strategy=make_strategy("miss"),
            adversary=Adversary(models, config, "linf", args.budget / 255.0),
            thresholds=(50.0,),
            distance="max",
        )

    def image_run(attacks: Path):
        # the warm start is part of the run's cost (a campaign shares it between runs of one s)
        warm = warm_start(scene, first, config=config, models=models, cache=cache)
        return run_image_test(
            cache,
            scene,
            args.target,
            args.s,
            args.k,
            models=models,
            config=config,
            threat=threat,
            norm="linf",
            budget=args.budget,
            thresholds=(50.0,),
            distance="max",
            attacks_dir=attacks,
            warm=warm,
        )

    window_run()
    image_run(work / "attacks_warmup")
    w_times, i_times, image_records, window_record = [], [], [], None
    for rep in range(args.repeats):
        t = time.perf_counter()
        window_record = window_run()
        w_times.append(time.perf_counter() - t)
        t = time.perf_counter()
        image_records.append(image_run(work / f"attacks_{rep}"))
        i_times.append(time.perf_counter() - t)
    window_t, image_t = Timing(tuple(w_times)), Timing(tuple(i_times))
    reproduced = []
    for r in image_records:
        track = reproduce_track(
            r.extra["attack_dir"],
            config=dataclasses.replace(config, cnn=dataclasses.replace(config.cnn, threads=args.threads)),
            models=models,
        )
        reproduced.append(bool(np.array_equal(track.xy, r.attacked)))
    image = image_records[-1]
    print(
        json.dumps(
            {
                "scene": str(scene_dir),
                "shape": list(scene.shape),
                "target": args.target,
                "s": args.s,
                "k": args.k,
                "budget_levels": args.budget,
                "region": args.region,
                "patch_px": args.patch_px,
                "patience": threat.patience,
                "torch_threads": args.threads,
                "cache_s": round(cache_s, 1),
                "window_s": window_t.format(),
                "image_s": image_t.format(),
                "image_over_window": ratio(image_t, window_t),
                "window": {
                    "max_px": window_record.distances.max,
                    "violated": window_record.violated[0],
                    "linf_levels": None if window_record.linf is None else window_record.linf * 255,
                },
                "image": {
                    "max_px": image.distances.max,
                    "violated": image.violated[0],
                    "missed_frames": image.extra["missed_frames"],
                    "pixels": image.extra["pixels"],
                    "rounds": len(image.extra["rounds"]) - 1,
                    "later_frames_changed": sum(f["detections_changed"] for f in image.extra["later_frames"]),
                },
                "reproduced_bit_for_bit": f"{sum(reproduced)}/{len(reproduced)}",
            },
            indent=1,
        )
    )
    return 0 if all(reproduced) else 1


if __name__ == "__main__":
    raise SystemExit(main())
