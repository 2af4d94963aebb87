"""One validated configuration tree; every default is the value of the paper's system (DESIGN.md).

Sections are frozen dataclasses; :class:`Config` holds one of each. A tree is built from defaults, a
TOML file (``Config.from_toml``) and dotted overrides (``config.with_overrides(["track.sigma_q=4"])``);
unknown keys, wrong types and out-of-range values raise ``ValueError`` naming the key and the fix.

Time unit: one frame (0.8 s at 1.25 Hz). Velocities are pixels per frame and dt = 1 frame, so the Q
of the paper and the continuous white-noise-acceleration model agree.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wamival import vocab
from wamival.errors import InputError
from wamival.options import cpu_count

__all__ = [
    "FRAME_RATE_HZ",
    "RENAMED_KEYS",
    "AdversaryConfig",
    "BackgroundConfig",
    "CandidatesConfig",
    "CNNConfig",
    "Config",
    "DNNTestConfig",
    "parse_value",
    "RealismConfig",
    "RefineConfig",
    "RegistrationConfig",
    "replace_section",
    "SceneConfig",
    "TrackConfig",
    "TrainingConfig",
    "ValidateConfig",
    "WpafbConfig",
]

#: Frames per second of WPAFB 2009 (DESIGN.md section 1), the default of every scene.
FRAME_RATE_HZ = 1.25


def _require(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise ValueError(f"config: {key} {message}")


def _require_one_of(value: str, names: tuple[str, ...], key: str) -> None:
    _require(value in names, key, f"must be {vocab.one_of(names)}, got {value!r}")


@dataclass(frozen=True)
class SceneConfig:
    """The synthetic scene (see :mod:`wamival.scene`)."""

    preset: str = "default"
    frames: int = 40
    seed: int = 0
    frame_rate_hz: float = FRAME_RATE_HZ
    camera: str = "synthetic"
    homographies: str | None = None

    def __post_init__(self) -> None:
        _require(self.preset in ("small", "default", "wpafb"), "scene.preset",
                 "must be small, default or wpafb")
        _require(self.frames >= 1, "scene.frames", "must be >= 1")
        _require(self.frame_rate_hz > 0, "scene.frame_rate_hz", "must be > 0")
        _require(self.seed >= 0, "scene.seed", "must be >= 0")
        _require(self.camera in ("synthetic", "wpafb"), "scene.camera", "must be synthetic or wpafb")


@dataclass(frozen=True)
class WpafbConfig:
    """Reading the WPAFB 2009 data set (see :mod:`wamival.scene.wpafb`)."""

    truth_offset: int = 99
    moving_threshold_px: float = 1.6

    def __post_init__(self) -> None:
        _require(self.moving_threshold_px >= 0, "wpafb.moving_threshold_px",
                 "must be >= 0 (0.8 m per frame in pixels: 1.6 at 0.5 m/px)")


@dataclass(frozen=True)
class RegistrationConfig:
    """Frame-to-frame homography from feature points, matching and RANSAC."""

    features: str = "orb"
    max_features: int = 4000
    pyramid_scale: float = 0.5
    ransac_threshold_px: float = 2.0
    min_matches: int = 30
    refine: bool = True
    coarse_max_pixels: int = 2_000_000
    ratio: float = 0.8
    refine_grid: int = 8
    refine_tile: int = 96
    refine_points_per_tile: int = 12

    def __post_init__(self) -> None:
        _require(self.features in ("orb", "sift"), "registration.features", "must be orb or sift")
        _require(self.max_features >= 50, "registration.max_features", "must be >= 50")
        _require(0 < self.pyramid_scale <= 1, "registration.pyramid_scale", "must be in (0, 1]")
        _require(self.ransac_threshold_px > 0, "registration.ransac_threshold_px", "must be > 0")
        _require(self.min_matches >= 4, "registration.min_matches", "must be >= 4 (a homography needs 4)")
        _require(self.coarse_max_pixels >= 10_000, "registration.coarse_max_pixels", "must be >= 10000")
        _require(0 < self.ratio < 1, "registration.ratio", "(Lowe's ratio test) must be in (0, 1)")
        _require(self.refine_grid >= 2, "registration.refine_grid", "must be >= 2 (tiles per side)")
        _require(self.refine_tile >= 32, "registration.refine_tile", "must be >= 32 px")
        _require(self.refine_points_per_tile >= 1, "registration.refine_points_per_tile", "must be >= 1")


@dataclass(frozen=True)
class BackgroundConfig:
    """Per-pixel median of the L previous frames aligned to the current one.

    ``min_frames``: where fewer than L of the previous frames saw a pixel (the border strips of a
    moving camera), the background is the median of the frames that did, when there are at least
    ``min(min_frames, n_frames)`` of them; ``min_frames >= n_frames`` keeps only pixels every frame
    saw (the paper's rule). 1 was best of 1, 2, 3 and 5 on the tuning scene (seed 7, full-frame F1).
    """

    n_frames: int = 5
    illumination_cell: int = 64
    min_frames: int = 1

    def __post_init__(self) -> None:
        _require(self.min_frames >= 1, "background.min_frames",
                 "must be >= 1 (>= background.n_frames: only pixels every previous frame saw)")
        _require(self.n_frames >= 2, "background.n_frames", "(L) must be >= 2; the paper uses 4 or 5")
        _require(self.illumination_cell >= 0, "background.illumination_cell", "must be >= 0 (0 disables)")


@dataclass(frozen=True)
class CandidatesConfig:
    """Thresholded background difference, morphology, connected components."""

    threshold: float = 12.0
    min_area: int = 4
    opening: int = 3
    closing: int = 0
    max_area: int = 10000

    def __post_init__(self) -> None:
        _require(self.closing >= 0, "candidates.closing", "must be >= 0 (0 disables the closing)")
        _require(self.max_area >= self.min_area, "candidates.max_area", "must be >= candidates.min_area")
        _require(self.threshold > 0, "candidates.threshold", "(delta_bc) must be > 0")
        _require(self.min_area >= 1, "candidates.min_area", "must be >= 1")
        _require(self.opening >= 0, "candidates.opening", "must be >= 0 (0 disables the opening)")


@dataclass(frozen=True)
class CNNConfig:
    """The two CNNs' input geometry and how they are run (see :mod:`wamival.detect.inference`).

    ``precision`` ``"fp32"`` is the reference; ``"bf16"`` runs the convolutions and linear layers in
    bfloat16 (AVX-512 BF16 / AMX on a CPU). ``device`` ``"auto"`` takes a CUDA GPU when PyTorch sees
    one, else the CPU. ``batch_size`` (N_dr) and ``lp_batch_size`` (N_lp) are the windows per network
    call: on a CPU, batches whose activations stay in cache ran several times faster than 1024
    (BENCHMARKS.md, "Detector: throughput", ``bench/detect_throughput.py --batch-sweep``); a GPU may
    want larger ones (not measured yet).
    """

    n_previous: int = 3
    dr_window: int = 21
    lp_window: int = 45
    lp_output: int = 15
    batch_size: int = 256
    lp_batch_size: int = 16
    threads: int = 0
    precision: str = "fp32"
    device: str = "auto"

    def __post_init__(self) -> None:
        _require(self.precision in ("fp32", "bf16"), "cnn.precision", "must be fp32 or bf16")
        _require(self.device in ("auto", "cpu", "cuda"), "cnn.device", "must be auto, cpu or cuda")
        _require(self.batch_size >= 1, "cnn.batch_size", "must be >= 1")
        _require(self.lp_batch_size >= 1, "cnn.lp_batch_size", "must be >= 1")
        _require(0 <= self.threads <= cpu_count(), "cnn.threads",
                 f"must be in 0..{cpu_count()} (this machine's CPUs; 0: PyTorch's default)")
        _require(self.n_previous >= 0, "cnn.n_previous", "(N) must be >= 0")
        _require(self.dr_window % 2 == 1, "cnn.dr_window", "must be odd")
        _require(self.lp_window % 2 == 1, "cnn.lp_window", "must be odd")
        _require(self.lp_window % self.lp_output == 0, "cnn.lp_output", "must divide cnn.lp_window")


@dataclass(frozen=True)
class RefineConfig:
    """N_dr decision, blob rules and N_lp peak extraction.

    ``dr_threshold`` 0.3 and ``lp_threshold`` 0.35 were tuned on a held-out default-preset scene (seed
    7) with the shipped weights: at 0.5 / 0.5 precision 0.981, recall 0.896, F1 0.937; at 0.3 / 0.35
    precision 0.962, recall 0.927, F1 0.944 (BENCHMARKS.md, section detector). ``dedupe_px`` 6 (was 4:
    N_lp's twin peaks 5-6 px apart on one vehicle were false positives) and ``large_blob_area_px`` 75
    (new) were chosen on the same seed 7 (bench/detect_peaks.py); the hidden seeds' figures are in
    BENCHMARKS.md.
    """

    dr_threshold: float = 0.3
    near_distance_px: float = 15.0
    large_blob_px: int = 20
    # Beyond the paper: a kept blob of more pixels than this goes to N_lp too (0 = the paper's rule
    # alone), so two vehicles merged into one blob smaller than large_blob_px on each side are
    # separated instead of detected once. A property of the blob alone, like the paper's rules, so an
    # attack on one window cannot re-route a blob elsewhere in the frame.
    large_blob_area_px: int = 75
    lp_threshold: float = 0.35
    lp_margin_px: int = 6
    peak_margin_px: float = 3.0
    dedupe_px: float = 6.0

    def __post_init__(self) -> None:
        _require(self.lp_margin_px >= 0, "refine.lp_margin_px", "must be >= 0")
        _require(self.peak_margin_px >= 0, "refine.peak_margin_px", "must be >= 0")
        _require(self.dedupe_px >= 0, "refine.dedupe_px", "must be >= 0")
        _require(0 < self.dr_threshold < 1, "refine.dr_threshold", "must be in (0, 1)")
        _require(self.near_distance_px >= 0, "refine.near_distance_px", "must be >= 0")
        _require(self.large_blob_px >= 1, "refine.large_blob_px", "must be >= 1")
        _require(self.large_blob_area_px >= 0, "refine.large_blob_area_px", "must be >= 0 (0 = off)")
        _require(0 < self.lp_threshold < 1, "refine.lp_threshold", "(delta_lp) must be in (0, 1)")


@dataclass(frozen=True)
class TrackConfig:
    """Single-target Kalman filter with gated nearest-neighbour association (``tracker = "paper"``), or
    the multi-target tracker (``tracker = "multi"``) built from the same filter, carry and gate."""

    sigma_q: float = 3.0
    sigma_r: float = 5.0
    gate: float = 2.0
    initial_std: tuple[float, float, float, float] = (30.0, 30.0, 20.0, 20.0)
    trace_limit: float = 10000.0
    max_steps: int = 30
    carry_velocity: bool = True
    update_at_start: bool = False
    # The system under test: "paper" (the single-target tracker above) or "multi" (wamival.track.multi:
    # global nearest neighbour over every track, M-of-N confirmation, deletion). Keys below: multi only.
    tracker: str = "paper"
    # Defaults of the multi-target tracker chosen on scene seeds 3-7 (bench/mtt_quality.py; measured on
    # other seeds in BENCHMARKS.md). The session-2 tracker is multi_motion cv, multi_association
    # confirmed_first, multi_cost distance, multi_gate 2, multi_sigma_q 3, multi_sigma_r 5.
    multi_gate: float = 3.0
    init_velocity_std: float = 15.0
    confirm_hits: int = 3
    confirm_window: int = 5
    delete_misses: int = 4
    # The multi-target tracker's own noise (the paper tracker keeps sigma_q / sigma_r; the scene's
    # detections have about 1 px noise) and association cost: "likelihood" (-2 ln of P_D N(z; Hx, S) over
    # the density of clutter and new targets, a miss -2 ln(1 - P_D P_G)) or "distance" (the bare
    # Mahalanobis distance, a miss costs multi_gate).
    multi_sigma_q: float = 0.5
    multi_sigma_r: float = 1.0
    multi_cost: str = "likelihood"
    prob_detect: float = 0.8
    clutter_per_mpx: float = 500.0
    hold_distance_px: float = 10.0
    warmup_frames: int = 5
    # The multi-target tracker's motion model: "cv" (one near-constant-velocity filter, multi_sigma_q) or
    # "imm" (wamival.track.imm: a quiet mode with multi_sigma_q and a manoeuvre mode with imm_sigma_q,
    # switching with probabilities imm_enter / imm_leave per frame: the scene's vehicles turn and brake
    # within a frame).
    multi_motion: str = "imm"
    # "confirmed_first": confirmed tracks take their detections before tentative ones (Stone Soup's
    # MultiTargetTracker with a MultiMeasurementInitiator); "joint": one assignment over all live tracks,
    # so that a confirmed track cannot take a detection that a neighbour's tentative track explains better.
    multi_association: str = "joint"
    # Tracks CSV (wamival track --all) and evaluate: also write a deleted track's coasted steps after its
    # last detection (false positives where a vehicle stopped or left the frame)
    multi_write_tails: bool = False
    imm_sigma_q: float = 7.0
    imm_enter: float = 0.05
    imm_leave: float = 0.15
    # Multi-frame association (wamival.track.multi): each track's choice on frame t (a miss or one of
    # its gated detections) is priced with the least cost of its best continuation over the next
    # multi_lookahead frames (0 = single-frame assignment), keeping the multi_lookahead_branches
    # cheapest detections per path and frame; multi_lookahead_tracks "confirmed" (only confirmed tracks
    # look ahead) or "all". A frame's tracks are then known multi_lookahead frames later. Session 4
    # (seeds 3-7): look-ahead 2, confirmed tracks, with prob_detect 0.9 -> 0.8, confirm_window 4 -> 5,
    # imm_sigma_q 10 -> 7 and imm_enter 0.1 -> 0.05 (a coast's gate grows less).
    multi_lookahead: int = 2
    multi_lookahead_branches: int = 3
    multi_lookahead_tracks: str = "confirmed"

    def __post_init__(self) -> None:
        _require(self.tracker in ("paper", "multi"), "track.tracker", "must be paper or multi")
        _require(self.multi_gate > 0, "track.multi_gate", "must be > 0 (a Mahalanobis distance)")
        _require(self.init_velocity_std > 0, "track.init_velocity_std", "must be > 0 (pixels per frame)")
        _require(self.confirm_hits >= 2, "track.confirm_hits",
                 "(M of M-of-N) must be >= 2: a track is confirmed by detections after its first")
        _require(self.confirm_window >= self.confirm_hits, "track.confirm_window",
                 "(N of M-of-N) must be >= track.confirm_hits")
        _require(self.delete_misses >= 1, "track.delete_misses", "must be >= 1 (consecutive missed frames)")
        _require(self.multi_sigma_q > 0, "track.multi_sigma_q", "must be > 0 (px/frame^2)")
        _require(self.multi_sigma_r > 0, "track.multi_sigma_r", "must be > 0 (px)")
        _require(self.multi_cost in ("likelihood", "distance"), "track.multi_cost",
                 "must be likelihood or distance")
        _require(0 < self.prob_detect < 1, "track.prob_detect", "must be in (0, 1)")
        _require(self.clutter_per_mpx > 0, "track.clutter_per_mpx",
                 "must be > 0 (false and new-target detections per megapixel per frame)")
        _require(self.hold_distance_px > 0, "track.hold_distance_px", "must be > 0")
        _require(self.multi_motion in ("cv", "imm"), "track.multi_motion", "must be cv or imm")
        _require(0 <= self.multi_lookahead <= 5, "track.multi_lookahead",
                 "must be in 0..5 frames (the paths grow with multi_lookahead_branches to that power)")
        _require(self.multi_lookahead_branches >= 1, "track.multi_lookahead_branches", "must be >= 1")
        _require(self.multi_lookahead_tracks in ("all", "confirmed"), "track.multi_lookahead_tracks",
                 "must be all or confirmed")
        _require(self.multi_association in ("confirmed_first", "joint"), "track.multi_association",
                 "must be confirmed_first or joint")
        _require(self.imm_sigma_q > 0, "track.imm_sigma_q", "must be > 0 (px/frame^2)")
        _require(0 < self.imm_enter < 1, "track.imm_enter", "must be in (0, 1) (a probability per frame)")
        _require(0 < self.imm_leave < 1, "track.imm_leave", "must be in (0, 1) (a probability per frame)")
        _require(self.warmup_frames >= 0, "track.warmup_frames",
                 "must be >= 0 (frames the multi-target tracker runs before a campaign's start frame)")
        _require(self.sigma_q > 0, "track.sigma_q", "must be > 0")
        _require(self.sigma_r > 0, "track.sigma_r", "must be > 0")
        _require(self.gate > 0, "track.gate", "(g) must be > 0")
        _require(len(self.initial_std) == 4 and all(s > 0 for s in self.initial_std),
                 "track.initial_std", "must be four positive numbers (x, y, vx, vy)")
        _require(self.trace_limit > sum(s * s for s in self.initial_std), "track.trace_limit",
                 "must exceed trace(P0), or the track halts at once")
        _require(self.max_steps >= 1, "track.max_steps", "must be >= 1")


@dataclass(frozen=True)
class DNNTestConfig:
    """Coverage-guided DNN test generation.

    ``epsilon`` is the engines' distance bound around each seed, in the model's input units (L_inf,
    L_2) or a number of input elements (L_0). It is not ``validate.attack_budget`` renamed: under L_0
    the attack budget is a fraction of a window's elements, so the two keep their own names.
    """

    criterion: str = "nc"
    engine: str = "gradient"
    norm: str = "linf"
    epsilon: float = 0.1
    budget: int = 100
    seed: int = 0
    input_range: tuple[float, float] = (0.0, 1.0)

    def __post_init__(self) -> None:
        _require_one_of(self.norm, vocab.NORMS, "dnntest.norm")
        _require(self.epsilon > 0, "dnntest.epsilon", "must be > 0")
        _require(self.budget >= 1, "dnntest.budget", "must be >= 1")
        _require(self.seed >= 0, "dnntest.seed", "must be >= 0")
        _require(len(self.input_range) == 2 and self.input_range[0] < self.input_range[1],
                 "dnntest.input_range", "must be LO,HI with LO < HI")


@dataclass(frozen=True)
class ValidateConfig:
    """Reliability validation: Test(s, k), track distances, thresholds."""

    same_location_px: float = 10.0
    steps: int = 30
    starts: tuple[int, ...] = tuple(range(5, 21))
    lengths: tuple[int, ...] = (1, 2, 3, 4)
    threshold: float = 50.0
    distance: str = "max"
    strategy: str = "miss"
    norm: str = "linf"
    attack_budget: float = 0.1
    engine: str = "auto"
    criterion: str = "nc"
    confidence: float = 0.95
    interval: str = "wilson"
    report_tests: tuple[tuple[int, int], ...] = ()

    def __post_init__(self) -> None:
        _require(0 < self.confidence < 1, "validate.confidence",
                 "(of the binomial intervals) must be in (0, 1)")
        _require_one_of(self.interval, vocab.INTERVALS, "validate.interval")
        _require(all(s >= 1 and k >= 1 for s, k in self.report_tests), "validate.report_tests",
                 "must be [s, k] pairs with s, k >= 1 (empty: every Test(s, k))")
        _require(self.same_location_px > 0, "validate.same_location_px",
                 "(the distance within which two locations are the same) must be > 0 px")
        _require(self.steps >= 1, "validate.steps", "must be >= 1")
        _require(all(s >= 1 for s in self.starts), "validate.starts", "must be >= 1")
        _require(all(k >= 1 for k in self.lengths), "validate.lengths", "must be >= 1")
        _require_one_of(self.distance, vocab.DISTANCES, "validate.distance")
        _require_one_of(self.strategy, vocab.STRATEGIES, "validate.strategy")
        _require_one_of(self.norm, vocab.NORMS, "validate.norm")
        _require(self.threshold >= 0, "validate.threshold", "(E) must be >= 0")
        _require(self.attack_budget > 0, "validate.attack_budget", "(epsilon_0) must be > 0")
        _require(self.norm != "l0" or self.attack_budget <= 1, "validate.attack_budget",
                 "must be <= 1 with the l0 norm (the fraction of a window's elements that may change)")
        _require(self.engine == "auto" or self.engine in vocab.ENGINES, "validate.engine",
                 f"must be auto or {vocab.one_of(vocab.ENGINES)}, got {self.engine!r}")
        _require_one_of(self.criterion, vocab.ADVERSARY_CRITERIA, "validate.criterion")


@dataclass(frozen=True)
class AdversaryConfig:
    """How hard the adversary's perturbation search tries (see :mod:`wamival.validate.adversary`).

    ``steps``: gradient steps per search; ``time_limit_s``: seconds per search of the LP engine;
    ``margin``: the logit margin by which a search aims to meet its goal (doubled on the one retry
    after quantisation; the quantised window must meet half of it); ``seed``: the engines' random state.
    """

    steps: int = 50
    time_limit_s: float = 5.0
    margin: float = 0.25
    seed: int = 0

    def __post_init__(self) -> None:
        _require(self.steps >= 1, "adversary.steps", "(gradient steps per search) must be >= 1")
        _require(self.time_limit_s > 0, "adversary.time_limit_s", "must be > 0 seconds")
        _require(self.margin > 0, "adversary.margin", "(a logit margin) must be > 0")


@dataclass(frozen=True)
class RealismConfig:
    """Every realism parameter of the synthetic WAMI scene (see :mod:`wamival.scene.params`).

    Units: the ground sampling distance ``gsd_m`` (metres per pixel of the ground plane at frame scale,
    0.5 m as in WPAFB 2009's r1 level) converts metres to pixels; speeds are pixels per frame; heights
    are metres above the ground plane. Grouped: land use; roads; buildings and trees (with heights, for
    parallax and shadows); the platform (orbit, altitude) and the camera's frame-to-frame jitter;
    traffic and parking; light and sensor. The frame size is the scene preset's (``scene.preset``).
    """

    gsd_m: float = 0.5
    # land use: Voronoi fields of ``field_cell_px`` mean size
    field_cell_px: float = 256.0
    urban_fraction: float = 0.5
    urban_scale_px: float = 1400.0
    # roads: a curved, jittered grid; every crossing is an intersection with a traffic light
    road_spacing_px: float = 380.0
    road_spacing_jitter: float = 0.3
    road_curve_amplitude_px: float = 90.0
    road_curve_wavelength_px: tuple[float, float] = (1600.0, 4200.0)
    road_widths_px: tuple[float, ...] = (14.0, 16.0, 20.0)
    minor_street_probability: float = 0.8
    minor_width_px: float = 12.0
    # buildings: footprint side in metres, height in metres; houses fill ``frontage_fraction`` of the
    # plots along urban roads, and ``buildings_per_urban_mpx`` more are scattered in urban cells
    buildings_per_urban_mpx: float = 260.0
    frontage_fraction: float = 0.85
    house_side_m: tuple[float, float] = (7.0, 14.0)
    large_side_m: tuple[float, float] = (16.0, 45.0)
    large_fraction: float = 0.3
    house_height_m: tuple[float, float] = (4.0, 9.0)
    large_height_m: tuple[float, float] = (8.0, 35.0)
    road_setback_px: float = 10.0
    # trees: crown radius (m), crown height (m); density per megapixel of forest / urban ground
    trees_per_forest_mpx: float = 9000.0
    trees_per_urban_mpx: float = 500.0
    tree_radius_m: tuple[float, float] = (1.6, 4.0)
    tree_height_m: tuple[float, float] = (5.0, 16.0)
    # sun (fixed over a scene) and shadows
    sun_azimuth_deg: float = 140.0
    sun_elevation_deg: float = 50.0
    shadow_factor: float = 0.55
    # platform: circular orbit around the scene centre (source of parallax of tall objects)
    altitude_m: float = 2000.0
    orbit_radius_m: float = 800.0
    orbit_speed_m_per_frame: float = 56.0
    # camera jitter (synthetic camera): AR(1) translation, random-walk rotation and scale
    translation_per_frame: float = 0.0075
    translation_ar: float = 0.66
    translation_pull: float = 0.02
    rotation_std_deg: float = 0.0033
    scale_std: float = 0.0013
    # traffic
    moving_per_km_lane: float = 14.0
    minor_traffic_factor: float = 0.4
    parked_per_km_curb: float = 15.0
    parking_lots_per_urban_mpx: float = 5.0
    # parking lots: side lengths (px), stall width and row depth (m), the fraction of stalls taken;
    # kerbside parking: at most this many cars in a row
    parking_lot_width_px: tuple[float, float] = (40.0, 110.0)
    parking_lot_height_px: tuple[float, float] = (30.0, 80.0)
    parking_stall_m: float = 2.7
    parking_row_m: float = 5.5
    parking_occupancy: float = 0.55
    kerb_run_max_cars: int = 5
    car_length_m: tuple[float, float] = (3.9, 4.7)
    car_width_m: tuple[float, float] = (1.7, 2.0)
    truck_fraction: float = 0.08
    truck_length_m: tuple[float, float] = (6.5, 10.0)
    truck_width_m: tuple[float, float] = (2.2, 2.5)
    desired_speed_px: tuple[float, float] = (8.0, 22.0)
    slow_fraction: float = 0.1
    slow_speed_px: tuple[float, float] = (1.5, 6.0)
    max_speed_px: float = 25.0
    accel_px: float = 2.5
    brake_px: float = 7.0
    headway_frames: float = 1.3
    min_gap_px: float = 2.0
    turn_probability: float = 0.3
    turn_speed_px: float = 6.0
    signal_cycle_frames: tuple[int, int] = (24, 48)
    random_stop_probability: float = 0.004
    random_stop_frames: tuple[int, int] = (3, 15)
    moving_threshold_m: float = 0.8
    bright_fraction: float = 0.4
    dark_fraction: float = 0.4
    warmup_frames: int = 40
    # light and sensor
    gain_amplitude: float = 0.06
    gain_period_frames: float = 90.0
    gain_walk_std: float = 0.004
    vignetting: float = 0.12
    blur_sigma_px: float = 0.6
    read_noise: float = 2.0
    shot_noise: float = 0.03

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, what: str) -> None:
            _require(ok, f"realism.{name}", what)

        need(self.gsd_m > 0, "gsd_m", "must be > 0")
        need(0 <= self.urban_fraction <= 1, "urban_fraction", "must be in [0, 1]")
        need(self.road_spacing_px > 4 * max(self.road_widths_px), "road_spacing_px",
             "must exceed four road widths")
        need(self.altitude_m > 2 * max(self.large_height_m), "altitude_m",
             "must exceed twice the tallest building")
        need(0 < self.sun_elevation_deg <= 90, "sun_elevation_deg", "must be in (0, 90]")
        need(0 <= self.translation_ar < 1, "translation_ar", "must be in [0, 1)")
        need(0 < self.max_speed_px <= 25.0, "max_speed_px", "must be in (0, 25] px/frame")
        need(self.desired_speed_px[0] <= self.desired_speed_px[1] <= self.max_speed_px, "desired_speed_px",
             "must be LO <= HI <= max_speed_px")
        need(self.signal_cycle_frames[0] >= 4, "signal_cycle_frames", "must be >= 4 frames")
        need(self.read_noise >= 0 and self.shot_noise >= 0, "read_noise/shot_noise", "must be >= 0")
        need(0 <= self.parking_occupancy <= 1, "parking_occupancy", "must be in [0, 1]")
        need(self.kerb_run_max_cars >= 1, "kerb_run_max_cars", "must be >= 1")
        need(self.parking_stall_m > 0 and self.parking_row_m > 0, "parking_stall_m/parking_row_m",
             "must be > 0")


@dataclass(frozen=True)
class TrainingConfig:
    """Training data and optimisation of the two CNNs (see :mod:`wamival.detect.training`; recorded in
    the model card)."""

    epochs_dr: int = 6
    epochs_lp: int = 6
    batch_size: int = 128
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0
    validation_fraction: float = 0.15
    positive_radius_px: float = 5.0
    positive_margin_px: int = 2
    jitter_px: int = 3
    jittered_per_vehicle: float = 0.5
    max_negative_ratio: float = 4.0
    lp_jitter_px: int = 12
    lp_random_per_frame: int = 40
    lp_negative_per_frame: int = 10
    heat_sigma_cells: float = 0.7
    max_frames_per_scene: int = 0

    def __post_init__(self) -> None:
        _require(self.epochs_dr >= 1 and self.epochs_lp >= 1, "training.epochs_dr/epochs_lp", "must be >= 1")
        _require(0 < self.validation_fraction < 0.5, "training.validation_fraction", "must be in (0, 0.5)")
        _require(self.batch_size >= 1, "training.batch_size", "must be >= 1")
        _require(self.learning_rate > 0, "training.learning_rate", "must be > 0")
        _require(self.max_frames_per_scene >= 0, "training.max_frames_per_scene", "must be >= 0 (0: all)")


@dataclass(frozen=True)
class Config:
    """The whole configuration tree."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    wpafb: WpafbConfig = field(default_factory=WpafbConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    background: BackgroundConfig = field(default_factory=BackgroundConfig)
    candidates: CandidatesConfig = field(default_factory=CandidatesConfig)
    cnn: CNNConfig = field(default_factory=CNNConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    dnntest: DNNTestConfig = field(default_factory=DNNTestConfig)
    validate: ValidateConfig = field(default_factory=ValidateConfig)
    adversary: AdversaryConfig = field(default_factory=AdversaryConfig)
    realism: RealismConfig = field(default_factory=RealismConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        """Build from a nested dict (e.g. parsed TOML); missing keys take defaults."""
        return _build(cls, data, "")

    @classmethod
    def from_toml(cls, path: str | Path) -> Config:
        """Read a TOML file; raises ``ValueError`` naming the file on a syntax error or a bad key."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"config file {path} does not exist") from None
        except (OSError, UnicodeDecodeError) as exc:  # a directory, no permission, not UTF-8 text
            raise InputError(f"config file {path} cannot be read ({exc}); give a UTF-8 TOML file") from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"config file {path} is not valid TOML: {exc}") from None
        try:
            return cls.from_dict(data)
        except ValueError as exc:
            raise InputError(f"{path}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """A nested dict of plain values (tuples as lists), suitable for JSON or TOML."""
        return _plain(dataclasses.asdict(self))

    def with_overrides(self, assignments: list[str]) -> Config:
        """Apply ``section.key=value`` assignments (value parsed as TOML, else taken as a string)."""
        data = self.to_dict()
        for item in assignments:
            key, sep, raw = item.partition("=")
            _require(bool(sep), item, "is not of the form section.key=value")
            parts = key.strip().split(".")
            _require(len(parts) == 2, key, "must name section.key")
            try:
                value = tomllib.loads(f"v = {raw.strip()}")["v"]
            except tomllib.TOMLDecodeError:
                value = raw.strip()
            section = data.get(parts[0])
            _require(isinstance(section, dict), parts[0], f"is not a section; sections: {', '.join(data)}")
            section[parts[1]] = value
        return Config.from_dict(data)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


#: Keys that were renamed: old dotted key -> new one. Reading an old key is an error naming the new one.
RENAMED_KEYS: dict[str, str] = {
    "validate.epsilon": "validate.attack_budget",
}


def _refuse_renamed(key: str) -> None:
    if key in RENAMED_KEYS:
        new = RENAMED_KEYS[key]
        raise ValueError(f"config: {key} was renamed {new} (the attack budget epsilon_0 is not the "
                         f"same-location distance validate.same_location_px); write {new} instead")


def replace_section(section: Any, changes: dict[str, Any], *, key: str) -> Any:
    """``section`` (one section of the tree, e.g. a :class:`ValidateConfig`) with ``changes`` applied.

    ``changes`` are parsed as a config file's table would be: an unknown key, a wrong type or a value
    out of range raises ``ValueError`` naming ``key.name`` (``key`` is the section's name, ``validate``).
    """
    return _build(type(section), {**_plain(dataclasses.asdict(section)), **changes}, key + ".")


def parse_value(section: type, name: str, value: Any, *, key: str) -> Any:
    """``value`` read as the field ``name`` of the dataclass ``section`` is read from a file (types
    checked, lists as tuples); ranges are the section's to check. ``ValueError`` names ``key``."""
    hints = typing.get_type_hints(section)
    _require(name in hints, key, f"is not a key of {section.__name__}")
    return _coerce(hints[name], value, key)


def _build(cls: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, dict):
        where = prefix.rstrip(".") or "top level"
        raise ValueError(f"config: {where} must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    for old in unknown:
        _refuse_renamed(prefix + old)
    if unknown:
        where = prefix.rstrip(".") or "top level"
        raise ValueError(
            f"config: unknown key(s) {', '.join(prefix + u for u in unknown)} in {where}; "
            f"known: {', '.join(sorted(names))}"
        )
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, prefix + name)
    return cls(**kwargs)


def _coerce(hint: Any, value: Any, key: str) -> Any:
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, key + ".")
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(inner[0], value, key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"config: {key} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, key) for v in value)
        if len(value) != len(args):
            raise ValueError(f"config: {key} must have {len(args)} items, got {len(value)}")
        return tuple(_coerce(a, v, key) for a, v in zip(args, value, strict=True))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"config: {key} must be a number, got {value!r}")
        try:
            number = float(value)
        except OverflowError:  # an integer beyond float range
            number = math.inf
        if not math.isfinite(number):
            raise ValueError(f"config: {key} must be a finite number, got {value!r}")
        return number
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"config: {key} must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"config: {key} must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"config: {key} must be a string, got {value!r}")
        return value
    return value
