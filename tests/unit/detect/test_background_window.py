"""The background is the median of exactly the L previous frames: not L - 1, not L + 1.

A static camera (identity homographies) and frames of independent random grey levels make the
median of the L previous frames differ, at most pixels, from the median of any L - 1 or L + 1 of them,
so the test tells the window length directly. The oracle is NumPy's median (even L: the two middle
values' mean rounded down, as the model documents).
"""

from __future__ import annotations

import numpy as np
import pytest

from wamival.config import BackgroundConfig
from wamival.detect.background import BackgroundModel

SHAPE = (24, 32)


def _median(frames: list[np.ndarray]) -> np.ndarray:
    return np.floor(np.median(np.stack(frames).astype(np.float64), axis=0)).astype(np.uint8)


@pytest.mark.parametrize("n_frames", [2, 3, 4, 5, 6, 7])
def test_background_is_the_median_of_the_last_l_frames(n_frames: int) -> None:
    rng = np.random.default_rng(100 + n_frames)
    frames = [rng.integers(0, 256, SHAPE, dtype=np.uint8) for _ in range(n_frames + 4)]
    model = BackgroundModel(BackgroundConfig(n_frames=n_frames, illumination_cell=0))
    identity = np.eye(3)
    results = [model.update(frames[0], None)] + [model.update(f, identity) for f in frames[1:]]
    assert all(r is None for r in results[:n_frames]), "a background needs L previous frames"
    inner = (slice(2, -2), slice(2, -2))  # away from the one-pixel footprint shrink
    for t in range(n_frames, len(frames)):
        r = results[t]
        assert r is not None and r.aligned.shape[0] == n_frames
        want = _median(frames[t - n_frames:t])
        np.testing.assert_array_equal(r.background[inner], want[inner])
        # and it is not the median of one frame fewer or more, at most pixels
        for other in (frames[t - n_frames + 1:t], frames[max(0, t - n_frames - 1):t]):
            if len(other) != n_frames:
                assert np.mean(_median(other)[inner] != want[inner]) > 0.3
        np.testing.assert_array_equal(r.aligned[0], frames[t - 1])
        np.testing.assert_array_equal(r.aligned[-1], frames[t - n_frames])


def test_a_reset_needs_l_frames_again() -> None:
    rng = np.random.default_rng(5)
    frames = [rng.integers(0, 256, SHAPE, dtype=np.uint8) for _ in range(12)]
    model = BackgroundModel(BackgroundConfig(n_frames=4, illumination_cell=0))
    homs = [None, *[np.eye(3)] * 5, None, *[np.eye(3)] * 5]
    ready = [model.update(f, h) is not None for f, h in zip(frames, homs, strict=True)]
    assert ready == [False] * 4 + [True, True] + [False] * 4 + [True, True]
