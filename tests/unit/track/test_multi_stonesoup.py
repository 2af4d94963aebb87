"""The multi-target tracker against Stone Soup's ``MultiTargetTracker`` built from the same components.

The reference: ``MultiTargetTracker`` with ``GNNWith2DAssignment`` over a ``DistanceHypothesiser``
(``Mahalanobis`` measure, ``missed_distance = multi_gate``), ``KalmanPredictor`` with two
``ConstantVelocity`` models (the same Q at dt = 1 frame), ``KalmanUpdater`` in Joseph form, a
``CompositeDeleter`` of ``UpdateTimeStepsDeleter(delete_misses)`` and ``CovarianceBasedDeleter
(trace_limit)``, and a ``MultiMeasurementInitiator(min_points = confirm_hits)`` whose holding tracks run
the same GNN and are deleted by a deleter of the M-of-N rule (more than N - M missed frames: Stone Soup
has no M-of-N deleter, so that one rule is written here in its ``Deleter`` interface). Stone Soup has no
camera-motion carry: the feeder carries every track's last state (ours, tested in test_kalman.py)
before it hands the tracker the next frame. Stone Soup orders the state [x, vx, y, vy].

With ``multi_cost = "likelihood"`` the hypothesiser's measure is -2 ln of the likelihood ratio
``P_D N(z; z_pred, S) / lambda`` (scipy's multivariate normal density, in Stone Soup's ``Measure``
interface, infinite beyond the gate) and ``missed_distance = -2 ln(1 - P_D P_G)`` with ``P_G`` the
chi-square probability of the gate: the weights of a ``PDAHypothesiser`` minimised in sum of logs (Stone
Soup's ``GNNWith2DAssignment`` over probability hypotheses maximises their plain sum, not their product,
so it is not the reference here).

Every frame, the live tracks of both (confirmed and tentative, matched by the detection each was born
from) must agree: states and covariances to 1e-6 (px), assigned detections and statuses exactly.
"""

from __future__ import annotations

import copy
import datetime

import numpy as np
import pytest

pytest.importorskip("stonesoup", reason="Stone Soup is a dev dependency (pip install -e .[dev])")

from scipy.stats import chi2, multivariate_normal  # noqa: E402
from stonesoup.base import Property  # noqa: E402
from stonesoup.dataassociator.neighbour import GNNWith2DAssignment  # noqa: E402
from stonesoup.deleter.base import Deleter  # noqa: E402
from stonesoup.deleter.error import CovarianceBasedDeleter  # noqa: E402
from stonesoup.deleter.multi import CompositeDeleter  # noqa: E402
from stonesoup.deleter.time import UpdateTimeStepsDeleter  # noqa: E402
from stonesoup.hypothesiser.distance import DistanceHypothesiser  # noqa: E402
from stonesoup.initiator.simple import MultiMeasurementInitiator  # noqa: E402
from stonesoup.measures import Mahalanobis, Measure, SquaredMahalanobis  # noqa: E402
from stonesoup.models.measurement.linear import LinearGaussian  # noqa: E402
from stonesoup.models.transition.linear import (  # noqa: E402
    CombinedLinearGaussianTransitionModel,
    ConstantVelocity,
)
from stonesoup.predictor.kalman import KalmanPredictor  # noqa: E402
from stonesoup.tracker.simple import MultiTargetTracker as SSMultiTargetTracker  # noqa: E402
from stonesoup.types.array import CovarianceMatrix, StateVector  # noqa: E402
from stonesoup.types.detection import Detection as SSDetection  # noqa: E402
from stonesoup.types.state import GaussianState  # noqa: E402
from stonesoup.types.update import Update  # noqa: E402
from stonesoup.updater.kalman import KalmanUpdater  # noqa: E402

from wamival.config import TrackConfig  # noqa: E402
from wamival.geometry import apply_homography  # noqa: E402
from wamival.track.kalman import carry_state  # noqa: E402
from wamival.track.multi import run_multi_tracker  # noqa: E402
from wamival.types import Detection, FrameDetections  # noqa: E402

PERM = np.array([0, 2, 1, 3])  # ours [x, y, vx, vy] -> Stone Soup [x, vx, y, vy]
INV = np.argsort(PERM)
T0 = datetime.datetime(2009, 1, 1)
TRACE_LIMIT = 350.0  # between the traces of the confirmed tracks of that test after one miss
#: What Stone Soup can build: one constant-velocity model, confirmed tracks associated first, one frame's
#: assignment at a time (the package defaults are the IMM, the joint assignment and a look-ahead of two
#: frames, tests/unit/track/test_imm.py, test_multi_association.py and test_multi_lookahead.py); with the
#: session-2 defaults of the other keys unless a test sets them.
STONE_SOUP_KEYS = {"tracker": "multi", "multi_motion": "cv", "multi_association": "confirmed_first",
                   "multi_lookahead": 0}
SESSION2 = {"multi_gate": 2.0, "multi_sigma_q": 3.0, "multi_sigma_r": 5.0, "prob_detect": 0.75,
            "clutter_per_mpx": 200.0}


def _config(**keys) -> TrackConfig:
    return TrackConfig(**{**STONE_SOUP_KEYS, **SESSION2, **keys})


class _MissedMoreThan(Deleter):
    """Delete a holding track that has missed more than ``limit`` frames (M-of-N: limit = N - M)."""

    limit: int = Property(doc="Most missed frames a holding track survives")

    def check_for_deletion(self, track, **kwargs):
        return sum(not (isinstance(s, Update) and s.hypothesis) for s in track) > self.limit


class _NegLogLikelihoodRatio(Measure):
    """-2 ln(P_D N(z; z_pred, S) / lambda) of a measurement prediction and a detection; inf beyond the
    gate."""

    gate: float = Property(doc="Mahalanobis gate")
    prob_detect: float = Property(doc="P_D")
    clutter_density: float = Property(doc="lambda, per px^2")

    def __call__(self, state1, state2):
        if SquaredMahalanobis()(state1, state2) >= self.gate**2:
            return np.inf
        z = np.asarray(state2.state_vector, np.float64).ravel()
        log_pdf = multivariate_normal.logpdf(z, np.asarray(state1.state_vector, np.float64).ravel(),
                                             np.asarray(state1.covar, np.float64))
        return -2.0 * (log_pdf + np.log(self.prob_detect) - np.log(self.clutter_density))


class _CarryingFeeder:
    """Yields (time, detections) per frame, first carrying every track through the frame's homography."""

    def __init__(self, frames: list[FrameDetections], measurement, config: TrackConfig):
        self.frames, self.measurement, self.config = frames, measurement, config
        self.tracker = None

    def _carry(self, track, h: np.ndarray) -> None:
        last = track.states[-1]
        mean = np.asarray(last.state_vector, np.float64).reshape(-1)[INV]
        cov = np.asarray(last.covar, np.float64)[np.ix_(INV, INV)]
        mean, cov = carry_state(mean, cov, h, carry_velocity=self.config.carry_velocity)
        carried = copy.copy(last)
        carried.state_vector = StateVector(mean[PERM].reshape(-1, 1))
        carried.covar = CovarianceMatrix(cov[np.ix_(PERM, PERM)])
        track.states[-1] = carried

    def __iter__(self):
        for fd in self.frames:
            if fd.cur_from_prev is not None:
                for track in self.tracker.tracks | self.tracker.initiator.holding_tracks:
                    self._carry(track, fd.cur_from_prev)
            time = T0 + datetime.timedelta(seconds=fd.frame)
            yield time, {
                SSDetection(np.array([[d.x], [d.y]]), timestamp=time, measurement_model=self.measurement,
                            metadata={"frame": fd.frame, "index": j})
                for j, d in enumerate(fd.detections)
            }


def _stone_soup(frames: list[FrameDetections], config: TrackConfig, on_frame=None):
    """Per frame: {birth (frame, index): (mean, cov, assigned index or -1, confirmed)} of Stone Soup.

    ``on_frame(frame)``, when given, is called as each frame is done (bench/mtt_speed.py times it).
    Stone Soup has no IMM and associates confirmed tracks first: those keys must be ``cv`` and
    ``confirmed_first`` (tests/unit/track/test_imm.py cross-checks the IMM against filterpy instead).
    """
    if config.multi_motion != "cv" or config.multi_association != "confirmed_first":
        raise ValueError("the Stone Soup reference is the cv, confirmed_first tracker")
    q = config.multi_sigma_q**2
    transition = CombinedLinearGaussianTransitionModel([ConstantVelocity(q), ConstantVelocity(q)])
    measurement = LinearGaussian(ndim_state=4, mapping=(0, 2),
                                 noise_covar=config.multi_sigma_r**2 * np.eye(2))
    predictor = KalmanPredictor(transition)
    updater = KalmanUpdater(measurement, use_joseph_cov=True, force_symmetric_covariance=True)
    if config.multi_cost == "likelihood":
        measure = _NegLogLikelihoodRatio(gate=config.multi_gate, prob_detect=config.prob_detect,
                                         clutter_density=config.clutter_per_mpx * 1e-6)
        missed = -2.0 * np.log(1.0 - config.prob_detect * chi2.cdf(config.multi_gate**2, df=2))
    else:
        measure, missed = Mahalanobis(), config.multi_gate

    def gnn():
        return GNNWith2DAssignment(DistanceHypothesiser(predictor, updater, measure, missed_distance=missed))

    v2 = config.init_velocity_std**2
    initiator = MultiMeasurementInitiator(
        prior_state=GaussianState(np.zeros((4, 1)), np.diag([1.0, v2, 1.0, v2])),
        measurement_model=measurement,
        deleter=_MissedMoreThan(limit=config.confirm_window - config.confirm_hits),
        data_associator=gnn(),
        updater=updater,
        min_points=config.confirm_hits,
    )
    deleter = CompositeDeleter(
        [UpdateTimeStepsDeleter(config.delete_misses),
         CovarianceBasedDeleter(covar_trace_thresh=config.trace_limit)],
        intersect=False,
    )
    feeder = _CarryingFeeder(frames, measurement, config)
    tracker = SSMultiTargetTracker(
        initiator=initiator, deleter=deleter, detector=feeder, data_associator=gnn(), updater=updater,
    )
    feeder.tracker = tracker
    out = []
    for number, (time, confirmed) in enumerate(tracker, start=frames[0].frame if frames else 1):
        if on_frame is not None:
            on_frame(number)
            continue
        frame = {}
        for track, is_confirmed in [(t, True) for t in confirmed] + [
            (t, False) for t in initiator.holding_tracks
        ]:
            meta = track.states[0].hypothesis.measurement.metadata
            last = track.states[-1]
            assigned = -1
            if isinstance(last, Update) and last.timestamp == time:
                assigned = last.hypothesis.measurement.metadata["index"]
            mean = np.asarray(last.state_vector, np.float64).reshape(-1)[INV]
            cov = np.asarray(last.covar, np.float64)[np.ix_(INV, INV)]
            frame[(meta["frame"], meta["index"])] = (mean, cov, assigned, is_confirmed)
        out.append(frame)
    return out


def _ours(frames: list[FrameDetections], config: TrackConfig):
    result = run_multi_tracker(frames, config=config)
    birth: dict[int, tuple[int, int]] = {}
    out = []
    for ft in result.frames:
        frame = {}
        for k, tid in enumerate(ft.ids):
            if ft.born[k]:
                birth[int(tid)] = (ft.frame, int(ft.detection_index[k]))
            if ft.deleted[k]:
                continue
            frame[birth[int(tid)]] = (
                ft.mean[k], ft.covariance[k], int(ft.detection_index[k]), bool(ft.confirmed[k])
            )
        out.append(frame)
    return out


def _scene(rng: np.random.Generator, n_frames: int, n_targets: int, clutter: int, miss: float,
           camera: bool) -> list[FrameDetections]:
    """Targets at near-constant velocity (some close together), misses, uniform clutter, camera motion."""
    pos = rng.uniform(100, 400, (n_targets, 2))
    vel = rng.normal(0, 6, (n_targets, 2))
    frames = []
    for f in range(1, n_frames + 1):
        h = None
        if f > 1:
            vel = vel + rng.normal(0, 1.0, vel.shape)
            pos = pos + vel
            if camera:
                scale = np.array([[1e-3, -2e-3, 0], [2e-3, 1e-3, 0], [1e-6, -1e-6, 0]])
                h = np.eye(3) + scale * rng.normal(size=(3, 3))
                h[:2, 2] = rng.normal(0, 3, 2)
                pos = apply_homography(h, pos)
        seen = pos[rng.random(len(pos)) >= miss]
        seen = seen + rng.normal(0, 1.0, seen.shape)
        xy = np.vstack([seen, rng.uniform(50, 450, (rng.poisson(clutter), 2))])
        xy = xy[rng.permutation(len(xy))]
        frames.append(FrameDetections(f, tuple(Detection(float(x), float(y), 1.0, "direct", j)
                                                for j, (x, y) in enumerate(xy)), h))
    return frames


def _compare(frames: list[FrameDetections], config: TrackConfig) -> tuple[int, int]:
    ours, ref = _ours(frames, config), _stone_soup(frames, config)
    assert len(ours) == len(ref)
    n_states = n_confirmed = 0
    for f, (a, b) in enumerate(zip(ours, ref, strict=True), start=1):
        assert a.keys() == b.keys(), f"frame {f}: tracks {sorted(a.keys() ^ b.keys())} differ"
        for key in a:
            (m, c, idx, conf), (m_ref, c_ref, idx_ref, conf_ref) = a[key], b[key]
            assert idx == idx_ref, f"frame {f}, track born at {key}: detection {idx} vs {idx_ref}"
            assert conf == conf_ref, f"frame {f}, track born at {key}: status differs"
            np.testing.assert_allclose(m, m_ref, rtol=0, atol=1e-6)
            np.testing.assert_allclose(c, c_ref, rtol=1e-9, atol=1e-6)
            n_states += 1
            n_confirmed += conf
    return n_states, n_confirmed


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("camera", [False, True])
@pytest.mark.parametrize("cost", ["distance", "likelihood"])
def test_same_tracks_as_stone_soup(seed, camera, cost):
    rng = np.random.default_rng(seed)
    frames = _scene(rng, n_frames=25, n_targets=8, clutter=4, miss=0.2, camera=camera)
    config = _config(multi_cost=cost)
    n_states, n_confirmed = _compare(frames, config)
    assert n_confirmed > 100  # the comparison covered confirmed tracks, not only clutter


@pytest.mark.parametrize("seed", range(3))
def test_same_tracks_with_the_default_noise_gate_and_cost(seed):
    """The package defaults of every key Stone Soup can build (noise, gate, likelihood cost, P_D, clutter
    density, M-of-N, deletion), on a single-model tracker associating confirmed tracks first."""
    frames = _scene(np.random.default_rng(20 + seed), n_frames=25, n_targets=8, clutter=4, miss=0.2,
                    camera=True)
    defaults = TrackConfig(**STONE_SOUP_KEYS)
    assert defaults.multi_cost == "likelihood" and defaults.multi_sigma_r != SESSION2["multi_sigma_r"]
    _, n_confirmed = _compare(frames, defaults)
    assert n_confirmed > 100


def test_the_likelihood_cost_is_not_the_distance_cost():
    """The likelihood check above is not the distance check again: on a scene with uncertain tracks
    (high process noise, dense clutter) the two costs assign differently."""
    frames = _scene(np.random.default_rng(5), n_frames=25, n_targets=8, clutter=12, miss=0.3, camera=True)
    base = {"multi_sigma_q": 6.0, "multi_gate": 3.0, "clutter_per_mpx": 400.0}
    runs = [_ours(frames, _config(**base, multi_cost=c)) for c in ("distance", "likelihood")]
    assigned = [{(f, k): v[2] for f, frame in enumerate(run) for k, v in frame.items()} for run in runs]
    assert assigned[0] != assigned[1]
    _compare(frames, _config(**base, multi_cost="likelihood"))


@pytest.mark.parametrize("carry_velocity", [True, False])
@pytest.mark.parametrize("cost", ["distance", "likelihood"])
def test_same_tracks_other_parameters(carry_velocity, cost):
    """Other M-of-N, deletion, gate, prior and noise values, and the paper's velocity carry."""
    rng = np.random.default_rng(11)
    frames = _scene(rng, n_frames=30, n_targets=10, clutter=6, miss=0.3, camera=True)
    config = _config(confirm_hits=2, confirm_window=3, delete_misses=2, multi_gate=2.5,
                     init_velocity_std=10.0, multi_sigma_q=4.0, multi_sigma_r=3.0,
                     carry_velocity=carry_velocity, multi_cost=cost, prob_detect=0.8,
                     clutter_per_mpx=40.0, initial_std=(5.0, 5.0, 5.0, 5.0), trace_limit=TRACE_LIMIT)
    _, n_confirmed = _compare(frames, config)
    assert n_confirmed > 50
    # both deletion rules of confirmed tracks were exercised
    result = run_multi_tracker(frames, config=config)
    gone = [(ft.deleted & ft.confirmed, np.trace(ft.covariance, axis1=1, axis2=2)) for ft in result.frames]
    assert sum(np.sum(d & (tr > TRACE_LIMIT)) for d, tr in gone) > 0
    assert sum(np.sum(d & (tr <= TRACE_LIMIT)) for d, tr in gone) > 0
