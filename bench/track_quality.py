"""Tracking quality of the Kalman tracker on simulated detections of a default-preset synthetic scene.

For every vehicle of the scene that is in the frame and moving on all ``--steps`` frames from
``--start``, start a track at its ground-truth position and score it (:mod:`wamival.track.evaluate`):
the fraction tracked for all steps (never farther than 10 px from the vehicle, never halted) and the
mean error. Detections are the moving vehicles' ground-truth positions with Gaussian noise
(``--noise`` px per axis), ``--miss`` misses and uniform clutter (``--clutter`` per megapixel), made
by :func:`wamival.track.evaluate.detections_from_truth`.

The homography the tracker carries its state with is, per variant:

- ``true``: the scene's true ``cur_from_prev``;
- ``perturbed``: the true one followed by a random translation of ``--h-noise`` px per axis (a
  registration error of about that size);
- ``none`` (baseline): the identity, i.e. no camera-motion compensation.

Each is run with the velocity carried through the homography's Jacobian (``carry_velocity``) and with
the paper's behaviour (velocity unchanged).

``--density F`` scales the scene's moving traffic (``SceneParams.moving_per_km_lane``, i.e. the number of
moving vehicles; parked vehicles and everything else as in the preset) by F, e.g. ``--density 0.25``.
``--startup`` adds diagnostics of the start-up (nothing in the package changes): the same tracks scored
with losses counted only after step 3, and tracks started from the vehicle's true velocity instead of
zero (with the paper's P0, and with a narrow P0). A second table times the tracker against the Stone Soup
reference loop of the test suite (same decisions, see tests/unit/track/test_stonesoup_crosscheck.py).

Run: ``.venv/bin/python bench/track_quality.py`` (about a minute on a 2-core CPU container).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from _timing import ratio, timed  # bench/ is the script's directory
from wamival.config import TrackConfig
from wamival.scene.params import preset
from wamival.scene.synthetic import make_scene
from wamival.track.evaluate import detections_from_truth, evaluate_track, summarise, visible_moving_targets
from wamival.track.tracker import Track, advance, initial_step, run_tracker, start_from_truth


def _perturbed(h: np.ndarray, rng: np.random.Generator, sigma: float) -> np.ndarray:
    shift = np.eye(3)
    shift[:2, 2] = rng.normal(0.0, sigma, 2)
    return shift @ h


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--start", type=int, default=6, help="start frame of every track")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--noise", type=float, default=1.0)
    parser.add_argument("--miss", type=float, default=0.1)
    parser.add_argument("--clutter", type=float, default=20.0,
                        help="false detections per megapixel per frame")
    parser.add_argument("--h-noise", type=float, default=0.5, help="registration error (px) of 'perturbed'")
    parser.add_argument("--density", type=float, default=1.0,
                        help="factor on the preset's moving traffic (moving_per_km_lane), e.g. 0.25")
    parser.add_argument("--startup", action="store_true",
                        help="also the start-up diagnostics (losses after step 3 only, true start velocity)")
    parser.add_argument("--time-targets", type=int, default=20, help="targets timed against Stone Soup")
    parser.add_argument("--repeat", type=int, default=5, help="timed runs after a warm-up (>= 5)")
    parser.add_argument("--detector", action="store_true",
                        help="also track on the package's detector output (its own homographies)")
    parser.add_argument("--models", help="trained CNNs for --detector (default: the package's)")
    parser.add_argument("--detections", help="instead of running the detector, read its output for this "
                        "scene from a detections CSV (written by `wamival detect`)")
    args = parser.parse_args(argv)
    if not args.density > 0:
        parser.error(f"--density must be > 0, got {args.density}")

    t0 = time.perf_counter()
    last = args.start + args.steps - 1
    params = preset(args.preset)
    if args.density != 1.0:
        params = params.replace(moving_per_km_lane=params.moving_per_km_lane * args.density)
    scene = make_scene(args.preset, seed=args.seed, frames=last, params=params)
    truths, true_h = [], {}
    for frame in scene:
        truths.append(frame.truth)
        if frame.cur_from_prev is not None:
            true_h[frame.index] = frame.cur_from_prev
    shape = scene.shape
    print(f"scene {args.preset} seed {args.seed}: {len(truths)} frames of {shape[1]}x{shape[0]} px, "
          f"rendered in {time.perf_counter() - t0:.1f} s")
    window = [gt for gt in truths if args.start <= gt.frame <= last]
    per_mpx = np.mean([gt.moving.sum() for gt in window]) / (shape[0] * shape[1] / 1e6)
    print(f"traffic density x{args.density:g} (moving_per_km_lane {params.moving_per_km_lane:g}): "
          f"{per_mpx:.1f} moving vehicles per Mpx on frames {args.start}..{last}")
    targets = visible_moving_targets(truths, start_frame=args.start, steps=args.steps, frame_shape=shape)
    print(f"{len(targets)} vehicles moving and in the frame on all {args.steps} frames from frame "
          f"{args.start}; detections: noise {args.noise} px, {args.miss:.0%} misses, "
          f"{args.clutter:g} clutter/Mpx/frame")

    def quality(homographies, config, *, miss=args.miss, clutter=args.clutter):
        dets = detections_from_truth(
            truths, homographies, frame_shape=shape, rng=np.random.default_rng(args.seed + 2),
            noise_px=args.noise, miss_rate=miss, clutter_per_mpx=clutter,
        )
        evals = []
        for vid in targets:
            start = start_from_truth(truths, vid, args.start)
            track = run_tracker(dets, start_xy=start, start_frame=args.start, config=config, target_id=vid)
            evals.append(evaluate_track(track, truths))
        return summarise(evals, steps=args.steps)

    def row(label, s):
        print(f"{label:<48} {s.fraction_tracked:>8.1%} {s.mean_error:>12.2f} {s.mean_error_all:>13.2f}")

    rng = np.random.default_rng(args.seed + 1)
    variants = {
        "true": true_h,
        "perturbed": {f: _perturbed(h, rng, args.h_noise) for f, h in true_h.items()},
        "none": {f: np.eye(3) for f in true_h},
    }
    header = f"{'':<48} {'tracked':>8} {'mean err px':>12} {'mean err all':>13}"
    print("\npaper's parameters; homography the state is carried with x velocity carry")
    print(header)
    results = {}
    for name, homographies in variants.items():
        for carry_velocity in (True, False):
            config = TrackConfig(max_steps=args.steps, carry_velocity=carry_velocity)
            results[name, carry_velocity] = s = quality(homographies, config)
            row(f"{name} homography, {'Jacobian velocity' if carry_velocity else 'velocity kept (paper)'}", s)
    base = results["none", True].fraction_tracked
    if base > 0:
        print(f"fraction tracked, true homography / no compensation: "
              f"{results['true', True].fraction_tracked / base:.2f}x")

    print("\nwhat limits it (true homographies, Jacobian velocity carry)")
    print(header)
    paper = TrackConfig(max_steps=args.steps)
    row("paper's parameters (as above)", results["true", True])
    row("no misses", quality(true_h, paper, miss=0.0))
    row("no clutter", quality(true_h, paper, clutter=0.0))
    row("no misses, no clutter", quality(true_h, paper, miss=0.0, clutter=0.0))
    row("sigma_r = 2 px (R matched closer to the noise)",
        quality(true_h, dataclasses.replace(paper, sigma_r=2.0)))
    row("update at the start frame", quality(true_h, dataclasses.replace(paper, update_at_start=True)))

    if args.startup:
        _startup(truths, true_h, targets, shape, args, row, header)

    if args.detector or args.detections:
        print("\nthe package's detector output (the tracker carries with the detector's own homographies)")
        print(header)
        dets = _detector_output(scene, args)
        found = sum(len(fd) for fd in dets if args.start <= fd.frame <= last)
        print(f"({found / args.steps:.0f} detections per frame on frames {args.start}..{last})")
        config = TrackConfig(max_steps=args.steps)
        evals = []
        for vid in targets:
            start = start_from_truth(truths, vid, args.start)
            track = run_tracker(dets, start_xy=start, start_frame=args.start, config=config, target_id=vid)
            evals.append(evaluate_track(track, truths))
        row("detector output, paper's parameters", summarise(evals, steps=args.steps))
        row("simulated detections (as above)", results["true", True])

    _time_against_stone_soup(truths, true_h, targets[: args.time_targets], shape, args)
    return 0


def _tracked_after(e, steps: int, after: int, lost_px: float = 10.0) -> bool:
    """Tracked for ``steps`` steps when errors of steps 0..``after`` do not count as losses."""
    if len(e.errors) < steps:
        return False
    if e.halted_step is not None and e.halted_step < steps - 1:
        return False
    return bool(np.all(e.errors[after + 1: steps] <= lost_px))


def _startup(truths, true_h, targets, shape, args, row, header) -> None:
    """Start-up diagnostics (true homographies, paper's parameters): nothing in the package changes."""
    dets = detections_from_truth(
        truths, true_h, frame_shape=shape, rng=np.random.default_rng(args.seed + 2),
        noise_px=args.noise, miss_rate=args.miss, clutter_per_mpx=args.clutter,
    )
    frames = {fd.frame: fd for fd in dets}
    by_frame = {gt.frame: gt for gt in truths}
    paper = TrackConfig(max_steps=args.steps)

    def tracks(config, *, true_velocity):
        out = []
        for vid in targets:
            start = start_from_truth(truths, vid, args.start)
            if not true_velocity:
                out.append(run_tracker(dets, start_xy=start, start_frame=args.start, config=config,
                                       target_id=vid))
                continue
            gt = by_frame[args.start]
            v = gt.velocity[int(np.flatnonzero(gt.ids == vid)[0])]
            s0 = initial_step(start, frames[args.start], config)
            mean = np.array([start[0], start[1], v[0], v[1]])
            steps = [dataclasses.replace(s0, mean=mean, predicted_mean=mean.copy())]
            while len(steps) < config.max_steps and not steps[-1].halted and steps[-1].frame + 1 in frames:
                steps.append(advance(steps[-1], frames[steps[-1].frame + 1], config))
            out.append(Track(tuple(steps), args.start, start, vid))
        return [evaluate_track(t, truths) for t in out]

    def summary_after(evals, after):
        s = summarise(evals, steps=args.steps)
        frac = float(np.mean([_tracked_after(e, args.steps, after) for e in evals]))
        return dataclasses.replace(s, fraction_tracked=frac)

    print("\nstart-up diagnostics (true homographies, Jacobian velocity carry; scoring or start state only)")
    print(header)
    base = tracks(paper, true_velocity=False)
    row("paper's parameters (as above)", summarise(base, steps=args.steps))
    early = np.mean([e.lost_step is not None and e.lost_step <= 3 for e in base])
    print(f"  (lost in steps 1-3: {early:.1%} of the tracks; lost later: "
          f"{np.mean([e.lost_step is not None and e.lost_step > 3 for e in base]):.1%})")
    row("lost counted only after step 3", summary_after(base, 3))
    row("start from the true velocity (paper's P0)",
        summarise(tracks(paper, true_velocity=True), steps=args.steps))
    narrow = dataclasses.replace(paper, initial_std=(2.0, 2.0, 2.0, 2.0))
    row("true velocity, narrow P0 (std 2 px, 2 px/frame)",
        summarise(tracks(narrow, true_velocity=True), steps=args.steps))
    narrow_xy = dataclasses.replace(paper, initial_std=(2.0, 2.0, 20.0, 20.0))
    row("zero velocity, narrow position P0 (std 2 px)",
        summarise(tracks(narrow_xy, true_velocity=False), steps=args.steps))


def _detector_output(scene, args) -> list:
    if args.detections:
        from wamival.detect.detections_io import read_detections_csv

        return read_detections_csv(args.detections)
    from wamival.config import Config
    from wamival.detect.models import load_default_models, load_models
    from wamival.detect.pipeline import detect_scene

    models = load_models(args.models) if args.models else load_default_models()
    t = time.perf_counter()
    records = detect_scene(scene, config=Config(), models=models)
    print(f"(detector: {len(records)} frames in {time.perf_counter() - t:.0f} s)")
    return [r.detections for r in records]


def _time_against_stone_soup(truths, homographies, targets, shape, args) -> None:
    if not targets:
        return
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "unit" / "track"))
    try:
        from test_stonesoup_crosscheck import _stone_soup_track, stone_soup_detections
    except ImportError as exc:
        print(f"\n(Stone Soup timing skipped: {exc})")
        return
    dets = detections_from_truth(
        truths, homographies, frame_shape=shape, rng=np.random.default_rng(args.seed + 2),
        noise_px=args.noise, miss_rate=args.miss, clutter_per_mpx=args.clutter,
    )
    config = TrackConfig(max_steps=args.steps)
    window = [fd for fd in dets if fd.frame >= args.start]
    starts = [start_from_truth(truths, vid, args.start) for vid in targets]
    # Stone Soup's detection objects are its input format, as our FrameDetections are ours: both are
    # built before the timer, and each loop is timed as the median of --repeat runs after a warm-up
    ss_window = stone_soup_detections(window, config)
    t_ours, ours = timed(lambda: [run_tracker(window, start_xy=s, start_frame=args.start, config=config)
                                  for s in starts], repeats=args.repeat)
    t_ref, ref = timed(lambda: [_stone_soup_track(window, s, config, ss_window) for s in starts],
                       repeats=args.repeat)
    n_steps = sum(len(tr) for tr in ours)
    assert n_steps == sum(len(r) for r in ref)
    per_frame = np.mean([len(fd) for fd in window])
    print(f"\ntiming, {len(starts)} tracks, {n_steps} steps, {per_frame:.0f} detections per frame; median of "
          f"{args.repeat} runs after a warm-up (min-max):")
    print(f"  wamival tracker   {t_ours.scaled(1 / n_steps).format('ms/step', 1e3)}")
    print(f"  Stone Soup loop   {t_ref.scaled(1 / n_steps).format('ms/step', 1e3)}")
    print(f"  speed-up          {ratio(t_ref, t_ours)}")


if __name__ == "__main__":
    sys.exit(main())
