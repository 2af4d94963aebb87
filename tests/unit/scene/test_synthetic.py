"""The synthetic scene: ground truth against pixels, true homographies against texture, determinism,
sizes, and the behaviours the detector and tracker must face (stops, turns, merged blobs, parallax)."""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import ndimage

from wamival.config import SceneConfig
from wamival.geometry import apply_homography
from wamival.scene.camera import scaled_homographies
from wamival.scene.homographies import Homographies, read_homographies_csv
from wamival.scene.params import PRESETS, SceneParams
from wamival.scene.synthetic import SyntheticScene, make_scene

SHARED_CSV = Path(__file__).resolve().parents[4] / "shared" / "data" / "wpafb2009_train_homographies.csv"
FRAMES = 16


@pytest.fixture(scope="module")
def scene() -> SyntheticScene:
    return make_scene("small", seed=0, frames=FRAMES)


@pytest.fixture(scope="module")
def frames(scene: SyntheticScene) -> list:
    return list(scene)


def _patch_shifts(prev: np.ndarray, cur: np.ndarray, cur_from_prev: np.ndarray, step: int = 96,
                  size: int = 64) -> np.ndarray:
    """Residual (dx, dy) per patch between frame t and frame t-1 warped by ``cur_from_prev``."""
    h, w = cur.shape
    warped = cv2.warpPerspective(prev.astype(np.float32), cur_from_prev, (w, h), flags=cv2.INTER_CUBIC)
    window = cv2.createHanningWindow((size, size), cv2.CV_32F)
    out = []
    for y in range(48, h - size - 48, step):
        for x in range(48, w - size - 48, step):
            (dx, dy), _ = cv2.phaseCorrelate(warped[y:y + size, x:x + size],
                                             cur[y:y + size, x:x + size].astype(np.float32), window)
            out.append((dx, dy))
    return np.array(out)


def test_frames_have_the_documented_records(scene: SyntheticScene, frames: list) -> None:
    assert len(scene) == FRAMES and len(frames) == FRAMES
    assert [f.index for f in frames] == list(range(1, FRAMES + 1))
    assert frames[0].cur_from_prev is None
    for f in frames:
        assert f.image.shape == (1024, 1024) and f.image.dtype == np.uint8
        assert f.truth is not None and f.truth.frame == f.index
    for t in range(2, FRAMES + 1):
        np.testing.assert_array_equal(frames[t - 1].cur_from_prev, scene.homographies.cur_from_prev(t))
    assert scene.frame_rate_hz == 1.25
    assert scene.metadata()["params"]["width"] == 1024


def test_ground_truth_agrees_with_the_pixels() -> None:
    # without noise, shadows and blur, frame - background is exactly the vehicles
    params = PRESETS["small"].replace(read_noise=0.0, shot_noise=0.0, shadow_factor=1.0, blur_sigma_px=0.0)
    sc = make_scene("small", seed=4, frames=3, params=params)
    frame = sc.frame(3)
    diff = np.abs(frame.image.astype(np.float64) - sc.background(3).astype(np.float64))
    truth = frame.truth
    assert len(truth) > 50
    labels, n = ndimage.label(diff > 0)
    near_border = np.zeros(diff.shape, bool)
    near_border[12:-12, 12:-12] = True
    # every blob of changed pixels away from the border belongs to a listed vehicle
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        cy, cx = ndimage.center_of_mass(labels[sl] == k)
        cx, cy = cx + sl[1].start, cy + sl[0].start
        if not near_border[int(cy), int(cx)]:
            continue
        dist = np.hypot(truth.xy[:, 0] - cx, truth.xy[:, 1] - cy)
        assert dist.min() < 12, f"a vehicle is drawn at ({cx:.1f}, {cy:.1f}) but not in the ground truth"
    # every listed vehicle is drawn centred where the ground truth says (isolated ones: to 0.6 px)
    others = np.hypot(*(truth.xy[:, None] - truth.xy[None]).transpose(2, 0, 1))
    np.fill_diagonal(others, np.inf)
    checked = 0
    for (x, y), nearest, length in zip(truth.xy, others.min(1), truth.length, strict=True):
        xi, yi = int(round(x)), int(round(y))
        assert diff[yi, xi] > 0, f"no vehicle drawn at ground-truth position ({x:.1f}, {y:.1f})"
        if nearest < length + 6 or not (14 <= x < 1010 and 14 <= y < 1010):
            continue
        r = 7 if length < 11 else 12
        win = diff[yi - r:yi + r + 1, xi - r:xi + r + 1]
        gy, gx = np.mgrid[-r:r + 1, -r:r + 1]
        mx, my = (win * gx).sum() / win.sum() + xi, (win * gy).sum() / win.sum() + yi
        assert np.hypot(mx - x, my - y) < 0.6
        checked += 1
    assert checked > 20


def test_true_homographies_map_static_ground_within_half_a_pixel() -> None:
    # ground only (no tall objects, so no parallax), vehicles removed, with light change and noise
    params = PRESETS["small"].replace(buildings_per_urban_mpx=0.0, frontage_fraction=0.0,
                                      trees_per_forest_mpx=0.0, trees_per_urban_mpx=0.0)
    sc = make_scene("small", seed=2, frames=4, params=params)
    for t in (2, 4):
        h = sc.homographies.cur_from_prev(t)
        assert np.hypot(*h[:2, 2]) > 1.0, "the camera must move"
        shifts = _patch_shifts(sc.background(t - 1), sc.background(t), h)
        assert len(shifts) > 50
        assert np.abs(shifts).max() < 0.5
        assert np.median(np.abs(shifts)) < 0.1
        # the identity is wrong by the camera motion: the check can fail
        wrong = _patch_shifts(sc.background(t - 1), sc.background(t), np.eye(3))
        assert np.median(np.hypot(*wrong.T)) > 1.0


def test_tall_objects_show_parallax(scene: SyntheticScene) -> None:
    # roofs move against the ground: their residual after the ground homography grows with height
    w = scene.world
    tall = np.flatnonzero(w.building_height > 30)
    assert tall.size > 0
    first, last = 1, len(scene)
    h = scene.img_from_world
    last_from_first = h[last - 1] @ np.linalg.inv(h[first - 1])
    shifts, ground = [], []
    for b in tall:
        corners, height = w.buildings[b], np.full(4, w.building_height[b])
        roof_first, roof_last = scene.project(first, corners, height), scene.project(last, corners, height)
        shifts.append(np.hypot(*(roof_last - apply_homography(last_from_first, roof_first)).T).mean())
        foot_first, foot_last = scene.project(first, corners), scene.project(last, corners)
        ground.append(np.hypot(*(foot_last - apply_homography(last_from_first, foot_first)).T).max())
    assert max(shifts) > 2.0
    assert max(ground) < 1e-6


def test_same_seed_gives_identical_bytes_and_other_seeds_differ() -> None:
    a = make_scene("small", seed=7, frames=2)
    b = make_scene("small", seed=7, frames=2)
    c = make_scene("small", seed=8, frames=2)
    for t in (1, 2):
        fa, fb = a.frame(t), b.frame(t)
        assert fa.image.tobytes() == fb.image.tobytes()
        np.testing.assert_array_equal(fa.truth.xy, fb.truth.xy)
        np.testing.assert_array_equal(fa.truth.ids, fb.truth.ids)
    np.testing.assert_array_equal(a.homographies.matrices, b.homographies.matrices)
    assert a.frame(1).image.tobytes() != c.frame(1).image.tobytes()
    # random access renders the same frame as sequential iteration
    assert a.frame(2).image.tobytes() == list(b)[1].image.tobytes()


@pytest.mark.parametrize(("name", "shape"), [("small", (1024, 1024)), ("default", (2048, 2048))])
def test_preset_sizes(name: str, shape: tuple[int, int]) -> None:
    sc = make_scene(name, frames=1)
    assert sc.shape == shape
    assert sc.frame(1).image.shape == shape


@pytest.mark.slow
def test_wpafb_preset_renders_one_full_size_frame() -> None:
    sc = make_scene("wpafb", frames=1)
    assert sc.shape == (10000, 12000)
    frame = sc.frame(1)
    assert frame.image.shape == (10000, 12000)
    assert frame.truth.moving.sum() > 1000


def test_speeds_sizes_and_counts_within_documented_ranges(scene: SyntheticScene, frames: list) -> None:
    p = scene.params
    speed = np.concatenate([np.hypot(*f.truth.velocity.T) for f in frames])
    moving = np.concatenate([f.truth.moving for f in frames])
    length = np.concatenate([f.truth.length for f in frames])
    width = np.concatenate([f.truth.width for f in frames])
    assert speed.max() <= p.max_speed_px * 1.01
    assert speed[moving].min() >= 0.8 / p.gsd_m * 0.99
    assert np.percentile(speed[moving], 90) > 12.0
    assert np.all(speed[~moving] < 0.8 / p.gsd_m)
    cars = length < 10.0
    assert cars.mean() > 0.85
    assert np.all(width[cars] < 10.0)
    assert 8.0 <= np.median(length) <= 9.6 and 3.4 <= np.median(width) <= 4.1
    assert length.max() <= p.truck_length_m[1] / p.gsd_m * 1.01
    per_frame_moving = [int(f.truth.moving.sum()) for f in frames]
    per_frame = [len(f.truth) for f in frames]
    assert min(per_frame_moving) >= 30 and max(per_frame) <= 600
    # bright and dark vehicles both occur
    states = scene.vehicles(1)
    assert (states.tone < 60).any() and (states.tone > 160).any()


def test_stops_turns_parked_and_merged_vehicles_occur(scene: SyntheticScene, frames: list) -> None:
    tracks: dict[int, dict[int, tuple[np.ndarray, bool]]] = defaultdict(dict)
    for f in frames:
        for i, v, m in zip(f.truth.ids, f.truth.velocity, f.truth.moving, strict=True):
            tracks[int(i)][f.index] = (v, bool(m))
    stop_and_go, turned, never_moved = 0, 0, 0
    for track in tracks.values():
        flags = "".join("1" if track[k][1] else "0" for k in sorted(track))
        if "10" in flags and "01" in flags[flags.index("10"):]:
            stop_and_go += 1
        if len(track) == len(frames) and "1" not in flags:
            never_moved += 1
        for k in sorted(track):
            if k + 1 in track:
                a, b = track[k][0], track[k + 1][0]
                if np.hypot(*a) > 2 and np.hypot(*b) > 2:
                    cos = a @ b / np.hypot(*a) / np.hypot(*b)
                    if cos < 0.5:
                        turned += 1
                        break
    assert stop_and_go >= 3, "vehicles must stop and start again"
    assert turned >= 2, "vehicles must turn"
    assert never_moved >= 10, "some vehicles must be parked"
    # vehicles closer than 3 px bumper to bumper (their blobs merge), moving ones among them
    truth = frames[len(frames) // 2].truth
    d = np.hypot(*(truth.xy[:, None] - truth.xy[None]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    gap = d - (truth.length[:, None] + truth.length[None]) / 2
    close = (gap < 3.0).any(1)
    assert close.sum() >= 10
    assert (close & truth.moving).sum() >= 2


def test_wpafb_camera_needs_homographies_and_uses_them_scaled(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="homographies"):
        make_scene("small", camera="wpafb", frames=3)
    h = np.array([[1.0005, 0.0001, -90.0], [-0.0001, 0.9998, 60.0], [1e-8, -2e-8, 1.0]])
    recorded = Homographies(np.array([1, 2]), np.array([h, h]))
    sc = make_scene("small", camera="wpafb", homographies=recorded, frames=3)
    s = 1024 / 12000
    expected = np.diag([s, s, 1.0]) @ h @ np.diag([1 / s, 1 / s, 1.0])
    np.testing.assert_allclose(sc.homographies.cur_from_prev(2), expected / expected[2, 2], rtol=1e-9,
                               atol=1e-12)
    np.testing.assert_allclose(scaled_homographies(recorded, s).matrices[0], expected, rtol=1e-12)
    with pytest.raises(ValueError, match="not enough for 5 frames"):
        make_scene("small", camera="wpafb", homographies=recorded, frames=5)
    with pytest.raises(ValueError, match="camera='wpafb'"):
        make_scene("small", camera="synthetic", homographies=recorded, frames=3)


def test_wpafb_camera_from_the_shared_file() -> None:
    if not SHARED_CSV.is_file():
        pytest.skip(f"shared data absent: {SHARED_CSV}")
    sc = make_scene("small", camera="wpafb", homographies=SHARED_CSV, frames=3)
    real = read_homographies_csv(SHARED_CSV)
    s = 1024 / 12000
    for t in (2, 3):
        m = np.diag([s, s, 1.0]) @ real.cur_from_prev(t) @ np.diag([1 / s, 1 / s, 1.0])
        np.testing.assert_allclose(sc.homographies.cur_from_prev(t), m / m[2, 2], rtol=1e-9, atol=1e-12)
        assert sc.frame(t).image.shape == (1024, 1024)


def test_from_config_and_bad_parameters() -> None:
    sc = SyntheticScene.from_config(SceneConfig(preset="small", frames=2, seed=3))
    assert sc.shape == (1024, 1024) and len(sc) == 2 and sc.seed == 3
    with pytest.raises(ValueError, match="unknown scene preset"):
        make_scene("huge")
    with pytest.raises(ValueError, match="frames"):
        make_scene("small", frames=0)
    with pytest.raises(ValueError, match="max_speed_px"):
        SceneParams(max_speed_px=40.0)
    with pytest.raises(IndexError, match="1..2"):
        sc.frame(3)
    assert SceneParams.from_dict(sc.params.to_dict()) == sc.params


def test_close_vehicles_merge_into_one_blob() -> None:
    params = PRESETS["small"].replace(read_noise=0.0, shot_noise=0.0, shadow_factor=1.0, blur_sigma_px=0.0)
    sc = make_scene("small", seed=4, frames=3, params=params)
    frame = sc.frame(3)
    diff = np.abs(frame.image.astype(np.float64) - sc.background(3).astype(np.float64))
    labels, _ = ndimage.label(ndimage.binary_dilation(diff > 8, iterations=1))
    xy = np.rint(frame.truth.xy).astype(int)
    blob = labels[xy[:, 1], xy[:, 0]]
    blob = blob[blob > 0]
    _, per_blob = np.unique(blob, return_counts=True)
    assert (per_blob >= 2).sum() >= 5, "some blobs must hold two or more vehicles"


def test_light_changes_slowly_and_sensor_noise_has_the_documented_level() -> None:
    sc = make_scene("small", seed=6, frames=40)
    means = np.array([sc.background(t).mean() for t in (1, 2, 40)])
    assert abs(means[1] / means[0] - 1) < 0.02, "light changes slowly between frames"
    assert abs(means[2] / means[0] - 1) > 0.005, "light changes over the sequence"
    quiet = make_scene("small", seed=6, frames=40, params=sc.params.replace(read_noise=0.0, shot_noise=0.0))
    noise = sc.background(2).astype(np.float64) - quiet.background(2).astype(np.float64)
    level = np.sqrt(sc.params.read_noise**2 + sc.params.shot_noise * quiet.background(2).mean())
    assert 0.8 * level < noise.std() < 1.25 * level
    assert abs(noise.mean()) < 0.1


def test_the_realism_section_is_the_scenes_parameters() -> None:
    from wamival.config import Config, RealismConfig
    from wamival.scene.params import preset

    overrides = ["realism.moving_per_km_lane=20", "realism.parking_occupancy=0.3"]
    realism = Config().with_overrides(overrides).realism
    p = preset("small", realism=realism)
    assert (p.moving_per_km_lane, p.parking_occupancy, p.shape) == (20.0, 0.3, (1024, 1024))
    assert preset("small") == PRESETS["small"]
    # every realism default is the configuration's, written once
    assert all(getattr(PRESETS["default"], f.name) == getattr(RealismConfig(), f.name)
               for f in dataclasses.fields(RealismConfig))
    sc = SyntheticScene.from_config(SceneConfig(preset="small", frames=2, frame_rate_hz=2.0), realism)
    assert sc.params == preset("small", realism=realism, frame_rate_hz=2.0)
    with pytest.raises(ValueError, match="config: realism.parking_occupancy must be in"):
        Config().with_overrides(["realism.parking_occupancy=1.5"])


def test_parking_parameters_shape_the_world() -> None:
    import numpy as np

    from wamival.scene.world import build_world

    base = PRESETS["small"].replace(height=512, width=512, parking_lots_per_urban_mpx=60.0)
    centre = np.array([256.0, 256.0])

    def parked(**changes) -> int:
        return len(build_world(base.replace(**changes), (512, 512), 3, centre).parked)

    assert parked(parking_occupancy=1.0) > parked() > parked(parking_occupancy=0.0)
    assert parked(kerb_run_max_cars=8) > parked(kerb_run_max_cars=1)
