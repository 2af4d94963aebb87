"""Interacting multiple models (IMM) over K tracks at once: the mixing, mode-probability and combination
steps of the multi-target tracker's ``track.multi_motion = "imm"``.

>>> import numpy as np
>>> from wamival.track.imm import mix, transition_matrix
>>> means = np.zeros((1, 2, 4)); covs = np.broadcast_to(np.eye(4), (1, 2, 4, 4))
>>> _, _, predicted = mix(means, covs, np.array([[0.9, 0.1]]), transition=transition_matrix(0.05, 0.3))
>>> predicted.round(3).tolist()
[[0.885, 0.115]]

Convention
----------
K tracks, M motion modes. Modal means ``(K, M, 4)`` and covariances ``(K, M, 4, 4)`` of the state
``[x, y, vx, vy]`` (pixels, pixels per frame, as :mod:`wamival.track.kalman`); mode probabilities
``(K, M)``, rows summing to 1. ``transition[i, j]`` is the probability of mode j at frame t given mode i
at frame t-1 (rows sum to 1).

One IMM cycle (Blom and Bar-Shalom's; the order of filterpy's ``IMMEstimator``):

1. :func:`mix`: the predicted mode probabilities ``c_j = sum_i mu_i T_ij``, and each mode's mixed
   initial state ``x0_j = sum_i mu_(i|j) x_i`` with ``mu_(i|j) = mu_i T_ij / c_j`` and the spread of the
   modes added to its covariance;
2. each mode's Kalman prediction from its mixed state with its own process noise;
3. the update of each mode with the assigned detection (Joseph form) and :func:`mode_probabilities`:
   ``mu_j ∝ c_j N(z; H x_j, S_j)``; a track without a detection keeps ``c`` (a miss is as likely in
   every mode);
4. :func:`combine`: the moment-matched Gaussian, the state the tracker reports, gates with and scores.

With M = 1 every step reduces to the plain Kalman filter exactly (no mixing, probability 1).
"""

from __future__ import annotations

import numpy as np

from wamival.track.kalman import innovation_covariances, inverse_2x2

__all__ = [
    "combine",
    "mix",
    "mixture_log_likelihoods",
    "mode_log_likelihoods",
    "mode_probabilities",
    "transition_matrix",
]


def transition_matrix(enter: float, leave: float) -> np.ndarray:
    """The (2, 2) mode transition matrix of a quiet mode 0 and a manoeuvre mode 1.

    Parameters
    ----------
    enter : float
        Probability per frame of going from the quiet mode to the manoeuvre mode, in (0, 1).
    leave : float
        Probability per frame of going from the manoeuvre mode back to the quiet one, in (0, 1).
    """
    return np.array([[1.0 - enter, enter], [leave, 1.0 - leave]])


def mix(
    means: np.ndarray, covs: np.ndarray, probs: np.ndarray, *, transition: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The IMM mixing step: mixed initial states and the predicted mode probabilities.

    Parameters
    ----------
    means : ndarray of shape (K, M, 4)
    covs : ndarray of shape (K, M, 4, 4)
    probs : ndarray of shape (K, M)
        Mode probabilities after the last update.
    transition : ndarray of shape (M, M)

    Returns
    -------
    mixed_means : ndarray of shape (K, M, 4)
    mixed_covs : ndarray of shape (K, M, 4, 4)
    predicted_probs : ndarray of shape (K, M)
        ``c = probs @ transition``.
    """
    c = probs @ transition
    weight = probs[:, :, None] * transition[None] / c[:, None, :]  # [k, i, j] = mu_(i|j)
    # the sums over the modes i written out in order (the numbers of einsum "kij,kin->kjn" and
    # "kij,kimn->kjmn", several times faster on the few modes)
    mixed = weight[:, 0, :, None] * means[:, 0, None]
    moment = weight[:, 0, :, None, None] * covs[:, 0, None]
    for i in range(1, means.shape[1]):
        mixed = mixed + weight[:, i, :, None] * means[:, i, None]
        moment = moment + weight[:, i, :, None, None] * covs[:, i, None]
    spread = means[:, :, None, :] - mixed[:, None, :, :]  # [k, i, j, n] = x_i - x0_j
    outer = weight[..., None, None] * spread[..., :, None] * spread[..., None, :]
    spread_sum = outer[:, 0]
    for i in range(1, means.shape[1]):  # the sum over i in order, as .sum(axis=1) takes it
        spread_sum = spread_sum + outer[:, i]
    mixed_cov = moment + spread_sum
    return mixed, 0.5 * (mixed_cov + mixed_cov.transpose(0, 1, 3, 2)), c


def combine(means: np.ndarray, covs: np.ndarray, probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The moment-matched Gaussian of each track's modes: means (K, 4) and covariances (K, 4, 4)."""
    # the sums over the modes written out in order (einsum's "km,kmn->kn" and "km,kmij->kij" numbers)
    mean = probs[:, 0, None] * means[:, 0]
    for m in range(1, means.shape[1]):
        mean = mean + probs[:, m, None] * means[:, m]
    spread = means - mean[:, None, :]
    moment = covs + spread[..., :, None] * spread[..., None, :]
    cov = probs[:, 0, None, None] * moment[:, 0]
    for m in range(1, means.shape[1]):
        cov = cov + probs[:, m, None, None] * moment[:, m]
    return mean, 0.5 * (cov + cov.transpose(0, 2, 1))


def mode_log_likelihoods(
    means: np.ndarray, covs: np.ndarray, zs: np.ndarray, *, R: np.ndarray
) -> np.ndarray:
    """The log densities ``ln N(z_p; H x_pj, S_pj)`` of P position measurements under each predicted mode.

    Parameters
    ----------
    means : ndarray of shape (P, M, 4)
        Predicted modal means (one row per measurement: a track's, repeated for each of its pairs).
    covs : ndarray of shape (P, M, 4, 4)
    zs : ndarray of shape (P, 2)
        Measured positions (x, y) in pixels.
    R : ndarray of shape (2, 2)

    Returns
    -------
    ndarray of shape (P, M), float64 (ln of a density per px^2).
    """
    p, m = means.shape[:2]
    s = innovation_covariances(covs.reshape(p * m, 4, 4), R=R)
    y = (zs[:, None, :] - means[:, :, :2]).reshape(p * m, 2)
    d2 = np.einsum("pi,pij,pj->p", y, inverse_2x2(s), y)
    log_det = np.log(s[:, 0, 0] * s[:, 1, 1] - s[:, 0, 1] * s[:, 1, 0])
    return (-0.5 * (d2 + log_det) - np.log(2 * np.pi)).reshape(p, m)


def mixture_log_likelihoods(predicted_probs: np.ndarray, log_likelihoods: np.ndarray) -> np.ndarray:
    """``ln sum_j c_j N_j`` (P,) from the predicted mode probabilities (P, M) and the modes' log densities
    (P, M), without underflow."""
    joint = np.log(predicted_probs) + log_likelihoods
    top = joint.max(axis=1)
    return top + np.log(np.exp(joint - top[:, None]).sum(axis=1))


def mode_probabilities(predicted_probs: np.ndarray, log_likelihoods: np.ndarray) -> np.ndarray:
    """The updated mode probabilities ``mu_j ∝ c_j N_j`` (K, M), from the predicted probabilities (K, M)
    and each mode's log density of the track's detection (K, M)."""
    joint = np.log(predicted_probs) + log_likelihoods
    w = np.exp(joint - joint.max(axis=1, keepdims=True))
    return w / w.sum(axis=1, keepdims=True)
