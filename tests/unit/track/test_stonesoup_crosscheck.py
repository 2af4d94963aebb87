"""The tracker against Stone Soup: predict, update, gating and halting agree to 1e-9.

Stone Soup has no camera-motion carry, so the carry (ours, tested on its own in test_kalman.py) is
applied to Stone Soup's state between its steps; everything else of the reference loop is Stone Soup:
two ``ConstantVelocity`` models with ``noise_diff_coeff = sigma_q^2`` (the same Q at dt = 1 frame),
``KalmanPredictor``, ``KalmanUpdater`` (Joseph form) with a ``LinearGaussian`` measurement model,
``DistanceHypothesiser`` with the ``Mahalanobis`` measure and ``missed_distance = gate``, and
``CovarianceBasedDeleter``. Stone Soup orders the state [x, vx, y, vy]; ours is [x, y, vx, vy].
"""

from __future__ import annotations

import datetime

import numpy as np
import pytest

pytest.importorskip("stonesoup", reason="Stone Soup is a dev dependency (pip install -e .[dev])")

from stonesoup.deleter.error import CovarianceBasedDeleter  # noqa: E402
from stonesoup.hypothesiser.distance import DistanceHypothesiser  # noqa: E402
from stonesoup.measures import Mahalanobis  # noqa: E402
from stonesoup.models.measurement.linear import LinearGaussian  # noqa: E402
from stonesoup.models.transition.linear import (  # noqa: E402
    CombinedLinearGaussianTransitionModel,
    ConstantVelocity,
)
from stonesoup.predictor.kalman import KalmanPredictor  # noqa: E402
from stonesoup.types.detection import Detection as SSDetection  # noqa: E402
from stonesoup.types.state import GaussianState  # noqa: E402
from stonesoup.types.track import Track as SSTrack  # noqa: E402
from stonesoup.updater.kalman import KalmanUpdater  # noqa: E402

from wamival.config import TrackConfig  # noqa: E402
from wamival.track.evaluate import detections_from_truth  # noqa: E402
from wamival.track.kalman import carry_state, constant_velocity_model, measurement_model  # noqa: E402
from wamival.track.tracker import run_tracker  # noqa: E402
from wamival.types import Detection, FrameDetections, GroundTruth  # noqa: E402

#: ours [x, y, vx, vy] -> Stone Soup [x, vx, y, vy]
PERM = np.array([0, 2, 1, 3])
INV = np.argsort(PERM)
T0 = datetime.datetime(2009, 1, 1)
TOL = {"rtol": 1e-9, "atol": 1e-9}


def _to_ss(mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return mean[PERM], cov[np.ix_(PERM, PERM)]


def _from_ss(state) -> tuple[np.ndarray, np.ndarray]:
    mean = np.asarray(state.state_vector, dtype=np.float64).reshape(-1)
    cov = np.asarray(state.covar, dtype=np.float64)
    return mean[INV], cov[np.ix_(INV, INV)]


def stone_soup_measurement(config: TrackConfig) -> LinearGaussian:
    """The position measurement model of the reference loop (x and y of [x, vx, y, vy])."""
    return LinearGaussian(ndim_state=4, mapping=(0, 2), noise_covar=config.sigma_r**2 * np.eye(2))


def stone_soup_detections(detections: list[FrameDetections], config: TrackConfig) -> list[set[SSDetection]]:
    """Each frame's detections as Stone Soup ``Detection`` objects (built once, e.g. outside a timer)."""
    measurement = stone_soup_measurement(config)
    return [
        {
            SSDetection(np.array([[d.x], [d.y]]), timestamp=T0 + datetime.timedelta(seconds=fd.frame),
                        measurement_model=measurement, metadata={"index": j})
            for j, d in enumerate(fd.detections)
        }
        for fd in detections[: config.max_steps]
    ]


def _stone_soup_track(detections: list[FrameDetections], start_xy: np.ndarray, config: TrackConfig,
                      ss_detections: list[set[SSDetection]] | None = None):
    """The reference tracker, built from Stone Soup components; yields per step its decisions.
    ``ss_detections``: the frames' detections from :func:`stone_soup_detections` (built here if None)."""
    if ss_detections is None:
        ss_detections = stone_soup_detections(detections, config)
    q = config.sigma_q**2
    transition = CombinedLinearGaussianTransitionModel([ConstantVelocity(q), ConstantVelocity(q)])
    measurement = stone_soup_measurement(config)
    predictor = KalmanPredictor(transition)
    updater = KalmanUpdater(measurement, use_joseph_cov=True, force_symmetric_covariance=True)
    hypothesiser = DistanceHypothesiser(predictor, updater, Mahalanobis(), missed_distance=config.gate)
    deleter = CovarianceBasedDeleter(covar_trace_thresh=config.trace_limit)

    mean0 = np.array([start_xy[0], start_xy[1], 0.0, 0.0])
    cov0 = np.diag(np.square(config.initial_std))
    out = []
    track = SSTrack()
    for i, fd in enumerate(detections[: config.max_steps]):
        time = T0 + datetime.timedelta(seconds=fd.frame)
        if i == 0 and not config.update_at_start:
            # step 0 is the initial state itself
            m, p = _to_ss(mean0, cov0)
            track = SSTrack([GaussianState(m.reshape(-1, 1), p, timestamp=time)])
            halted = deleter.check_for_deletion(track)
            out.append(((mean0, cov0), (mean0, cov0), None, halted))
            if halted:
                break
            continue
        if i == 0:
            # step 0: associate the initial state with the start frame's detections, no predict
            m, p = _to_ss(mean0, cov0)
            prior_time = time
        else:
            m, p = _from_ss(track.state)
            if fd.cur_from_prev is not None:
                m, p = carry_state(m, p, fd.cur_from_prev, carry_velocity=config.carry_velocity)
            m, p = _to_ss(m, p)
            prior_time = time - datetime.timedelta(seconds=1)
        track = SSTrack([GaussianState(m.reshape(-1, 1), p, timestamp=prior_time)])
        ss_dets = ss_detections[i]
        hypotheses = hypothesiser.hypothesise(track, ss_dets, time)
        best = hypotheses[0]
        if best:
            state = updater.update(best)
            index = best.measurement.metadata["index"]
        else:
            state = best.prediction
            index = None
        track.append(state)
        halted = deleter.check_for_deletion(track)
        out.append((_from_ss(best.prediction), _from_ss(state), index, halted))
        if halted:
            break
    return out


def _compare(detections: list[FrameDetections], start_xy: np.ndarray, config: TrackConfig) -> int:
    ours = run_tracker(detections, start_xy=start_xy, start_frame=detections[0].frame, config=config)
    ref = _stone_soup_track(detections, start_xy, config)
    assert len(ours) == len(ref)
    for step, ((pm, pc), (m, c), index, halted) in zip(ours.steps, ref, strict=True):
        np.testing.assert_allclose(step.predicted_mean, pm, **TOL)
        np.testing.assert_allclose(step.predicted_covariance, pc, **TOL)
        assert step.detection_index == index
        np.testing.assert_allclose(step.mean, m, **TOL)
        np.testing.assert_allclose(step.covariance, c, **TOL)
        assert step.halted == halted
    return sum(s.coasted for s in ours.steps)


def _random_sequence(rng: np.random.Generator, n: int, *, spread: float, count: int) -> list[FrameDetections]:
    truth = np.array([200.0, 150.0]) + np.cumsum(rng.normal([2.0, 1.0], 1.0, (n, 2)), axis=0)
    frames = []
    for f in range(n):
        xy = np.vstack([truth[f] + rng.normal(0, 2, (int(rng.random() > 0.2), 2)),
                        truth[f] + rng.normal(0, spread, (int(rng.integers(0, count + 1)), 2))])
        dets = tuple(Detection(float(x), float(y), 1.0, "direct", j) for j, (x, y) in enumerate(xy))
        h = None
        if f > 0:
            scale = np.array([[1e-3, -2e-3, 0], [2e-3, 1e-3, 0], [1e-6, -1e-6, 0]])
            a = np.eye(3) + scale * rng.normal(size=(3, 3))
            a[:2, 2] = rng.normal(0, 3, 2)
            h = a
        frames.append(FrameDetections(f + 1, dets, h))
    return frames


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("carry_velocity", [True, False])
@pytest.mark.parametrize("update_at_start", [False, True])
def test_random_sequences_agree(seed, carry_velocity, update_at_start):
    rng = np.random.default_rng(seed)
    config = TrackConfig(max_steps=40, carry_velocity=carry_velocity, update_at_start=update_at_start)
    detections = _random_sequence(rng, 40, spread=25.0, count=4)
    _compare(detections, np.array([203.0, 149.0]), config)


def test_gating_refusals_and_halting_agree():
    """Sparse, far detections: many refusals, then a halt, both decided like Stone Soup."""
    rng = np.random.default_rng(11)
    config = TrackConfig(max_steps=60, trace_limit=6000.0)
    frames = []
    for f in range(60):
        n = 1 if f < 8 else int(rng.integers(0, 2))
        xy = np.array([[100.0 + 2 * f, 80.0]]) + (rng.normal(0, 40, (n, 2)) if f >= 8 else 0)
        dets = tuple(Detection(float(x), float(y), 1.0, "direct", 0) for x, y in xy)
        frames.append(FrameDetections(f + 1, dets))
    coasted = _compare(frames, np.array([100.0, 80.0]), config)
    track = run_tracker(frames, start_xy=np.array([100.0, 80.0]), start_frame=1, config=config)
    assert coasted >= 3 and track.halted_at is not None


def test_synthetic_truth_sequences_agree():
    """Vehicles on a turning path, detections made from ground truth with noise, misses and clutter."""
    rng = np.random.default_rng(7)
    n, k = 30, 12
    start = rng.uniform(100, 900, (k, 2))
    heading = rng.uniform(0, 2 * np.pi, k)
    speed = rng.uniform(2, 8, k)
    truths, xy = [], start.copy()
    homographies = {}
    for f in range(1, n + 1):
        turn = heading + 0.03 * f
        vel = np.column_stack([speed * np.cos(turn), speed * np.sin(turn)])
        if f > 1:
            xy = xy + vel
            homographies[f] = np.eye(3)
        truths.append(
            GroundTruth(f, np.arange(k), xy.copy(), vel, np.ones(k, bool), np.full(k, 8.0), np.full(k, 4.0))
        )
    detections = detections_from_truth(
        truths, homographies, frame_shape=(1000, 1000), rng=rng,
        noise_px=1.0, miss_rate=0.1, clutter_per_mpx=40.0,
    )
    for vid in range(k):
        config = TrackConfig(update_at_start=bool(vid % 2))
        _compare(detections, truths[0].xy[vid] + rng.normal(0, 2, 2), config)


def test_the_reference_q_is_the_design_q():
    """The premise of the comparison: Stone Soup's Q (in our order) is DESIGN.md's Q at dt = 1 frame."""
    q = 9.0
    model = CombinedLinearGaussianTransitionModel([ConstantVelocity(q), ConstantVelocity(q)])
    dt = datetime.timedelta(seconds=1)
    f, qq = constant_velocity_model(1.0, 3.0)
    np.testing.assert_allclose(model.matrix(time_interval=dt)[np.ix_(PERM, PERM)], f)
    np.testing.assert_allclose(model.covar(time_interval=dt)[np.ix_(PERM, PERM)], qq, rtol=1e-15)
    _, qc = constant_velocity_model(2.0, 3.0, continuous=True)
    np.testing.assert_allclose(model.covar(time_interval=2 * dt)[np.ix_(PERM, PERM)], qc, rtol=1e-15)
    h, r = measurement_model(5.0)
    lg = LinearGaussian(ndim_state=4, mapping=(0, 2), noise_covar=25 * np.eye(2))
    np.testing.assert_array_equal(lg.matrix()[:, PERM], h)
    np.testing.assert_array_equal(lg.covar(), r)


@pytest.mark.slow
def test_synthetic_scene_sequences_agree():
    """The package's synthetic scene: real camera motion (its true homographies) and real traffic."""
    from wamival.scene.params import preset
    from wamival.scene.synthetic import make_scene

    scene = make_scene("small", seed=5, frames=16, params=preset("small").replace(height=320, width=384))
    frames = list(scene)
    truths = [f.truth for f in frames]
    homographies = {f.index: f.cur_from_prev for f in frames if f.cur_from_prev is not None}
    assert any(np.abs(h - np.eye(3)).max() > 1e-3 for h in homographies.values())
    rng = np.random.default_rng(3)
    detections = detections_from_truth(truths, homographies, frame_shape=scene.shape, rng=rng,
                                       noise_px=1.0, miss_rate=0.2, clutter_per_mpx=200.0)
    moving = np.flatnonzero(truths[0].moving)
    assert moving.size >= 3
    for k, i in enumerate(moving[:8]):
        config = TrackConfig(carry_velocity=bool(k % 2), update_at_start=bool(k % 3 == 0))
        _compare(detections, truths[0].xy[i], config)
