"""``wamival track``: follow one vehicle (or, with the multi-target tracker, every one), write the tracks."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np

from wamival.config import Config
from wamival.options import integer, number

__all__ = ["parse_point", "read_detection_stream", "register", "run", "run_evaluate"]


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "track",
        help="track one vehicle (paper or multi-target tracker), or every vehicle",
        description=(
            "Track one vehicle from a start frame, with the paper's single-target Kalman tracker "
            "(--tracker paper, the default: track.tracker) or by following the track of the multi-target "
            "tracker that holds it (--tracker multi). The start is a ground-truth vehicle (--target-id) or a "
            "point (--start X,Y; x = column, y = row); --all --tracker multi writes every confirmed track "
            "instead. Detections come from --detections (a file written by the detector, with the "
            "homographies beside it or from --homographies; no scene directory is then needed except for "
            "--target-id) or, without it, from the package's detector run on the scene. One target: one CSV "
            "row per step (frame,x,y, the covariance, the associated detection, coasted, halted). --all: "
            "one row per track per frame (frame,track_id,x,y,...)."
        ),
    )
    parser.add_argument("scene_dir", metavar="SCENE_DIR", nargs="?",
                        help="scene directory (frames, ground truth); optional with --detections")
    start = parser.add_mutually_exclusive_group(required=True)
    start.add_argument("--target-id", type=int, metavar="ID", help="start on this ground-truth vehicle")
    start.add_argument("--start", metavar="X,Y", help="start point in pixels of the start frame")
    start.add_argument("--all", action="store_true", help="every confirmed track (--tracker multi)")
    parser.add_argument("--frame", type=integer(low=1), required=True, metavar="F",
                        help="start frame (1-based)")
    parser.add_argument("--steps", type=integer(low=1), metavar="N",
                        help="at most N steps (default: track.max_steps, 30)")
    parser.add_argument("--tracker", choices=("paper", "multi"),
                        help="the tracker (default: track.tracker, paper)")
    parser.add_argument("--detections", metavar="CSV", help="detections file (default: run the detector)")
    parser.add_argument("--homographies", metavar="CSV",
                        help="homographies for --detections (default: the file beside it, "
                        "<stem>_homographies.csv)")
    parser.add_argument("--models", metavar="DIR|MODULE:FUNCTION",
                        help="trained CNNs for the detector without --detections: a models directory or a "
                        "user's pair as module:function (default: the package's)")
    parser.add_argument("--out", required=True, metavar="CSV", help="output track CSV")
    parser.add_argument("--plot", metavar="PNG", help="also draw the track over the start frame")
    parser.add_argument("--force", action="store_true",
                        help="replace --out (and --plot) if an earlier `wamival track` wrote them")
    parser.set_defaults(func=run)

    evaluate = subparsers.add_parser(
        "evaluate-tracks",
        help="MOT metrics of a tracks CSV against the scene's ground truth",
        description=(
            "Score a tracks CSV (columns frame,track_id,x,y first, e.g. from `wamival track --all`) against "
            "the moving vehicles of the scene's ground truth: MOTA, MOTP, IDF1, ID switches (motmetrics), "
            "HOTA (TrackEval), GOSPA and OSPA (Stone Soup). A track matches a vehicle within --max-distance "
            "px."
        ),
    )
    evaluate.add_argument("scene_dir", metavar="SCENE_DIR", help="scene directory (ground truth)")
    evaluate.add_argument("tracks", metavar="TRACKS_CSV", help="tracks file")
    evaluate.add_argument("--max-distance", type=number(low=0, low_open=True), metavar="PX",
                          help="match distance and GOSPA/OSPA cut-off (default: validate.same_location_px)")
    evaluate.add_argument("--ospa-p", type=number(low=1), default=1.0, metavar="P",
                          help="GOSPA/OSPA order p (1)")
    evaluate.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    evaluate.set_defaults(func=run_evaluate)


def run_evaluate(args: argparse.Namespace, config: Config) -> int:
    import json

    from wamival.scene.directory import open_scene
    from wamival.track.mot import evaluate_tracks, require_libraries
    from wamival.track.multi_io import read_tracks_csv

    require_libraries()
    distance = config.validate.same_location_px if args.max_distance is None else args.max_distance
    if not distance > 0:
        raise ValueError(f"--max-distance must be > 0 px, got {distance}")
    if not args.ospa_p >= 1:
        raise ValueError(f"--ospa-p must be >= 1, got {args.ospa_p}")
    tracks = read_tracks_csv(args.tracks)
    scene = open_scene(args.scene_dir)
    last = int(tracks.frame.max())
    if last > len(scene):
        raise ValueError(
            f"{args.tracks} has frame {last} but the scene {args.scene_dir} has frames 1..{len(scene)}; "
            "evaluate the tracks against the scene they were made on"
        )
    truths = [scene.frame(f).truth for f in range(int(tracks.frame.min()), last + 1)]
    if any(t is None for t in truths):
        raise ValueError(f"the scene {args.scene_dir} has no ground truth on some frames of {args.tracks}")
    m = evaluate_tracks(tracks, truths, max_distance=distance, frame_shape=scene.shape, ospa_p=args.ospa_p)
    if args.json:
        print(json.dumps(m, sort_keys=True))
        return 0
    print(f"{args.tracks}: {int(m['frames'])} frames, {int(m['num_unique_objects'])} moving vehicles, "
          f"match within {distance:g} px")
    rows = [
        ("MOTA", f"{m['mota']:.3f}", "motmetrics"), ("MOTP (px)", f"{m['motp']:.2f}", "motmetrics"),
        ("IDF1", f"{m['idf1']:.3f}", "motmetrics"),
        ("ID switches", f"{int(m['num_switches'])}", "motmetrics"),
        ("false positives", f"{int(m['num_false_positives'])}", "motmetrics"),
        ("misses", f"{int(m['num_misses'])}", "motmetrics"),
        ("mostly tracked / lost", f"{int(m['mostly_tracked'])} / {int(m['mostly_lost'])}", "motmetrics"),
        ("HOTA", f"{m['hota']:.3f}", "TrackEval"), ("DetA / AssA", f"{m['deta']:.3f} / {m['assa']:.3f}",
                                                     "TrackEval"),
        (f"GOSPA (c={distance:g}, p={args.ospa_p:g})", f"{m['gospa']:.1f}", "Stone Soup"),
        ("OSPA", f"{m['ospa']:.2f}", "Stone Soup"),
    ]
    for name, value, library in rows:
        print(f"  {name:<24} {value:>14}   {library}")
    return 0


def parse_point(text: str) -> np.ndarray:
    """``"X,Y"`` as a (2,) float64 array; ``ValueError`` naming the expected form otherwise."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        xy = np.array([float(parts[0]), float(parts[1])])
    except ValueError:
        raise ValueError(f"--start {text!r} is not of the form X,Y (two numbers, e.g. 512.5,300)") from None
    if not np.all(np.isfinite(xy)):
        raise ValueError(f"--start {text!r} must be two finite numbers")
    return xy


def _detect(scene: Any, config: Config, last: int, models_dir: str | None) -> list[Any]:
    """Run the package's detector on frames 1..``last`` (the background model needs the earlier frames)."""
    try:
        from wamival.detect.models import resolve_models
        from wamival.detect.pipeline import detect_scene
    except ImportError as exc:
        raise ValueError(
            f"the package's detector (wamival.detect.pipeline) is not available ({exc}); pass "
            "--detections FILE with detections written by the detector"
        ) from None
    frames = (scene.frame(i) for i in range(1, last + 1))
    models = resolve_models(models_dir, config.cnn)
    records = detect_scene(frames, config=config, models=models)
    return [record.detections for record in records]


def read_detection_stream(detections: str, homographies: str | None) -> list[Any]:
    """The frames of a detections CSV with their homographies (from ``homographies`` when given).

    Raises
    ------
    ValueError
        When there are no homographies (neither the file beside the detections nor ``homographies``),
        naming the file and the fix.
    """
    from wamival.detect.detections_io import homographies_path, read_detections_csv
    from wamival.scene.homographies import read_homographies_csv

    sibling = homographies_path(detections)
    if homographies is None and not sibling.is_file():
        raise ValueError(
            f"{detections} has no homographies ({sibling.name} is not beside it); pass --homographies CSV "
            "(the camera motion, columns from_frame,to_frame,h00..h22) so that tracks follow the camera"
        )
    frames = read_detections_csv(detections)
    if homographies is None:
        return frames
    given = read_homographies_csv(homographies)
    cur_from_prev = {int(f) + 1: m for f, m in zip(given.from_frames, given.matrices, strict=True)}
    numbers = {fd.frame for fd in frames}
    stray = sorted(set(cur_from_prev) - numbers - {min(numbers)})
    if stray:
        raise ValueError(
            f"{homographies}: homographies into frame(s) {stray[:5]} outside the detections' frames "
            f"{min(numbers)}..{max(numbers)}; give the homographies of the same sequence"
        )
    return [dataclasses.replace(fd, cur_from_prev=cur_from_prev.get(fd.frame)) for fd in frames]


def run(args: argparse.Namespace, config: Config) -> int:
    from wamival.outputs import OutputPlan
    from wamival.track.evaluate import evaluate_track
    from wamival.track.track_io import write_track_csv
    from wamival.track.tracker import check_start_point, run_tracker, start_from_truth

    track_config = config.track
    if args.tracker is not None:
        track_config = dataclasses.replace(track_config, tracker=args.tracker)
    if args.steps is not None:
        track_config = dataclasses.replace(track_config, max_steps=args.steps)
    plan = OutputPlan("wamival track", force=args.force,
                      inputs=[args.scene_dir, args.detections, args.homographies, args.models])
    plan.file(args.out)
    if args.plot:
        plan.file(args.plot)
    plan.check()
    if args.all and track_config.tracker != "multi":
        raise ValueError("--all writes every track of the multi-target tracker; add --tracker multi")
    if args.homographies and not args.detections:
        raise ValueError("--homographies goes with --detections CSV; without it the detector estimates them")
    if args.scene_dir is None:
        if not args.detections:
            raise ValueError(
                "give SCENE_DIR, or --detections CSV (and its homographies) to track without one"
            )
        for flag, given in (("--target-id", args.target_id is not None), ("--plot", args.plot)):
            if given:
                raise ValueError(
                    f"{flag} needs SCENE_DIR (its ground truth / frames); give the scene directory"
                )
    scene = None
    if args.scene_dir is not None:
        from wamival.scene.directory import open_scene

        scene = open_scene(args.scene_dir)
        n_frames = len(scene)
        if not 1 <= args.frame <= n_frames:
            raise ValueError(f"--frame {args.frame} does not exist; the scene has frames 1..{n_frames}")
    start_frame = scene.frame(args.frame) if scene is not None else None
    start_xy = None
    if args.target_id is not None:
        if start_frame.truth is None:
            raise ValueError(f"frame {args.frame} has no ground truth; start with --start X,Y instead")
        start_xy = start_from_truth({args.frame: start_frame.truth}, args.target_id, args.frame)
    elif args.start is not None:
        start_xy = parse_point(args.start)
        if scene is not None:
            check_start_point(start_xy, scene.shape)
    last = args.frame + track_config.max_steps - 1
    if scene is not None:
        last = min(len(scene), last)
    if args.detections:
        detections = read_detection_stream(args.detections, args.homographies)
        numbers = [fd.frame for fd in detections]
        if not numbers[0] <= args.frame <= numbers[-1]:
            raise ValueError(
                f"--frame {args.frame} is outside the detections' frames {numbers[0]}..{numbers[-1]} "
                f"({args.detections}); pick a frame in range"
            )
    else:
        detections = _detect(scene, config, last, args.models)

    if track_config.tracker == "multi":
        from wamival.track.multi import run_multi_tracker

        result = run_multi_tracker(detections, config=track_config, last_frame=last)
        if args.all:
            from wamival.track.multi_io import write_tracks_csv

            n = write_tracks_csv(args.out, result, first_frame=args.frame, last_frame=last,
                                 tails=track_config.multi_write_tails)
            print(f"wrote {args.out}: {n} confirmed tracks on frames {args.frame}..{last}", file=sys.stderr)
            plan.mark()
            return 0
        holder = result.holder(start_xy, args.frame, max_distance=track_config.hold_distance_px)
        if holder is None:
            raise ValueError(
                f"no multi-target track within {track_config.hold_distance_px:g} px of the start point on "
                f"frame {args.frame}; start on a later frame (tracks are confirmed after track.confirm_hits "
                "detections) or raise track.hold_distance_px"
            )
        track = result.track(holder, from_frame=args.frame, max_steps=track_config.max_steps,
                             target_id=args.target_id)
        what = f"multi-target track {holder}"
    else:
        track = run_tracker(
            detections, start_xy=start_xy, start_frame=args.frame, config=track_config,
            frame_shape=scene.shape if scene is not None else None, target_id=args.target_id,
        )
        what = "track"
    write_track_csv(args.out, track)

    truths = None
    if scene is not None and (args.target_id is not None or args.plot):
        truths = {f: scene.frame(f).truth for f in range(args.frame, args.frame + len(track))}
    summary = f"{what}, {len(track)} steps from frame {args.frame}"
    if track.halted_at is not None:
        summary += f", {'deleted' if track_config.tracker == 'multi' else 'halted'} at step {track.halted_at}"
    summary += f", {sum(s.coasted for s in track.steps)} coasted"
    if args.target_id is not None and truths is not None and all(t is not None for t in truths.values()):
        ev = evaluate_track(track, truths)
        lost = "never lost" if ev.lost_step is None else f"lost at step {ev.lost_step}"
        summary += f"; error mean {ev.mean_error:.2f} px, max {ev.max_error:.2f} px, {lost}"
    print(f"wrote {args.out}: {summary}", file=sys.stderr)

    if args.plot:
        _plot(args, scene, start_frame.image, track, detections, truths)
        print(f"wrote {args.plot}", file=sys.stderr)
    plan.mark()
    return 0


def _plot(
    args: argparse.Namespace, scene: Any, image: np.ndarray, track: Any, detections: Any, truths: Any
) -> None:
    from wamival.track.plot import plot_track, start_from_frame_chain

    last = track.steps[-1].frame
    # the scene's true camera motion where known, else the detector's estimates
    chain = {fd.frame: fd.cur_from_prev for fd in detections}
    true_h = scene.homographies
    if true_h is not None:
        for f in range(args.frame + 1, last + 1):
            if f - 1 in true_h.from_frames:
                chain[f] = true_h.cur_from_prev(f)
    truth_xy = None
    if args.target_id is not None:
        rows = []
        for s in track.steps:
            gt = truths.get(s.frame)
            pos = None if gt is None else gt.position_of(args.target_id)
            rows.append([np.nan, np.nan] if pos is None else pos)
        truth_xy = np.array(rows)
    who = f"vehicle {args.target_id}" if args.target_id is not None else f"start {args.start}"
    plot_track(
        Path(args.plot), image, track, start_from_frame=start_from_frame_chain(chain, args.frame, last),
        truth_xy=truth_xy,
        title=f"{Path(args.scene_dir).name}: {who}, frame {args.frame}, {len(track)} steps",
    )
