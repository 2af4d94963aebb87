"""``wamival search SCENE --target-id ID ... --out DIR``: the fewest attacked frames that break one track."""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

from wamival import vocab
from wamival.config import Config
from wamival.options import integer, number

__all__ = ["register", "run"]

#: What ``--out DIR`` holds.
SEARCH_FILE = "search.json"
PLOT_FILE = "search.png"


def register(subparsers: Any) -> None:
    """Add ``search`` to the ``wamival`` command."""
    p = subparsers.add_parser(
        "search",
        help="search attack schedules: the fewest attacked frames that push a track past E",
        description="Track one ground-truth vehicle from --start-frame for --steps steps, then search "
        "schedules of at most K attacked frames (any steps, not necessarily consecutive; one strategy per "
        "frame) for the fewest frames whose attack pushes the verdict distance above E. Writes "
        "DIR/search.json (min_frames, the schedule, the best distance per number of frames, the "
        "configuration and input digests) and DIR/search.png. Candidate schedules cost a replay of "
        "the tracker over a cache of the clean detector run (DIR/cache, or --cache).",
    )
    p.add_argument("scene", metavar="SCENE", help="scene directory (frames and ground truth)")
    p.add_argument(
        "--target-id", type=int, required=True, metavar="ID", help="ground-truth vehicle to attack"
    )
    p.add_argument(
        "--epsilon",
        type=number(),
        metavar="E0",
        help="attack budget epsilon_0 in (0, 1], in window / 255 units (default validate.attack_budget)",
    )
    p.add_argument("--norm", choices=vocab.NORMS, help="norm of the budget (default validate.norm)")
    p.add_argument(
        "--threshold",
        type=number(),
        metavar="E",
        help="threshold E of the verdict distance (default validate.threshold)",
    )
    p.add_argument("--distance", choices=vocab.DISTANCES, help="verdict distance (default validate.distance)")
    p.add_argument("--max-frames", type=int, default=4, metavar="K", help="most attacked frames (default 4)")
    p.add_argument(
        "--start-frame",
        type=integer(low=1),
        required=True,
        metavar="F",
        help="scene frame of the track's step 1 (the tracker starts on the vehicle's ground truth)",
    )
    p.add_argument("--steps", type=integer(low=2), metavar="N", help="track length (default validate.steps)")
    p.add_argument(
        "--first-step",
        type=int,
        default=2,
        metavar="S",
        help="first attackable step (default 2: step 1 is the tracker's initial state)",
    )
    p.add_argument(
        "--last-step",
        type=int,
        default=None,
        metavar="S",
        help="last attackable step (default: the track's last)",
    )
    p.add_argument(
        "--strategies",
        default="miss",
        metavar="LIST",
        help=f"strategies a frame may use, comma-separated: {', '.join(vocab.SEARCH_STRATEGIES)} "
        "(default miss)",
    )
    p.add_argument(
        "--neighbour",
        type=int,
        metavar="ID",
        help="hijack: the vehicle to lead the track onto (default: the one passing closest)",
    )
    p.add_argument(
        "--method",
        default="beam",
        metavar="METHOD",
        help=f"{vocab.one_of(vocab.SEARCH_METHODS)} (default beam)",
    )
    p.add_argument("--beam-width", type=int, default=4, metavar="B", help="beam width (default 4)")
    p.add_argument(
        "--threat",
        choices=("window", "image"),
        default="window",
        help="window (the paper's: each CNN window on its own) or image: the attacked frames' pixels, "
        "--epsilon then in grey levels (pixels under l0), default 255 x validate.attack_budget; the "
        "reported schedule is written as DIR/attack, a scene directory the plain detector reproduces",
    )
    p.add_argument("--patch-px", type=integer(low=3), metavar="N", help="image: the attacker's square patch "
                   "around the target, in pixels (default 64)")
    p.add_argument("--models", metavar="DIR|MODULE:FUNCTION", help="trained CNNs (default: the package's)")
    p.add_argument(
        "--cache",
        metavar="DIR",
        help="replay cache directory to reuse or build (default: DIR/cache inside --out)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--force", action="store_true", help="replace --out if an earlier `wamival search` wrote it"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace, config: Config) -> int:
    from wamival.outputs import OutputPlan
    from wamival.search.target import (
        SearchSpec,
        check_spec,
        check_target,
        parse_strategies,
        resolve_neighbour,
    )

    v = config.validate
    steps = v.steps if args.steps is None else args.steps
    budget = v.attack_budget if args.epsilon is None else args.epsilon
    if args.threat == "image":
        from wamival.imagespace.search import image_budget

        image_budget(args.norm or v.norm, args.epsilon, v.attack_budget)
    spec = SearchSpec(
        target=args.target_id,
        threshold=v.threshold if args.threshold is None else args.threshold,
        max_frames=args.max_frames,
        strategies=parse_strategies(args.strategies),
        first_step=args.first_step,
        last_step=steps if args.last_step is None else args.last_step,
        method=args.method,
        beam_width=args.beam_width,
        neighbour=args.neighbour,
        distance=args.distance or v.distance,
    )
    check_spec(spec, track_steps=steps, attack_budget=budget if args.threat == "window" else 1.0)
    out = Path(args.out)
    plan = OutputPlan("wamival search", force=args.force, inputs=[args.scene])
    plan.directory(out)
    plan.check()

    from wamival.scene.directory import open_scene

    scene = open_scene(args.scene)
    if args.threat == "image":
        from wamival.imagespace.search import check_search_patch

        check_search_patch(args.patch_px, scene.shape)
    last = args.start_frame + steps - 1
    if last > len(scene):
        raise ValueError(
            f"--steps {steps} from --start-frame {args.start_frame} needs frames up to {last} but the "
            f"scene {args.scene} has {len(scene)}; lower --steps or --start-frame"
        )
    truths = {f: scene.frame(f).truth for f in range(args.start_frame, last + 1)}
    start_xy = check_target(truths, spec.target, args.start_frame)
    attackable = range(args.start_frame + spec.first_step - 1, last + 1)
    neighbour, path = resolve_neighbour(truths, spec, attackable)
    run_config = dataclasses.replace(
        config,
        validate=dataclasses.replace(
            v,
            steps=steps,
            threshold=spec.threshold,
            distance=spec.distance,
            norm=args.norm or v.norm,
            attack_budget=budget if args.threat == "window" else v.attack_budget,
        ),
        track=dataclasses.replace(config.track, max_steps=steps),
    )
    _search_into(args, run_config, scene, spec, start_xy, (neighbour, path), out)
    plan.mark()
    return 0


def _search_into(
    args: argparse.Namespace, config: Config, scene: Any, spec: Any, start_xy: Any, hijack: tuple, out: Path
) -> None:
    from wamival.campaign.campaign import models_digest, replay_cache, scene_digests
    from wamival.detect.models import check_models_match, resolve_models
    from wamival.io import atomic_directory, write_json_atomic
    from wamival.search.plot import search_png
    from wamival.search.target import result_document, search_target
    from wamival.validate.adversary import Adversary

    neighbour, path = hijack
    t0 = time.perf_counter()
    models = resolve_models(args.models, config.cnn)
    check_models_match(models, config.cnn, context="search: ")
    adversary = Adversary(models, config)
    with atomic_directory(out, overwrite=args.force) as tmp:
        cache_dir = Path(args.cache) if args.cache else tmp / "cache"
        cache = replay_cache(
            scene,
            args.scene,
            cache_dir,
            config=config,
            models=models,
            start_frame=args.start_frame,
            steps=config.validate.steps,
            start_points={spec.target: start_xy},
            replace=args.cache is None,
        )
        t1 = time.perf_counter()
        image: dict[str, Any] = {}
        if args.threat == "image":
            from wamival.imagespace.search import search_image

            result, evaluator, image = search_image(cache, scene, spec, config=config, models=models,
                                                    epsilon=args.epsilon, patch_px=args.patch_px,
                                                    neighbour_xy=path, out=(tmp, out))
        else:
            result, evaluator = search_target(cache, spec, adversary=adversary, neighbour_xy=path)
        provenance = {
            "scene": str(Path(args.scene).resolve()),
            "models": args.models,
            "models_sha256": models_digest(models),
            "inputs": scene_digests(args.scene),
            "config": config.to_dict(),
            "clean_run_s": t1 - t0,
            **image,
        }
        document = result_document(result, evaluator, spec, neighbour=neighbour, provenance=provenance)
        write_json_atomic(tmp / SEARCH_FILE, document)
        (tmp / PLOT_FILE).write_bytes(
            search_png(
                result,
                evaluator.clean.xy,
                target=spec.target,
                distance=spec.distance,
                neighbour_xy=path,
                start_frame=cache.start_frame,
            )
        )
    found = (
        f"no schedule within K = {spec.max_frames} frames exceeds E"
        if result.min_frames is None
        else f"{result.min_frames} attacked frame(s) push the {spec.distance} distance to "
        f"{result.best.value:.1f} > E = {spec.threshold:g} (steps {list(result.best.steps)})"
    )
    print(
        f"search: target {spec.target}, {result.method}: {found}; {result.evaluations} schedules, "
        f"{evaluator.perturbations.searches} perturbation searches, clean run {t1 - t0:.1f} s, search "
        f"{result.wall_s:.1f} s -> {out / SEARCH_FILE}"
    )
