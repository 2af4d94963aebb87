"""Registration: known homographies recovered, composition, failures flagged, bad input rejected."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from _detect_scenes import make_sequence, texture

from wamival.config import RegistrationConfig
from wamival.detect.registration import (
    _match,
    chain,
    coarse_features,
    compose,
    estimate_homography,
    two_nearest_hamming,
)
from wamival.geometry import corner_error

WPAFB_CSV = Path(__file__).resolve().parents[4] / "shared" / "data" / "wpafb2009_train_homographies.csv"


def test_known_homography_recovered() -> None:
    prev = texture((480, 640), seed=3)
    true = np.array([[1.001, -0.0035, 6.5], [0.0035, 1.001, -4.25], [2e-7, -1e-7, 1.0]])
    cur = cv2.warpPerspective(prev, true, (640, 480), flags=cv2.INTER_LINEAR)
    result = estimate_homography(prev, cur)
    assert result.ok and result.reason == ""
    assert result.n_inliers >= 30
    assert corner_error(result.cur_from_prev, true, prev.shape) < 0.1


def test_features_computed_once_give_the_same_homography() -> None:
    """The detector hands each frame's coarse features on to the next registration."""
    prev = texture((480, 640), seed=4)
    true = np.array([[1.0, 0.002, -3.5], [-0.002, 1.0, 2.25], [0.0, 0.0, 1.0]])
    cur = cv2.warpPerspective(prev, true, (640, 480), flags=cv2.INTER_LINEAR)
    fresh = estimate_homography(prev, cur)
    reused = estimate_homography(prev, cur, prev_features=coarse_features(prev),
                                 cur_features=coarse_features(cur))
    np.testing.assert_array_equal(reused.cur_from_prev, fresh.cur_from_prev)
    assert (reused.n_matches, reused.n_inliers) == (fresh.n_matches, fresh.n_inliers)
    with pytest.raises(ValueError, match="computed on a frame of shape"):
        estimate_homography(prev, cur, prev_features=coarse_features(prev[:200]))


def test_large_translation_is_found() -> None:
    """WPAFB-like platform motion: 320 px at 12000 px width is ~ 55 px at 2048; use 120 px here."""
    big = texture((800, 1000), seed=5)
    prev = big[100:700, 100:900]
    true = np.array([[1.0, 0.0, 120.0], [0.0, 1.0, -80.0], [0.0, 0.0, 1.0]])
    cur = cv2.warpPerspective(big, true @ np.array([[1, 0, -100], [0, 1, -100], [0, 0, 1.0]]), (800, 600))
    result = estimate_homography(prev, cur)
    assert result.ok
    assert corner_error(result.cur_from_prev, true, prev.shape) < 0.5


def test_sequence_with_moving_vehicles() -> None:
    seq = make_sequence(4, vehicles=[{"start": (60, 60), "velocity": (5, 0)},
                                     {"start": (200, 100), "velocity": (0, -4)}])
    for k in range(1, 4):
        result = estimate_homography(seq.frames[k - 1], seq.frames[k])
        assert result.ok
        assert corner_error(result.cur_from_prev, seq.cur_from_prev[k], seq.frames[k].shape) < 0.5


def test_flat_frame_fails_without_inventing_a_homography() -> None:
    flat = np.full((300, 400), 128, np.uint8)
    result = estimate_homography(flat, flat)
    assert not result.ok and result.cur_from_prev is None
    assert "too few feature points" in result.reason


def test_unrelated_frames_fail() -> None:
    a, b = texture((300, 400), seed=1), texture((300, 400), seed=2)
    result = estimate_homography(a, b, config=RegistrationConfig(min_matches=40))
    assert not result.ok and result.cur_from_prev is None


def test_frames_of_different_sizes_are_rejected() -> None:
    with pytest.raises(ValueError, match="same shape"):
        estimate_homography(texture((100, 120), 0), texture((100, 121), 0))


def test_wrong_dtype_is_rejected() -> None:
    with pytest.raises(ValueError, match="dtype uint8"):
        estimate_homography(np.zeros((64, 64)), np.zeros((64, 64)))


def test_composition_follows_the_names() -> None:
    rng = np.random.default_rng(0)
    hs = [np.eye(3) + np.diag([1e-3, 1e-3, 0]) + np.pad(rng.normal(0, 2, (2, 1)), ((0, 1), (2, 0)))
          for _ in range(3)]
    prev_from_older = compose(hs[1], hs[0])
    cur_from_older = chain(hs[2], [prev_from_older, hs[1]])
    pt = np.array([10.0, 20.0, 1.0])
    step = hs[2] @ (hs[1] @ (hs[0] @ pt))
    got = cur_from_older[0] @ pt
    np.testing.assert_allclose(got[:2] / got[2], step[:2] / step[2], atol=1e-9)
    assert cur_from_older[0][2, 2] == pytest.approx(1.0)


def _scene_corner_errors(camera: str, homographies: Path | None) -> list[float]:
    from wamival.scene.synthetic import make_scene

    scene = make_scene("small", seed=11, frames=4, camera=camera, homographies=homographies)
    frames = list(scene)
    errors = []
    for prev, cur in zip(frames[:-1], frames[1:], strict=True):
        result = estimate_homography(prev.image, cur.image)
        assert result.ok, result.reason
        errors.append(corner_error(result.cur_from_prev, cur.cur_from_prev, cur.shape))
    return errors


@pytest.mark.slow
def test_synthetic_scene_corner_error_below_half_a_pixel() -> None:
    errors = _scene_corner_errors("synthetic", None)
    assert max(errors) < 0.5, errors


@pytest.mark.slow
def test_wpafb_camera_corner_error_below_half_a_pixel() -> None:
    if not WPAFB_CSV.is_file():
        pytest.skip(f"{WPAFB_CSV} is absent (shared data not mounted)")
    errors = _scene_corner_errors("wpafb", WPAFB_CSV)
    assert max(errors) < 0.5, errors


def _hamming_brute_force(query: np.ndarray, train: np.ndarray) -> np.ndarray:
    """(Q, T) Hamming distances by XOR and a bit count, one pair at a time."""
    return np.array([[int(np.unpackbits(np.bitwise_xor(q, t)).sum()) for t in train] for q in query])


@pytest.mark.parametrize(("q_count", "t_count", "chunk"), [(37, 53, 8), (20, 1, 512), (9, 2, 4), (5, 0, 512)])
def test_two_nearest_hamming_is_the_brute_force(q_count: int, t_count: int, chunk: int,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    from wamival.detect import registration

    monkeypatch.setattr(registration, "HAMMING_CHUNK", chunk)
    rng = np.random.default_rng(q_count)
    train = rng.integers(0, 256, (t_count, 32), dtype=np.uint8)
    query = rng.integers(0, 256, (q_count, 32), dtype=np.uint8)
    if t_count > 2:  # exact copies (distance 0), a tie for the nearest, and an all-ones / all-zeros pair
        query[:3] = train[:3]
        train[5] = train[4]
        query[3] = train[4] ^ np.uint8(1)
        query[4], train[6] = 255, 0
    nearest, first, second = two_nearest_hamming(query, train)
    if t_count == 0:
        assert np.all(np.isinf(first)) and np.all(np.isinf(second))
        return
    dist = _hamming_brute_force(query, train)
    ordered = np.sort(dist, axis=1)
    np.testing.assert_array_equal(first, ordered[:, 0])
    np.testing.assert_array_equal(dist[np.arange(q_count), nearest], ordered[:, 0])
    np.testing.assert_array_equal(second, ordered[:, 1] if t_count > 1 else np.inf)


@pytest.mark.parametrize("wait_policy", ["PASSIVE", "ACTIVE"])  # the int8 product, then OpenCV's matcher
def test_orb_matches_are_opencvs_brute_force_knn_matches(wait_policy: str,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The pairs passing the ratio test, in order, as OpenCV's ``BFMatcher(NORM_HAMMING)`` gives them."""
    from wamival.detect import registration

    monkeypatch.setenv("OMP_WAIT_POLICY", wait_policy)
    used = []
    product = registration.two_nearest_hamming
    monkeypatch.setattr(registration, "two_nearest_hamming", lambda q, t: used.append(1) or product(q, t))
    config = RegistrationConfig()
    prev = texture((480, 640), seed=8)
    cur = cv2.warpPerspective(prev, np.array([[1.0, 0.01, 4.0], [-0.01, 1.0, -2.0], [0, 0, 1.0]]), (640, 480))
    des_prev, des_cur = coarse_features(prev).descriptors, coarse_features(cur).descriptors
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(des_prev, des_cur, k=2)
    want = [(m[0].queryIdx, m[0].trainIdx) for m in knn if m[0].distance < config.ratio * m[1].distance]
    got = _match(des_prev, des_cur, config)
    assert len(want) > 100
    np.testing.assert_array_equal(got, np.array(want).reshape(-1, 2))
    assert len(_match(des_prev, des_cur[:1], config)) == 0  # one train descriptor: no second nearest
    assert bool(used) == (wait_policy == "PASSIVE")
