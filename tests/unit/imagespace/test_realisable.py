"""The nearest image whose windows equal given perturbed windows: a round trip through OpenCV's warp."""

from __future__ import annotations

import cv2
import numpy as np

from wamival.imagespace.realisable import nearest_image_changes


def test_pixel_changes_are_recovered_from_the_windows_they_make() -> None:
    rng = np.random.default_rng(7)
    shape = (96, 96)
    frames = {f: rng.uniform(40, 200, shape).astype(np.float32) for f in (4, 5)}
    cur_from_prev = {5: np.array([[1.0, 0.01, 1.3], [-0.01, 1.0, -0.8], [0.0, 0.0, 1.0]])}
    # the attacker's change of both frames, on a region the window reads
    truth = {f: np.zeros(shape, np.float32) for f in (4, 5)}
    truth[5][30:60, 30:60] = rng.integers(-20, 21, (30, 30))
    truth[4][28:62, 28:62] = rng.integers(-20, 21, (34, 34))

    def window(images: dict) -> np.ndarray:
        warped = cv2.warpPerspective(images[4], cur_from_prev[5], shape[::-1], flags=cv2.INTER_LINEAR)
        return np.stack([images[5][35:56, 35:56], warped[35:56, 35:56]])

    clean = window(frames)
    attacked = window({f: frames[f] + truth[f] for f in frames})
    changes = nearest_image_changes(
        {5: [(np.array([35, 35]), clean, attacked)]}, shape=shape, cur_from_prev=cur_from_prev, levels=255
    )
    assert set(changes) == {4, 5}
    (x0, y0, w, h), current = changes[5]
    full = np.zeros(shape)
    full[y0 : y0 + h, x0 : x0 + w] = current
    np.testing.assert_array_equal(full[35:56, 35:56], truth[5][35:56, 35:56])  # channel 0: the pixels
    (x0, y0, w, h), previous = changes[4]
    full = np.zeros(shape)
    full[y0 : y0 + h, x0 : x0 + w] = previous
    # channel 1: the least-squares change, warped like the frame, gives the window's change back
    rewarped = cv2.warpPerspective(
        full.astype(np.float32), cur_from_prev[5], shape[::-1], flags=cv2.INTER_LINEAR
    )
    residual = rewarped[36:55, 36:55] - (attacked[1] - clean[1])[1:-1, 1:-1]
    assert np.abs(residual).mean() < 0.6 and np.abs(residual).max() <= 3.0


def test_changes_respect_the_budget() -> None:
    shape = (40, 40)
    clean = np.full((1, 9, 9), 100, np.uint8)
    attacked = clean.copy()
    attacked[0, 4, 4] = 200
    changes = nearest_image_changes(
        {3: [(np.array([10, 10]), clean, attacked)]}, shape=shape, cur_from_prev={}, levels=25.5
    )
    (_, _, _, _), change = changes[3]
    assert change.max() == 25 and change.min() == 0
