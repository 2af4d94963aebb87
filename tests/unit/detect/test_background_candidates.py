"""Background model and candidates: uint8 median against NumPy, masks, static scene, moving blob."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from _detect_scenes import make_sequence, texture

from wamival.config import BackgroundConfig, CandidatesConfig
from wamival.detect.background import BackgroundModel, footprint_mask, match_illumination, median_uint8
from wamival.detect.candidates import difference_mask, find_candidates


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6, 7])
# one block; blocks of 4 rows, the last of 1; blocks of one row
@pytest.mark.parametrize("block_pixels", [1 << 18, 53 * 4 + 7, 1])
def test_uint8_median_matches_numpy(n: int, block_pixels: int, monkeypatch: pytest.MonkeyPatch) -> None:
    from wamival.detect import background

    monkeypatch.setattr(background, "MEDIAN_BLOCK_PIXELS", block_pixels)
    rng = np.random.default_rng(n)
    stack = rng.integers(0, 256, (n, 37, 53), dtype=np.uint8)
    want = np.floor(np.median(stack.astype(np.float64), axis=0)).astype(np.uint8)
    np.testing.assert_array_equal(median_uint8(stack), want)


def test_footprint_mask_matches_warped_ones() -> None:
    shape = (120, 160)
    homs = np.stack([np.array([[1, 0, 7.3], [0, 1, -4.6], [0, 0, 1.0]]),
                     np.array([[1.01, 0.01, -3.0], [-0.01, 1.01, 5.0], [0, 0, 1.0]])])
    mask = footprint_mask(shape, homs)
    ones = np.full(shape, 255, np.uint8)
    covered = np.ones(shape, bool)
    for h in homs:
        covered &= cv2.warpPerspective(ones, h, shape[::-1], flags=cv2.INTER_LINEAR) == 255
    assert not np.any(mask & ~covered), "the mask must never mark a partly uncovered pixel valid"
    assert mask.sum() > 0.9 * covered.sum()


def test_warm_up_then_aligned_frames() -> None:
    seq = make_sequence(7)
    model = BackgroundModel(BackgroundConfig(n_frames=5))
    results = [model.update(f, h if h is not None else None) for f, h in zip(seq.frames, seq.cur_from_prev,
                                                                            strict=True)]
    assert all(r is None for r in results[:5])
    r = results[5]
    assert r is not None and r.aligned.shape == (5, *seq.frames[0].shape)
    # the most recent aligned frame is frame 5 carried into frame 6: it matches frame 6 where valid
    diff = np.abs(r.aligned[0].astype(int) - seq.frames[5].astype(int))[r.valid]
    assert np.median(diff) <= 2
    assert np.abs(r.background.astype(int) - seq.frames[5].astype(int))[r.valid].mean() < 2.5


def test_static_scene_gives_no_candidates() -> None:
    seq = make_sequence(7, noise=1.0)
    model = BackgroundModel()
    for f, h in zip(seq.frames[:-1], seq.cur_from_prev[:-1], strict=True):
        model.update(f, h)
    r = model.update(seq.frames[-1], seq.cur_from_prev[-1])
    cands = find_candidates(seq.frames[-1], r.background, r.valid)
    assert len(cands) == 0


def test_moving_blob_gives_one_candidate() -> None:
    car = {"start": (120, 90), "velocity": (9, 2), "size": (9, 4), "contrast": 60}
    seq = make_sequence(7, vehicles=[car])
    model = BackgroundModel()
    for f, h in zip(seq.frames[:-1], seq.cur_from_prev[:-1], strict=True):
        model.update(f, h)
    r = model.update(seq.frames[-1], seq.cur_from_prev[-1])
    cands = find_candidates(seq.frames[-1], r.background, r.valid)
    assert len(cands) == 1
    assert np.hypot(*(cands.xy[0] - seq.vehicles[-1][0])) < 1.5
    assert cands.area[0] >= 20 and tuple(cands.bbox[0, 2:]) >= (8, 3)


def test_light_change_is_absorbed() -> None:
    seq = make_sequence(7)
    model = BackgroundModel()
    for f, h in zip(seq.frames[:-1], seq.cur_from_prev[:-1], strict=True):
        model.update(f, h)
    brighter = np.clip(seq.frames[-1].astype(int) + 25, 0, 255).astype(np.uint8)
    r = model.update(brighter, seq.cur_from_prev[-1])
    assert len(find_candidates(brighter, r.background, r.valid)) == 0
    r_off = BackgroundModel(BackgroundConfig(illumination_cell=0))
    for f, h in zip(seq.frames[:-1], seq.cur_from_prev[:-1], strict=True):
        r_off.update(f, h)
    r2 = r_off.update(brighter, seq.cur_from_prev[-1])
    flooded = difference_mask(brighter, r2.background, r2.valid, config=CandidatesConfig())
    assert flooded.sum() > 0.9 * r2.valid.sum(), "without compensation the whole frame is foreground"


def test_min_area_and_threshold() -> None:
    bg = np.full((50, 50), 100, np.uint8)
    img = bg.copy()
    img[10:14, 10:14] = 130  # 16 px, contrast 30
    img[30, 30] = 200  # one noisy pixel
    c = find_candidates(img, bg, config=CandidatesConfig(threshold=20, min_area=4, opening=0))
    assert len(c) == 1 and c.area[0] == 16
    np.testing.assert_allclose(c.xy[0], [11.5, 11.5])
    np.testing.assert_array_equal(c.bbox[0], [10, 10, 4, 4])
    assert len(find_candidates(img, bg, config=CandidatesConfig(threshold=40, opening=0))) == 0


def test_bad_input() -> None:
    model = BackgroundModel()
    model.update(texture((40, 50), 0), None)
    with pytest.raises(ValueError, match="differs from the previous frames"):
        model.update(texture((40, 51), 0), np.eye(3))
    with pytest.raises(ValueError, match="background shape"):
        find_candidates(np.zeros((5, 5), np.uint8), np.zeros((5, 6), np.uint8))


def test_illumination_matching_follows_a_smooth_ramp() -> None:
    rng = np.random.default_rng(3)
    bg = rng.integers(60, 180, (256, 320), dtype=np.uint8)
    ramp = np.linspace(-20, 30, 320)[None, :] + np.linspace(0, 10, 256)[:, None]
    img = np.clip(bg + ramp, 0, 255).astype(np.uint8)
    valid = np.ones(bg.shape, bool)
    valid[:, :40] = False  # the offset comes from valid pixels only
    out = match_illumination(bg, img, valid, 32)
    err = np.abs(out.astype(int) - img.astype(int))[48:-48, 88:-48]
    assert err.mean() < 1.5 and err.max() <= 4


def _panning(n_frames: int, step: int, *, shape: tuple[int, int] = (120, 200), seed: int = 3,
             vehicle: tuple[int, int] | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    """Frames panning right by ``step`` whole px per frame over a fixed ground (each with its own noise),
    so frame t-k is frame t shifted by k * step px, exactly; optionally a bright 6x4 vehicle moving 3 px
    per frame down at ground column ``vehicle[0]`` from row ``vehicle[1]``."""
    h, w = shape
    ground = texture((h, w + step * n_frames), seed).astype(np.int16)
    rng = np.random.default_rng(seed)
    frames = []
    for t in range(n_frames):
        img = ground[:, step * t:step * t + w] + rng.integers(-6, 7, (h, w))
        if vehicle is not None:
            x, y = vehicle[0] - step * t, vehicle[1] + 3 * t
            img[max(y, 0):y + 4, max(x, 0):max(x + 6, 0)] += 80
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    shift = np.array([[1.0, 0, -step], [0, 1, 0], [0, 0, 1]])  # cur_from_prev: content moves left
    return frames, shift


def test_border_strip_background_is_the_median_of_the_frames_that_saw_it() -> None:
    step, n = 9, 5
    frames, shift = _panning(n + 1, step)
    model = BackgroundModel(BackgroundConfig(n_frames=n, illumination_cell=0, min_frames=2))
    for f in frames[:n]:
        model.update(f, None if not model._frames else shift)
    r = model.update(frames[n], shift)
    h, w = frames[0].shape
    # brute force: pixel x of frame n is pixel x + k*step of frame n - k, seen when that lies in [1, w-2]
    for x in range(w - 5 * step, w - 1):
        seen = [frames[n - k][1:h - 1, x + k * step] for k in range(1, n + 1) if x + k * step <= w - 2]
        if len(seen) < 2:
            assert not r.valid[1:h - 1, x].any()
            continue
        want = np.floor(np.median(np.stack(seen).astype(np.float64), axis=0) + 1e-9)
        if len(seen) % 2 == 0:  # mean of the two middle values, rounded down, as in median_uint8
            srt = np.sort(np.stack(seen).astype(np.int64), axis=0)
            want = (srt[len(seen) // 2 - 1] + srt[len(seen) // 2]) // 2
        assert r.valid[1:h - 1, x].all(), x
        np.testing.assert_array_equal(r.background[1:h - 1, x], want.astype(np.uint8), err_msg=f"x={x}")
        # a frame that did not see the pixel shows the background there, not black
        for k in range(1, n + 1):
            if x + k * step > w - 2:
                np.testing.assert_array_equal(r.aligned[k - 1, 1:h - 1, x], want.astype(np.uint8))


def test_min_frames_of_all_keeps_the_paper_rule() -> None:
    frames, shift = _panning(6, 9)
    model = BackgroundModel(BackgroundConfig(min_frames=5))
    for f in frames[:5]:
        model.update(f, None if not model._frames else shift)
    r = model.update(frames[5], shift)
    np.testing.assert_array_equal(r.valid, footprint_mask(frames[0].shape, r.cur_from_older))
    assert not r.aligned[4][r.valid.shape[0] // 2, -10:].any(), "outside its footprint a frame stays 0"


@pytest.mark.parametrize(("min_frames", "found"), [(1, True), (5, False)])
def test_vehicle_in_the_border_strip_is_a_candidate(min_frames: int, found: bool) -> None:
    """A vehicle where only the last two previous frames saw the ground (the right-hand strip)."""
    step = 12
    frames, shift = _panning(6, step, vehicle=(200 + 5 * step - 20, 30))
    model = BackgroundModel(BackgroundConfig(min_frames=min_frames))
    for f in frames[:5]:
        model.update(f, None if not model._frames else shift)
    r = model.update(frames[5], shift)
    cands = find_candidates(frames[5], r.background, r.valid)
    near = [c for c in cands.xy if abs(c[0] - 182.5) < 4 and abs(c[1] - 46.5) < 4]
    assert bool(near) is found, cands.xy
