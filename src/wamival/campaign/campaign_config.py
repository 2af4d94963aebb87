"""The campaign configuration: which tracks, which Test(s, k) grid, which attacks (a TOML file).

Example::

    scene = "out/scene"          # scene directory (relative paths are relative to this file)
    models = "out/models"        # models directory; leave out for the package's shipped/cached models
    # models = "mynets:make_pair"  # or a user's pair, module:function (see wamival.detect.models)
    targets = 5                  # a number: sample among moving vehicles visible for the whole track
    # targets = [3, 8, 12]       # or a list of ground-truth vehicle ids
    start_frame = 6              # first frame of every track (default: scene frame 1)
    steps = 30                   # track length
    starts = [5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20]   # s, 1-based track steps
    lengths = [1, 2, 3, 4]       # k; attacked steps s .. s+k-1
    strategies = ["miss"]        # miss | decoy | shift
    norms = ["linf"]             # linf | l2 | l0
    epsilons = [0.1]             # budgets epsilon_0 (> 0)
    thresholds = [50.0]          # E, in the unit of the chosen distance
    distance = "max"             # sum | mean | max | count: the one the verdict uses
    same_location_px = 10.0      # epsilon of the epsilon-count and of Q1's convergence
    seed = 0                     # target sampling
    engine = "auto"              # the test generator's engine: auto (by norm) | gradient | lp | l0
    criterion = "nc"             # coverage measured on the perturbed windows: nc | ss | ds | sv | dv
    trackers = ["paper"]         # systems under test: paper | multi; both run the same grid

Keys not given take the ``[validate]`` section of the package configuration (the paper's values).
Parsing is as strict as :mod:`wamival.config` (its machinery is reused): an unknown key, a wrong type or
a value out of range raises ``ValueError`` naming the key. :func:`validate_campaign` adds the checks
that need the scene (frames, directories, targets), so that bad input fails before any work starts.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wamival.config import ValidateConfig, _build
from wamival.types import GroundTruth
from wamival.validate.records import RunKey
from wamival.vocab import ADVERSARY_CRITERIA, DISTANCES, ENGINES, NORMS, STRATEGIES, engine_norms


def _require(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise ValueError(f"campaign: {key} {message}")


def _distinct(values: Sequence[Any]) -> bool:
    return len(set(values)) == len(values)


@dataclass(frozen=True)
class CampaignConfig:
    """A validation campaign: targets x strategies x norms x epsilons x the (s, k) grid.

    Attributes
    ----------
    scene : str
        Scene directory.
    models : str or None
        Models directory, or a user's pair as ``module:function`` (the module on PYTHONPATH); None for
        the package's shipped or cached models.
    targets : tuple of int
        Ground-truth vehicle ids to attack (empty when ``sample_targets`` is used).
    sample_targets : int
        How many targets to sample (seeded) among moving vehicles visible for the whole track; 0 when
        ``targets`` lists them. In TOML both are written ``targets`` (a list or a number).
    start_frame : int or None
        Scene frame of every track's first step; None for frame 1.
    steps : int
        Track length in steps.
    starts, lengths : tuple of int
        The grid of Test(s, k): first attacked step s (1-based step of the track) and number of steps k.
    strategies, norms : tuple of str
    epsilons : tuple of float
        Perturbation budgets epsilon_0 (> 0) under each norm.
    thresholds : tuple of float
        Reliability thresholds E (>= 0) for the verdict ``distance > E``.
    distance : str
        The track distance of the verdict: sum, mean, max or count.
    same_location_px : float
        Same-location epsilon in pixels (> 0).
    seed : int
        Seed of the target sampling.
    engine : str
        The DNN test generator's engine searching the perturbations: ``auto`` (gradient for L_inf and
        L_2, l0 for L_0), ``gradient``, ``lp`` (L_inf only) or ``l0`` (L_0 only).
    criterion : str
        The coverage criterion measured on the perturbed windows: ``nc`` or an MC/DC kind.
    trackers : tuple of str
        The systems under test, ``paper`` (the single-target tracker) and/or ``multi`` (the
        multi-target tracker following the target's track): each runs the same grid over the same clean
        detector run. With more than one, each tracker's store is in its own sub-directory of the output.
    """

    scene: str
    models: str | None = None
    targets: tuple[int, ...] = ()
    sample_targets: int = 0
    start_frame: int | None = None
    steps: int = 30
    starts: tuple[int, ...] = tuple(range(5, 21))
    lengths: tuple[int, ...] = (1, 2, 3, 4)
    strategies: tuple[str, ...] = ("miss",)
    norms: tuple[str, ...] = ("linf",)
    epsilons: tuple[float, ...] = (0.1,)
    thresholds: tuple[float, ...] = (50.0,)
    distance: str = "max"
    same_location_px: float = 10.0
    seed: int = 0
    engine: str = "auto"
    criterion: str = "nc"
    trackers: tuple[str, ...] = ("paper",)

    def __post_init__(self) -> None:
        _require(bool(self.scene), "scene", "must name the scene directory")
        _require(bool(self.targets) != (self.sample_targets > 0), "targets",
                 "must be a non-empty list of vehicle ids or a number >= 1 of targets to sample")
        _require(self.sample_targets >= 0, "targets", "(a number of targets to sample) must be >= 1")
        _require(_distinct(self.targets), "targets", "lists a vehicle id twice")
        _require(self.start_frame is None or self.start_frame >= 1, "start_frame",
                 "must be >= 1 (frames are 1-based)")
        _require(self.steps >= 1, "steps", "must be >= 1")
        for name in ("starts", "lengths", "strategies", "norms", "epsilons", "thresholds"):
            values = getattr(self, name)
            _require(len(values) > 0, name, "must not be empty")
            _require(_distinct(values), name, f"lists a value twice: {list(values)}")
        _require(min(self.starts) >= 1, "starts",
                 f"(s) must be >= 1 (steps are 1-based), got {min(self.starts)}")
        _require(min(self.lengths) >= 1, "lengths", f"(k) must be >= 1, got {min(self.lengths)}")
        bad = sorted(set(self.strategies) - set(STRATEGIES))
        _require(not bad, "strategies", f"must be among {', '.join(STRATEGIES)}; unknown: {', '.join(bad)}")
        bad = sorted(set(self.norms) - set(NORMS))
        _require(not bad, "norms", f"must be among {', '.join(NORMS)}; unknown: {', '.join(bad)}")
        _require(min(self.epsilons) > 0, "epsilons",
                 f"(the budgets epsilon_0) must be > 0, got {min(self.epsilons)}")
        _require(min(self.thresholds) >= 0, "thresholds", f"(E) must be >= 0, got {min(self.thresholds)}")
        _require(self.distance in DISTANCES, "distance", f"must be one of {', '.join(DISTANCES)}")
        _require(self.same_location_px > 0, "same_location_px", "(epsilon) must be > 0 pixels")
        _require(self.engine == "auto" or self.engine in ENGINES, "engine",
                 f"must be auto or one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.engine != "auto":
            supported = engine_norms(self.engine)
            bad = sorted(set(self.norms) - set(supported))
            _require(not bad, "engine", f"= {self.engine} does not search under {', '.join(bad)} (it "
                     f"supports {', '.join(supported)}); use engine = \"auto\" or drop those norms")
        _require(len(self.trackers) > 0 and _distinct(self.trackers), "trackers",
                 f"must list paper and/or multi, each once, got {list(self.trackers)}")
        bad = sorted(set(self.trackers) - set(TRACKERS))
        _require(not bad, "trackers", f"must be among {', '.join(TRACKERS)}; unknown: {', '.join(bad)}")
        _require(self.criterion in ADVERSARY_CRITERIA, "criterion",
                 f"must be one of {', '.join(ADVERSARY_CRITERIA)}, got {self.criterion!r}")

    @classmethod
    def from_dict(
        cls, data: Mapping[str, Any], *, defaults: ValidateConfig | None = None, base_dir: Path | None = None
    ) -> CampaignConfig:
        """Build from a parsed TOML table; missing grid keys come from ``defaults`` (``[validate]``).

        Relative ``scene`` and ``models`` paths are taken relative to ``base_dir`` when it is given.
        """
        v = defaults or ValidateConfig()
        table = dict(data)
        _require("sample_targets" not in table, "sample_targets", "is written targets = N in the file")
        _require("scene" in table, "scene", 'is required: add scene = "DIR" (the scene directory)')
        merged: dict[str, Any] = {
            "steps": v.steps, "starts": list(v.starts), "lengths": list(v.lengths),
            "strategies": [v.strategy], "norms": [v.norm], "epsilons": [v.epsilon],
            "thresholds": [v.threshold], "distance": v.distance, "same_location_px": v.same_location_px,
        }
        targets = table.pop("targets", None)
        merged.update(table)
        if isinstance(targets, bool) or not isinstance(targets, (int, list)):
            raise ValueError(
                "campaign: targets is required: a list of vehicle ids or a number of targets to sample, "
                f"got {targets!r}"
            )
        if isinstance(targets, int):
            merged["sample_targets"] = targets
            _require(targets >= 1, "targets", f"(a number of targets to sample) must be >= 1, got {targets}")
        else:
            merged["targets"] = targets
        try:
            config = _build(cls, merged, "")
        except ValueError as exc:
            raise ValueError(str(exc).replace("config: ", "campaign: ", 1)) from None
        if base_dir is not None:
            config = _with_paths(config, base_dir)
        return config

    @classmethod
    def from_toml(cls, path: str | Path, *, defaults: ValidateConfig | None = None) -> CampaignConfig:
        """Read a campaign file; errors name the file."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise FileNotFoundError(f"campaign file {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"campaign file {path} is not valid TOML: {exc}") from None
        try:
            return cls.from_dict(data, defaults=defaults, base_dir=path.parent)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None

    @property
    def first_frame(self) -> int:
        """Scene frame of every track's first step."""
        return 1 if self.start_frame is None else self.start_frame

    def run_keys(self, targets: Sequence[int]) -> list[RunKey]:
        """Every run of the campaign for the given (resolved) targets, in a fixed order."""
        return [
            RunKey(int(t), s, k, strategy, norm, float(eps))
            for t in targets for strategy in self.strategies for norm in self.norms for eps in self.epsilons
            for s in self.starts for k in self.lengths
        ]


#: The systems under test a campaign can run (``track.tracker`` values).
TRACKERS: tuple[str, ...] = ("paper", "multi")


def _with_paths(config: CampaignConfig, base_dir: Path) -> CampaignConfig:
    import dataclasses

    from wamival.plugins import is_function_spec

    def resolve(p: str | None) -> str | None:
        return None if p is None else str(p if Path(p).is_absolute() else Path(base_dir) / p)

    models = config.models if config.models and is_function_spec(config.models) else resolve(config.models)
    return dataclasses.replace(config, scene=resolve(config.scene), models=models)


def eligible_targets(truths: Mapping[int, GroundTruth], *, start_frame: int, steps: int) -> tuple[int, ...]:
    """Vehicles that move at ``start_frame`` and are in every frame start_frame .. start_frame+steps-1.

    Parameters
    ----------
    truths : mapping of int to GroundTruth
        Ground truth per 1-based frame (as read by :func:`wamival.scene.groundtruth.read_ground_truth_csv`).
    """
    frames = range(start_frame, start_frame + steps)
    if any(f not in truths for f in frames):
        return ()
    first = truths[start_frame]
    ids = set(first.ids[first.moving].tolist())
    for f in frames[1:]:
        ids &= set(truths[f].ids.tolist())
    return tuple(sorted(int(i) for i in ids))


def resolve_targets(config: CampaignConfig, truths: Mapping[int, GroundTruth]) -> tuple[int, ...]:
    """The campaign's target ids: the listed ones (each checked to be eligible) or a seeded sample."""
    eligible = eligible_targets(truths, start_frame=config.first_frame, steps=config.steps)
    last = config.first_frame + config.steps - 1
    if config.targets:
        bad = [t for t in config.targets if t not in eligible]
        _require(not bad, "targets",
                 f"{bad} are not moving vehicles visible in frames {config.first_frame}..{last}; "
                 f"eligible ids: {list(eligible[:20])}{' ...' if len(eligible) > 20 else ''}")
        return tuple(config.targets)
    _require(len(eligible) >= config.sample_targets, "targets",
             f"= {config.sample_targets} but only {len(eligible)} moving vehicles are visible in frames "
             f"{config.first_frame}..{last}; ask for fewer targets or shorter tracks")
    rng = np.random.default_rng(config.seed)
    chosen = rng.choice(np.asarray(eligible, np.int64), size=config.sample_targets, replace=False)
    return tuple(sorted(int(t) for t in chosen))


def validate_campaign(
    config: CampaignConfig, *, n_frames: int, truths: Mapping[int, GroundTruth] | None = None
) -> tuple[int, ...] | None:
    """Check a campaign against its scene before any work; return the resolved targets when ``truths``.

    Checks: the scene and models directories exist; every Test(s, k) of the grid lies inside the track
    (s + k - 1 <= steps); the track lies inside the scene's frames; and, given the ground truth, that the
    targets exist (see :func:`resolve_targets`).

    Raises
    ------
    FileNotFoundError, NotADirectoryError
        A directory is missing.
    ValueError
        Anything else; the message names the key and the fix.
    """
    from wamival.plugins import is_function_spec

    for name in ("scene", "models"):
        value = getattr(config, name)
        if value is None or (name == "models" and is_function_spec(value)):
            continue
        if not Path(value).exists():
            raise FileNotFoundError(
                f"campaign: {name} directory {value} does not exist; fix {name} = in the file"
            )
        if not Path(value).is_dir():
            raise NotADirectoryError(
                f"campaign: {name} {value} is not a directory; give the {name} directory"
            )
    if "l0" in config.norms:
        _require(max(config.epsilons) <= 1, "epsilons",
                 f"must be <= 1 with the l0 norm (under l0 epsilon_0 is the fraction of a window's elements "
                 f"that may change), got {max(config.epsilons)}")
    s_max, k_max = max(config.starts), max(config.lengths)
    _require(s_max + k_max - 1 <= config.steps, "starts/lengths",
             f"reach beyond the track: Test(s={s_max}, k={k_max}) attacks steps {s_max}..{s_max + k_max - 1} "
             f"but tracks have steps = {config.steps}; lower the largest s or k or raise steps")
    last = config.first_frame + config.steps - 1
    _require(config.first_frame <= n_frames, "start_frame", f"= {config.first_frame} is after the scene's "
             f"last frame {n_frames}")
    _require(last <= n_frames, "steps",
             f"= {config.steps} from frame {config.first_frame} needs frames up to "
             f"{last} but the scene has {n_frames}; lower steps or start_frame")
    if truths is None:
        return None
    return resolve_targets(config, truths)
