"""``wamival demo``: the main job end to end on the built-in scene.

1. Simulate the default synthetic scene (2048x2048 px, 40 frames) into ``DIR/scene``, or reuse it
   when an earlier demo made the same one.
2. Load the package's shipped models (``wamival/weights``).
3. Run a campaign (``DIR/campaign.toml``, results in ``DIR/campaign``): ``--targets`` (3) moving
   vehicles sampled among those visible for the whole track, tracks of 30 steps from frame 6 (after the
   background model's warm-up), the paper's grid s in 5..20, k in 1..4, the ``miss`` attack under
   L_inf with the attack budget epsilon_0 = ``validate.attack_budget`` and threshold E =
   ``validate.threshold``. An earlier
   demo's store with the same configuration is resumed (``--fresh`` starts over).
4. Write the report (``DIR/campaign/report/index.html``), print Q1 and Q2 as answered there and the
   path to open.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path
from typing import Any

from wamival.config import Config
from wamival.options import integer
from wamival.options import workers as workers_option

__all__ = ["DEMO_START_FRAME", "campaign_toml", "register", "run"]

#: Frame of every demo track's first step: after the L = 5 frames (``background.n_frames``) the background
#: model warms up on.
DEMO_START_FRAME = 6


def register(subparsers: Any) -> None:
    """Add ``demo`` to the ``wamival`` command."""
    parser = subparsers.add_parser(
        "demo", help="run the main job on the built-in synthetic scene",
        description="Simulate the default synthetic scene (or reuse it), run a reliability-validation "
                    "campaign over a few targets and the paper's Test(s, k) grid with the shipped models, "
                    "write the HTML report and print where it is.",
    )
    parser.add_argument("--out", metavar="DIR", default="out/demo",
                        help="output directory (default: out/demo)")
    parser.add_argument("--targets", type=integer(low=1), default=3, help="number of targets (default: 3)")
    parser.add_argument("--workers", type=workers_option, default=None,
                        help="worker processes (default: the CPU count, at most 8)")
    parser.add_argument("--fresh", action="store_true",
                        help="discard an earlier demo's campaign results and cache (the scene is kept)")
    parser.set_defaults(func=run)


#: What a demo writes into its scene and campaign directories; it replaces nothing else.
SCENE_NAMES = frozenset({"frames", "ground_truth.csv", "homographies.csv", "scene.json",
                         "contact_sheet.png"})
CAMPAIGN_NAMES = frozenset({"results.sqlite", "results.sqlite-wal", "results.sqlite-shm",
                            "results.sqlite.lock", "cache", "report"})


def _check_own(directory: Path, names: frozenset[str], what: str) -> None:
    """Refuse to replace ``directory`` when it holds anything a demo does not write (hidden markers and
    a killed run's ``.part`` leftovers aside)."""
    if not directory.exists():
        return
    if not directory.is_dir():
        raise FileExistsError(f"{directory} exists and is not {what}; move it away or choose another "
                              "--out")
    foreign = sorted(p.name for p in directory.iterdir()
                     if p.name not in names and not p.name.startswith("."))
    if foreign:
        raise FileExistsError(f"{directory} holds {', '.join(foreign[:3])}, which the demo did not write; "
                              "move them away or choose another --out")


def _same_scene(scene_dir: Path, config: Config) -> bool:
    import json

    try:
        meta = json.loads((scene_dir / "scene.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    from wamival.scene.params import preset

    s = config.scene
    params = preset(s.preset, realism=config.realism, frame_rate_hz=s.frame_rate_hz).to_dict()
    return (meta.get("source") == "synthetic" and meta.get("preset") == s.preset
            and meta.get("params") == params
            and meta.get("frames") == s.frames and meta.get("seed") == s.seed
            and meta.get("camera") == s.camera
            and all((scene_dir / "frames" / f"frame{i:06d}.png").is_file() for i in range(1, s.frames + 1)))


def campaign_toml(scene_dir: Path, config: Config, targets: int) -> str:
    """The demo's campaign file (the grid and attack of ``config.validate``)."""
    v = config.validate

    def lst(values: Any) -> str:
        return "[" + ", ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in values) + "]"

    return (
        "# written by `wamival demo`\n"
        f'scene = "{scene_dir.resolve()}"\n'
        f"targets = {targets}\n"
        f"start_frame = {DEMO_START_FRAME}\n"
        f"steps = {v.steps}\n"
        f"starts = {lst(v.starts)}\n"
        f"lengths = {lst(v.lengths)}\n"
        f'strategies = ["{v.strategy}"]\n'
        f'norms = ["{v.norm}"]\n'
        f"attack_budgets = [{v.attack_budget:g}]\n"
        f"thresholds = [{v.threshold:g}]\n"
        f'distance = "{v.distance}"\n'
        f"same_location_px = {v.same_location_px:g}\n"
    )


def run(args: argparse.Namespace, config: Config) -> int:
    from wamival.campaign.campaign import describe, prepare_campaign, run_campaign
    from wamival.campaign.campaign_config import CampaignConfig
    from wamival.campaign.commands import default_workers
    from wamival.campaign.executors import LocalExecutor
    from wamival.campaign.store import STORE_FILENAME, load_store
    from wamival.report import commands as report_commands
    from wamival.report.answers import q1_sentence, q2_sentence
    from wamival.scene.commands import format_summary
    from wamival.scene.directory import write_scene
    from wamival.scene.synthetic import SyntheticScene
    from wamival.validate.analysis import analyse

    workers = default_workers() if args.workers is None else args.workers
    out = Path(args.out)
    scene_dir = out / "scene"
    campaign_dir = out / "campaign"
    # the demo replaces only what a demo writes: a scene directory, a campaign directory
    _check_own(scene_dir, SCENE_NAMES, "a scene directory")
    _check_own(campaign_dir, CAMPAIGN_NAMES, "a campaign directory")
    if scene_dir.exists() and not (scene_dir / "scene.json").is_file():
        raise FileExistsError(
            f"{scene_dir} exists and is not a scene directory; move it away or choose another --out"
        )
    start = time.perf_counter()
    if _same_scene(scene_dir, config):
        print(f"demo: reusing the {config.scene.preset} synthetic scene in {scene_dir}")
    else:
        print(f"demo: simulating the {config.scene.preset} synthetic scene ({config.scene.frames} frames)")
        scene = SyntheticScene.from_config(config.scene, config.realism)
        summary = write_scene(scene, scene_dir, force=True, contact_sheet=True)
        print(format_summary(summary))
        if campaign_dir.exists():
            shutil.rmtree(campaign_dir)
    t_scene = time.perf_counter()
    if args.fresh and campaign_dir.exists():
        shutil.rmtree(campaign_dir)
    toml_path = out / "campaign.toml"
    toml_path.parent.mkdir(parents=True, exist_ok=True)
    toml_path.write_text(campaign_toml(scene_dir, config, args.targets), encoding="utf-8")
    campaign = CampaignConfig.from_toml(toml_path, defaults=config.validate)
    resume = (campaign_dir / STORE_FILENAME).exists()
    try:
        prepared = prepare_campaign(campaign, config=config, out=campaign_dir, resume=resume)
    except ValueError as exc:
        if "different config" not in str(exc) and "store schema" not in str(exc):
            raise
        print("demo: the earlier demo's results were made with another configuration; starting over")
        shutil.rmtree(campaign_dir)
        prepared = prepare_campaign(campaign, config=config, out=campaign_dir, resume=False)
    print(f"demo: campaign {describe(prepared)}; {workers} worker(s)")
    result = run_campaign(prepared, executor=LocalExecutor(workers))
    s = result.summary
    print(f"demo: {s.done} runs done ({s.failed} failed), {s.skipped} reused; clean run "
          f"{result.cache_s:.0f} s, runs {result.runs_s:.0f} s")
    namespace = argparse.Namespace(dir=str(campaign_dir), out=None, force=True, confidence=None,
                                   interval=None, q2_tolerance=None)
    report_commands.run(namespace, config)
    with load_store(campaign_dir / STORE_FILENAME) as store:
        analysis = analyse(store.records(), confidence=config.validate.confidence,
                           method=config.validate.interval)
    for c in analysis.convergence:
        print(f"demo: {q1_sentence(c)}")
    for m in analysis.monotonicity:
        print(f"demo: {q2_sentence(m)}")
    index = (campaign_dir / "report" / "index.html").resolve()
    elapsed = time.perf_counter() - start
    print(f"demo: done in {elapsed:.0f} s (scene {t_scene - start:.0f} s); open {index}")
    return 0
