"""Camera trajectories: one ground-plane homography per frame, and the platform position for parallax.

Convention: ``img_from_world[t - 1]`` maps world ground-plane pixels (x, y) into frame t's pixels; the
true frame-to-frame homography is ``cur_from_prev = img_from_world[t] @ inv(img_from_world[t - 1])``.
A point at height h above world point X appears where the ray from the platform (nadir C, altitude A,
both in world pixels) through it meets the ground: ``C + (X - C) * A / (A - h)``, then through the
frame's homography; so tall objects move differently from the ground when the platform moves.
"""

from __future__ import annotations

import numpy as np

from wamival.scene.homographies import Homographies
from wamival.scene.params import SceneParams

__all__ = [
    "lift",
    "platform_nadirs",
    "recorded_camera",
    "scaled_homographies",
    "synthetic_camera",
    "translation",
]


def translation(dx: float, dy: float) -> np.ndarray:
    """The (3, 3) homography of a translation by (dx, dy)."""
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def synthetic_camera(p: SceneParams, n_frames: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 3) ``img_from_world`` of a camera whose image centre starts at world (0, 0).

    Translation per frame follows an AR(1) process (coefficient ``translation_ar``, typical magnitude
    ``translation_per_frame`` x frame width, as the WPAFB 2009 motion scaled to the frame), pulled back
    weakly towards the start; rotation and scale follow small random walks.
    """
    centre_img = np.array([(p.width - 1) / 2.0, (p.height - 1) / 2.0])
    sigma = p.translation_per_frame * p.width
    phi = p.translation_ar
    vel = rng.normal(0.0, sigma, 2)
    pos = np.zeros(2)
    theta, log_scale = 0.0, 0.0
    out = np.empty((n_frames, 3, 3))
    for t in range(n_frames):
        if t > 0:
            vel = phi * vel + np.sqrt(1 - phi * phi) * rng.normal(0.0, sigma, 2) - p.translation_pull * pos
            pos = pos + vel
            theta += np.deg2rad(rng.normal(0.0, p.rotation_std_deg))
            log_scale = 0.9 * log_scale + rng.normal(0.0, p.scale_std)
        c, s = np.cos(theta), np.sin(theta)
        k = np.exp(log_scale)
        rot = np.array([[k * c, -k * s, 0.0], [k * s, k * c, 0.0], [0.0, 0.0, 1.0]])
        out[t] = translation(*centre_img) @ rot @ translation(-pos[0], -pos[1])
    return out


def scaled_homographies(homographies: Homographies, scale: float) -> Homographies:
    """Conjugate every matrix by S = diag(scale, scale, 1): the motion in a frame ``scale`` x the size."""
    s = np.diag([scale, scale, 1.0])
    s_inv = np.diag([1.0 / scale, 1.0 / scale, 1.0])
    mats = np.array([s @ h @ s_inv for h in homographies.matrices]).reshape(-1, 3, 3)
    return Homographies(homographies.from_frames.copy(), mats / mats[:, 2:3, 2:3])


def recorded_camera(p: SceneParams, n_frames: int, homographies: Homographies, source: str) -> np.ndarray:
    """(n, 3, 3) ``img_from_world`` driven by recorded frame-to-frame motion (e.g. WPAFB 2009).

    The matrices are scaled from a 12000 px wide WPAFB frame to ``p.width`` and chained from frame 1.
    """
    need = n_frames - 1
    available = [f for f in range(1, n_frames) if np.any(homographies.from_frames == f)]
    if len(available) < need:
        raise ValueError(
            f"{source} holds homographies for {len(homographies)} frame pairs, not enough for {n_frames} "
            f"frames (needs frames 1..{n_frames - 1} -> 2..{n_frames}); ask for at most "
            f"{_longest_run(homographies) + 1} frames"
        )
    scaled = scaled_homographies(homographies, p.width / 12000.0)
    centre_img = np.array([(p.width - 1) / 2.0, (p.height - 1) / 2.0])
    out = np.empty((n_frames, 3, 3))
    out[0] = translation(*centre_img)
    for t in range(1, n_frames):
        m = scaled.next_from_cur(t) @ out[t - 1]
        out[t] = m / m[2, 2]
    return out


def _longest_run(homographies: Homographies) -> int:
    frames = set(int(f) for f in homographies.from_frames)
    n = 0
    while n + 1 in frames:
        n += 1
    return n


def platform_nadirs(p: SceneParams, n_frames: int, centre: np.ndarray,
                    rng: np.random.Generator) -> np.ndarray:
    """(n, 2) world position of the platform's nadir per frame: a circular orbit around ``centre``."""
    radius = p.orbit_radius_m / p.gsd_m
    omega = p.orbit_speed_m_per_frame / p.orbit_radius_m
    start = rng.uniform(0, 2 * np.pi)
    angle = start + omega * np.arange(n_frames)
    return centre + radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)


def lift(points: np.ndarray, heights: np.ndarray, nadir: np.ndarray, altitude: float) -> np.ndarray:
    """Where on the ground (K, 2) points (K, 2) at heights (K,) (world px) are seen from the platform."""
    factor = altitude / (altitude - np.asarray(heights, dtype=np.float64))
    return nadir + (np.asarray(points, dtype=np.float64) - nadir) * factor[..., None]
