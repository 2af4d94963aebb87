import math

import numpy as np
import pytest

from wamival.validate.distance import dist_loc, track_distances
from wamival.vocab import DISTANCES


def test_dist_loc_known_answers():
    assert float(dist_loc(np.array([0.0, 0.0]), np.array([3.0, 4.0]))) == 5.0
    got = dist_loc(np.array([[1.0, 1.0], [0.0, 0.0]]), np.array([[1.0, 1.0], [-6.0, 8.0]]))
    np.testing.assert_array_equal(got, [0.0, 10.0])


def test_dist_loc_rejects_wrong_shape():
    with pytest.raises(ValueError, match="last axis of length 2"):
        dist_loc(np.zeros(3), np.zeros(3))


def test_equal_tracks_have_zero_distance():
    track = np.array([[10.0, 20.0], [12.0, 21.0], [14.0, 22.5]])
    d = track_distances(track, track.copy(), same_location_px=1.0)
    assert (d.sum, d.mean, d.max, d.count, d.steps) == (0.0, 0.0, 0.0, 0, 3)
    assert not d.original_halted and not d.attacked_halted


def test_known_sum_mean_max_count():
    original = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    # offsets 0, 3-4-5 triangle (5), 12 along y, 2 along x
    attacked = np.array([[0.0, 0.0], [4.0, 4.0], [2.0, 12.0], [5.0, 0.0]])
    d = track_distances(original, attacked, same_location_px=4.0)
    assert d.per_step == (0.0, 5.0, 12.0, 2.0)
    assert d.sum == 19.0
    assert d.mean == 19.0 / 4
    assert d.max == 12.0
    assert d.count == 2  # 5 and 12 exceed 4; 2 does not
    assert d.value("count") == 2.0
    assert d.violates(11.0, distance="max") and not d.violates(12.0, distance="max")


def test_count_is_strictly_farther_than_the_same_location_distance():
    original = np.zeros((3, 2))
    attacked = np.array([[0.0, 10.0], [0.0, 10.000001], [0.0, 9.0]])
    assert track_distances(original, attacked, same_location_px=10.0).count == 1


def test_attacked_track_that_halts_stays_at_its_last_location():
    original = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])
    attacked = np.array([[0.0, 0.0], [10.0, 0.0]])
    d = track_distances(original, attacked, same_location_px=5.0, attacked_halt_step=2)
    assert d.per_step == (0.0, 0.0, 10.0, 20.0)
    assert (d.sum, d.max, d.count, d.steps) == (30.0, 20.0, 2, 4)
    assert d.attacked_halt_step == 2 and d.attacked_halted
    assert d.original_halt_step is None


def test_shorter_attacked_track_counts_as_halted_without_a_flag():
    original = np.array([[0.0, 0.0], [0.0, 1.0], [0.0, 2.0]])
    d = track_distances(original, np.array([[0.0, 0.0]]), same_location_px=0.5)
    assert d.attacked_halt_step == 1
    assert d.per_step == (0.0, 1.0, 2.0)


def test_halt_step_cuts_later_locations():
    original = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    attacked = np.array([[0.0, 0.0], [1.0, 0.0], [50.0, 0.0]])
    d = track_distances(original, attacked, same_location_px=0.5, attacked_halt_step=2)
    # the location after the halt is ignored: the track stays at (1, 0)
    assert d.per_step == (0.0, 0.0, 1.0)


def test_original_that_halts_early_limits_the_comparison():
    original = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    attacked = np.array([[0.0, 0.0], [1.0, 3.0], [2.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    d = track_distances(original, attacked, same_location_px=1.0, original_halt_step=3)
    assert d.steps == 3
    assert d.per_step == (0.0, 3.0, 0.0)
    assert d.mean == 1.0
    assert d.original_halt_step == 3 and d.attacked_halt_step is None


def test_longer_attacked_track_is_cut_to_the_original():
    original = np.array([[0.0, 0.0], [1.0, 1.0]])
    attacked = np.array([[0.0, 0.0], [1.0, 1.0], [99.0, 99.0]])
    d = track_distances(original, attacked, same_location_px=1.0)
    assert d.steps == 2 and d.sum == 0.0


def test_symmetric_for_equal_length_tracks_without_halts():
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 100, (12, 2))
    b = rng.uniform(0, 100, (12, 2))
    assert track_distances(a, b, same_location_px=20.0) == track_distances(b, a, same_location_px=20.0)


def test_not_symmetric_when_one_track_halts():
    a = np.array([[0.0, 0.0], [0.0, 5.0], [0.0, 10.0]])
    b = np.array([[0.0, 0.0]])
    assert track_distances(a, b, same_location_px=1.0).steps == 3
    assert track_distances(b, a, same_location_px=1.0).steps == 1


@pytest.mark.parametrize("seed", range(5))
def test_brute_force_cross_check_on_random_tracks(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 31))
    m = int(rng.integers(1, 31))
    original = rng.normal(500, 40, (n, 2))
    attacked = rng.normal(500, 40, (m, 2))
    epsilon = float(rng.uniform(5, 60))
    d = track_distances(original, attacked, same_location_px=epsilon)
    per_step = []
    for t in range(n):
        x, y = attacked[min(t, m - 1)]
        per_step.append(math.sqrt((original[t][0] - x) ** 2 + (original[t][1] - y) ** 2))
    assert d.steps == n
    assert d.sum == pytest.approx(sum(per_step), rel=1e-12)
    assert d.mean == pytest.approx(sum(per_step) / n, rel=1e-12)
    assert d.max == pytest.approx(max(per_step), rel=1e-12)
    assert d.count == sum(1 for v in per_step if v > epsilon)
    assert d.attacked_halt_step == (m if m < n else None)


def test_value_names_and_bad_name():
    d = track_distances(np.zeros((2, 2)), np.ones((2, 2)), same_location_px=1.0)
    assert [d.value(n) for n in DISTANCES] == [2 * math.sqrt(2), math.sqrt(2), math.sqrt(2), 2.0]
    with pytest.raises(ValueError, match="unknown track distance"):
        d.value("median")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"same_location_px": 0.0}, "same_location_px must be > 0"),
        ({"same_location_px": 1.0, "original_halt_step": 0}, "original_halt_step must be a step"),
        ({"same_location_px": 1.0, "attacked_halt_step": 4}, "attacked_halt_step must be a step"),
    ],
)
def test_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        track_distances(np.zeros((3, 2)), np.zeros((3, 2)), **kwargs)


def test_bad_track_shapes():
    with pytest.raises(ValueError, match=r"original must have shape \(n, 2\)"):
        track_distances(np.zeros((0, 2)), np.zeros((3, 2)), same_location_px=1.0)
    with pytest.raises(ValueError, match="attacked must have shape"):
        track_distances(np.zeros((3, 2)), np.zeros((3, 3)), same_location_px=1.0)
    with pytest.raises(ValueError, match="finite"):
        track_distances(np.full((3, 2), np.nan), np.zeros((3, 2)), same_location_px=1.0)
