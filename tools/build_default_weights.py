"""Rebuild the package's default trained pair (``src/wamival/weights``) from synthetic scenes.

Run ``python tools/build_default_weights.py --out src/wamival/weights`` (a maintainer's script, outside
the package; the shipped card's ``built_by`` names its former place, ``wamival.detect.default_weights``,
with the same seeds and options). It renders the training
scenes of :data:`TRAINING_SEEDS` (default preset, synthetic camera), trains both CNNs with
:class:`wamival.config.TrainingConfig` defaults and writes the safetensors files and the
model card. Seeds in :data:`HELD_OUT_SEEDS` are never used for training: the benchmarks and the
quality test evaluate on them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

#: Scenes (default preset, synthetic camera) the shipped weights were trained on.
TRAINING_SEEDS: tuple[int, ...] = (101, 102)
#: Frames per training scene.
TRAINING_FRAMES = 30
#: Seeds kept out of training for evaluation.
HELD_OUT_SEEDS: tuple[int, ...] = (7, 8)


def main(argv: list[str] | None = None) -> int:
    import torch

    from wamival.config import Config
    from wamival.detect.models import save_models
    from wamival.detect.training import collect_training_data, train_models
    from wamival.scene.synthetic import make_scene

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="models directory to write")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    ap.add_argument(
        "--frames", type=int, default=TRAINING_FRAMES, help=f"frames per scene (default {TRAINING_FRAMES})"
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = Config()
    options = config.training
    t0 = time.perf_counter()
    scenes = [make_scene("default", seed=s, frames=args.frames) for s in TRAINING_SEEDS]
    data = collect_training_data(
        scenes, config=config, options=options, names=[f"default seed {s}" for s in TRAINING_SEEDS]
    )
    models = train_models(data, config=config, options=options)
    card = dict(models.card)
    card["scenes"] = [
        {"preset": "default", "seed": s, "frames": args.frames, "camera": "synthetic"} for s in TRAINING_SEEDS
    ]
    card["held_out_seeds"] = list(HELD_OUT_SEEDS)
    card["build_seconds"] = time.perf_counter() - t0
    save_models(args.out, models.dr, models.lp, card)
    print(f"wrote {args.out} in {card['build_seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
