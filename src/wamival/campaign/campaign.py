"""A validation campaign end to end: check, clean run into the replay cache, every Test(s, k), the store.

:func:`prepare_campaign` does everything that can fail on bad input before any work: it reads the scene
and its ground truth, checks the campaign against them (:func:`~wamival.campaign.campaign_config.
validate_campaign`), loads the models and opens the results store (``--resume`` with a store of another
configuration is refused here). :func:`run_campaign` then builds (or reuses) the replay cache in
``OUT/cache`` with one detector pass over the scene, and runs every (target, strategy, norm, attack
budget, s, k) as an independent task over that read-only cache with
:func:`~wamival.campaign.runner.run_into_store` on an executor (local processes or Ray,
:mod:`wamival.campaign.executors`), one committed record per run.
Each worker loads the models, the cache and the wrapped networks once (:class:`CampaignWorker`, built
by :func:`load_worker` as the executor's per-worker ``setup``), not once per run.

The store's configuration is ``{"campaign": <the campaign>, "config": <Config.to_dict()>,
"models_sha256": <digest of both networks' weights>}``, so ``--resume`` with other models is refused
too. The run configuration is the package's with the campaign's ``validate`` section (engine, criterion,
distance, same-location distance, ...) and the tracker's ``max_steps`` set to the campaign's ``steps``,
so the clean tracks have that length; the adversary's search knobs are its ``[adversary]`` section.
The replay cache is rebuilt when the scene, the weights, the detector's configuration, the track span
or the targets differ from those it was built from.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wamival.campaign.campaign_config import CampaignConfig, validate_campaign
from wamival.campaign.executors import Executor, LocalExecutor
from wamival.campaign.runner import RunSummary, run_into_store
from wamival.campaign.store import STORE_FILENAME, ResultsStore, open_store
from wamival.config import Config
from wamival.validate.records import RunKey, RunRecord

__all__ = [
    "ATTACKS_DIRNAME",
    "CACHE_DIRNAME",
    "cache_for",
    "campaign_run_config",
    "CampaignResult",
    "CampaignTask",
    "CampaignWorker",
    "describe",
    "load_campaign_models",
    "load_worker",
    "models_digest",
    "prepare_campaign",
    "PreparedCampaign",
    "replay_cache",
    "run_campaign",
    "run_task",
    "task_key",
    "tracker_runs",
    "WorkerSpec",
]

CACHE_DIRNAME = "cache"
#: Where an image-space campaign writes each run's attacked scene directory.
ATTACKS_DIRNAME = "attacks"


@dataclass(frozen=True)
class CampaignTask:
    """One run for a worker: its key and the thresholds E of its verdicts (plain, picklable values).

    Everything else a run needs (distance, same-location distance, engine, criterion, the search's
    knobs) is the worker's configuration, the campaign's run configuration.
    """

    key: RunKey
    thresholds: tuple[float, ...]


def task_key(task: CampaignTask) -> RunKey:
    return task.key


@dataclass(frozen=True)
class WorkerSpec:
    """What a worker loads once, before its first run (plain, picklable values)."""

    cache_dir: str
    models: str | None
    config: dict[str, Any]
    threads: int = 1
    certify: bool = False
    #: threat = "image": the scene directory, the ``[image]`` table and where attacks are written
    scene: str | None = None
    image: dict[str, Any] | None = None
    attacks_dir: str | None = None
    #: threat = "image": the grid has several (strategy, norm, budget) settings, so each attack
    #: directory's name carries its setting (:func:`wamival.imagespace.realise.attack_dirname`)
    attack_names_with_setting: bool = False


def load_campaign_models(models: str | None, cnn: Any = None):  # -> DetectorModels
    """The campaign's models: a directory, a user's pair as ``module:function`` (``cnn``, the run's
    ``cnn`` section, fills in what its networks do not declare), or the package's shipped models when
    None."""
    from wamival.detect.models import resolve_models

    return resolve_models(models, cnn)


class CampaignWorker:
    """One worker's read-only state, loaded once and reused for every run the worker is given.

    The executor builds it once per worker with :func:`load_worker` (``setup`` of
    :meth:`~wamival.campaign.executors.Executor.map`: in this process, as a pool initializer, or in a
    Ray actor) and passes it to :func:`run_task`. It holds the configuration, the detector models, the
    replay cache (the clean detections and tracks) and the networks wrapped for the test generator;
    each run still gets its own :class:`~wamival.validate.adversary.Adversary` (its engine and random
    state fresh), so a run's record does not depend on which runs the worker did before.
    """

    def __init__(self, config: Config, models: Any, cache: Any, *, certify: bool = False,
                 image: Any = None) -> None:
        self.config = config
        self.models = models
        self.cache = cache
        self.wrappers: dict[str, Any] = {}
        self.certify = certify
        self._certifier: Any = None
        #: threat = "image": a :class:`wamival.imagespace.worker.ImageWorker` (None: the window model)
        self.image = image

    def certifier(self):  # -> RunCertifier
        """The run certifier of this worker (its window bounds memoised across the worker's runs)."""
        if self._certifier is None:
            from wamival.certify.run import RunCertifier
            from wamival.certify.window import WindowCertifier

            windows = WindowCertifier(self.models, self.config, wrappers=self.wrappers)
            self._certifier = RunCertifier(self.cache, windows, self.config)
        return self._certifier

    def adversary(self, norm: str, attack_budget: float):  # -> Adversary
        """A fresh adversary for one run (the rest of its settings the configuration's), sharing this
        worker's wrapped networks."""
        from wamival.validate.adversary import Adversary

        return Adversary(self.models, self.config, norm, float(attack_budget), wrappers=self.wrappers)


def load_worker(spec: WorkerSpec) -> CampaignWorker:
    """Load a worker's state: torch threads, configuration, models, the replay cache, both wrappers."""
    import torch

    from wamival.validate.adversary import Adversary
    from wamival.validate.replay import ReplayCache

    torch.set_num_threads(spec.threads)
    config = Config.from_dict(spec.config)
    worker = CampaignWorker(config, load_campaign_models(spec.models, config.cnn),
                            ReplayCache.load(spec.cache_dir, config=config), certify=spec.certify)
    if spec.image is not None:
        from wamival.imagespace.worker import load_image_worker

        worker.image = load_image_worker(spec, worker.cache)
    # any setting wraps the networks; auto fits every norm, whatever engine the campaign names
    probe = Adversary(worker.models, config, engine="auto", wrappers=worker.wrappers)
    for net in ("dr", "lp"):
        probe.wrapper(net)
    return worker


def run_task(worker: CampaignWorker, task: CampaignTask) -> RunRecord:
    """Run one Test(s, k) on a worker's loaded state: attack, replay, measure."""
    from wamival.validate.adversary import make_strategy
    from wamival.validate.test import run_test

    k, v = task.key, worker.config.validate
    if worker.image is not None:
        return worker.image.run(worker, task)
    record = run_test(worker.cache, k.target, k.s, k.k, strategy=make_strategy(k.strategy),
                      adversary=worker.adversary(k.norm, k.attack_budget), thresholds=task.thresholds,
                      distance=v.distance, same_location_px=v.same_location_px)
    return worker.certifier().certify(record) if worker.certify else record


@dataclass
class PreparedCampaign:
    """A checked campaign, ready to run (the store is open)."""

    campaign: CampaignConfig
    config: Config
    out: Path
    scene: Any
    targets: tuple[int, ...]
    start_points: dict[int, np.ndarray]
    models: Any
    store: ResultsStore
    cache_dir: Path | None = None


def models_digest(models: Any) -> str:
    """SHA-256 (hex) of both networks' weights: what the results and the cache depend on (not the card)."""
    import hashlib

    digest = hashlib.sha256()
    for net in (models.dr, models.lp):
        for name, tensor in sorted(net.state_dict().items()):
            digest.update(name.encode())
            digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


#: Sub-packages whose code decides what a replay cache holds (the detections and the clean tracks).
CACHED_CODE = ("detect", "track")


def code_digest(packages: tuple[str, ...] = CACHED_CODE) -> str:
    """SHA-256 (hex) of the package version and the sources of ``packages``: a cache built by other
    detector or tracker code (an upgrade, a local edit) is rebuilt instead of silently reused."""
    import hashlib

    import wamival

    root = Path(wamival.__file__).parent
    digest = hashlib.sha256(wamival.__version__.encode())
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def campaign_run_config(config: Config, campaign: CampaignConfig) -> Config:
    """``config`` with the campaign's ``validate`` section and the tracker's ``max_steps`` set to the
    campaign's track length."""
    return dataclasses.replace(config, validate=campaign.validate,
                               track=dataclasses.replace(config.track, max_steps=campaign.validate.steps))


def tracker_runs(campaign: CampaignConfig, *, config: Config, out: str | Path
                 ) -> list[tuple[CampaignConfig, Config, Path]]:
    """One (campaign, configuration, output directory) per tracker of ``campaign.trackers``.

    A single tracker writes into ``out`` itself; several write into ``out/<tracker>`` each, and share
    one replay cache in ``out/cache`` (the clean detector run does not depend on the tracker).
    """
    out = Path(out)
    several = len(campaign.trackers) > 1
    return [
        (dataclasses.replace(campaign, trackers=(tracker,)),
         dataclasses.replace(config, track=dataclasses.replace(config.track, tracker=tracker)),
         out / tracker if several else out)
        for tracker in campaign.trackers
    ]


def prepare_campaign(campaign: CampaignConfig, *, config: Config, out: str | Path,
                     resume: bool = False, cache_dir: str | Path | None = None) -> PreparedCampaign:
    """Every check before work: scene, ground truth, grid, targets, models, the store (see module doc).

    Raises
    ------
    FileNotFoundError, NotADirectoryError
        A scene or models directory is missing.
    FileExistsError
        The store exists and ``resume`` is false.
    ValueError
        Anything else (grid outside the track, unknown targets, a store of another configuration, ...).
    """
    from wamival.scene.directory import open_scene

    out = Path(out)
    scene = open_scene(campaign.scene)
    first, last = campaign.first_frame, campaign.first_frame + campaign.validate.steps - 1
    validate_campaign(campaign, n_frames=len(scene))
    truths = {f: scene.frame(f).truth for f in range(first, last + 1)}
    if any(t is None for t in truths.values()):
        raise ValueError(f"campaign: the scene {campaign.scene} has no ground truth for frames "
                         f"{first}..{last}; targets are ground-truth vehicles")
    targets = validate_campaign(campaign, n_frames=len(scene), truths=truths)
    assert targets is not None
    run_config = campaign_run_config(config, campaign)
    models = load_campaign_models(campaign.models, run_config.cnn)
    from wamival.detect.models import check_models_match

    check_models_match(models, run_config.cnn, context="campaign: ")
    if campaign.certify and run_config.cnn.precision != "fp32":
        raise ValueError(f"campaign: certify = true bounds the fp32 networks, but cnn.precision is "
                         f"{run_config.cnn.precision}; run the campaign with --set cnn.precision=fp32")
    from wamival.detect.inference import inference_nets

    # an unavailable cnn.device or cnn.precision fails here, before the store or the cache is made
    inference_nets(models, precision=run_config.cnn.precision, device=run_config.cnn.device)
    points = {t: truths[first].position_of(t) for t in targets}
    campaign_dict = dataclasses.asdict(campaign)
    if campaign.threat == "window":  # the window model's stores stay those of before the threat key
        del campaign_dict["threat"], campaign_dict["image"]
    else:
        from wamival.imagespace.threat import check_patch_fits

        check_patch_fits(campaign.image, tuple(scene.shape))
    store_config = {"campaign": campaign_dict, "config": run_config.to_dict(),
                    "models_sha256": models_digest(models), "inputs": scene_digests(campaign.scene)}
    store = open_store(out / STORE_FILENAME, store_config, resume=resume,
                       fixed={"cnn.precision": run_config.cnn.precision})
    # only the lock holder writes here, so a .part is a killed run's leftover (the shared cache's too)
    for directory in {out, *(() if cache_dir is None else (Path(cache_dir).parent,))}:
        remove_stale_parts(directory)
    return PreparedCampaign(campaign, run_config, out, scene, targets, points, models, store,
                            None if cache_dir is None else Path(cache_dir))


#: Suffixes of a scene directory's image files, recorded by name and size (not content: frames are
#: large, and a regenerated scene changes its other files anyway).
_IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".ntf", ".nitf", ".jpg", ".jpeg")


def scene_digests(scene_dir: str | Path) -> dict[str, str]:
    """What a campaign's results depend on in its scene directory, for the store to compare on resume.

    ``{"files/<name>": sha256}`` of every file directly in the directory that is not an image
    (``scene.json``, ``ground_truth.csv``, ``homographies.csv``, a WPAFB truth CSV or MAT file), and
    ``"frames"``: the SHA-256 of the list of image files (in the directory and in ``frames/``) with
    their sizes. A regenerated scene (another seed) changes them, so ``--resume`` refuses it, naming
    the file.
    """
    import hashlib

    root = Path(scene_dir)
    digests: dict[str, str] = {}
    listing = hashlib.sha256()
    for folder in (root, root / "frames"):
        if not folder.is_dir():
            continue
        for path in sorted(folder.iterdir()):
            if not path.is_file():
                continue
            name = str(path.relative_to(root))
            if path.suffix.lower() in _IMAGE_SUFFIXES:
                listing.update(f"{name}\t{path.stat().st_size}\n".encode())
            elif path.parent == root and not path.name.startswith("."):
                digest = hashlib.sha256()
                with path.open("rb") as fh:
                    for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                        digest.update(block)
                digests[f"files/{path.name}"] = digest.hexdigest()
    digests["frames (names and sizes)"] = listing.hexdigest()
    return digests


def remove_stale_parts(directory: Path) -> list[Path]:
    """Remove what killed runs left in ``directory``: temporary ``.*.part`` files and directories of
    the atomic writes (:mod:`wamival.io`) and ``.*.old`` copies. Returns what was removed."""
    import shutil

    removed = []
    for path in sorted(directory.glob(".*")):
        if path.name.endswith((".part", ".old")):
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def cache_for(prepared: PreparedCampaign, *, show_progress: bool | None = None):  # -> ReplayCache
    """The replay cache in ``OUT/cache``: reused when it was built from the same inputs, else rebuilt."""
    c = prepared.campaign
    return replay_cache(prepared.scene, c.scene, prepared.cache_dir or prepared.out / CACHE_DIRNAME,
                        config=prepared.config, models=prepared.models, start_frame=c.first_frame,
                        steps=c.validate.steps, start_points=prepared.start_points,
                        show_progress=show_progress)


def replay_cache(scene: Any, scene_dir: str | Path, directory: Path, *, config: Config, models: Any,
                 start_frame: int, steps: int, start_points: dict[int, np.ndarray],
                 show_progress: bool | None = None, replace: bool = True):  # -> ReplayCache
    """The replay cache in ``directory``: reused when it was built from the same scene, weights,
    detector configuration, track span, targets and detector/tracker code (:func:`code_digest`), else
    (re)built with one detector pass (with ``replace`` false, an existing directory of other inputs is
    refused instead of replaced)."""
    from wamival.validate.replay import ReplayCache, build_cache, cache_key

    sections = ("registration", "background", "candidates", "cnn", "refine")
    detection = {k: config.to_dict()[k] for k in sections}
    key = cache_key(str(Path(scene_dir).resolve()), scene.metadata(), models_digest(models), detection,
                    start_frame, steps, {str(t): p for t, p in start_points.items()},
                    {"warmup_frames": config.track.warmup_frames}, {"code": code_digest()})
    if directory.is_dir():
        try:
            cache = ReplayCache.load(directory, config=config)
        except (FileNotFoundError, ValueError):
            cache = None
        if cache is not None and cache.key == key:
            return cache
        if not replace:
            raise ValueError(f"{directory} is not a replay cache of this scene, these models, track span, "
                             "targets and code; give a new cache directory (it is built there)")
    return build_cache(iter(scene), directory, config=config, models=models, start_frame=start_frame,
                       steps=steps, start_points=start_points, key=key, overwrite=True,
                       show_progress=show_progress)


@dataclass(frozen=True)
class CampaignResult:
    """What a campaign pass did: the run counts, where the store is, and its wall times."""

    summary: RunSummary
    total: int
    store_path: Path
    cache_s: float
    runs_s: float


def run_campaign(
    prepared: PreparedCampaign,
    *,
    executor: Executor | None = None,
    retry_failed: bool = False,
    show_progress: bool | None = None,
) -> CampaignResult:
    """Build or reuse the replay cache, then run every pending run into the store (closing it).

    The runs go to ``executor`` (default: this process); a worker runs torch on one thread when the
    executor runs several at once, else on two.
    """
    c = prepared.campaign
    executor = LocalExecutor(1) if executor is None else executor
    try:
        t0 = time.perf_counter()
        cache = cache_for(prepared, show_progress=show_progress)
        t1 = time.perf_counter()
        spec = WorkerSpec(str(cache.directory), c.models, prepared.config.to_dict(),
                          threads=1 if executor.workers > 1 else 2, certify=c.certify)
        if c.threat == "image":
            settings = len(c.strategies) * len(c.norms) * len(c.attack_budgets)
            spec = dataclasses.replace(spec, scene=c.scene, image=dataclasses.asdict(c.image),
                                       attacks_dir=str(prepared.out / ATTACKS_DIRNAME),
                                       attack_names_with_setting=settings > 1)
        tasks = [CampaignTask(key, tuple(c.thresholds)) for key in c.run_keys(prepared.targets)]
        summary = run_into_store(prepared.store, tasks, run_task, key_of=task_key, setup=load_worker,
                                 setup_arg=spec, executor=executor, retry_failed=retry_failed,
                                 show_progress=show_progress)
        return CampaignResult(summary, len(tasks), prepared.store.path, t1 - t0, time.perf_counter() - t1)
    finally:
        prepared.store.close()


def pending_runs(prepared: PreparedCampaign, *, retry_failed: bool = False) -> int:
    """How many runs of the grid the store does not hold yet (or holds as failures, with
    ``retry_failed``): the work of this pass."""
    done = prepared.store.done_keys(include_failed=not retry_failed)
    return sum(1 for key in prepared.campaign.run_keys(prepared.targets) if key not in done)


def describe(prepared: PreparedCampaign) -> str:
    """One line naming the campaign's size."""
    c = prepared.campaign
    n = len(c.run_keys(prepared.targets))
    return (f"{len(prepared.targets)} targets {list(prepared.targets)} x {len(c.strategies)} strategies x "
            f"{len(c.norms)} norms x {len(c.attack_budgets)} attack budgets x {len(c.validate.starts)} s x "
            f"{len(c.validate.lengths)} k = {n} runs; tracks of {c.validate.steps} steps from frame "
            f"{c.first_frame}")

