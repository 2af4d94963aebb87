#!/usr/bin/env python3
"""The detector's front-end stages against an earlier revision of the same code, on the same inputs.

Each stage function is taken twice: from the working tree, and from ``--against REV`` (its module's
source at that git revision, loaded beside the current package). Both run on the same inputs, captured
from the front end on frames of a scene preset (seed 7) or on ``panning_frames``; their results
must be equal (else the bench stops), and they are timed in rounds (each side once per round, so a
change of load hits both): the median of ``--repeats`` rounds after a warm-up call, with the spread,
and the ratio with its spread from the extremes.

Stages: the border strips (``border_median``), the uint8 median of the L aligned frames
(``median_uint8``), the coarse ORB matching (``_match``), the labelling of the candidates' mask
(``connected_components``), the all-frames footprint (``footprint_mask``).

    python bench/detect_stages.py --against fd40085~3 [--frames default|panWxH|denseWxH] [--repeats 7]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import Timing, ratio  # noqa: E402  (the benches' median-of-repeats timing)

ROOT = Path(__file__).resolve().parents[1]


def module_at(revision: str, path: str, name: str):
    """The module at ``path`` (relative to the repository root) as it was at git ``revision``."""
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{revision}:{path}"], check=True,
                            capture_output=True, text=True).stdout
    spec = importlib.util.spec_from_loader(name, loader=None)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    exec(compile(source, f"{revision}:{path}", "exec"), module.__dict__)  # noqa: S102 (our own source)
    return module


def interleaved(sides: dict[str, object], repeats: int) -> dict[str, Timing]:
    for f in sides.values():
        f()
    runs: dict[str, list[float]] = {k: [] for k in sides}
    for _ in range(repeats):
        for k, f in sides.items():
            t0 = time.perf_counter()
            f()
            runs[k].append(time.perf_counter() - t0)
    return {k: Timing(tuple(v)) for k, v in runs.items()}


def captured_front_end(frames: list[np.ndarray]):
    """The background result and the coarse features of the last frame pair, as the front end made them."""
    from wamival.config import Config
    from wamival.detect.pipeline import FrontEnd
    from wamival.detect.registration import coarse_features

    config = Config()
    front = FrontEnd(config)
    captured = {}
    update = front.background.update

    def capture(img, hom):
        captured["r"] = update(img, hom)
        return captured["r"]

    front.background.update = capture
    for f in frames:
        front.step(f)
    prev, cur = (coarse_features(f, config=config.registration) for f in frames[-2:])
    return config, captured["r"], prev, cur


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--against", required=True, help="the git revision to compare with (e.g. a commit)")
    ap.add_argument("--frames", default="default", metavar="PRESET",
                    help="a scene preset, or panWxH / denseWxH (bench/detect_throughput.py's panning frames)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    from wamival.cli import OMP_WAIT_POLICY

    os.environ.setdefault("OMP_WAIT_POLICY", OMP_WAIT_POLICY)  # as the CLI runs, before torch loads
    import cv2
    import torch

    from detect_throughput import _preset_frames
    from wamival.detect import background, candidates, registration

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    from wamival.scene.synthetic import make_scene

    frames = _preset_frames(args.frames, 8, 7, make_scene)
    config, r, prev, cur = captured_front_end(frames)
    old_bg = module_at(args.against, "src/wamival/detect/background.py", "old_background")
    old_reg = module_at(args.against, "src/wamival/detect/registration.py", "old_registration")
    old_cand = module_at(args.against, "src/wamival/detect/candidates.py", "old_candidates")
    mask = candidates.difference_mask(frames[-1], r.background, r.valid, config=config.candidates)
    valid0 = background.footprint_mask(r.background.shape, r.cur_from_older)
    median0 = background.median_uint8(r.aligned)
    outside = int((~valid0).sum())

    def border(module):
        def run():
            aligned, bg, valid = r.aligned.copy(), median0.copy(), valid0.copy()
            module.border_median(aligned, bg, valid, r.cur_from_older, config.background.min_frames)
            return aligned, bg, valid
        return run

    stages = {
        f"border strips ({outside} px outside the all-frames region)": (border(old_bg), border(background)),
        f"median of {len(r.aligned)} aligned frames": (lambda: old_bg.median_uint8(r.aligned),
                                                      lambda: background.median_uint8(r.aligned)),
        f"ORB matching ({len(prev.xy)} x {len(cur.xy)} descriptors)": (
            lambda: old_reg._match(prev.descriptors, cur.descriptors, config.registration),
            lambda: registration._match(prev.descriptors, cur.descriptors, config.registration)),
        f"labelling the candidates' mask ({len(candidates.connected_components(mask)[0])} blobs)": (
            lambda: old_cand.connected_components(mask), lambda: candidates.connected_components(mask)),
        "footprint of the aligned frames": (
            lambda: old_bg.footprint_mask(r.background.shape, r.cur_from_older),
            lambda: background.footprint_mask(r.background.shape, r.cur_from_older)),
    }
    shape = frames[0].shape
    print(f"front-end stages, {shape[1]}x{shape[0]} frame, {args.against} against the working tree, "
          f"{args.repeats} rounds, {args.threads} threads, load average {os.getloadavg()[0]:.1f}")
    for label, (old, new) in stages.items():
        a, b = old(), new()
        same = all(np.array_equal(x, y) for x, y in zip(a, b, strict=True)) if isinstance(a, tuple) \
            else np.array_equal(a, b)
        if not same:
            raise SystemExit(f"{label}: the two revisions give different results")
        t = interleaved({"before": old, "now": new}, args.repeats)
        print(f"  {label}: before {t['before'].format('ms', 1e3, 1)}, now {t['now'].format('ms', 1e3, 1)}, "
              f"{ratio(t['before'], t['now'])}")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
