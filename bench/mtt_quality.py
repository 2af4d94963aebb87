"""Track quality of the multi-target tracker beside the paper's tracker, on scene seeds not tuned on.

The multi-target tracker's defaults (the IMM, the joint assignment, the likelihood cost and their keys)
were chosen on the default-preset scenes of seeds 3-7 (bench/mtt_diagnose.py says why tracks are lost);
the default ``--seeds`` here (41-46) were used for nothing else. For each seed (default preset,
``--density`` times its moving traffic), two streams of detections simulated from the ground truth with
the scene's true homographies:

- ``default``: the moving vehicles with 1 px noise, 10 % misses and 20 clutter detections per megapixel
  per frame (:func:`wamival.track.evaluate.detections_from_truth`, as bench/track_quality.py);
- ``gaps``: real-like gaps: each moving vehicle misses 30-45 % of its frames (its own fraction, uniform)
  in runs of 1-3 frames, with 1 px noise, and uniform clutter at the density of the moving vehicles.

Targets: the vehicles moving and in the frame on all ``--steps`` frames from ``--start`` (31 frames for
30 steps). The paper's tracker starts at the vehicle's ground-truth position (zero velocity, P0); the
multi-target tracker runs from frame 1 and the target's track is the one that holds it on the start
frame (nearest within ``track.hold_distance_px``). Both are scored over the same steps:

- *tracked*: all ``--steps`` steps within 10 px of the vehicle, never halted (deleted);
- *kept* (``gaps``): neither halted nor switched: never deleted, and within 10 px of its vehicle on every
  step where the vehicle was detected (a coast through a gap may stray, as long as it comes back);
- for the multi-target tracker over all its confirmed tracks on those frames: MOTA, IDF1, ID switches,
  HOTA (``wamival evaluate-tracks``'s libraries, match within 10 px).

The tracks scored by MOTA / IDF1 / HOTA are the ones ``wamival track --all`` writes (a deleted track's
tail after its last detection left out, ``track.multi_write_tails``).

Run: ``.venv/bin/python bench/mtt_quality.py`` (about 10 minutes on a 2-core container).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from wamival.config import TrackConfig
from wamival.scene.params import preset
from wamival.scene.synthetic import make_scene
from wamival.track.evaluate import detections_from_truth, visible_moving_targets
from wamival.track.mot import evaluate_tracks
from wamival.track.multi import run_multi_tracker
from wamival.track.multi_io import confirmed_rows
from wamival.track.tracker import run_tracker, start_from_truth
from wamival.types import Detection, FrameDetections


def gap_masks(n_vehicles: int, n_frames: int, rng: np.random.Generator) -> np.ndarray:
    """(n_vehicles, n_frames) bool, True = detected: missed runs of 1-3 frames, 30-45 % of the frames."""
    out = np.ones((n_vehicles, n_frames), bool)
    for v in range(n_vehicles):
        target = rng.uniform(0.30, 0.45)
        while True:
            row = np.ones(n_frames, bool)
            f = int(rng.integers(0, 4))
            while f < n_frames:
                run = int(rng.integers(1, 4))
                row[f : f + run] = False
                # detected runs of mean length 2 (1 - p) / p for a missed fraction p (mean missed run 2)
                f += run + 1 + int(rng.poisson(max(0.0, 2 * (1 - target) / target - 1)))
            if 0.30 <= 1 - row.mean() <= 0.45:
                break
        out[v] = row
    return out


def gap_detections(truths, homographies, shape, rng, *, noise: float) -> tuple[list[FrameDetections], dict]:
    """The ``gaps`` stream, and per vehicle id its detected mask (frame -> bool)."""
    ids = np.unique(np.concatenate([gt.ids[gt.moving] for gt in truths]))
    masks = gap_masks(len(ids), len(truths), rng)
    index = {int(i): k for k, i in enumerate(ids)}
    density = np.mean([gt.moving.sum() for gt in truths]) / (shape[0] * shape[1])
    height, width = shape
    out = []
    for t, gt in enumerate(truths):
        keep = np.array([m and masks[index[int(i)], t] for i, m in zip(gt.ids, gt.moving, strict=True)], bool)
        xy = gt.xy[keep] + rng.normal(0, noise, (int(keep.sum()), 2))
        n_clutter = rng.poisson(density * height * width)
        xy = np.vstack(
            [xy, np.c_[rng.uniform(0, width - 1, n_clutter), rng.uniform(0, height - 1, n_clutter)]]
        )
        inside = (xy[:, 0] >= 0) & (xy[:, 0] <= width - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= height - 1)
        xy = xy[inside][rng.permutation(int(inside.sum()))]
        h = homographies.get(gt.frame)
        out.append(
            FrameDetections(
                gt.frame,
                tuple(Detection(float(x), float(y), 1.0, "direct", j) for j, (x, y) in enumerate(xy)),
                h,
            )
        )
    detected = {
        int(i): {gt.frame: bool(masks[k, t]) for t, gt in enumerate(truths)} for i, k in index.items()
    }
    return out, detected


def scene_truths(seed: int, last: int, params=None) -> tuple[list, dict, tuple[int, int]]:
    """The default-preset scene's ground truth of frames 1..last, its true homographies and frame shape."""
    scene = make_scene("default", seed=seed, frames=last, params=params)
    truths, homographies = [], {}
    for frame in scene:
        truths.append(frame.truth)
        if frame.cur_from_prev is not None:
            homographies[frame.index] = frame.cur_from_prev
    return truths, homographies, scene.shape


def simulated_streams(truths, homographies, shape, seed: int) -> dict[str, tuple[list, dict | None]]:
    """The ``default`` and ``gaps`` streams of a scene (module docstring), with the gaps' detected masks."""
    rng = np.random.default_rng(seed + 2)
    default = detections_from_truth(truths, homographies, frame_shape=shape, rng=rng, noise_px=1.0,
                                    miss_rate=0.1, clutter_per_mpx=20.0)
    return {
        "default": (default, None),
        "gaps": gap_detections(truths, homographies, shape, np.random.default_rng(seed + 3), noise=1.0),
    }


def _errors(track, truths, vid) -> np.ndarray:
    return np.array([np.hypot(*(s.mean[:2] - truths[s.frame - 1].position_of(vid))) for s in track.steps])


def score(tracks: dict[int, object], truths, steps: int, detected: dict | None) -> tuple[int, int]:
    """(tracked, kept) counts over the targets; a missing track (None) counts as neither."""
    tracked = kept = 0
    for vid, track in tracks.items():
        if track is None:
            continue
        err = _errors(track, truths, vid)
        full = len(track) >= steps and not any(s.halted for s in track.steps[: steps - 1])
        tracked += full and bool(np.all(err[:steps] <= 10.0))
        if detected is not None:
            seen = np.array([detected[vid][s.frame] for s in track.steps[:steps]])
            kept += full and bool(np.all(err[:steps][seen] <= 10.0))
    return tracked, kept


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[41, 42, 43, 44, 45, 46])
    parser.add_argument("--start", type=int, default=6)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--density", type=float, default=1.0)
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        help="track.KEY=VALUE for the multi-target tracker (repeatable)",
    )
    args = parser.parse_args(argv)
    from wamival.config import Config

    multi = Config().with_overrides(["track.tracker=multi", *args.overrides]).track
    paper = TrackConfig(max_steps=args.steps)
    print(f"multi-target tracker: {', '.join(f'{k}={v}' for k, v in vars(multi).items())}")
    last = args.start + args.steps - 1
    totals: dict[str, list[float]] = {}
    for seed in args.seeds:
        t0 = time.perf_counter()
        params = preset("default")
        if args.density != 1.0:
            params = params.replace(moving_per_km_lane=params.moving_per_km_lane * args.density)
        truths, homographies, shape = scene_truths(seed, last, params)
        targets = visible_moving_targets(truths, start_frame=args.start, steps=args.steps, frame_shape=shape)
        streams = simulated_streams(truths, homographies, shape, seed)
        for name, (dets, detected) in streams.items():
            ours = run_multi_tracker(dets, config=multi, last_frame=last)
            multi_tracks, paper_tracks = {}, {}
            for vid in targets:
                start = start_from_truth(truths, vid, args.start)
                holder = ours.holder(start, args.start, max_distance=multi.hold_distance_px)
                multi_tracks[vid] = (
                    None
                    if holder is None
                    else ours.track(holder, from_frame=args.start, max_steps=args.steps)
                )
                window = [fd for fd in dets if fd.frame >= args.start]
                paper_tracks[vid] = run_tracker(window, start_xy=start, start_frame=args.start, config=paper)
            m_tracked, m_kept = score(multi_tracks, truths, args.steps, detected)
            p_tracked, p_kept = score(paper_tracks, truths, args.steps, detected)
            rows = confirmed_rows(
                ours, first_frame=args.start, last_frame=last, tails=multi.multi_write_tails
            )
            metrics = evaluate_tracks(rows, truths[args.start - 1 : last], frame_shape=shape)
            n = len(targets)
            line = (
                f"seed {seed} {name:<7} targets {n:4d} | paper tracked {p_tracked / n:6.1%}"
                + (f" kept {p_kept / n:6.1%}" if detected else "")
                + f" | multi tracked {m_tracked / n:6.1%}"
                + (f" kept {m_kept / n:6.1%}" if detected else "")
                + f" | MOTA {metrics['mota']:.3f} IDF1 {metrics['idf1']:.3f}"
                + f" IDsw {int(metrics['num_switches'])}"
                f" HOTA {metrics['hota']:.3f} | {np.mean([len(fd) for fd in dets]):.0f} det/frame"
            )
            print(line, flush=True)
            for key, value in (
                ("targets", n),
                ("paper_tracked", p_tracked),
                ("paper_kept", p_kept),
                ("multi_tracked", m_tracked),
                ("multi_kept", m_kept),
            ):
                totals.setdefault(f"{name}.{key}", []).append(value)
            for key in ("mota", "idf1", "hota", "num_switches"):
                totals.setdefault(f"{name}.{key}", []).append(metrics[key])
        print(f"  (seed {seed}: {time.perf_counter() - t0:.0f} s)", flush=True)
    print("\npooled over seeds", args.seeds)
    for name in ("default", "gaps"):
        n = sum(totals[f"{name}.targets"])
        parts = [f"{name:<7} targets {n}", f"paper tracked {sum(totals[f'{name}.paper_tracked']) / n:.1%}"]
        if name == "gaps":
            parts.append(f"paper kept {sum(totals[f'{name}.paper_kept']) / n:.1%}")
        parts.append(f"multi tracked {sum(totals[f'{name}.multi_tracked']) / n:.1%}")
        if name == "gaps":
            parts.append(f"multi kept {sum(totals[f'{name}.multi_kept']) / n:.1%}")
        parts += [
            f"mean MOTA {np.mean(totals[f'{name}.mota']):.3f}",
            f"mean IDF1 {np.mean(totals[f'{name}.idf1']):.3f}",
            f"mean HOTA {np.mean(totals[f'{name}.hota']):.3f}",
        ]
        print("  " + ", ".join(parts))
        per_seed = np.array(totals[f"{name}.multi_{'kept' if name == 'gaps' else 'tracked'}"]) / np.array(
            totals[f"{name}.targets"]
        )
        idf1 = np.array(totals[f"{name}.idf1"])
        std = per_seed.std(ddof=1) if len(per_seed) > 1 else 0.0
        print(
            f"  {'':<7} spread over seeds: multi {'kept' if name == 'gaps' else 'tracked'} "
            f"{per_seed.min():.1%}-{per_seed.max():.1%} (std {std:.1%}), "
            f"IDF1 {idf1.min():.3f}-{idf1.max():.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
