"""``wamival simulate``: write a synthetic scene directory (frames, ground truth, homographies)."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from wamival.config import Config
from wamival.options import integer

__all__ = ["format_summary", "register", "run", "scene_config"]


def register(subparsers: Any) -> None:
    """Add ``simulate`` to the ``wamival`` command."""
    parser = subparsers.add_parser(
        "simulate",
        help="write a synthetic WAMI scene (frames, ground truth, homographies, contact sheet)",
        description=(
            "Render a synthetic WAMI scene into OUT_DIR: frames/frame000001.png..., ground_truth.csv "
            "(frame,id,x,y,vx,vy,moving,length,width), homographies.csv, scene.json and contact_sheet.png. "
            "Options default to the [scene] section of the configuration."
        ),
    )
    parser.add_argument("out_dir", metavar="OUT_DIR", help="directory to create")
    parser.add_argument("--preset", choices=("small", "default", "wpafb"),
                        help="frame size: small 1024x1024, default 2048x2048, wpafb 12000x10000")
    parser.add_argument("--frames", type=integer(low=1), metavar="N", help="number of frames")
    parser.add_argument("--seed", type=integer(low=0), metavar="S",
                        help="random seed (same seed, same bytes)")
    parser.add_argument("--camera", choices=("synthetic", "wpafb"),
                        help="camera motion: synthetic jitter, or the WPAFB motion of --homographies")
    parser.add_argument("--homographies", metavar="CSV",
                        help="recorded frame-to-frame homographies (CSV or MAT) for --camera wpafb")
    parser.add_argument("--force", action="store_true",
                        help="replace OUT_DIR if an earlier `wamival simulate` wrote it")
    parser.add_argument("--no-contact-sheet", action="store_true", help="do not write contact_sheet.png")
    parser.set_defaults(func=run)


def scene_config(args: argparse.Namespace, config: Config) -> Any:
    """The [scene] configuration with the command-line options applied."""
    changes = {k: getattr(args, k) for k in ("preset", "frames", "seed", "camera", "homographies")
               if getattr(args, k, None) is not None}
    if changes.get("homographies") and "camera" not in changes:
        changes["camera"] = "wpafb"
    return dataclasses.replace(config.scene, **changes)


def format_summary(summary: dict[str, Any]) -> str:
    """The lines printed after a scene is written."""
    h, w = summary["shape"]
    lines = [
        f"scene: {w}x{h} px, {summary['frames']} frames, {summary['vehicles']} vehicles "
        f"({summary['vehicles_per_frame']:.0f} per frame on average, "
        f"{summary['moving_per_frame']:.0f} moving)",
        f"written to {summary['path']}",
    ]
    if "contact_sheet.png" in summary["files"]:
        lines.append(f"contact sheet: {summary['path']}/contact_sheet.png")
    return "\n".join(lines)


def run(args: argparse.Namespace, config: Config) -> int:
    from wamival.outputs import OutputPlan
    from wamival.scene.directory import write_scene
    from wamival.scene.synthetic import SyntheticScene

    cfg = scene_config(args, config)
    plan = OutputPlan("wamival simulate", force=args.force, inputs=[cfg.homographies])
    plan.directory(args.out_dir)
    plan.check()
    scene = SyntheticScene.from_config(cfg, config.realism)
    h, w = scene.shape
    print(f"simulate: {cfg.preset} scene, {w}x{h} px, {len(scene)} frames, seed {cfg.seed}, "
          f"{cfg.camera} camera; building the world...", flush=True)
    summary = write_scene(scene, args.out_dir, force=args.force, contact_sheet=not args.no_contact_sheet)
    plan.mark()
    print(format_summary(summary))
    return 0
