"""Speed of the multi-target tracker (``track.tracker = "multi"``) against Stone Soup's, side by side.

Two streams of simulated detections (``--case``):

- ``scene``: the default-preset synthetic scene (2048x2048 px, ``--seed``), its moving vehicles with
  1 px noise, 10 % misses and 20 clutter detections per megapixel, the true homographies (about 300
  detections and 300-450 live tracks per frame);
- ``wpafb``: a WPAFB-sized stream (12000x10000 px): ``--targets`` vehicles at near-constant velocity
  with 10 % misses plus uniform clutter up to ``--detections`` per frame, identity camera motion; every
  clutter point starts a tentative track, so a few thousand confirmed tracks run beside many more
  tentative ones.

The wamival tracker runs every frame; the figure is the median time per frame over the frames after the
first ``--warmup`` (min-max in brackets), over ``--repeat`` runs. The baseline is Stone Soup's
``MultiTargetTracker`` built from the same components, exactly as tests/unit/track/test_multi_stonesoup.py
builds it (it makes the same tracks to 1e-6 px there): ``GNNWith2DAssignment`` over a
``DistanceHypothesiser``, ``MultiMeasurementInitiator``, the same deleters and the camera-motion carry.
Its hypothesiser pairs every track with every detection in Python, so it runs once on the first
``--ss-frames`` frames (``scene``) or on a crop of ``--ss-crop`` of the area (``wpafb``, the crop's own
per-frame time is reported, not an extrapolation).

``--set track.KEY=VALUE`` (repeatable) sets the multi-target tracker's keys, e.g. ``--set
track.multi_motion=imm``; where a key has no Stone Soup counterpart (the IMM, the joint assignment, the
look-ahead) the
baseline is Stone Soup's nearest tracker, and the output says so. ``--without-stone-soup`` times only the
wamival tracker (a second configuration in the same session, back to back).

Run: ``.venv/bin/python bench/mtt_speed.py --case scene`` (about 3 minutes on a 2-core container) and
``.venv/bin/python bench/mtt_speed.py --case wpafb`` (about 2 minutes).
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time
from pathlib import Path

import numpy as np

from wamival.config import Config, TrackConfig
from wamival.track.multi import MultiTargetTracker
from wamival.types import Detection, FrameDetections


def _scene_stream(seed: int) -> list[FrameDetections]:
    from wamival.scene.synthetic import make_scene
    from wamival.track.evaluate import detections_from_truth

    scene = make_scene("default", seed=seed, frames=36)
    truths, homographies = [], {}
    for frame in scene:
        truths.append(frame.truth)
        if frame.cur_from_prev is not None:
            homographies[frame.index] = frame.cur_from_prev
    return detections_from_truth(
        truths,
        homographies,
        frame_shape=scene.shape,
        rng=np.random.default_rng(seed),
        noise_px=1.0,
        miss_rate=0.1,
        clutter_per_mpx=20.0,
    )


def _wpafb_stream(
    seed: int,
    n_frames: int,
    n_targets: int,
    n_detections: int,
    area: tuple[float, float] = (12000.0, 10000.0),
) -> list[FrameDetections]:
    rng = np.random.default_rng(seed)
    width, height = area
    pos = rng.uniform(0, 1, (n_targets, 2)) * (width, height)
    vel = rng.normal(0, 6, (n_targets, 2))
    frames = []
    for f in range(1, n_frames + 1):
        if f > 1:
            vel = vel + rng.normal(0, 1.0, vel.shape)
            pos = pos + vel
        seen = pos[rng.random(n_targets) >= 0.1]
        seen = seen + rng.normal(0, 1.0, seen.shape)
        clutter = rng.uniform(0, 1, (max(0, n_detections - len(seen)), 2)) * (width, height)
        xy = np.vstack([seen, clutter])
        inside = (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height)
        xy = xy[inside][rng.permutation(int(inside.sum()))]
        dets = tuple(Detection(float(x), float(y), 1.0, "direct", j) for j, (x, y) in enumerate(xy))
        frames.append(FrameDetections(f, dets, np.eye(3) if f > 1 else None))
    return frames


def _time_ours(frames: list[FrameDetections], config: TrackConfig) -> tuple[np.ndarray, list[int], list[int]]:
    tracker = MultiTargetTracker(config)
    times, live, confirmed = [], [], []
    for n, fd in enumerate(frames):
        t = time.perf_counter()
        out = tracker.step(fd, frames[n + 1 : n + 1 + config.multi_lookahead])
        times.append(time.perf_counter() - t)
        live.append(len(out))
        confirmed.append(int(out.confirmed.sum()))
    return np.array(times), live, confirmed


def _time_stone_soup(frames: list[FrameDetections], config: TrackConfig) -> np.ndarray | None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "unit" / "track"))
    try:
        import test_multi_stonesoup as ref
    except ImportError as exc:
        print(f"(Stone Soup timing skipped: {exc})")
        return None
    times = []
    stamps = [time.perf_counter()]

    def tick(_frame):
        stamps.append(time.perf_counter())

    ref._stone_soup(frames, config, on_frame=tick)
    times = np.diff(stamps)
    return times


def _fmt(times: np.ndarray) -> str:
    return f"{1e3 * np.median(times):8.2f} ms ({1e3 * times.min():.2f}-{1e3 * times.max():.2f})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=("scene", "wpafb"), default="scene")
    parser.add_argument("--seed", type=int, default=21)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=5, help="frames left out of the timing (start-up)")
    parser.add_argument("--frames", type=int, default=12, help="frames of the wpafb stream")
    parser.add_argument("--targets", type=int, default=3000, help="vehicles of the wpafb stream")
    parser.add_argument("--detections", type=int, default=15000, help="detections per frame, wpafb stream")
    parser.add_argument("--ss-frames", type=int, default=10, help="frames Stone Soup runs (scene)")
    parser.add_argument("--ss-crop", type=float, default=1 / 64, help="area fraction Stone Soup runs (wpafb)")
    parser.add_argument(
        "--without-stone-soup",
        action="store_true",
        help="time only the wamival tracker (e.g. a second configuration in the same session)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        help="track.KEY=VALUE for the multi-target tracker (repeatable), e.g. track.multi_motion=imm",
    )
    args = parser.parse_args(argv)
    config = Config().with_overrides(["track.tracker=multi", *args.overrides]).track
    # Stone Soup has no IMM, no joint confirmed + tentative assignment and no multi-frame assignment: its
    # baseline is then the nearest tracker it has (constant velocity, confirmed tracks first, one frame at
    # a time), said so in the output
    ss_config = dataclasses.replace(config, multi_motion="cv", multi_association="confirmed_first",
                                    multi_lookahead=0)
    print(f"multi-target tracker: {', '.join(f'{k}={v}' for k, v in vars(config).items())}")
    if ss_config != config:
        print("Stone Soup baseline: the same keys but multi_motion=cv, multi_association=confirmed_first, "
              "multi_lookahead=0 (Stone Soup has no IMM and no multi-frame assignment; its "
              "MultiMeasurementInitiator associates confirmed tracks first)")
    print(
        f"machine: {platform.machine()}, {platform.python_implementation()} {platform.python_version()}, "
        f"numpy {np.__version__}; shared 2-core container (figures noisy)"
    )

    if args.case == "scene":
        frames = _scene_stream(args.seed)
        ss_frames = frames[: args.ss_frames]
    else:
        frames = _wpafb_stream(args.seed, args.frames, args.targets, args.detections)
        scale = np.sqrt(args.ss_crop)
        ss_frames = _wpafb_stream(
            args.seed,
            args.frames,
            int(args.targets * args.ss_crop),
            int(args.detections * args.ss_crop),
            area=(12000.0 * scale, 10000.0 * scale),
        )
    _time_ours(frames, config)  # warm-up run
    runs = [_time_ours(frames, config) for _ in range(args.repeat)]
    per_frame = np.array([np.median(t[args.warmup :]) for t, _, _ in runs])
    _, live, confirmed = runs[0]
    n_det = np.mean([len(fd) for fd in frames[args.warmup :]])
    print(
        f"\ncase {args.case}: {len(frames)} frames, {n_det:.0f} detections per frame, "
        f"{np.mean(live[args.warmup :]):.0f} live tracks per frame ({np.mean(confirmed[args.warmup :]):.0f} "
        "confirmed), after the first "
        f"{args.warmup} frames"
    )
    print(
        f"  wamival multi      median over {args.repeat} runs of the per-frame median: "
        f"{1e3 * np.median(per_frame):.2f} ms/frame "
        f"({1e3 * per_frame.min():.2f}-{1e3 * per_frame.max():.2f}),"
        f" {1 / np.median(per_frame):.0f} frames/s"
    )

    ours_small = np.array(
        [np.median(_time_ours(ss_frames, config)[0][args.warmup :]) for _ in range(args.repeat)]
    )
    ss = None if args.without_stone_soup else _time_stone_soup(ss_frames, ss_config)
    if ss is not None:
        ss_times = ss[args.warmup :]
        n_small = np.mean([len(fd) for fd in ss_frames[args.warmup :]])
        print(
            f"\nside by side on {len(ss_frames)} frames ({n_small:.0f} detections per frame"
            f"{'' if args.case == 'scene' else f', a crop of {args.ss_crop:.4g} of the area'}), "
            "per frame after "
            f"{args.warmup}:"
        )
        print(
            f"  Stone Soup MultiTargetTracker (baseline) {_fmt(ss_times)}   "
            f"over {len(ss_times)} frames, 1 run"
        )
        print(f"  wamival multi                            {_fmt(ours_small)}   median of {args.repeat} runs")
        print(
            f"  speed-up                                 {np.median(ss_times) / np.median(ours_small):8.0f}x"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
