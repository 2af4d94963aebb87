"""Detection of a long sequence in chunks on several workers (local processes or Ray), then merged.

The detector's only state is the background model's buffer of the L previous frames (and the
previous frame for registration), and it depends on nothing older: after a frame with no
registration the buffer restarts, and L frames later it holds exactly the frames a run from the
start would hold, with the same homographies. So a chunk that reports frames ``first..last`` starts
L frames earlier, at ``first - L`` (the *overlap*, warm-up frames whose records it drops), and
reports exactly what one process running the whole sequence reports for those frames.
:func:`detect_scene_chunked` plans the chunks, runs them on an executor
(:mod:`wamival.campaign.executors`) and merges the records in frame order.

What a real cluster needs: every worker opens the scene directory itself (the task carries its path,
not its frames), so the frames must be on storage all nodes see at the same path (NFS, a parallel
file system, or a copy on each node), as must a ``--models`` directory; the package and its
dependencies must be installed on every node (or shipped with a Ray runtime environment). Each chunk
reads its frames once plus L overlap frames, so chunks much longer than L keep the extra work small.

>>> [(c.start, c.first, c.last) for c in plan_chunks(20, chunks=3, overlap=5)]
[(1, 1, 7), (3, 8, 13), (9, 14, 20)]
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wamival.config import Config
from wamival.types import FrameRecord

__all__ = [
    "Chunk",
    "ChunkSpec",
    "detect_chunk",
    "detect_scene_chunked",
    "load_chunk_context",
    "plan_chunks",
]


@dataclass(frozen=True)
class Chunk:
    """Frames ``first..last`` (1-based, inclusive) reported by one worker, which starts at ``start``."""

    start: int
    first: int
    last: int


def plan_chunks(n_frames: int, *, chunks: int, overlap: int) -> list[Chunk]:
    """Split frames 1..``n_frames`` into at most ``chunks`` contiguous chunks of near-equal length.

    Each chunk but the first starts ``overlap`` frames before the first frame it reports (L, the
    background model's buffer), so its detector is warm when its own frames begin.
    """
    if n_frames < 1:
        raise ValueError(f"a scene needs at least one frame to detect in, got {n_frames}")
    if chunks < 1 or overlap < 0:
        raise ValueError(f"chunks must be >= 1 and overlap >= 0, got {chunks} and {overlap}")
    bounds = np.linspace(0, n_frames, min(chunks, n_frames) + 1).round().astype(int)
    return [Chunk(max(1, int(a) + 1 - overlap), int(a) + 1, int(b)) for a, b in zip(bounds[:-1], bounds[1:],
                                                                                 strict=True)]


@dataclass(frozen=True)
class ChunkSpec:
    """What every worker loads once: the scene directory, the models (as ``--models`` names them:
    None for the shipped pair, a directory or ``module:function``), the configuration, and the torch
    intra-op thread count of the process that split the scene.

    The CNNs' float sums are ordered by the thread count (oneDNN splits the reductions by threads), so
    a worker left at its own default (Ray gives a task one thread) differs from the single process in
    the last bits of N_lp's heat maps, and so of the regressed detections. Each worker runs with the
    splitting process's count (``cnn.threads`` when it is set) and the chunks equal one process bit
    for bit on machines of the same instruction set.
    """

    scene: str
    models: str | None
    config: dict[str, Any]
    threads: int


def load_chunk_context(spec: ChunkSpec) -> tuple[Any, Any, Config]:
    """A worker's context: the opened scene, the loaded models and the configuration."""
    import torch

    from wamival.detect.models import resolve_models
    from wamival.scene.directory import open_scene

    config = Config.from_dict(spec.config)
    torch.set_num_threads(spec.threads)
    return open_scene(spec.scene), resolve_models(spec.models, config.cnn), config


def detect_chunk(context: tuple[Any, Any, Config], chunk: Chunk) -> list[FrameRecord]:
    """The records of frames ``chunk.first..chunk.last``, without their CNN windows (to travel light)."""
    from wamival.detect.pipeline import Detector

    scene, models, config = context
    detector = Detector(config, models)
    out = []
    for index in range(chunk.start, chunk.last + 1):
        record = detector.step(scene.frame(index).image, index)
        if index >= chunk.first:
            out.append(dataclasses.replace(record, dr_windows=record.dr_windows[:0],
                                           lp_windows=record.lp_windows[:0]))
    return out


def detect_scene_chunked(scene_dir: str | Path, *, config: Config, executor: Any,
                         models: str | Path | None = None, chunks: int | None = None,
                         show_progress: bool | None = None) -> list[FrameRecord]:
    """Detect every frame of a scene directory in chunks on ``executor``; records in frame order.

    Parameters
    ----------
    scene_dir : path
        A scene directory (``wamival simulate`` / the WPAFB layout) every worker can open.
    config : Config
    executor : wamival.campaign.executors.Executor
        Local processes or Ray.
    models : str or path, optional
        What ``--models`` takes: a models directory every worker can read, or ``module:function``
        importable on every worker (default: the package's trained pair).
    chunks : int, optional
        How many chunks (default: the executor's workers).

    Returns
    -------
    list of FrameRecord
        One per frame, as :func:`wamival.detect.pipeline.detect_scene` gives them, except that the
        CNN input windows are left out (``dr_windows`` / ``lp_windows`` empty).

    Raises
    ------
    RuntimeError
        When a chunk failed (its error text and the frames it covered).
    """
    from wamival.campaign.executors import run_tasks
    from wamival.scene.directory import open_scene

    n_frames = len(open_scene(scene_dir))
    plan = plan_chunks(n_frames, chunks=chunks or executor.workers, overlap=config.background.n_frames)
    from wamival.plugins import is_function_spec

    if models is not None and not is_function_spec(str(models)):
        models = str(Path(models).resolve())
    import torch

    spec = ChunkSpec(str(Path(scene_dir).resolve()), None if models is None else str(models),
                     config.to_dict(), config.cnn.threads or torch.get_num_threads())
    outcomes = run_tasks(detect_chunk, plan, executor=executor, setup=load_chunk_context, setup_arg=spec,
                         desc="detect chunks", show_progress=show_progress)
    failed = [o for o in outcomes if not o.ok]
    if failed:
        o = failed[0]
        raise RuntimeError(f"detection of frames {o.task.first}..{o.task.last} failed: {o.error}")
    records = [r for o in outcomes for r in o.value]
    return sorted(records, key=lambda r: r.frame)
