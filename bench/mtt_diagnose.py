"""Why the multi-target tracker loses its targets, and the most a perfect association could keep.

For each ``--seeds`` scene and stream of bench/mtt_quality.py (the same detections, targets and scores),
every target that is not *tracked* (``default``) or not *kept* (``gaps``) is classified by its first
failing step: what the track did there (``coast``: no detection; ``took neighbour``: another moving
vehicle's detection; ``took clutter``; ``deleted``) and where its own vehicle's detection went (``own
missed``: the stream had none; ``own taken by other``: another track's; ``own started new``: no track
took it, it started a tentative one; ``no track at start``: no track held the vehicle on the start
frame). A detection is a vehicle's when it lies within 3.5 px of it (the noise is 1 px per axis).

``--ceiling`` adds the motion model's limit: each target followed alone by the configured filter
(``multi_motion``, noise, carry) on its own detections only, with no gate (a perfect association). No
association, however good, keeps more targets than that under the same scoring: a coast through a turn
or a braking leaves the prediction more than 10 px off.

Run: ``PYTHONPATH=src .venv/bin/python bench/mtt_diagnose.py --seeds 3 4 --ceiling`` (about 2 minutes
on a 2-core container); ``--set track.KEY=VALUE`` as bench/mtt_quality.py.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys

import numpy as np
from scipy.spatial import cKDTree

from mtt_quality import scene_truths, score, simulated_streams
from wamival.config import Config
from wamival.track.evaluate import visible_moving_targets
from wamival.track.multi import MultiTargetTracker, run_multi_tracker
from wamival.track.tracker import start_from_truth
from wamival.types import FrameDetections

OWN_PX = 3.5


def _labels(dets, truths) -> list[np.ndarray]:
    """Per frame, the vehicle id of each detection (-1: clutter)."""
    out = []
    for fd, gt in zip(dets, truths, strict=True):
        xy = fd.xy.reshape(-1, 2)
        lab = np.full(len(xy), -1)
        if len(xy) and gt.moving.any():
            d, k = cKDTree(gt.xy[gt.moving]).query(xy)
            lab[d < OWN_PX] = gt.ids[gt.moving][k[d < OWN_PX]]
        out.append(lab)
    return out


def _first_failure(track, truths, vid, steps, detected) -> int | None:
    for k, s in enumerate(track.steps[:steps]):
        seen = detected is None or detected[vid][s.frame]
        err = np.hypot(*(s.mean[:2] - truths[s.frame - 1].position_of(vid)))
        if (err > 10 and seen) or (s.halted and k < steps - 1):
            return k
    return None if len(track.steps) >= steps else len(track.steps) - 1


def classify(result, dets, truths, targets, tracks, *, steps, detected) -> collections.Counter:
    labels = _labels(dets, truths)
    causes: collections.Counter = collections.Counter()
    for vid in targets:
        held = tracks[vid]
        if held is None:
            causes["no track at start"] += 1
            continue
        track_id, track = held
        bad = _first_failure(track, truths, vid, steps, detected)
        if bad is None:
            continue
        s = track.steps[bad]
        ft = result.frame(s.frame)
        lab = labels[s.frame - 1]
        if s.halted:
            did = "deleted"
        elif s.coasted:
            did = "coast"
        else:
            did = "took clutter" if lab[s.detection_index] < 0 else "took neighbour"
        own = np.flatnonzero(lab == vid)
        if not len(own):
            went = "own missed"
        else:
            holder = np.flatnonzero(ft.detection_index == own[0])
            went = ("own started new" if ft.born[holder[0]] else "own taken by other") if len(holder) else "?"
        causes[f"{did}, {went}"] += 1
    return causes


def ceiling(dets, truths, targets, config, *, start, steps, detected) -> tuple[int, int]:
    """(tracked, kept) of each target followed alone on its own detections, without a gate."""
    alone = dataclasses.replace(config, multi_gate=1e9, multi_cost="distance", delete_misses=10**6,
                                trace_limit=1e18, confirm_hits=2)
    labels = _labels(dets, truths)
    tracked = kept = 0
    for vid in targets:
        tracker, errors, seen = MultiTargetTracker(alone), [], []
        for fd, lab, gt in zip(dets, labels, truths, strict=True):
            own = tuple(fd.detections[j] for j in np.flatnonzero(lab == vid)[:1])
            if tracker.frame is None and not own:
                continue
            out = tracker.step(FrameDetections(fd.frame, own, fd.cur_from_prev))
            if start <= fd.frame < start + steps:
                errors.append(np.hypot(*(out.mean[0, :2] - gt.position_of(vid))))
                seen.append(detected is None or detected[vid][fd.frame])
        errors, seen = np.array(errors), np.array(seen)
        tracked += bool(np.all(errors <= 10))
        kept += bool(np.all(errors[seen] <= 10))
    return tracked, kept


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[3, 4])
    parser.add_argument("--start", type=int, default=6)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--ceiling", action="store_true", help="also the perfect-association limit")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="track.KEY=VALUE")
    args = parser.parse_args(argv)
    config = Config().with_overrides(["track.tracker=multi", *args.overrides]).track
    last = args.start + args.steps - 1
    totals: dict[str, collections.Counter] = {"default": collections.Counter(), "gaps": collections.Counter()}
    for seed in args.seeds:
        truths, homographies, shape = scene_truths(seed, last)
        targets = visible_moving_targets(truths, start_frame=args.start, steps=args.steps, frame_shape=shape)
        streams = simulated_streams(truths, homographies, shape, seed)
        for name, (dets, detected) in streams.items():
            result = run_multi_tracker(dets, config=config, last_frame=last)
            tracks = {}
            for vid in targets:
                holder = result.holder(start_from_truth(truths, vid, args.start), args.start,
                                       max_distance=config.hold_distance_px)
                tracks[vid] = None if holder is None else (
                    holder, result.track(holder, from_frame=args.start, max_steps=args.steps))
            tracked, kept = score({v: t and t[1] for v, t in tracks.items()}, truths, args.steps, detected)
            causes = classify(result, dets, truths, targets, tracks, steps=args.steps, detected=detected)
            tot = totals[name]
            tot.update({"targets": len(targets), "tracked": tracked, "kept": kept})
            tot.update({f"cause: {k}": v for k, v in causes.items()})
            line = f"seed {seed} {name:<7} targets {len(targets)} tracked {tracked} kept {kept}"
            if args.ceiling:
                c_tracked, c_kept = ceiling(dets, truths, targets, config, start=args.start, steps=args.steps,
                                            detected=detected)
                tot.update({"ceiling tracked": c_tracked, "ceiling kept": c_kept})
                line += f" | perfect association: tracked {c_tracked} kept {c_kept}"
            print(line, flush=True)
    for name, tot in totals.items():
        n = tot["targets"]
        head = f"\n{name}: {n} targets, tracked {tot['tracked'] / n:.1%}, kept {tot['kept'] / n:.1%}"
        if args.ceiling:
            head += (f"; perfect association tracked {tot['ceiling tracked'] / n:.1%}, "
                     f"kept {tot['ceiling kept'] / n:.1%}")
        print(head)
        for key, count in tot.most_common():
            if key.startswith("cause: "):
                print(f"  {count:4d}  {key[7:]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
