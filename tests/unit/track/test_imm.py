"""The IMM of the multi-target tracker (``track.multi_motion = "imm"``) against filterpy's ``IMMEstimator``.

filterpy (an independent implementation: two ``KalmanFilter`` objects in Joseph form, mixed by
``IMMEstimator``) follows one target given its detection on every frame; our tracker follows the same
detections (one per frame, identity camera motion, a gate no detection leaves). Combined mean, covariance
and mode probabilities must agree to 1e-9 on every frame. Where filterpy has no counterpart (a frame
without a detection: filterpy's ``update(None)`` reuses a stale innovation), the known answer is checked
instead: the mode probabilities become the predicted ones.
"""

from __future__ import annotations

import numpy as np
import pytest

from wamival.config import TrackConfig
from wamival.track.imm import combine, mix, mixture_log_likelihoods, mode_log_likelihoods, transition_matrix
from wamival.track.kalman import constant_velocity_model, measurement_model
from wamival.track.multi import MultiTargetTracker, run_multi_tracker
from wamival.types import Detection, FrameDetections

filterpy_kalman = pytest.importorskip("filterpy.kalman", reason="filterpy is a dev dependency")

# the distance cost with a gate no detection leaves: every frame's one detection is the track's
CONFIG = TrackConfig(tracker="multi", multi_motion="imm", multi_sigma_q=0.7, imm_sigma_q=9.0, imm_enter=0.08,
                     imm_leave=0.35, multi_sigma_r=1.5, init_velocity_std=12.0, multi_gate=1e6,
                     multi_cost="distance")


def _manoeuvring_target(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 2) noisy positions of a target that drives straight, turns sharply, brakes, drives on."""
    pos, vel, out = np.array([300.0, 400.0]), np.array([9.0, 0.5]), []
    for t in range(n):
        if t == 8:
            vel = np.array([0.3, -8.5])  # a 90 degree turn within one frame
        if 14 <= t < 17:
            vel = vel * 0.5  # hard braking
        pos = pos + vel
        out.append(pos + rng.normal(0, 1.0, 2))
    return np.array(out)


def _detections(xy: np.ndarray) -> tuple[Detection, ...]:
    rows = xy.reshape(-1, 2)
    return tuple(Detection(float(x), float(y), 1.0, "direct", j) for j, (x, y) in enumerate(rows))


def _frames(zs: np.ndarray, *, missed: tuple[int, ...] = ()) -> list[FrameDetections]:
    return [
        FrameDetections(t + 1, () if t in missed else _detections(z), None if t == 0 else np.eye(3))
        for t, z in enumerate(zs)
    ]


def _filterpy_imm(z0: np.ndarray, config: TrackConfig):
    f, q0 = constant_velocity_model(1.0, config.multi_sigma_q)
    _, q1 = constant_velocity_model(1.0, config.imm_sigma_q)
    h, r = measurement_model(config.multi_sigma_r)
    filters = []
    for q in (q0, q1):
        kf = filterpy_kalman.KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.array([z0[0], z0[1], 0.0, 0.0])
        kf.P = np.diag([r[0, 0], r[1, 1], config.init_velocity_std**2, config.init_velocity_std**2])
        kf.F, kf.Q, kf.H, kf.R = f.copy(), q.copy(), h.copy(), r.copy()
        filters.append(kf)
    t = transition_matrix(config.imm_enter, config.imm_leave)
    stay = config.imm_enter / (config.imm_enter + config.imm_leave)
    return filterpy_kalman.IMMEstimator(filters, np.array([1 - stay, stay]), t)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_imm_equals_filterpy_on_a_manoeuvring_target(seed):
    zs = _manoeuvring_target(np.random.default_rng(seed), 24)
    tracker = MultiTargetTracker(CONFIG)
    tracker.step(_frames(zs)[0])
    reference = _filterpy_imm(zs[0], CONFIG)
    manoeuvre = []
    for fd, z in zip(_frames(zs)[1:], zs[1:], strict=True):
        out = tracker.step(fd)
        reference.predict()
        reference.update(z)
        assert out.ids.tolist() == [1] and out.detection_index.tolist() == [0]
        np.testing.assert_allclose(out.mean[0], reference.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(out.covariance[0], reference.P, rtol=0, atol=1e-9)
        np.testing.assert_allclose(tracker.snapshot().mode_prob[0], reference.mu, rtol=0, atol=1e-9)
        manoeuvre.append(reference.mu[1])
    # the manoeuvre mode takes over at the turn (frame 9) and lets go on the straight road after it
    assert manoeuvre[7] > 0.9 > 0.2 > manoeuvre[12]


def test_a_missed_frame_keeps_the_predicted_mode_probabilities():
    zs = _manoeuvring_target(np.random.default_rng(3), 12)
    tracker = MultiTargetTracker(CONFIG)
    for fd in _frames(zs, missed=(6,))[:6]:
        tracker.step(fd)
    before = tracker.snapshot().mode_prob[0]
    out = tracker.step(_frames(zs, missed=(6,))[6])
    assert out.detection_index.tolist() == [-1]
    expected = before @ transition_matrix(CONFIG.imm_enter, CONFIG.imm_leave)
    np.testing.assert_allclose(tracker.snapshot().mode_prob[0], expected, rtol=0, atol=1e-15)


def test_one_mode_is_the_plain_kalman_filter():
    """A degenerate IMM (both modes the same model) tracks exactly as the single-model tracker."""
    rng = np.random.default_rng(4)
    frames = []
    for t in range(15):
        xy = rng.uniform(0, 500, (12, 2))
        frames.append(FrameDetections(t + 1, _detections(xy), None if t == 0 else np.eye(3)))
    cv = run_multi_tracker(frames, config=TrackConfig(tracker="multi", multi_motion="cv", multi_sigma_q=3.0))
    imm = run_multi_tracker(frames, config=TrackConfig(tracker="multi", multi_motion="imm", multi_sigma_q=3.0,
                                                       imm_sigma_q=3.0))
    for a, b in zip(cv.frames, imm.frames, strict=True):
        assert a.ids.tolist() == b.ids.tolist()
        assert a.detection_index.tolist() == b.detection_index.tolist()
        np.testing.assert_allclose(a.mean, b.mean, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=0, atol=1e-9)


def test_mixing_and_combining_by_brute_force():
    rng = np.random.default_rng(5)
    k, m = 3, 2
    means = rng.normal(0, 5, (k, m, 4))
    a = rng.normal(0, 1, (k, m, 4, 4))
    covs = a @ a.transpose(0, 1, 3, 2) + np.eye(4)
    probs = rng.dirichlet([1, 1], k)
    t = transition_matrix(0.1, 0.4)
    mixed, mixed_cov, c = mix(means, covs, probs, transition=t)
    mean, cov = combine(means, covs, probs)
    for i in range(k):
        for j in range(m):
            w = [probs[i, n] * t[n, j] for n in range(m)]
            assert c[i, j] == pytest.approx(sum(w))
            x0 = sum(w[n] * means[i, n] for n in range(m)) / sum(w)
            spread = [means[i, n] - x0 for n in range(m)]
            p0 = sum(w[n] * (covs[i, n] + np.outer(spread[n], spread[n])) for n in range(m)) / sum(w)
            np.testing.assert_allclose(mixed[i, j], x0, atol=1e-12)
            np.testing.assert_allclose(mixed_cov[i, j], p0, atol=1e-12)
        xm = probs[i] @ means[i]
        pm = sum(probs[i, n] * (covs[i, n] + np.outer(means[i, n] - xm, means[i, n] - xm)) for n in range(m))
        np.testing.assert_allclose(mean[i], xm, atol=1e-12)
        np.testing.assert_allclose(cov[i], pm, atol=1e-12)


def test_mixture_likelihood_is_the_weighted_sum_of_densities():
    from scipy.stats import multivariate_normal

    rng = np.random.default_rng(6)
    means = rng.normal(0, 5, (4, 2, 4))
    a = rng.normal(0, 1, (4, 2, 4, 4))
    covs = a @ a.transpose(0, 1, 3, 2) + np.eye(4)
    zs = rng.normal(0, 5, (4, 2))
    probs = rng.dirichlet([1, 1], 4)
    _, r = measurement_model(2.0)
    log_l = mode_log_likelihoods(means, covs, zs, R=r)
    total = mixture_log_likelihoods(probs, log_l)
    for i in range(4):
        dens = [multivariate_normal(means[i, j, :2], covs[i, j, :2, :2] + r).pdf(zs[i]) for j in range(2)]
        np.testing.assert_allclose(np.exp(log_l[i]), dens, rtol=1e-10)
        assert np.exp(total[i]) == pytest.approx(probs[i] @ dens, rel=1e-10)
