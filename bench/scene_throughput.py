"""Synthetic-scene generation throughput, in megapixels of frames per second, per preset.

A generation benchmark has no external baseline; each figure is given as a ratio to the real-time
rate of the WPAFB 2009 sensor (12000 x 10000 px at 1.25 Hz = 150 Mpx/s). Figures per preset:
building the scene (world raster, camera path, traffic) once, rendering frames in memory (the path
tests and benchmarks use; also per CPU-second, which depends less on other jobs sharing the machine),
and rendering with the scene written to disk (PNG frames, ground truth, homographies: ``wamival
simulate``).

Each figure is the median of ``--repeat`` runs (>= 5) after a warm-up run, with the min-max spread
(``bench/_timing.py``): a fresh scene is built for each build run; the same scene is rendered (and
written) again for each render run (rendering is deterministic).

Usage: ``.venv/bin/python bench/scene_throughput.py [--presets small default] [--frames 20 10] [--repeat 5]``
(``--presets wpafb --frames 2`` adds a full-size frame: about 1 minute per build run here).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import Timing, timed  # noqa: E402  (bench/)

REAL_TIME_MPX_S = 12000 * 10000 * 1.25 / 1e6


def _rate(mpx: float, t: Timing) -> str:
    """``median (min-max)`` of a rate: the spread comes from the slowest and the fastest run."""
    return f"{mpx / t.median:.1f} ({mpx / t.high:.1f}-{mpx / t.low:.1f})"


def measure(preset: str, frames: int, write: bool, repeats: int) -> dict[str, object]:
    from wamival.scene.directory import write_scene
    from wamival.scene.synthetic import make_scene

    build, scene = timed(lambda: _built(make_scene(preset, seed=0, frames=frames)), repeats=repeats)
    h, w = scene.shape
    cpu: list[float] = []

    def render() -> None:
        c0 = time.process_time()
        for _ in scene:
            pass
        cpu.append(time.process_time() - c0)

    render_t, _ = timed(render, repeats=repeats)
    mpx = frames * h * w / 1e6
    out: dict[str, object] = {"mpx_per_frame": h * w / 1e6, "build": build, "render": render_t, "mpx": mpx,
                              "render_cpu": Timing(tuple(cpu[1:]))}
    if write:
        with tempfile.TemporaryDirectory() as tmp:
            def write_once() -> None:
                shutil.rmtree(Path(tmp) / "scene", ignore_errors=True)
                write_scene(scene, Path(tmp) / "scene", contact_sheet=False, show_progress=False)

            out["write"], _ = timed(write_once, repeats=repeats)
    return out


def _built(scene):
    scene.prepare()
    return scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["small", "default"])
    parser.add_argument("--frames", nargs="+", type=int, default=[20, 10],
                        help="frames per preset, in the order of --presets")
    parser.add_argument("--repeat", type=int, default=5, help="timed runs after a warm-up (>= 5)")
    parser.add_argument("--no-write", action="store_true", help="skip the written-to-disk figure")
    args = parser.parse_args()
    if len(args.frames) != len(args.presets):
        parser.error(f"--frames needs one count per preset ({len(args.presets)}), got {len(args.frames)}")
    print(f"real-time WPAFB rate: {REAL_TIME_MPX_S:.0f} Mpx/s; each figure the median of {args.repeat} runs "
          "after a warm-up (min-max)")
    print("| preset | frame Mpx | frames | build s | render Mpx/s | x real time | Mpx per CPU-s | "
          "written Mpx/s | x real time |")
    print("|---|---|---|---|---|---|---|---|---|")
    for preset, frames in zip(args.presets, args.frames, strict=True):
        r = measure(preset, frames, write=not args.no_write and preset != "wpafb", repeats=args.repeat)
        mpx = r["mpx"]
        written = r.get("write")
        wcol = (f"{_rate(mpx, written)} | {mpx / written.median / REAL_TIME_MPX_S:.3f}" if written
                else "- | -")
        print(f"| {preset} | {r['mpx_per_frame']:.1f} | {frames} | {r['build'].format('s', digits=1)} | "
              f"{_rate(mpx, r['render'])} | {mpx / r['render'].median / REAL_TIME_MPX_S:.3f} | "
              f"{_rate(mpx, r['render_cpu'])} | {wcol} |", flush=True)


if __name__ == "__main__":
    main()
