"""``wamival wpafb DIR``: check a converted WPAFB 2009 directory and say what it holds."""

from __future__ import annotations

import argparse
from typing import Any

from wamival.config import Config
from wamival.options import number

__all__ = ["register", "run", "summary_lines"]


def register(subparsers: Any) -> None:
    """Add ``wpafb`` to the ``wamival`` command."""
    parser = subparsers.add_parser(
        "wpafb",
        help="check a converted WPAFB 2009 directory (frames, ground truth, homographies)",
        description=(
            "Open DIR the way every command reads WPAFB data (frames frame000001.png... in DIR or "
            "DIR/frames, *truth*.csv, *homograph*.csv|mat or TransformationMatrices*.mat), check every "
            "file, and print what was found. Options default to the [wpafb] section of the configuration."
        ),
    )
    parser.add_argument("root", metavar="DIR", help="the converted WPAFB directory")
    parser.add_argument("--truth", metavar="CSV", help="the ground-truth CSV (default: *truth*.csv in DIR)")
    parser.add_argument("--homographies", metavar="FILE",
                        help="the homography CSV or MAT file (default: found in DIR)")
    parser.add_argument("--truth-offset", type=int, metavar="K",
                        help="FRAME_NUMBER - K is the frame number (default 99: frame 1 is truth frame 100)")
    parser.add_argument("--moving-threshold-px", type=number(low=0), metavar="PX",
                        help="displacement per frame from which a vehicle is moving (default 1.6 = 0.8 m)")
    parser.add_argument("--decode", action="store_true",
                        help="also decode every frame (slow on real 12000x10000 frames)")
    parser.set_defaults(func=run)


def summary_lines(scene: Any) -> list[str]:
    """What a :class:`~wamival.scene.wpafb.WpafbScene` holds, as printable lines."""
    import numpy as np

    meta = scene.metadata()
    h, w = scene.shape
    suffix = scene.frame_paths[0].suffix.lstrip(".")
    lines = [f"frames: {len(scene)} of {w}x{h} px ({suffix}) in {scene.frame_paths[0].parent}"]
    if meta["truth"] is None:
        lines.append("ground truth: none found (name it with --truth)")
    else:
        truths = [scene.truth(t) for t in range(1, len(scene) + 1)]
        counts = np.array([len(gt) for gt in truths])
        moving = np.array([int(gt.moving.sum()) for gt in truths])
        vehicles = len(np.unique(np.concatenate([gt.ids for gt in truths])))
        offset = meta["truth_offset"]
        lines.append(
            f"ground truth: {meta['truth']}: {int(counts.sum())} points of {vehicles} vehicles on "
            f"FRAME_NUMBER {1 + offset}..{len(scene) + offset}; {counts.mean():.1f} per frame, "
            f"{moving.mean():.1f} moving (>= {meta['moving_threshold_px']:g} px per frame)"
        )
    if scene.homographies is None:
        lines.append("homographies: none found (velocities assume stabilised frames)")
    else:
        m = scene.homographies.matrices
        shift = np.hypot(m[:, 0, 2] / m[:, 2, 2], m[:, 1, 2] / m[:, 2, 2])
        median = f"median translation {np.median(shift):.1f} px per frame" if len(m) else "no frame pairs"
        lines.append(f"homographies: {meta['homographies']}: {len(m)} matrices, {median}")
    return lines


def run(args: argparse.Namespace, config: Config) -> int:
    from wamival.progress import progress
    from wamival.scene.wpafb import open_wpafb

    scene = open_wpafb(
        args.root,
        truth=args.truth,
        homographies=args.homographies,
        truth_offset=config.wpafb.truth_offset if args.truth_offset is None else args.truth_offset,
        moving_threshold_px=(
            config.wpafb.moving_threshold_px if args.moving_threshold_px is None else args.moving_threshold_px
        ),
    )
    decoded = 0
    if args.decode:
        decoded = sum(1 for _ in progress(scene, total=len(scene), desc="decoding", unit="frame"))
    print("\n".join(summary_lines(scene)))
    print(f"wpafb: {args.root} is readable" + (f" ({decoded} frames decoded)" if args.decode else ""))
    return 0
