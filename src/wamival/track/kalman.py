"""The Kalman filter of the tracker: pure predict / update over (mean, covariance), and a thin class.

Convention
----------
State ``s = [x, y, vx, vy]``: position in pixels of the current frame (x = column, y = row) and
velocity in pixels per frame. The time unit is one frame (0.8 s at 1.25 Hz), so ``dt = 1`` is one frame.
Means are float64 arrays of shape (4,), covariances (4, 4); measurements are (2,) positions.

Models (DESIGN.md section 2, step 8):

- near-constant velocity ``F = [[I, dt I], [0, I]]``;
- process noise as the paper writes it, ``Q = sigma_q^2 [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, I]]``; the
  continuous white-noise-acceleration model has ``dt I`` in the last block (``continuous=True``). The
  two are equal at ``dt = 1`` frame, the only step the tracker takes;
- ``H = [I 0]``, ``R = sigma_r^2 I``.

The update uses the Joseph form and symmetrises the result, so that long runs without detections
(huge P) and updates after them stay symmetric positive definite.
"""

from __future__ import annotations

import numpy as np

from wamival.check import check_array
from wamival.geometry import apply_homography, check_homography, homography_jacobian

__all__ = [
    "carry_state",
    "carry_states",
    "constant_velocity_model",
    "innovation",
    "innovation_covariances",
    "inverse_2x2",
    "KalmanFilter",
    "mahalanobis",
    "mahalanobis_many",
    "measurement_model",
    "predict",
    "predict_states",
    "update",
    "update_states",
]


def constant_velocity_model(
    dt: float = 1.0, sigma_q: float = 3.0, *, continuous: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """The near-constant-velocity transition ``F`` and process noise ``Q``.

    Parameters
    ----------
    dt : float
        Time step in frames (> 0).
    sigma_q : float
        Process-noise standard deviation, pixels per frame^(3/2) (> 0).
    continuous : bool
        False: ``Q`` as the paper writes it (last block ``sigma_q^2 I``); True: the continuous
        white-noise-acceleration model (last block ``sigma_q^2 dt I``). Equal at ``dt = 1``.

    Returns
    -------
    F, Q : ndarray of shape (4, 4), float64
    """
    if not dt > 0:
        raise ValueError(f"dt must be > 0 (frames), got {dt}")
    if not sigma_q > 0:
        raise ValueError(f"sigma_q must be > 0, got {sigma_q}")
    eye = np.eye(2)
    f = np.block([[eye, dt * eye], [np.zeros((2, 2)), eye]])
    last = dt if continuous else 1.0
    q = sigma_q**2 * np.block([[dt**3 / 3 * eye, dt**2 / 2 * eye], [dt**2 / 2 * eye, last * eye]])
    return f, q


def measurement_model(sigma_r: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """The position measurement ``H = [I 0]`` of shape (2, 4) and ``R = sigma_r^2 I`` of shape (2, 2)."""
    if not sigma_r > 0:
        raise ValueError(f"sigma_r must be > 0, got {sigma_r}")
    return np.hstack([np.eye(2), np.zeros((2, 2))]), sigma_r**2 * np.eye(2)


def _state(mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = check_array(mean, "mean", shape=(4,), finite=True).astype(np.float64)
    p = check_array(cov, "covariance", shape=(4, 4), finite=True).astype(np.float64)
    return m, p


def _symmetric(p: np.ndarray) -> np.ndarray:
    return 0.5 * (p + p.T)


def predict(
    mean: np.ndarray, cov: np.ndarray, *, F: np.ndarray, Q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One prediction step: ``(F s, F P F^T + Q)``.

    Parameters
    ----------
    mean : ndarray of shape (4,)
    cov : ndarray of shape (4, 4)
    F, Q : ndarray of shape (4, 4)

    Returns
    -------
    mean, cov : ndarray of shape (4,) and (4, 4), float64
    """
    m, p = _state(mean, cov)
    return F @ m, _symmetric(F @ p @ F.T + Q)


def innovation(
    mean: np.ndarray, cov: np.ndarray, z: np.ndarray, *, H: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The innovation ``y = z - H s`` of shape (2,) and its covariance ``S = H P H^T + R`` (2, 2)."""
    m, p = _state(mean, cov)
    z = check_array(z, "z", shape=(H.shape[0],), finite=True).astype(np.float64)
    return z - H @ m, _symmetric(H @ p @ H.T + R)


def mahalanobis(mean: np.ndarray, cov: np.ndarray, z: np.ndarray, *, H: np.ndarray, R: np.ndarray) -> float:
    """The Mahalanobis distance ``sqrt(y^T S^-1 y)`` of the measurement ``z`` (2,) from ``H s``."""
    y, s = innovation(mean, cov, z, H=H, R=R)
    return float(np.sqrt(y @ np.linalg.solve(s, y)))


def mahalanobis_many(
    mean: np.ndarray, cov: np.ndarray, zs: np.ndarray, *, H: np.ndarray, R: np.ndarray
) -> np.ndarray:
    """The Mahalanobis distances of the rows of ``zs`` (D, 2) from ``H s``: ndarray (D,), float64."""
    m, p = _state(mean, cov)
    zs = check_array(zs, "measurements", shape=(None, H.shape[0]), finite=True).astype(np.float64)
    s = _symmetric(H @ p @ H.T + R)
    y = zs - H @ m
    return np.sqrt(np.einsum("ij,ij->i", y, np.linalg.solve(s, y.T).T))


def update(
    mean: np.ndarray, cov: np.ndarray, z: np.ndarray, *, H: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One measurement update, Joseph form: ``P' = (I - K H) P (I - K H)^T + K R K^T``, symmetrised.

    Parameters
    ----------
    mean : ndarray of shape (4,)
    cov : ndarray of shape (4, 4)
    z : ndarray of shape (2,)
        Measured position (x, y) in pixels.
    H : ndarray of shape (2, 4)
    R : ndarray of shape (2, 2)

    Returns
    -------
    mean, cov : ndarray of shape (4,) and (4, 4), float64
    """
    m, p = _state(mean, cov)
    y, s = innovation(m, p, z, H=H, R=R)
    gain = np.linalg.solve(s, H @ p).T  # K = P H^T S^-1, with S and P symmetric
    a = np.eye(len(m)) - gain @ H
    return m + gain @ y, _symmetric(a @ p @ a.T + gain @ R @ gain.T)


def carry_state(
    mean: np.ndarray, cov: np.ndarray, cur_from_prev: np.ndarray, *, carry_velocity: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Carry a state of the previous frame into the current one through the camera motion.

    With ``carry_velocity`` (the default), the state map is ``f(p, v) = (h(p), J(p) v)``, where ``h``
    is the homography and ``J(p)`` its Jacobian at the position: the velocity turns and scales with the
    image, and the covariance is carried through the full Jacobian of ``f``,
    ``G = [[J, 0], [d(J v)/dp, J]]`` (the lower-left block vanishes for an affine homography).

    With ``carry_velocity=False`` (the paper's behaviour), ``f(p, v) = (h(p), v)``: the velocity is
    left as it was, and the covariance is carried through ``G = [[J, 0], [0, I]]``, i.e. the position
    block becomes ``J P_pp J^T``, the cross block ``J P_pv``, the velocity block is unchanged.

    Parameters
    ----------
    mean : ndarray of shape (4,)
        ``[x, y, vx, vy]`` in pixels (per frame) of the previous frame.
    cov : ndarray of shape (4, 4)
    cur_from_prev : ndarray of shape (3, 3)
        Maps pixel coordinates of the previous frame into the current one.
    carry_velocity : bool

    Returns
    -------
    mean, cov : ndarray of shape (4,) and (4, 4), float64, in the current frame.

    Raises
    ------
    ValueError
        When the homography is singular, or maps the position to infinity (w <= 0 there).
    """
    m, p = _state(mean, cov)
    h = check_homography(cur_from_prev, "cur_from_prev")
    pos, vel = m[:2], m[2:]
    w = h[2, 0] * pos[0] + h[2, 1] * pos[1] + h[2, 2]
    if w * np.sign(h[2, 2] or 1.0) <= 0:
        raise ValueError(
            f"cur_from_prev maps the track position {pos.tolist()} to infinity or behind the camera "
            f"(w = {w:.3g}); the homography does not fit this frame pair"
        )
    jac = homography_jacobian(h, pos)
    new_pos = apply_homography(h, pos)
    g = np.zeros((4, 4))
    g[:2, :2] = jac
    if carry_velocity:
        new_vel = jac @ vel
        g[2:, :2] = _velocity_jacobian(h, pos, vel)
        g[2:, 2:] = jac
    else:
        new_vel = vel.copy()
        g[2:, 2:] = np.eye(2)
    return np.concatenate([new_pos, new_vel]), _symmetric(g @ p @ g.T)


def _velocity_jacobian(h: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """d(J(p) v)/dp of shape (2, 2) for the homography ``h``, at position ``pos`` and velocity ``vel``.

    With ``u_i = h_i . [p, 1]``, ``w = h_2 . [p, 1]``, ``a_i = h_i[:2] . v``, ``b = h_2[:2] . v``:
    ``(J v)_i = a_i / w - u_i b / w^2``, whose derivative by ``p_k`` is
    ``-a_i h_2k / w^2 - b h_ik / w^2 + 2 u_i b h_2k / w^3``.
    """
    hom = np.array([pos[0], pos[1], 1.0])
    u = h[:2] @ hom
    w = h[2] @ hom
    a = h[:2, :2] @ vel
    b = h[2, :2] @ vel
    return (-np.outer(a, h[2, :2]) - b * h[:2, :2]) / w**2 + 2 * b * np.outer(u, h[2, :2]) / w**3


class KalmanFilter:
    """A filter holding ``(mean, cov)``; each method applies the pure function of the same name.

    Parameters
    ----------
    mean : ndarray of shape (4,)
    cov : ndarray of shape (4, 4)
    F, Q : ndarray of shape (4, 4)
        Transition and process noise (:func:`constant_velocity_model`).
    H : ndarray of shape (2, 4)
    R : ndarray of shape (2, 2)
        Measurement model (:func:`measurement_model`).
    """

    def __init__(
        self, mean: np.ndarray, cov: np.ndarray, *, F: np.ndarray, Q: np.ndarray, H: np.ndarray, R: np.ndarray
    ) -> None:
        self.mean, self.cov = _state(mean, cov)
        self.F, self.Q, self.H, self.R = (np.asarray(a, dtype=np.float64) for a in (F, Q, H, R))

    def predict(self) -> None:
        """Replace the state by its prediction one frame ahead."""
        self.mean, self.cov = predict(self.mean, self.cov, F=self.F, Q=self.Q)

    def update(self, z: np.ndarray) -> None:
        """Replace the state by its update with the position measurement ``z`` of shape (2,)."""
        self.mean, self.cov = update(self.mean, self.cov, z, H=self.H, R=self.R)

    def carry(self, cur_from_prev: np.ndarray, *, carry_velocity: bool = True) -> None:
        """Carry the state into the next frame through the homography ``cur_from_prev``."""
        self.mean, self.cov = carry_state(self.mean, self.cov, cur_from_prev, carry_velocity=carry_velocity)

    def mahalanobis(self, z: np.ndarray) -> float:
        """Mahalanobis distance of ``z`` (2,) from the predicted measurement."""
        return mahalanobis(self.mean, self.cov, z, H=self.H, R=self.R)


# Batched forms over K states at once, for the multi-target tracker. Each equals the single-state
# function of the same name applied to every state (tests/unit/track/test_kalman.py checks it).


def predict_states(
    means: np.ndarray, covs: np.ndarray, *, F: np.ndarray, Q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`predict` of K states: ``means`` (K, 4) and ``covs`` (K, 4, 4) -> the same shapes."""
    p = F @ covs @ F.T + Q
    return means @ F.T, 0.5 * (p + p.transpose(0, 2, 1))


def innovation_covariances(covs: np.ndarray, *, R: np.ndarray) -> np.ndarray:
    """``S = H P H^T + R`` of shape (K, 2, 2) for K position-measured states (``H = [I 0]``)."""
    s = covs[:, :2, :2] + R
    return 0.5 * (s + s.transpose(0, 2, 1))


def inverse_2x2(s: np.ndarray) -> np.ndarray:
    """The inverses of K symmetric 2x2 matrices ``s`` (K, 2, 2), in closed form."""
    det = s[:, 0, 0] * s[:, 1, 1] - s[:, 0, 1] * s[:, 1, 0]
    inv = np.empty_like(s)
    inv[:, 0, 0] = s[:, 1, 1] / det
    inv[:, 1, 1] = s[:, 0, 0] / det
    inv[:, 0, 1] = -s[:, 0, 1] / det
    inv[:, 1, 0] = -s[:, 1, 0] / det
    return inv


def update_states(
    means: np.ndarray, covs: np.ndarray, zs: np.ndarray, *, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`update` (Joseph form, symmetrised) of K states, each with its measurement.

    ``means`` (K, 4), ``covs`` (K, 4, 4), ``zs`` (K, 2) positions; ``H = [I 0]`` and ``R`` (2, 2) as in
    :func:`measurement_model`. Returns means (K, 4) and covariances (K, 4, 4), float64.
    """
    s_inv = inverse_2x2(innovation_covariances(covs, R=R))
    gain = covs[:, :, :2] @ s_inv  # K = P H^T S^-1
    y = zs - means[:, :2]
    a = np.broadcast_to(np.eye(4), covs.shape).copy()
    a[:, :, :2] -= gain
    p = a @ covs @ a.transpose(0, 2, 1) + gain @ R @ gain.transpose(0, 2, 1)
    return means + np.einsum("kij,kj->ki", gain, y), 0.5 * (p + p.transpose(0, 2, 1))


def carry_states(
    means: np.ndarray, covs: np.ndarray, cur_from_prev: np.ndarray, *, carry_velocity: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`carry_state` of K states ``means`` (K, 4), ``covs`` (K, 4, 4) through one homography.

    Raises
    ------
    ValueError
        When the homography is singular, or maps a position to infinity (naming the first such one).
    """
    h = check_homography(cur_from_prev, "cur_from_prev")
    pos, vel = means[:, :2], means[:, 2:]
    u = pos @ h[:2, :2].T + h[:2, 2]
    w = pos @ h[2, :2] + h[2, 2]
    bad = np.flatnonzero(w * np.sign(h[2, 2] or 1.0) <= 0)
    if bad.size:
        raise ValueError(
            f"cur_from_prev maps the track position {pos[bad[0]].tolist()} to infinity or behind the "
            f"camera (w = {w[bad[0]]:.3g}); the homography does not fit this frame pair"
        )
    if h[2, 0] == 0 and h[2, 1] == 0 and h[2, 2] == 1:
        # an affine homography: w = 1 and one Jacobian diag(h[:2, :2], h[:2, :2]) for every state, the
        # numbers the general form below gives it (whose velocity rows' position block is then zero)
        jac = h[:2, :2]
        g = np.zeros((4, 4))
        g[:2, :2] = jac
        g[2:, 2:] = jac if carry_velocity else np.eye(2)
        new_vel = np.einsum("kij,kj->ki", np.broadcast_to(jac, (len(means), 2, 2)), vel) if carry_velocity \
            else vel.copy()
        p = g @ covs @ g.T
        return np.hstack([u / w[:, None], new_vel]), 0.5 * (p + p.transpose(0, 2, 1))
    # J_ik = (h_ik w - u_i h_2k) / w^2
    jac = (h[None, :2, :2] * w[:, None, None] - u[:, :, None] * h[None, 2, None, :2]) / (w**2)[:, None, None]
    g = np.zeros((len(means), 4, 4))
    g[:, :2, :2] = jac
    if carry_velocity:
        new_vel = np.einsum("kij,kj->ki", jac, vel)
        a = vel @ h[:2, :2].T
        b = vel @ h[2, :2]
        w2, w3 = (w**2)[:, None, None], (w**3)[:, None, None]
        g[:, 2:, :2] = (
            (-a[:, :, None] * h[None, 2, None, :2] - b[:, None, None] * h[None, :2, :2]) / w2
            + 2 * b[:, None, None] * u[:, :, None] * h[None, 2, None, :2] / w3
        )
        g[:, 2:, 2:] = jac
    else:
        new_vel = vel.copy()
        g[:, 2:, 2:] = np.eye(2)
    p = g @ covs @ g.transpose(0, 2, 1)
    return np.hstack([u / w[:, None], new_vel]), 0.5 * (p + p.transpose(0, 2, 1))
