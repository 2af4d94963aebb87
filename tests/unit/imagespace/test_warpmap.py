"""The pixel-to-window map against OpenCV's own warp (an independent implementation)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from wamival.imagespace.warpmap import bilinear_weights, chain_to, window_operators


def _homography(angle: float, shift: tuple[float, float], scale: float = 1.0) -> np.ndarray:
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    return np.array([[c, -s, shift[0]], [s, c, shift[1]], [1e-5, -2e-5, 1.0]])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_previous_channel_matches_cv2_warp_of_the_perturbation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    shape = (120, 140)
    older = rng.uniform(0, 255, shape).astype(np.float32)
    box = (30, 20, 60, 50)
    delta = np.zeros(shape, np.float32)
    delta[20:70, 30:90] = rng.uniform(-30, 30, (50, 60))
    cur_from_prev = {5: _homography(0.03 * (seed + 1), (2.5, -1.7)), 4: _homography(-0.01, (1.2, 0.6))}
    cur_from_older = chain_to(5, 3, cur_from_prev)
    # OpenCV warps the frame, with and without the perturbation; the map must give the difference
    warp = lambda img: cv2.warpPerspective(img, cur_from_older, (shape[1], shape[0]), flags=cv2.INTER_LINEAR)  # noqa: E731
    expected = warp(older + delta) - warp(older)
    origins = np.array([[40, 30], [55, 41]])
    ops = window_operators({3: box}, 5, origins, 21, 3, cur_from_prev)
    assert set(ops) == {3}
    flat = torch.from_numpy(delta[20:70, 30:90].reshape(-1, 1))
    windows = torch.sparse.mm(ops[3], flat).reshape(2, 3, 21, 21).numpy()
    for i, (x0, y0) in enumerate(origins):
        np.testing.assert_allclose(windows[i, 2], expected[y0 : y0 + 21, x0 : x0 + 21], atol=0.6)
        assert not windows[i, :2].any()  # channels 0 and 1 are frames 5 and 4, not perturbed


def test_current_channel_is_the_box_pixels_exactly() -> None:
    box = (10, 5, 30, 30)
    delta = torch.arange(900, dtype=torch.float32).reshape(30, 30)
    ops = window_operators({7: box}, 7, np.array([[12, 9]]), 21, 2, {})
    out = torch.sparse.mm(ops[7], delta.reshape(-1, 1)).reshape(1, 2, 21, 21)
    np.testing.assert_array_equal(out[0, 0].numpy(), delta[4:25, 2:23].numpy())
    assert not out[0, 1].any()


def test_window_outside_the_box_gets_nothing_and_unknown_registration_breaks_the_chain() -> None:
    ops = window_operators({3: (0, 0, 10, 10)}, 3, np.array([[50, 50]]), 5, 1, {})
    assert ops == {}
    assert chain_to(5, 3, {5: np.eye(3), 4: None}) is None
    np.testing.assert_allclose(chain_to(4, 4, {}), np.eye(3))


def test_bilinear_weights_sum_to_one_inside_the_box() -> None:
    points = np.random.default_rng(3).uniform(2, 8, (50, 2))
    rows, _, weights = bilinear_weights(points, (0, 0, 12, 12))
    np.testing.assert_allclose(np.bincount(rows, weights, minlength=50), 1.0)
