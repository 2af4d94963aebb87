"""The covariance update on an ill-conditioned step, judged by exact rational arithmetic.

After a long coast (P of order 1e9 px^2) a precise measurement (R = 1e-6 px^2) makes the posterior
position variance about R, the difference of two numbers of order 1e9: the short form ``(I - K H) P``
loses it to cancellation (relative error ~1e-2 here), the Joseph form keeps it. The oracle computes
``P - P H^T (H P H^T + R)^-1 H P`` on the same float64 inputs in exact fractions.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from wamival.track.kalman import constant_velocity_model, measurement_model, predict, update


def _exact_posterior(p: np.ndarray, h: np.ndarray, r: np.ndarray) -> np.ndarray:
    pf = [[Fraction(float(v)) for v in row] for row in p]
    hf = [[Fraction(float(v)) for v in row] for row in h]
    n, m = len(pf), len(hf)
    pht = [[sum(pf[i][k] * hf[j][k] for k in range(n)) for j in range(m)] for i in range(n)]
    s = [[sum(hf[i][k] * pht[k][j] for k in range(n)) + Fraction(float(r[i, j])) for j in range(m)]
         for i in range(m)]
    det = s[0][0] * s[1][1] - s[0][1] * s[1][0]
    s_inv = [[s[1][1] / det, -s[0][1] / det], [-s[1][0] / det, s[0][0] / det]]
    gain = [[sum(pht[i][k] * s_inv[k][j] for k in range(m)) for j in range(m)] for i in range(n)]
    return np.array([[float(pf[i][j] - sum(gain[i][k] * pht[j][k] for k in range(m))) for j in range(n)]
                     for i in range(n)])


def _coasted(frames: int) -> tuple[np.ndarray, np.ndarray]:
    f, q = constant_velocity_model(1.0, 3.0)
    mean, cov = np.array([100.0, 50.0, 1.0, -2.0]), np.diag([25.0, 25.0, 4.0, 4.0])
    for _ in range(frames):
        mean, cov = predict(mean, cov, F=f, Q=q)
    return mean, cov


@pytest.mark.parametrize(("frames", "sigma_r"), [(1000, 1e-3), (3000, 0.05), (200, 1e-2)])
def test_update_after_a_long_coast_matches_exact_arithmetic(frames: int, sigma_r: float) -> None:
    mean, cov = _coasted(frames)
    h, r = measurement_model(sigma_r)
    _, got = update(mean, cov, np.array([1100.0, -1950.0]), H=h, R=r)
    want = _exact_posterior(cov, h, r)
    # the position block is about R although P is ~1e9: this is where the short form cancels
    np.testing.assert_allclose(got[:2, :2], want[:2, :2], rtol=1e-8, atol=0)
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-12 * np.abs(want).max())
    assert np.array_equal(got, got.T)
    assert np.linalg.eigvalsh(got).min() > 0


def test_posterior_position_variance_is_bounded_by_the_measurement_noise() -> None:
    """A measurement can only add information: var(x | z) <= min(var(x), sigma_r^2)."""
    mean, cov = _coasted(1000)
    h, r = measurement_model(1e-3)
    _, got = update(mean, cov, np.array([0.0, 0.0]), H=h, R=r)
    assert np.all(np.diag(got)[:2] <= r[0, 0] * (1 + 1e-9))
    assert np.all(np.diag(got) <= np.diag(cov))
