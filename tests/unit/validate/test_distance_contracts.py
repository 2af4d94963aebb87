"""Track-distance contracts beyond the known answers: checks naming their argument, halt steps at the
ends of their range, an attacked halt flag kept when the attacked track is also short, and the
threshold recorded with the result."""

from __future__ import annotations

import numpy as np
import pytest

from wamival.validate.distance import dist_loc, track_distances
from wamival.vocab import DISTANCES

ORIGINAL = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])


@pytest.mark.parametrize(("a", "b", "name"), [(np.array([np.nan, 1.0]), np.zeros(2), "a"),
                                              (np.zeros(2), np.array([1.0, np.inf]), "b")])
def test_dist_loc_rejects_non_finite_locations_naming_them(a, b, name) -> None:
    with pytest.raises(ValueError, match=f"^{name} must be finite, got NaN or infinity$"):
        dist_loc(a, b)


@pytest.mark.parametrize(("a", "b"), [(np.zeros(3), np.zeros(2)), (np.zeros(2), np.zeros((4, 3)))])
def test_dist_loc_wants_a_last_axis_of_two_on_each_side(a, b) -> None:
    with pytest.raises(ValueError, match="last axis of length 2"):
        dist_loc(a, b)


def test_dist_loc_of_integer_locations_is_float() -> None:
    d = dist_loc(np.array([[0, 0], [1, 1]]), np.array([3, 4]))
    assert d.dtype == np.float64 and d.tolist() == [5.0, pytest.approx(np.hypot(2, 3))]


@pytest.mark.parametrize("track", [np.array([[0.0, np.nan]]), np.zeros(2), np.zeros((1, 1, 2)),
                                   np.zeros((0, 2)), np.zeros((3, 3))])
def test_bad_tracks_are_errors_naming_them(track) -> None:
    with pytest.raises(ValueError, match="original"):
        track_distances(track, ORIGINAL, same_location_px=1.0)
    with pytest.raises(ValueError, match="attacked"):
        track_distances(ORIGINAL, track, same_location_px=1.0)


def test_halt_steps_at_both_ends_of_their_range() -> None:
    one = track_distances(ORIGINAL, ORIGINAL + [0.0, 2.0], same_location_px=1.0, original_halt_step=1)
    assert one.steps == 1 and one.original_halt_step == 1 and one.per_step == (2.0,)
    last = track_distances(ORIGINAL, ORIGINAL, same_location_px=1.0, attacked_halt_step=4)
    assert last.steps == 4 and last.attacked_halt_step == 4
    for bad in (0, 5, True):
        with pytest.raises(ValueError, match=r"original_halt_step must be a step in 1\.\.4"):
            track_distances(ORIGINAL, ORIGINAL, same_location_px=1.0, original_halt_step=bad)


def test_an_explicit_attacked_halt_is_kept_when_the_track_is_also_short() -> None:
    attacked = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]])
    got = track_distances(ORIGINAL, attacked, same_location_px=1.0, attacked_halt_step=2)
    # halted at step 2: stays at (1, 0) for steps 3 and 4
    assert got.attacked_halt_step == 2 and got.per_step == (0.0, 0.0, 1.0, 2.0)
    short = track_distances(ORIGINAL, attacked, same_location_px=1.0)
    assert short.attacked_halt_step == 3 and short.per_step[2] == pytest.approx(np.hypot(1.0, 3.0))


def test_an_attacked_track_as_long_as_the_original_is_not_cut_or_flagged() -> None:
    got = track_distances(ORIGINAL, ORIGINAL + [0.0, 1.5], same_location_px=1.0)
    assert got.steps == 4 and got.attacked_halt_step is None and got.count == 4
    assert got.same_location_px == 1.0 and isinstance(got.same_location_px, float)
    assert track_distances(ORIGINAL, ORIGINAL, same_location_px=2).same_location_px == 2.0


def test_unknown_distance_name_lists_the_known_ones() -> None:
    got = track_distances(ORIGINAL, ORIGINAL, same_location_px=1.0)
    known = ", ".join(DISTANCES)
    with pytest.raises(ValueError, match=f"unknown track distance 'median'; use one of {known}"):
        got.value("median")
