"""Border strips under projective camera motion: :func:`border_median` against a per-pixel brute force.

The brute force maps every pixel of the current frame back into each older frame (no runs of columns,
no chunks, no pre-selection of pixels), counts the frames that saw it one pixel inside their border,
sorts those frames' warped values and takes the middle one (the two middle ones averaged, rounded
down).
"""

from __future__ import annotations

import numpy as np
import pytest

from wamival.detect import background as background_module
from wamival.detect.background import border_median, footprint_mask, median_uint8, seen_columns


def _homographies(rng: np.random.Generator, n: int, strong: bool = False) -> np.ndarray:
    """Small camera motion, or (``strong``) rotations up to 25 degrees and a visible perspective."""
    out = []
    for _ in range(n):
        h = np.eye(3)
        if strong:
            a = rng.uniform(-0.45, 0.45)
            h[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
            h[:2, :2] *= rng.uniform(0.85, 1.15)
            h[2, :2] = rng.normal(0, 6e-4, 2)
        else:
            h[:2, :2] += rng.normal(0, 0.02, (2, 2))
            h[2, :2] = rng.normal(0, 4e-5, 2)
        h[:2, 2] = rng.uniform(-60, 60, 2)
        out.append(h)
    return np.stack(out)


def _seen_by_brute_force(older_from_cur: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w]
    q = np.einsum("ij,jhw->ihw", older_from_cur, np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = q[0] / q[2], q[1] / q[2]
    return (q[2] > 0) & (x >= 1) & (x <= w - 2) & (y >= 1) & (y <= h - 2)


def _brute_force(aligned: np.ndarray, valid: np.ndarray, background: np.ndarray, homs: np.ndarray,
                 min_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n, h, w = aligned.shape
    seen = np.zeros((n, h, w), bool)
    for k, hom in enumerate(homs):
        seen[k] = _seen_by_brute_force(np.linalg.inv(hom), (h, w))
    bg, ok, al = background.copy(), valid.copy(), aligned.copy()
    for r, c in zip(*np.nonzero(~valid & (seen.sum(axis=0) >= min_frames)), strict=True):
        vals = np.sort(aligned[seen[:, r, c], r, c].astype(int))
        med = (vals[(len(vals) - 1) // 2] + vals[len(vals) // 2]) // 2
        bg[r, c], ok[r, c] = med, True
        al[~seen[:, r, c], r, c] = med
    return bg, ok, al


@pytest.mark.parametrize(("seed", "n", "min_frames", "strong"),
                         [(0, 5, 1, False), (1, 5, 3, False), (2, 4, 2, False), (3, 3, 1, False),
                          (4, 5, 1, True), (5, 6, 1, True), (6, 4, 1, True), (7, 2, 1, True),
                          (8, 7, 2, True)])
def test_border_median_matches_a_per_pixel_brute_force(seed: int, n: int, min_frames: int, strong: bool,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(seed)
    h, w = 316, 346
    homs = _homographies(rng, n, strong)
    if strong:  # several chunks, the last one partial
        monkeypatch.setattr(background_module, "BORDER_CHUNK", 7919)
    aligned = rng.integers(0, 256, (n, h, w), dtype=np.uint8)
    aligned[:, ::7] = 0  # seen values equal to the 0 and 255 of the unseen entries
    aligned[:, 3::11] = 255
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


@pytest.mark.parametrize("seed", range(6))
def test_seen_columns_are_the_brute_force_runs(seed: int) -> None:
    """Each row's seen pixels are one run, under rotation, zoom and perspective (and rows that see none)."""
    rng = np.random.default_rng(100 + seed)
    shape = (240, 320)
    for hom in _homographies(rng, 3, strong=True):
        older_from_cur = np.linalg.inv(hom)
        if seed == 5:  # the older frame's horizon crosses the current frame: q2 <= 0 on part of it
            older_from_cur = older_from_cur @ np.array([[1, 0, 0], [0, 1, 0], [0, -6e-3, 1.0]])
        want = _seen_by_brute_force(older_from_cur, shape)
        first, last = seen_columns(older_from_cur, shape)
        cols = np.arange(shape[1])
        got = (cols >= first[:, None]) & (cols <= last[:, None])
        np.testing.assert_array_equal(got, want)
        assert want.any() and not want.all()


def test_seen_columns_of_a_frame_out_of_view_are_empty() -> None:
    first, last = seen_columns(np.array([[1.0, 0, 5000], [0, 1, 0], [0, 0, 1]]), (50, 60))
    assert np.all(first > last)


@pytest.mark.parametrize("seed", range(3))
def test_seen_columns_where_ends_fall_on_a_whole_column(seed: int) -> None:
    """Decimal zoom, shear and shift put runs' ends (and whole rows) on a whole pixel, where the closed
    form and the per-pixel test round differently; the per-pixel test decides."""
    rng = np.random.default_rng(200 + seed)
    shape = (40, 50)
    cols = np.arange(shape[1])
    for _ in range(150):
        zoom = rng.integers(1, 20) / 10
        g = np.array([[zoom, rng.integers(-3, 4) / 10, rng.integers(-50, 50) / 10],
                      [rng.integers(-3, 4) / 10, zoom, rng.integers(-30, 30) / 10], [0.0, 0.0, 1.0]])
        first, last = seen_columns(g, shape)
        got = (cols >= first[:, None]) & (cols <= last[:, None])
        np.testing.assert_array_equal(got, _seen_by_brute_force(g, shape), err_msg=str(g.tolist()))


def test_seen_columns_of_a_bound_that_does_not_depend_on_x() -> None:
    """y' = 1 falls on row 4 of the current frame, where the closed form of the bound gives exactly 0
    (seen) and the per-pixel test 0.9999999999999998 (not seen)."""
    g = np.array([[1.0, 0.0, 0.0], [0.0, 0.575, -1.3], [0.0, 0.0, 1.0]])
    shape = (40, 50)
    first, last = seen_columns(g, shape)
    cols = np.arange(shape[1])
    got = (cols >= first[:, None]) & (cols <= last[:, None])
    np.testing.assert_array_equal(got, _seen_by_brute_force(g, shape))
