"""Background-model contracts from the module's documentation, by known answers: the exact valid
footprint (warped outlines shrunk by one pixel, then one more for the bilinear footprint), an empty
footprint when a frame leaves the view, aligned frames 0 outside their footprint, whole-grey-level
illumination offsets taken from valid pixels only, and errors that name their argument.
"""

from __future__ import annotations

import numpy as np
import pytest

from wamival.config import BackgroundConfig
from wamival.detect.background import BackgroundModel, footprint_mask, match_illumination

SHAPE = (30, 40)  # (H, W)


def _shift(dx: float, dy: float = 0.0) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def _expected(shifts: list[tuple[float, float]]) -> np.ndarray:
    """Pixels of the current frame whose source pixel in every older frame lies 2 px or more inside it
    (the outline shrunk by 1 px, and 1 px more so that bilinear samples never touch the border fill)."""
    h, w = SHAPE
    y, x = np.mgrid[0:h, 0:w]
    want = np.ones(SHAPE, bool)
    for dx, dy in shifts:
        sx, sy = x - dx, y - dy
        want &= (sx >= 2) & (sx <= w - 3) & (sy >= 2) & (sy <= h - 3)
    return want


@pytest.mark.parametrize("shifts", [[(0.0, 0.0)], [(5.0, 3.0)], [(-4.0, 0.0)], [(5.0, 0.0), (0.0, -6.0)],
                                    [(2.0, 2.0), (-3.0, 1.0), (1.0, -2.0)]])
def test_footprint_of_integer_shifts_is_known(shifts) -> None:
    mask = footprint_mask(SHAPE, np.stack([_shift(dx, dy) for dx, dy in shifts]))
    np.testing.assert_array_equal(mask, _expected(shifts))


def test_a_frame_out_of_view_leaves_no_valid_pixel() -> None:
    mask = footprint_mask(SHAPE, np.stack([np.eye(3), _shift(60.0)]))
    assert mask.shape == SHAPE and mask.dtype == bool and not mask.any()
    # touching along one column only: no area, nothing valid
    assert not footprint_mask(SHAPE, np.stack([_shift(38.0)])).any()


def test_aligned_frames_are_zero_outside_their_footprint() -> None:
    frames = [np.full(SHAPE, 200, np.uint8) for _ in range(3)]
    # min_frames = n_frames: the paper's rule (the border strips are test_background_candidates's)
    model = BackgroundModel(BackgroundConfig(n_frames=2, illumination_cell=0, min_frames=2))
    model.update(frames[0], None)
    model.update(frames[1], _shift(6.0))
    result = model.update(frames[2], _shift(6.0))
    assert result is not None
    # aligned[0] is frame 1 moved by 6 px, aligned[1] frame 0 moved by 12 px: 0 to their left
    assert np.all(result.aligned[0][:, :6] == 0) and np.all(result.aligned[0][:, 7:] == 200)
    assert np.all(result.aligned[1][:, :12] == 0) and np.all(result.aligned[1][:, 13:] == 200)
    np.testing.assert_array_equal(result.valid, _expected([(6.0, 0.0), (12.0, 0.0)]))
    np.testing.assert_array_equal(result.cur_from_older[1], _shift(12.0))


def test_a_constant_light_change_is_removed_in_whole_grey_levels() -> None:
    rng = np.random.default_rng(1)
    dark = rng.integers(20, 60, (64, 96), dtype=np.uint8)
    mid = rng.integers(40, 200, (64, 96), dtype=np.uint8)
    valid = np.ones(mid.shape, bool)
    for bg, offset in ((mid, 17), (mid, -23), (dark, 150)):
        img = (bg.astype(int) + offset).astype(np.uint8)
        np.testing.assert_array_equal(match_illumination(bg, img, valid, 16), img)
    assert match_illumination(mid, mid + 5, valid, 0) is mid  # cell 0 disables the matching


def test_cells_with_almost_no_valid_pixels_get_no_offset() -> None:
    """A 32 px cell with 1 valid column (3 %) keeps the background as it is; one with 4 columns (12.5 %)
    is matched. The offset comes from valid pixels only, whatever the invalid ones hold."""
    bg = np.full((32, 64), 100, np.uint8)
    img = np.full((32, 64), 100, np.uint8)
    img[:, :32] = 140
    valid = np.zeros(bg.shape, bool)
    valid[:, 0] = True
    out = match_illumination(bg, img, valid, 32)
    assert np.all(out[8:24, 0:8] == 100)
    valid[:, :4] = True
    out = match_illumination(bg, img, valid, 32)
    assert np.all(out[8:24, 0:8] >= 130)


def test_errors_name_the_argument() -> None:
    model = BackgroundModel(BackgroundConfig(n_frames=2))
    with pytest.raises(ValueError, match="^image "):
        model.update(np.zeros(SHAPE, np.float32), None)
    model.update(np.zeros(SHAPE, np.uint8), None)
    with pytest.raises(ValueError, match="^cur_from_prev "):
        model.update(np.zeros(SHAPE, np.uint8), np.zeros((3, 3)))


def test_a_frame_narrower_than_one_cell_gets_one_constant_offset() -> None:
    """40 px wide, cells of 64 px: one cell, so a light ramp of 0..20 levels becomes its mean, 10."""
    bg = np.full((24, 40), 100, np.uint8)
    img = (100 + np.round(np.linspace(0, 20, 40))[None, :] * np.ones((24, 1))).astype(np.uint8)
    out = match_illumination(bg, img, np.ones(bg.shape, bool), 64)
    assert np.unique(out).tolist() == [100 + int(np.rint(img.mean() - 100))]


def test_one_pixel_cells_follow_the_image() -> None:
    bg = np.random.default_rng(4).integers(50, 150, (16, 24), dtype=np.uint8)
    img = (bg.astype(int) + np.arange(24)[None, :]).astype(np.uint8)
    np.testing.assert_array_equal(match_illumination(bg, img, np.ones(bg.shape, bool), 1), img)


@pytest.mark.parametrize("n", [8, 9, 10])
def test_uint8_median_of_longer_stacks(n: int) -> None:
    from wamival.detect.background import median_uint8

    stack = np.random.default_rng(n).integers(0, 256, (n, 9, 11), dtype=np.uint8)
    want = np.floor(np.median(stack.astype(np.float64), axis=0)).astype(np.uint8)
    np.testing.assert_array_equal(median_uint8(stack), want)
