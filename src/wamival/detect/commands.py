"""``wamival train``, ``wamival detect`` and ``wamival evaluate``.

Heavy imports (PyTorch, OpenCV) happen inside the commands so that ``wamival --help`` stays fast.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from wamival.config import Config
from wamival.options import integer, number
from wamival.options import workers as workers_option

__all__ = [
    "evaluate_files",
    "read_stages",
    "register",
    "run_detect",
    "run_evaluate",
    "run_train",
    "write_stages",
]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train", help="train N_dr and N_lp from scene directories with ground truth",
                              description="Train the detector's two CNNs from scenes written by "
                                          "`wamival simulate`; writes safetensors weights and "
                                          "model_card.json.")
    p.add_argument("scenes", nargs="+", type=Path, metavar="SCENE_DIR")
    p.add_argument("--out", required=True, type=Path, metavar="MODELS_DIR")
    p.add_argument("--epochs", type=integer(low=1), default=None,
                   help="epochs for both networks (default: training.epochs_dr / epochs_lp, 6)")
    p.add_argument("--seed", type=integer(low=0), default=None,
                   help="training seed (default: training.seed, 0)")
    p.add_argument("--max-frames", type=integer(low=0), default=None,
                   help="frames per scene at most (0: all; default: training.max_frames_per_scene)")
    p.add_argument("--force", action="store_true",
                   help="replace MODELS_DIR if an earlier `wamival train` wrote it")
    p.add_argument("--architecture", default=None, metavar="MODULE:FUNCTION",
                   help="train a user's pair: the function returns the untrained (dr, lp) networks "
                        "(default: the package's N_dr and N_lp)")
    p.set_defaults(func=run_train)

    p = subparsers.add_parser("detect", help="run the moving-vehicle detector over a scene",
                              description="Detect moving vehicles in every frame of a scene directory.")
    p.add_argument("scene", type=Path, metavar="SCENE_DIR")
    p.add_argument("--models", default=None, metavar="DIR|MODULE:FUNCTION",
                   help="models directory or a user's pair as module:function (default: the package's "
                        "trained pair)")
    p.add_argument("--out", required=True, type=Path, metavar="CSV",
                   help="detections CSV (siblings CSV_frames.csv, CSV_homographies.csv, CSV_stages.npz)")
    p.add_argument("--force", action="store_true",
                   help="replace the output files if an earlier `wamival detect` wrote them")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="with --workers N > 1 or ray: split the sequence into chunks overlapping by L frames "
                        "on local processes or Ray, and merge (the same detections as one process)")
    p.add_argument("--workers", type=workers_option, default=1, metavar="N",
                   help="chunks run at once, at most the CPU count (default 1: this process, one pass)")
    p.add_argument("--ray-address", metavar="ADDR", default=None,
                   help="address of a running Ray cluster (with --executor ray; the scene and models "
                        "directories must be at the same path on every node)")
    p.set_defaults(func=run_detect)

    p = subparsers.add_parser("evaluate", help="precision / recall / F1 of detections against ground truth",
                              description="Score a detections CSV against the scene's moving ground truth "
                                          "(TP: an unmatched moving vehicle within RADIUS px, one-to-one).")
    p.add_argument("scene", type=Path, metavar="SCENE_DIR")
    p.add_argument("detections", type=Path, metavar="CSV")
    p.add_argument("--radius", type=number(low=0, low_open=True), default=10.0,
                   help="largest distance of a match in px (default 10)")
    p.add_argument("--json", action="store_true",
                   help="print the full result (with per-frame figures) as JSON")
    p.set_defaults(func=run_evaluate)


def _set_threads(config: Config) -> None:
    import torch

    if config.cnn.threads:
        torch.set_num_threads(config.cnn.threads)


def run_train(args: argparse.Namespace, config: Config) -> int:
    from wamival.detect.models import save_models
    from wamival.detect.training import collect_training_data, train_models
    from wamival.io import atomic_directory
    from wamival.outputs import OutputPlan
    from wamival.scene.directory import open_scene

    _set_threads(config)
    if args.architecture is not None:
        from wamival.detect.models import build_user_pair

        build_user_pair(args.architecture, config.cnn, option="--architecture")  # fail before the data
    plan = OutputPlan("wamival train", force=args.force, inputs=args.scenes)
    plan.directory(args.out)
    plan.check()
    scenes = [open_scene(p) for p in args.scenes]
    kw: dict[str, Any] = {}
    if args.seed is not None:
        kw["seed"] = args.seed
    if args.max_frames is not None:
        kw["max_frames_per_scene"] = args.max_frames
    if args.epochs is not None:
        kw.update(epochs_dr=args.epochs, epochs_lp=args.epochs)
    options = dataclasses.replace(config.training, **kw)
    data = collect_training_data(scenes, config=config, options=options, names=[str(p) for p in args.scenes])
    models = train_models(data, config=config, options=options, architecture=args.architecture)
    card = dict(models.card)
    card["scenes"] = [{"path": str(p), **s.metadata()} for p, s in zip(args.scenes, scenes, strict=True)]
    with atomic_directory(args.out, overwrite=args.force) as tmp:
        save_models(tmp, models.dr, models.lp, card)
    plan.mark()
    v = card["validation"]
    print(f"wrote {args.out}: N_dr validation accuracy {v['dr']['accuracy']:.3f} precision "
          f"{v['dr']['precision']:.3f} recall {v['dr']['recall']:.3f}; N_lp peak precision "
          f"{v['lp']['peak_precision']:.3f} recall {v['lp']['peak_recall']:.3f} "
          f"({card['train_seconds']:.0f} s)")
    return 0


def write_stages(path: Path, records: list) -> Path:
    """Write the per-stage points of detector records beside a detections CSV: ``<stem>_stages.npz``.

    Arrays (no pickles): ``frames`` (F,), ``counts`` (F,) candidates per frame, ``xy`` (sum, 2)
    candidate centroids, ``dr_prob`` (sum,) N_dr probabilities, ``flags`` (F,) str joined by ``;``.
    """
    import numpy as np

    from wamival.io import atomic_path

    out = stages_path(path)
    with atomic_path(out) as tmp, tmp.open("wb") as fh:
        np.savez_compressed(
            fh, frames=np.array([r.frame for r in records], np.int64),
            counts=np.array([len(r.candidates) for r in records], np.int64),
            xy=(np.concatenate([r.candidates.xy for r in records]).reshape(-1, 2) if records
                else np.zeros((0, 2))),
            dr_prob=np.concatenate([r.dr_prob for r in records]) if records else np.zeros(0, np.float32),
            flags=np.array([";".join(r.flags) for r in records], dtype=str),
        )
    return out


def stages_path(path: Path) -> Path:
    """The stages file beside a detections CSV: ``<stem>_stages.npz``."""
    return path.with_name(f"{path.stem}_stages.npz")


STAGE_ARRAYS = ("frames", "counts", "xy", "dr_prob", "flags")


def read_stages(path: Path, dr_threshold: float) -> dict[str, dict[int, Any]] | None:
    """The per-stage points written by :func:`write_stages` (None when the file is absent).

    Raises :class:`~wamival.errors.InputError` naming the file when it is not such a file (truncated,
    arrays missing or of the wrong shapes).
    """
    import numpy as np

    from wamival.errors import InputError, read_npz

    src = stages_path(path)
    if not (src.exists() or src.is_symlink()):
        return None
    what = f"the stages file `wamival detect` writes beside {path.name} (arrays {', '.join(STAGE_ARRAYS)})"
    z = read_npz(src, what, STAGE_ARRAYS)
    frames, counts, xy, prob, flags = (z[n] for n in STAGE_ARRAYS)
    n = len(frames) if frames.ndim == 1 else -1
    ok = (n >= 0 and frames.dtype.kind in "iu" and counts.shape == (n,) and counts.dtype.kind in "iu"
          and flags.shape == (n,) and flags.dtype.kind == "U" and xy.ndim == 2 and xy.shape[1:] == (2,)
          and xy.dtype.kind == "f" and prob.ndim == 1 and prob.dtype.kind == "f"
          and bool(np.all(counts >= 0)) and int(counts.sum()) == len(xy) == len(prob))
    if not ok:
        raise InputError(f"{src}: arrays of inconsistent shapes or types (frames {frames.shape}, counts "
                         f"{counts.shape}, xy {xy.shape}, dr_prob {prob.shape}, flags {flags.shape}); give "
                         f"{what}, or delete it to evaluate the final detections only")
    out: dict[str, dict[int, Any]] = {"background": {}, "dr": {}}
    start = 0
    for f, n, fl in zip(frames, counts, flags, strict=True):
        sl = slice(start, start + int(n))
        start += int(n)
        if "warm-up" in str(fl).split(";"):
            continue
        out["background"][int(f)] = xy[sl]
        out["dr"][int(f)] = xy[sl][prob[sl] >= dr_threshold]
    return out


def run_detect(args: argparse.Namespace, config: Config) -> int:
    from wamival.detect.detections_io import frames_path, homographies_path, write_detections_csv
    from wamival.detect.models import resolve_models
    from wamival.detect.pipeline import detect_scene
    from wamival.outputs import OutputPlan
    from wamival.scene.directory import open_scene

    _set_threads(config)
    if args.ray_address is not None and args.executor != "ray":
        raise ValueError("--ray-address needs --executor ray")
    plan = OutputPlan("wamival detect", force=args.force, inputs=[args.scene, args.models])
    for path in (args.out, frames_path(args.out), homographies_path(args.out), stages_path(args.out)):
        plan.file(path)
    plan.check()
    chunked = args.executor == "ray" or args.workers > 1
    if chunked:
        from wamival.campaign.executors import check_ray_address, make_executor
        from wamival.detect.chunked import detect_scene_chunked

        if args.ray_address is not None:
            check_ray_address(args.ray_address)
        executor = make_executor(args.executor, workers=args.workers, ray_address=args.ray_address)
        records = detect_scene_chunked(args.scene, config=config, executor=executor, models=args.models)
    else:
        scene = open_scene(args.scene)
        models = resolve_models(args.models, config.cnn)
        records = detect_scene(scene, config=config, models=models)
    write_detections_csv(args.out, [r.detections for r in records])
    write_stages(args.out, records)
    plan.mark()
    n = sum(len(r.detections) for r in records)
    failed = [r.frame for r in records if "registration-failed" in r.flags]
    print(f"wrote {args.out}: {n} detections in {len(records)} frames"
          + (f" ({args.executor}, {args.workers} chunks)" if chunked else "")
          + (f"; registration failed on frames {failed}" if failed else ""))
    return 0


def evaluate_files(scene_dir: Path, detections: Path, *, config: Config, radius: float) -> dict[str, Any]:
    """Evaluate a detections CSV (and its stages file, when present) against a scene directory.

    Figures are given for the observable region (vehicles that the current and the L previous frames
    all saw, from the scene's true homographies: what a background model can detect) and for the full
    frame.
    """
    from wamival.detect.detections_io import read_detections_csv
    from wamival.detect.evaluate import (
        evaluate_detections,
        evaluate_points,
        observable_points,
        observable_truths,
    )
    from wamival.errors import InputError
    from wamival.scene.directory import open_scene

    scene = open_scene(scene_dir)
    frames = read_detections_csv(detections)
    first, last = frames[0].frame, frames[-1].frame  # consecutive, as the reader checks
    if (first, last) != (1, len(scene)):
        raise InputError(
            f"{detections} holds frames {first}..{last} but the scene {scene_dir} has frames "
            f"1..{len(scene)}; scoring a part of the scene would misstate precision and recall, so detect "
            "over the whole scene (`wamival detect`)"
        )
    truths = {}
    homs = {}
    for f in scene:
        if f.truth is None:
            raise ValueError(f"{scene_dir}: frame {f.index} has no ground truth; evaluation needs it")
        truths[f.index] = f.truth
        if f.cur_from_prev is not None:
            homs[f.index] = f.cur_from_prev
    seen = observable_truths(truths, homs, scene.shape, config.background.n_frames)
    result: dict[str, Any] = {"scene": str(scene_dir), "detections": str(detections), "radius": radius,
                              "region": "observable (covered by the L previous frames)"}

    def in_region(points: dict) -> dict:
        return observable_points(points, homs, scene.shape, config.background.n_frames)

    final_points = {fd.frame: fd.xy for fd in frames if "warm-up" not in fd.flags}
    final = evaluate_points(in_region(final_points), seen, radius)
    result["overall"] = final["overall"]
    result["per_frame"] = final["per_frame"]
    result["full_frame"] = evaluate_detections(frames, truths, radius)["overall"]
    stages = read_stages(detections, config.refine.dr_threshold)
    if stages is not None:
        result["stages"] = {name: evaluate_points(in_region(points), seen, radius)["overall"]
                            for name, points in stages.items()}
        result["stages"]["final"] = final["overall"]
    return result


def run_evaluate(args: argparse.Namespace, config: Config) -> int:
    result = evaluate_files(args.scene, args.detections, config=config, radius=args.radius)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    o, ff = result["overall"], result["full_frame"]
    print(f"frames {len(result['per_frame'])}  radius {args.radius:g} px")
    print(f"full frame: precision {ff['precision']:.3f}  recall {ff['recall']:.3f}  F1 {ff['f1']:.3f}  "
          f"(tp {ff['tp']}, fp {ff['fp']}, fn {ff['fn']})")
    print(f"observable region (vehicles the current and the L previous frames all saw): precision "
          f"{o['precision']:.3f}  recall {o['recall']:.3f}  F1 {o['f1']:.3f}  "
          f"(tp {o['tp']}, fp {o['fp']}, fn {o['fn']})")
    if result.get("stages"):
        print("  stages, observable region:")
    for name, s in result.get("stages", {}).items():
        label = {"background": "background only", "dr": "+ N_dr", "final": "+ rules + N_lp"}[name]
        print(f"  {label:16s} precision {s['precision']:.3f}  recall {s['recall']:.3f}  F1 {s['f1']:.3f}")
    return 0
