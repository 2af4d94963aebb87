"""The campaign configuration: which tracks, and a grid over ``validate`` values (a TOML file).

Example::

    scene = "out/scene"          # scene directory (relative paths are relative to this file)
    models = "out/models"        # models directory; leave out for the package's shipped/cached models
    # models = "mynets:make_pair"  # or a user's pair, module:function (see wamival.detect.models)
    targets = 5                  # a number: sample among moving vehicles visible for the whole track
    # targets = [3, 8, 12]       # or a list of ground-truth vehicle ids
    start_frame = 6              # first frame of every track (default: scene frame 1)
    seed = 0                     # target sampling
    trackers = ["paper"]         # systems under test: paper | multi; both run the same grid
    certify = false              # true: every run also gets the verdict violated | certified | unknown
    threat = "window"            # window (the paper's: each CNN window on its own) | image (frame pixels)
    # any key of the [validate] section, for every run:
    steps = 30                   # track length
    starts = [5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20]   # s, 1-based track steps
    lengths = [1, 2, 3, 4]       # k; attacked steps s .. s+k-1
    distance = "max"             # sum | mean | max | count: the one the verdict uses
    same_location_px = 10.0      # two locations within this many pixels are the same (count, Q1)
    engine = "auto"              # the test generator's engine: auto (by norm) | gradient | lp | l0
    criterion = "nc"             # coverage measured on the perturbed windows: nc | ss | ds | sv | dv
    # the grid: a list of values of one [validate] key (GRID_AXES)
    strategies = ["miss"]        # validate.strategy: miss | decoy | shift
    norms = ["linf"]             # validate.norm: linf | l2 | l0
    attack_budgets = [0.1]       # validate.attack_budget: budgets epsilon_0 (> 0; <= 1 under l0)
    thresholds = [50.0]          # validate.threshold: E, in the unit of the chosen distance
    # with threat = "image" the budgets are grey levels of the uint8 frames (wamival.imagespace.threat),
    # and an [image] table sets the region (frame | patch | road), patch_px, rounds, patience, steps, ...

A campaign is its own keys (``scene``, ``models``, ``targets``, ``start_frame``, ``seed``,
``trackers``), the
``validate`` values every run shares (keys not given take the ``[validate]`` section of the package
configuration, the paper's values) and the grid's axes. Every value is read and checked by the
configuration itself (:func:`wamival.config.replace_section`): an unknown key, a wrong type or a value
out of range raises ``ValueError`` naming the key, and every combination of the grid is checked as a
``validate`` section. :func:`validate_campaign` adds the checks that need the scene (frames,
directories, targets), so that bad input fails before any work starts.
"""

from __future__ import annotations

import dataclasses
import itertools
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wamival.config import RENAMED_KEYS, ValidateConfig, parse_value, replace_section
from wamival.errors import InputError, reading, require_file
from wamival.imagespace.threat import THREATS, ImageThreat, check_image_budget
from wamival.types import GroundTruth
from wamival.validate.records import RunKey
from wamival.vocab import engine_norms

__all__ = [
    "CAMPAIGN_KEYS",
    "GRID_AXES",
    "RENAMED_CAMPAIGN_KEYS",
    "TRACKERS",
    "CampaignConfig",
    "eligible_targets",
    "read_campaign_table",
    "resolve_targets",
    "validate_campaign",
]

#: The grid's axes: a campaign file's plural key -> the ``validate`` key whose values it lists. The
#: first three span the runs; the thresholds are verdicts of every run.
GRID_AXES: dict[str, str] = {
    "strategies": "strategy", "norms": "norm", "attack_budgets": "attack_budget", "thresholds": "threshold",
}
#: The campaign's own keys, beside the ``validate`` keys and the grid's axes.
CAMPAIGN_KEYS: tuple[str, ...] = ("scene", "models", "targets", "start_frame", "seed", "trackers",
                                  "certify", "threat", "image")
#: The systems under test a campaign can run (``track.tracker`` values).
TRACKERS: tuple[str, ...] = ("paper", "multi")
#: Keys a campaign file no longer takes, and the key to write instead.
RENAMED_CAMPAIGN_KEYS: dict[str, str] = {"epsilons": "attack_budgets"}


def _require(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise ValueError(f"campaign: {key} {message}")


def _distinct(values: Sequence[Any]) -> bool:
    return len(set(values)) == len(values)


def _as_campaign_error(exc: ValueError) -> ValueError:
    text = str(exc).replace("config: validate.", "campaign: ", 1)
    return ValueError(text.replace("config: ", "campaign: ", 1))


@dataclass(frozen=True)
class CampaignConfig:
    """A validation campaign: targets x the grid (strategies x norms x attack budgets) x the (s, k) grid.

    Attributes
    ----------
    scene : str
        Scene directory.
    validate : ValidateConfig
        The values every run shares: track length ``steps``, the (s, k) grid ``starts`` x ``lengths``,
        the verdict ``distance``, ``same_location_px``, the ``engine`` and coverage ``criterion``.
    axes : tuple of (str, tuple)
        The grid: ``(validate key, values)`` per axis of :data:`GRID_AXES` that the file lists; a key
        without an axis takes its one value from ``validate`` (see :meth:`values`).
    models : str or None
        Models directory, or a user's pair as ``module:function`` (the module on PYTHONPATH); None for
        the package's shipped or cached models.
    targets : tuple of int
        Ground-truth vehicle ids to attack (empty when ``sample_targets`` is used).
    sample_targets : int
        How many targets to sample (seeded) among moving vehicles visible for the whole track; 0 when
        ``targets`` lists them. In TOML both are written ``targets`` (a list or a number).
    start_frame : int or None
        Scene frame of every track's first step (None: frame 1).
    seed : int
        Seed of the target sampling.
    trackers : tuple of str
        The systems under test, ``paper`` (the single-target tracker) and/or ``multi`` (the
        multi-target tracker following the target's track): each runs the same grid over the same clean
        detector run. With more than one, each tracker's store is in its own sub-directory of the output.
    certify : bool
        Give every run the three-valued verdict ``violated``, ``certified`` or ``unknown``
        (:mod:`wamival.certify.run`): sound bounds on the CNNs over the whole budget, lifted to the track.
    threat : {"window", "image"}
        The threat model: ``window`` (the paper's, each CNN input window perturbed on its own) or
        ``image`` (the attacker writes the attacked frames' pixels; :mod:`wamival.imagespace`). Under
        ``image`` the attack budgets are grey levels (L_inf, L_2) or pixels per frame (L_0).
    image : ImageThreat
        The image-space attacker's region and search (the ``[image]`` table; used with ``image``).
    """

    scene: str
    validate: ValidateConfig = field(default_factory=ValidateConfig)
    axes: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    models: str | None = None
    targets: tuple[int, ...] = ()
    sample_targets: int = 0
    start_frame: int | None = None
    seed: int = 0
    trackers: tuple[str, ...] = ("paper",)
    certify: bool = False
    threat: str = "window"
    image: ImageThreat = field(default_factory=ImageThreat)

    def __post_init__(self) -> None:
        _require(bool(self.scene), "scene", "must name the scene directory")
        _require(bool(self.targets) != (self.sample_targets > 0), "targets",
                 "must be a non-empty list of vehicle ids or a number >= 1 of targets to sample")
        _require(self.sample_targets >= 0, "targets", "(a number of targets to sample) must be >= 1")
        _require(_distinct(self.targets), "targets", "lists a vehicle id twice")
        _require(self.start_frame is None or self.start_frame >= 1, "start_frame",
                 "must be >= 1 (frames are 1-based)")
        _require(self.seed >= 0, "seed", f"(of the target sampling) must be >= 0, got {self.seed}")
        v = self.validate
        for name in ("starts", "lengths"):
            values = getattr(v, name)
            _require(len(values) > 0, name, "must not be empty")
            _require(_distinct(values), name, f"lists a value twice: {list(values)}")
        plural = {key: name for name, key in GRID_AXES.items()}
        for key, values in self.axes:
            _require(key in plural, "axes", f"has no axis {key!r}; the axes are {', '.join(GRID_AXES)}")
            _require(len(values) > 0, plural[key], "must not be empty")
            _require(_distinct(values), plural[key], f"lists a value twice: {list(values)}")
        _require(self.threat in THREATS, "threat", f"must be {' or '.join(THREATS)}, got {self.threat!r}")
        image = self.threat == "image"
        for strategy, norm, budget in itertools.product(self.strategies, self.norms, self.attack_budgets):
            # an image-space budget is in grey levels, checked by the image threat model
            self._check(plural, strategy=strategy, norm=norm, attack_budget=1.0 if image else budget)
            if image:
                check_image_budget(norm, budget, key="campaign: attack_budgets")
        if image:
            _require(not self.certify, "certify", "must be false with threat = \"image\" (the bounds are "
                     "over the window model's budget ball, not over frame pixels)")
        for threshold in self.thresholds:
            self._check(plural, threshold=threshold)
        if v.engine != "auto":
            supported = engine_norms(v.engine)
            bad = sorted(set(self.norms) - set(supported))
            _require(not bad, "engine", f"= {v.engine} does not search under {', '.join(bad)} (it "
                     f"supports {', '.join(supported)}); use engine = \"auto\" or drop those norms")
        _require(len(self.trackers) > 0 and _distinct(self.trackers), "trackers",
                 f"must list paper and/or multi, each once, got {list(self.trackers)}")
        bad = sorted(set(self.trackers) - set(TRACKERS))
        _require(not bad, "trackers", f"must be among {', '.join(TRACKERS)}; unknown: {', '.join(bad)}")

    def _check(self, plural: Mapping[str, str], **values: Any) -> None:
        try:
            dataclasses.replace(self.validate, **values)
        except ValueError as exc:
            gridded = [k for k in values if k in dict(self.axes)]
            names = " x ".join(plural[k] for k in gridded)
            where = f"{names} = {', '.join(str(values[k]) for k in gridded)}: " if gridded else ""
            raise ValueError(f"campaign: {where}{str(exc).removeprefix('config: ')}") from None

    def values(self, key: str) -> tuple[Any, ...]:
        """The values of ``validate`` key ``key`` in the grid: its axis, or its one ``validate`` value."""
        return dict(self.axes).get(key, (getattr(self.validate, key),))

    @property
    def strategies(self) -> tuple[str, ...]:
        return self.values("strategy")

    @property
    def norms(self) -> tuple[str, ...]:
        return self.values("norm")

    @property
    def attack_budgets(self) -> tuple[float, ...]:
        return self.values("attack_budget")

    @property
    def thresholds(self) -> tuple[float, ...]:
        return self.values("threshold")

    @classmethod
    def from_dict(
        cls, data: Mapping[str, Any], *, defaults: ValidateConfig | None = None, base_dir: Path | None = None
    ) -> CampaignConfig:
        """Build from a parsed TOML table; ``validate`` keys not given come from ``defaults``.

        Relative ``scene`` and ``models`` paths are taken relative to ``base_dir`` when it is given.
        """
        table = dict(data)
        for old, new in {**RENAMED_CAMPAIGN_KEYS, **_renamed_validate_keys()}.items():
            _require(old not in table, old, f"was renamed {new} (the attack budget epsilon_0, not the "
                     f"same-location distance same_location_px); write {new} instead")
        _require("sample_targets" not in table, "sample_targets", "is written targets = N in the file")
        _require("scene" in table, "scene", 'is required: add scene = "DIR" (the scene directory)')
        validate_keys = {f.name for f in dataclasses.fields(ValidateConfig)}
        known = set(CAMPAIGN_KEYS) | validate_keys | set(GRID_AXES)
        unknown = sorted(set(table) - known)
        _require(not unknown, f"unknown key(s) {', '.join(unknown)}:",
                 f"known: {', '.join(sorted(known))}")
        for name, key in GRID_AXES.items():
            _require(not (name in table and key in table), name,
                     f"and {key} are both given; write the values as {name} = [...] only")
        own = {k: table.pop(k) for k in CAMPAIGN_KEYS if k in table}
        grid = {key: table.pop(name) for name, key in GRID_AXES.items() if name in table}
        try:
            validate = replace_section(defaults or ValidateConfig(), table, key="validate")
            axes = []
            for name, key in GRID_AXES.items():
                if key in grid:
                    _require(isinstance(grid[key], list), name, f"must be a list of {key} values, got "
                             f"{grid[key]!r}")
                    values = tuple(parse_value(ValidateConfig, key, v, key=name) for v in grid[key])
                    axes.append((key, values))
            return _with_paths(cls(validate=validate, axes=tuple(axes), **_own_keys(own)), base_dir)
        except ValueError as exc:
            raise _as_campaign_error(exc) from None

    @classmethod
    def from_toml(cls, path: str | Path, *, defaults: ValidateConfig | None = None) -> CampaignConfig:
        """Read a campaign file; errors name the file."""
        path = Path(path)
        data = read_campaign_table(path)
        try:
            return cls.from_dict(data, defaults=defaults, base_dir=path.parent)
        except ValueError as exc:
            raise InputError(f"{path}: {exc}") from None

    @property
    def first_frame(self) -> int:
        """Scene frame of every track's first step."""
        return 1 if self.start_frame is None else self.start_frame

    def run_keys(self, targets: Sequence[int]) -> list[RunKey]:
        """Every run of the campaign for the given (resolved) targets, in a fixed order."""
        v = self.validate
        return [
            RunKey(int(t), s, k, strategy, norm, float(budget))
            for t in targets for strategy in self.strategies for norm in self.norms
            for budget in self.attack_budgets for s in v.starts for k in v.lengths
        ]


def read_campaign_table(path: str | Path) -> dict[str, Any]:
    """The TOML table of a campaign file; errors name the file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"campaign file {path} does not exist")
    what = "a campaign TOML file (UTF-8)"
    require_file(path, what)
    try:
        with reading(path, what):
            return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"campaign file {path} is not valid TOML: {exc}") from None


def _renamed_validate_keys() -> dict[str, str]:
    prefix = "validate."
    return {old.removeprefix(prefix): new.removeprefix(prefix) for old, new in RENAMED_KEYS.items()
            if old.startswith(prefix)}


def _own_keys(own: dict[str, Any]) -> dict[str, Any]:
    """The campaign's own keys from a file's table, typed (``targets``: a list or a number)."""
    out: dict[str, Any] = {}
    targets = own.get("targets")
    if isinstance(targets, bool) or not isinstance(targets, (int, list)):
        raise ValueError("campaign: targets is required: a list of vehicle ids or a number of targets to "
                         f"sample, got {targets!r}")
    if isinstance(targets, int):
        _require(targets >= 1, "targets", f"(a number of targets to sample) must be >= 1, got {targets}")
        out["sample_targets"] = targets
    else:
        out["targets"] = parse_value(CampaignConfig, "targets", targets, key="targets")
    for name in ("scene", "models", "start_frame", "seed", "trackers", "certify", "threat"):
        if name in own:
            out[name] = parse_value(CampaignConfig, name, own[name], key=name)
    if "image" in own:
        out["image"] = ImageThreat.from_dict(own["image"])
    return out


def _with_paths(config: CampaignConfig, base_dir: Path | None) -> CampaignConfig:
    from wamival.plugins import is_function_spec

    if base_dir is None:
        return config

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
    steps = config.validate.steps
    eligible = eligible_targets(truths, start_frame=config.first_frame, steps=steps)
    last = config.first_frame + steps - 1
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
    steps = config.validate.steps
    s_max, k_max = max(config.validate.starts), max(config.validate.lengths)
    _require(s_max + k_max - 1 <= steps, "starts/lengths",
             f"reach beyond the track: Test(s={s_max}, k={k_max}) attacks steps {s_max}..{s_max + k_max - 1} "
             f"but tracks have steps = {steps}; lower the largest s or k or raise steps")
    last = config.first_frame + steps - 1
    _require(config.first_frame <= n_frames, "start_frame", f"= {config.first_frame} is after the scene's "
             f"last frame {n_frames}")
    _require(last <= n_frames, "steps",
             f"= {steps} from frame {config.first_frame} needs frames up to "
             f"{last} but the scene has {n_frames}; lower steps or start_frame")
    if truths is None:
        return None
    return resolve_targets(config, truths)
