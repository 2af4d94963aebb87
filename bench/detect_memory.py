#!/usr/bin/env python3
"""Peak extra memory of the detector on large frames, without rendering a synthetic scene.

Frames are crops of one textured ground (smooth blobs plus fine detail, grey levels ~60..190) moving
``--step`` px per frame, with a few hundred bright 8x4 px "vehicles" moving against it, so that every
stage runs (registration, the L warps, the border strips, candidates, both CNNs). The figure is the
peak resident set size while the timed frames run (sampled every 5 ms), above the level with the
frames loaded: the aim of issue 11 is at most 2 GB for one 120 Mpx frame.

    python bench/detect_memory.py [--size 12000x10000] [--timed 1] [--precision fp32]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from detect_throughput import PeakMemory, panning_frames  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="12000x10000", help="WIDTHxHEIGHT")
    ap.add_argument("--timed", type=int, default=1)
    ap.add_argument("--step", type=int, default=40, help="camera motion, px per frame")
    ap.add_argument("--precision", default="fp32")
    args = ap.parse_args(argv)
    from wamival.cli import OMP_WAIT_POLICY

    os.environ.setdefault("OMP_WAIT_POLICY", OMP_WAIT_POLICY)  # as the CLI runs, before torch loads
    import torch

    from wamival.config import Config
    from wamival.detect.models import load_default_models
    from wamival.detect.pipeline import Detector

    torch.set_num_threads(2)
    width, height = (int(v) for v in args.size.lower().split("x"))
    config = Config().with_overrides([f"cnn.precision={args.precision}"])
    seq = panning_frames(width, height, config.background.n_frames + args.timed, args.step)
    det = Detector(config, load_default_models())
    for f in seq[:config.background.n_frames]:
        det.step(f)
    with PeakMemory() as mem:
        t0 = time.perf_counter()
        for f in seq[config.background.n_frames:]:
            rec = det.step(f)
        seconds = time.perf_counter() - t0
    print(f"{width}x{height} ({width * height / 1e6:.0f} Mpx), {args.precision}: {len(rec.candidates)} "
          f"candidates, {len(rec.detections)} detections on the last frame; "
          f"{seconds / args.timed:.1f} s/frame; peak extra memory {mem.extra_mb:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
