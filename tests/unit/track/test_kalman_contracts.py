"""Kalman-filter contracts that the numerical tests do not reach: the documented defaults, the checks at
the boundary (each error names its argument), the batched Mahalanobis distance against SciPy's, and the
camera-motion carry's test for a position mapped to infinity (written with the y term alone, and with a
homography of negative scale, which maps points exactly as its negation does).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import mahalanobis as scipy_mahalanobis

from wamival.track.kalman import (
    KalmanFilter,
    carry_state,
    carry_states,
    constant_velocity_model,
    innovation,
    mahalanobis_many,
    measurement_model,
    predict,
)

MEAN = np.array([120.0, 80.0, 2.0, -1.0])
COV = np.diag([25.0, 16.0, 4.0, 9.0]) + 0.5


def test_default_models_are_one_frame_sigma_q_3_and_sigma_r_5() -> None:
    f, q = constant_velocity_model()
    np.testing.assert_array_equal(f, [[1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(q, 9.0 * np.array([[1 / 3, 0, 0.5, 0], [0, 1 / 3, 0, 0.5],
                                                  [0.5, 0, 1, 0], [0, 0.5, 0, 1]]), rtol=1e-15)
    h, r = measurement_model()
    np.testing.assert_array_equal(h, [[1, 0, 0, 0], [0, 1, 0, 0]])
    np.testing.assert_array_equal(r, 25.0 * np.eye(2))


def test_small_positive_noise_levels_are_valid_and_zero_is_not() -> None:
    _, q = constant_velocity_model(1.0, 0.5)
    assert q[2, 2] == 0.25
    _, r = measurement_model(0.5)
    assert r[0, 0] == 0.25
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="sigma_q must be > 0"):
            constant_velocity_model(1.0, bad)
        with pytest.raises(ValueError, match="sigma_r must be > 0"):
            measurement_model(bad)
        with pytest.raises(ValueError, match="dt must be > 0"):
            constant_velocity_model(bad)


@pytest.mark.parametrize(("mean", "cov", "name"), [
    (np.array([1.0, np.nan, 0, 0]), COV, "mean"),
    (np.zeros(3), COV, "mean"),
    (MEAN, np.full((4, 4), np.inf), "covariance"),
    (MEAN, np.eye(3), "covariance"),
])
def test_bad_states_are_errors_naming_the_argument(mean, cov, name) -> None:
    f, q = constant_velocity_model()
    with pytest.raises(ValueError, match=f"^{name} "):
        predict(mean, cov, F=f, Q=q)


@pytest.mark.parametrize("z", [np.array([1.0, np.nan]), np.array([1.0, 2.0, 3.0])])
def test_bad_measurement_is_an_error_naming_z(z) -> None:
    h, r = measurement_model()
    with pytest.raises(ValueError, match="^z "):
        innovation(MEAN, COV, z, H=h, R=r)


def test_batched_mahalanobis_matches_scipy() -> None:
    h, r = measurement_model(3.0)
    zs = np.random.default_rng(3).normal(MEAN[:2], 8.0, size=(7, 2))
    s = h @ COV @ h.T + r
    want = [scipy_mahalanobis(z, MEAN[:2], np.linalg.inv(s)) for z in zs]
    np.testing.assert_allclose(mahalanobis_many(MEAN, COV, zs, H=h, R=r), want, rtol=1e-12)
    assert mahalanobis_many(MEAN, COV, np.zeros((0, 2)), H=h, R=r).shape == (0,)
    for bad in (np.array([[1.0, np.nan]]), np.zeros((2, 3))):
        with pytest.raises(ValueError, match="^measurements "):
            mahalanobis_many(MEAN, COV, bad, H=h, R=r)
    with pytest.raises(ValueError, match="mean"):
        mahalanobis_many(np.zeros(3), COV, zs, H=h, R=r)


#: w = 1 - 0.01 y: the line y = 100 maps to infinity, rows below it behind the camera
TILT = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -0.01, 1.0]])


@pytest.mark.parametrize("y", [100.0, 150.0])
def test_a_position_mapped_to_infinity_is_an_error(y: float) -> None:
    mean = np.array([10.0, y, 0.0, 0.0])
    with pytest.raises(ValueError, match="cur_from_prev maps the track position"):
        carry_state(mean, COV, TILT)
    means = np.stack([np.array([10.0, 20.0, 0, 0]), mean])
    with pytest.raises(ValueError, match=rf"cur_from_prev maps the track position \[10.0, {y}\]"):
        carry_states(means, np.stack([COV, COV]), TILT)


def test_positions_before_the_horizon_carry_and_negative_scale_changes_nothing() -> None:
    mean = np.array([10.0, 50.0, 1.0, 2.0])
    m1, p1 = carry_state(mean, COV, TILT)
    m2, p2 = carry_state(mean, COV, -TILT)
    np.testing.assert_allclose(m1[:2], [10.0 / 0.5, 50.0 / 0.5])
    np.testing.assert_allclose(m2, m1, rtol=1e-12)
    np.testing.assert_allclose(p2, p1, rtol=1e-12)
    ms, ps = carry_states(mean[None], COV[None], -TILT)
    np.testing.assert_allclose(ms[0], m1, rtol=1e-12)
    np.testing.assert_allclose(ps[0], p1, rtol=1e-12)


def test_singular_homography_is_an_error_naming_cur_from_prev() -> None:
    singular = np.array([[1.0, 2.0, 0.0], [2.0, 4.0, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="cur_from_prev is singular"):
        carry_state(MEAN, COV, singular)
    with pytest.raises(ValueError, match="cur_from_prev is singular"):
        carry_states(MEAN[None], COV[None], singular)


ROTATE = np.array([[np.cos(0.3), -np.sin(0.3), 5.0], [np.sin(0.3), np.cos(0.3), -2.0], [0.0, 0.0, 1.0]])


def test_carry_velocity_default_and_the_filter_passes_the_choice_on() -> None:
    turned, _ = carry_state(MEAN, COV, ROTATE)
    kept, _ = carry_state(MEAN, COV, ROTATE, carry_velocity=False)
    np.testing.assert_allclose(turned[2:], ROTATE[:2, :2] @ MEAN[2:], rtol=1e-12)
    np.testing.assert_array_equal(kept[2:], MEAN[2:])
    batch, _ = carry_states(MEAN[None], COV[None], ROTATE)
    np.testing.assert_allclose(batch[0], turned, rtol=1e-12)
    f, q = constant_velocity_model()
    h, r = measurement_model()
    kf = KalmanFilter(MEAN, COV, F=f, Q=q, H=h, R=r)
    kf.carry(ROTATE, carry_velocity=False)
    np.testing.assert_array_equal(kf.mean, kept)
    kf = KalmanFilter(MEAN, COV, F=f, Q=q, H=h, R=r)
    kf.carry(ROTATE)
    np.testing.assert_allclose(kf.mean, turned, rtol=1e-12)
