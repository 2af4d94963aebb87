"""Border strips under projective camera motion: :func:`border_median` against a per-pixel brute force.

The brute force maps every pixel of the current frame back into each older frame (no tiles, no
pre-selection of pixels), counts the frames that saw it one pixel inside their border, and takes the
median rule of :func:`median_uint8` over those frames' warped values.
"""

from __future__ import annotations

import numpy as np
import pytest

from wamival.detect.background import BORDER_TILE, border_median, footprint_mask, median_uint8


def _homographies(rng: np.random.Generator, n: int) -> np.ndarray:
    out = []
    for _ in range(n):
        h = np.eye(3)
        h[:2, :2] += rng.normal(0, 0.02, (2, 2))
        h[:2, 2] = rng.uniform(-60, 60, 2)
        h[2, :2] = rng.normal(0, 4e-5, 2)
        out.append(h)
    return np.stack(out)


def _brute_force(aligned: np.ndarray, valid: np.ndarray, background: np.ndarray, homs: np.ndarray,
                 min_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n, h, w = aligned.shape
    ys, xs = np.mgrid[0:h, 0:w]
    seen = np.zeros((n, h, w), bool)
    for k, hom in enumerate(homs):
        inv = np.linalg.inv(hom)
        q = np.einsum("ij,jhw->ihw", inv, np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64))
        x, y = q[0] / q[2], q[1] / q[2]
        seen[k] = (q[2] > 0) & (x >= 1) & (x <= w - 2) & (y >= 1) & (y <= h - 2)
    bg, ok, al = background.copy(), valid.copy(), aligned.copy()
    for r, c in zip(*np.nonzero(~valid & (seen.sum(axis=0) >= min_frames)), strict=True):
        vals = aligned[seen[:, r, c], r, c]
        med = median_uint8(vals.reshape(-1, 1, 1))[0, 0]
        bg[r, c], ok[r, c] = med, True
        al[~seen[:, r, c], r, c] = med
    return bg, ok, al


@pytest.mark.parametrize(("seed", "n", "min_frames"), [(0, 5, 1), (1, 5, 3), (2, 4, 2), (3, 3, 1)])
def test_border_median_matches_a_per_pixel_brute_force(seed: int, n: int, min_frames: int) -> None:
    rng = np.random.default_rng(seed)
    h, w = BORDER_TILE + 60, BORDER_TILE + 90  # several tiles, partial ones at the right and bottom
    homs = _homographies(rng, n)
    aligned = rng.integers(0, 256, (n, h, w), dtype=np.uint8)
    valid = footprint_mask((h, w), homs)
    background = median_uint8(aligned)
    want = _brute_force(aligned, valid, background, homs, min_frames)
    border_median(aligned, background, valid, homs, min_frames)
    assert want[1].sum() > valid.sum() - 1 and (~footprint_mask((h, w), homs)).sum() > 1000
    np.testing.assert_array_equal(valid, want[1])
    np.testing.assert_array_equal(background, want[0])
    np.testing.assert_array_equal(aligned, want[2])


def test_min_frames_above_the_stack_changes_nothing() -> None:
    rng = np.random.default_rng(5)
    homs = _homographies(rng, 3)
    aligned = rng.integers(0, 256, (3, 80, 90), dtype=np.uint8)
    valid = footprint_mask((80, 90), homs)
    background = median_uint8(aligned)
    before = (aligned.copy(), background.copy(), valid.copy())
    border_median(aligned, background, valid, homs, 3)
    for a, b in zip(before, (aligned, background, valid), strict=True):
        np.testing.assert_array_equal(a, b)
