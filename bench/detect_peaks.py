"""Full-frame detection F1 against the N_lp peak merge radius (``refine.dedupe_px``), per scene seed.

The CNN outputs do not depend on the merge radius, so each seed's default-preset scene is detected
once (shipped weights, the configuration's precision) and its per-frame candidates, N_dr
probabilities, N_lp placement and heat maps are cached under ``--cache`` (``.npz``, one per seed and
frame count); every radius then re-runs only the pure last step
(:func:`wamival.detect.refine.detections_from_outputs`). Scoring as ``wamival evaluate``'s full frame:
a detection is a true positive when an unmatched moving vehicle lies within 10 px (one-to-one),
frames 6..``--frames`` (the warm-up frames are left out).

With ``--explain`` each false positive is classified by its nearest other detection and the nearest
moving vehicle (a duplicate of a matched detection, a stopped or parked vehicle, clutter), and each
missed vehicle by the stage that lost it (no candidate blob, N_dr rejected it, its detection matched a
neighbouring vehicle, or N_lp found no peak on it).

Run: ``PYTHONPATH=src .venv/bin/python bench/detect_peaks.py --seeds 7 --radii 4 5 6 7 8``
(tuning seed 7; the hidden seeds are measured with the chosen radius only).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import sys
import time
from pathlib import Path

import numpy as np

from wamival.config import Config
from wamival.detect.evaluate import evaluate_detections, match_points
from wamival.detect.models import load_default_models
from wamival.detect.pipeline import Detector
from wamival.detect.refine import detections_from_outputs, route_blobs
from wamival.scene.synthetic import make_scene
from wamival.types import Candidates, FrameDetections, GroundTruth, LPPlacement


def _cache_path(cache: Path, seed: int, frames: int, config: Config) -> Path:
    """One file per seed, frame count and every setting the CNN outputs depend on."""
    upstream = (config.registration, config.background, config.candidates, config.cnn,
                dataclasses.replace(config.refine, dedupe_px=0.0, lp_threshold=0.5, peak_margin_px=0.0))
    digest = hashlib.sha256(repr(upstream).encode()).hexdigest()[:10]
    return cache / f"default_seed{seed}_frames{frames}_{digest}.npz"


def detect_and_cache(seed: int, frames: int, config: Config, cache: Path) -> Path:
    """Detect the scene once and store what the last detection step needs (plus the ground truth)."""
    path = _cache_path(cache, seed, frames, config)
    if path.exists():
        return path
    cache.mkdir(parents=True, exist_ok=True)
    detector = Detector(config, load_default_models())
    arrays: dict[str, np.ndarray] = {}
    t0 = time.perf_counter()
    for f in make_scene("default", seed=seed, frames=frames):
        rec = detector.step(f.image, f.index)
        k = f"f{f.index}_"
        c = rec.candidates
        arrays[k + "flags"] = np.array(rec.flags, dtype="U32")
        arrays[k + "cand_xy"], arrays[k + "cand_area"], arrays[k + "cand_bbox"] = c.xy, c.area, c.bbox
        arrays[k + "dr_prob"], arrays[k + "lp_origins"] = rec.dr_prob, rec.lp.origins
        arrays[k + "lp_heatmaps"] = rec.lp_heatmaps
        arrays[k + "lp_members_len"] = np.array([len(m) for m in rec.lp.members], np.int64)
        arrays[k + "lp_members"] = (np.concatenate(rec.lp.members) if rec.lp.members
                                    else np.zeros(0, np.int64))
        arrays[k + "truth_xy"], arrays[k + "truth_moving"] = f.truth.xy, f.truth.moving
        arrays[k + "truth_id"], arrays[k + "truth_velocity"] = f.truth.ids, f.truth.velocity
    np.savez_compressed(path, **arrays)
    print(f"seed {seed}: detected {frames} frames in {time.perf_counter() - t0:.0f} s -> {path}",
          file=sys.stderr)
    return path


def load_outputs(path: Path, frames: int):
    data = np.load(path)
    out = []
    for i in range(1, frames + 1):
        k = f"f{i}_"
        lens = data[k + "lp_members_len"]
        members = tuple(np.split(data[k + "lp_members"], np.cumsum(lens)[:-1])) if len(lens) else ()
        out.append({
            "frame": i, "flags": tuple(str(s) for s in data[k + "flags"]),
            "candidates": Candidates(data[k + "cand_xy"], data[k + "cand_area"], data[k + "cand_bbox"]),
            "dr_prob": data[k + "dr_prob"],
            "placement": LPPlacement(data[k + "lp_origins"], members),
            "heatmaps": data[k + "lp_heatmaps"],
            "truth": GroundTruth(i, data[k + "truth_id"], data[k + "truth_xy"], data[k + "truth_velocity"],
                                 data[k + "truth_moving"], np.full(len(data[k + "truth_id"]), np.nan),
                                 np.full(len(data[k + "truth_id"]), np.nan)),
        })
    return out


def detections_at(outputs, config: Config) -> list[FrameDetections]:
    result = []
    for o in outputs:
        if o["flags"]:
            result.append(FrameDetections(o["frame"], (), None, o["flags"]))
            continue
        result.append(detections_from_outputs(o["frame"], o["candidates"], o["dr_prob"], o["placement"],
                                              o["heatmaps"], config=config.refine, cnn=config.cnn))
    return result


def _nearest(points: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return np.hypot(*(points - xy).T) if len(points) else np.array([np.inf])


def explain(frames: list[FrameDetections], outputs, config: Config) -> dict[str, object]:
    """Classify each false positive and each miss (first rule that holds wins)."""
    fp = {"duplicate (within 10 px of a matched detection)": 0, "on a stopped / parked vehicle": 0,
          "clutter": 0}
    fn = {"no candidate blob": 0, "N_dr rejected": 0, "one detection for two vehicles (direct)": 0,
          "one detection for two vehicles (N_lp)": 0, "routed to N_lp, no peak": 0, "other": 0}
    dup_px: list[float] = []
    for fd, o in zip(frames, outputs, strict=True):
        if "warm-up" in fd.flags:
            continue
        xy, truth, c = fd.xy.reshape(-1, 2), o["truth"], o["candidates"]
        moving = truth.xy[truth.moving]
        pairs = match_points(xy, moving, 10.0)
        det_hit = np.zeros(len(xy), bool)
        det_hit[pairs[:, 0]] = True
        car_hit = np.zeros(len(moving), bool)
        car_hit[pairs[:, 1]] = True
        for i in np.flatnonzero(~det_hit):
            d = _nearest(xy[det_hit], xy[i]).min()
            if d <= 10:
                fp["duplicate (within 10 px of a matched detection)"] += 1
                dup_px.append(float(d))
            elif _nearest(truth.xy[~truth.moving], xy[i]).min() <= 10:
                fp["on a stopped / parked vehicle"] += 1
            else:
                fp["clutter"] += 1
        kept = o["dr_prob"] >= config.refine.dr_threshold
        to_lp = route_blobs(c, kept, config=config.refine)
        for j in np.flatnonzero(~car_hit):
            x, y = moving[j]
            b = c.bbox
            inside = ((b[:, 0] - 3 <= x) & (x <= b[:, 0] + b[:, 2] + 2)
                      & (b[:, 1] - 3 <= y) & (y <= b[:, 1] + b[:, 3] + 2))
            near = inside | (_nearest(c.xy, moving[j]) <= 10) if len(c) else np.zeros(0, bool)
            d = _nearest(xy, moving[j])
            if not near.any():
                fn["no candidate blob"] += 1
            elif not kept[near].any():
                fn["N_dr rejected"] += 1
            elif d.min() <= 10:
                source = fd.detections[int(np.argmin(d))].source
                fn[f"one detection for two vehicles ({'direct' if source == 'direct' else 'N_lp'})"] += 1
            elif to_lp[near & kept].any():
                fn["routed to N_lp, no peak"] += 1
            else:
                fn["other"] += 1
    out: dict[str, object] = {"fp": fp, "fn": fn}
    if dup_px:
        q = np.percentile(dup_px, [10, 50, 90])
        out["duplicate px p10/p50/p90"] = tuple(round(float(v), 1) for v in q)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[7])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--radii", type=float, nargs="+", default=None,
                    help="refine.dedupe_px values (default: the configuration's)")
    ap.add_argument("--cache", type=Path, default=Path("out/detect_peaks"))
    ap.add_argument("--explain", action="store_true")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="SECTION.KEY=VALUE for the detector (repeatable)")
    args = ap.parse_args(argv)
    config = Config().with_overrides(args.overrides)
    radii = args.radii or [config.refine.dedupe_px]
    f1s: dict[float, list[float]] = {r: [] for r in radii}
    for seed in args.seeds:
        outputs = load_outputs(detect_and_cache(seed, args.frames, config, args.cache), args.frames)
        truths = {o["frame"]: o["truth"] for o in outputs}
        for r in radii:
            cfg = dataclasses.replace(config, refine=dataclasses.replace(config.refine, dedupe_px=r))
            frames = detections_at(outputs, cfg)
            o = evaluate_detections(frames, truths)["overall"]
            f1s[r].append(o["f1"])
            line = (f"seed {seed} dedupe_px {r:g}: full frame P {o['precision']:.4f} R {o['recall']:.4f} "
                    f"F1 {o['f1']:.4f} (tp {o['tp']}, fp {o['fp']}, fn {o['fn']})")
            if args.explain:
                line += f"  fp: {explain(frames, outputs, cfg)}"
            print(line, flush=True)
    for r in radii:
        v = np.array(f1s[r])
        print(f"dedupe_px {r:g}: F1 mean {v.mean():.4f} min {v.min():.4f} max {v.max():.4f} "
              f"std {v.std():.4f} over seeds {args.seeds}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
