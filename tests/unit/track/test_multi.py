"""The multi-target tracker's parts: batched filter steps, gating, the assignment, and track management."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from wamival.config import TrackConfig
from wamival.track.kalman import (
    carry_state,
    carry_states,
    constant_velocity_model,
    mahalanobis,
    measurement_model,
    predict,
    predict_states,
    update,
    update_states,
)
from wamival.track.multi import MultiTargetTracker, assign, gate_pairs, run_multi_tracker
from wamival.types import Detection, FrameDetections


def _states(rng: np.random.Generator, k: int) -> tuple[np.ndarray, np.ndarray]:
    means = np.c_[rng.uniform(0, 2000, (k, 2)), rng.normal(0, 10, (k, 2))]
    a = rng.normal(0, 3, (k, 4, 4))
    covs = a @ a.transpose(0, 2, 1) + np.eye(4)
    return means, covs


@pytest.mark.parametrize("projective", [True, False], ids=["projective", "affine"])
@pytest.mark.parametrize("carry_velocity", [True, False])
def test_batched_steps_equal_the_single_state_functions(carry_velocity, projective):
    rng = np.random.default_rng(0)
    means, covs = _states(rng, 7)
    f, q = constant_velocity_model(1.0, 3.0)
    h, r = measurement_model(5.0)
    # an affine homography (last row 0 0 1) takes carry_states' one-Jacobian path
    tilt = 1e-6 * projective
    hom = np.eye(3) + np.array([[1e-3, -2e-3, 4.0], [2e-3, 1e-3, -3.0], [tilt, -2 * tilt, 0]])
    zs = means[:, :2] + rng.normal(0, 5, (7, 2))
    bm, bc = predict_states(means, covs, F=f, Q=q)
    um, uc = update_states(means, covs, zs, R=r)
    cm, cc = carry_states(means, covs, hom, carry_velocity=carry_velocity)
    for k in range(7):
        m1, c1 = predict(means[k], covs[k], F=f, Q=q)
        np.testing.assert_allclose(bm[k], m1, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(bc[k], c1, rtol=1e-12, atol=1e-9)
        m1, c1 = update(means[k], covs[k], zs[k], H=h, R=r)
        np.testing.assert_allclose(um[k], m1, rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(uc[k], c1, rtol=1e-10, atol=1e-9)
        m1, c1 = carry_state(means[k], covs[k], hom, carry_velocity=carry_velocity)
        np.testing.assert_allclose(cm[k], m1, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(cc[k], c1, rtol=1e-12, atol=1e-9)


def test_carry_states_names_a_position_mapped_to_infinity():
    means, covs = _states(np.random.default_rng(1), 3)
    hom = np.eye(3)
    hom[2, 0] = -1.0 / 500  # w <= 0 for x >= 500
    with pytest.raises(ValueError, match="to infinity"):
        carry_states(means, covs, hom)


def test_gate_pairs_are_every_pair_within_the_gate():
    rng = np.random.default_rng(2)
    means, covs = _states(rng, 40)
    means[:, :2] = rng.uniform(0, 200, (40, 2))
    xy = rng.uniform(0, 200, (60, 2))
    h, r = measurement_model(5.0)
    rows, cols, d = gate_pairs(means, covs, xy, R=r, gate=2.0)
    brute = {(i, j): mahalanobis(means[i], covs[i], xy[j], H=h, R=r) for i in range(40) for j in range(60)}
    expected = sorted(k for k, v in brute.items() if v < 2.0)
    assert list(zip(rows.tolist(), cols.tolist(), strict=True)) == expected
    np.testing.assert_allclose(d, [brute[k] for k in expected], rtol=1e-10)


def _brute_force(cost: np.ndarray, gate: float) -> float:
    """The least total cost over every assignment: a pair costs its distance, a missed track the gate."""
    n_t, n_d = cost.shape
    best = np.inf
    for choice in itertools.product(range(-1, n_d), repeat=n_t):
        used = [c for c in choice if c >= 0]
        if len(used) != len(set(used)):
            continue
        if any(c >= 0 and not np.isfinite(cost[i, c]) for i, c in enumerate(choice)):
            continue
        best = min(best, sum(gate if c < 0 else cost[i, c] for i, c in enumerate(choice)))
    return best


@pytest.mark.parametrize("seed", range(30))
def test_assignment_has_the_least_total_cost(seed):
    rng = np.random.default_rng(seed)
    n_t, n_d, gate = int(rng.integers(1, 6)), int(rng.integers(1, 6)), 2.0
    cost = rng.uniform(0, 3, (n_t, n_d))
    cost[cost > gate] = np.inf
    rows, cols = np.nonzero(np.isfinite(cost))
    got = assign(rows, cols, cost[rows, cols], n_tracks=n_t, n_detections=n_d, gate=gate)
    used = got[got >= 0]
    assert len(used) == len(set(used.tolist()))
    total = sum(gate if c < 0 else cost[i, c] for i, c in enumerate(got))
    assert total == pytest.approx(_brute_force(cost, gate), abs=1e-12)


def test_an_exact_tie_gets_an_optimal_assignment():
    """Two tracks, two detections, both pairings of total cost 2.0: the one documented difference from
    Stone Soup (it may take the other pairing); either is optimal and uses both detections."""
    rows, cols = np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])
    got = assign(rows, cols, np.ones(4), n_tracks=2, n_detections=2, gate=2.0)
    assert sorted(got.tolist()) == [0, 1]


def test_a_neighbour_is_claimed_by_its_own_track():
    """Greedy nearest neighbour would give B's detection to A; the global assignment does not."""
    rows, cols = np.array([0, 0, 1]), np.array([0, 1, 1])
    got = assign(rows, cols, np.array([1.5, 0.5, 0.6]), n_tracks=2, n_detections=2, gate=2.0)
    assert got.tolist() == [0, 1]


def _frames(positions: list[list[tuple[float, float]]]) -> list[FrameDetections]:
    return [
        FrameDetections(f, tuple(Detection(x, y, 1.0, "direct", j) for j, (x, y) in enumerate(xy)), np.eye(3))
        for f, xy in enumerate(positions, start=1)
    ]


def test_confirmation_velocity_and_deletion():
    """A vehicle at 10 px/frame: confirmed on its third detection, velocity from its detections, deleted
    after delete_misses frames without one; a lone clutter point never confirmed."""
    cfg = TrackConfig(tracker="multi")
    track = [(100.0 + 10 * f, 200.0) for f in range(8)]
    frames = _frames([[p, (900.0, 900.0)] if f == 0 else [p] for f, p in enumerate(track)] + [[]] * 4)
    result = run_multi_tracker(frames, config=cfg)
    first = result.frames[0]
    assert first.ids.tolist() == [1, 2] and not first.confirmed.any()
    assert not result.frame(2).confirmed.any() and result.frame(3).confirmed.tolist() == [True, False]
    # the clutter point: deleted on its miss number N - M + 1 (more than N - M), gone after
    gone = 1 + cfg.confirm_window - cfg.confirm_hits + 1
    assert result.frame(gone).deleted.tolist() == [False, True] and result.frame(gone + 1).ids.tolist() == [1]
    assert not result.frame(gone - 1).deleted.any()
    assert result.frame(8).mean[0, 2] == pytest.approx(10.0, abs=0.5)
    steps = result.track(1).steps
    assert [s.coasted for s in steps[8:]] == [True] * cfg.delete_misses
    assert steps[-1].halted and len(steps) == 8 + cfg.delete_misses
    assert result.confirmed_ids().tolist() == [1]


def test_snapshot_and_restore_rerun_the_same_frames():
    rng = np.random.default_rng(5)
    frames = _frames([[tuple(p) for p in rng.uniform(0, 300, (6, 2)) + f * 3] for f in range(10)])
    tracker = MultiTargetTracker(TrackConfig(tracker="multi"))
    out = [tracker.step(fd) for fd in frames[:5]]
    state = tracker.snapshot()
    rest = [tracker.step(fd) for fd in frames[5:]]
    tracker.restore(state)
    again = [tracker.step(fd) for fd in frames[5:]]
    for a, b in zip(rest, again, strict=True):
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_array_equal(a.mean, b.mean)
    assert len(out) == 5


def test_frames_out_of_order_are_an_error():
    frames = _frames([[(1.0, 1.0)], [(2.0, 2.0)], [(3.0, 3.0)]])
    with pytest.raises(ValueError, match="frames out of order: frame 3 after frame 1"):
        run_multi_tracker([frames[0], frames[2], frames[1]])


def _lanes(n_frames: int, drop: dict[int, set[int]] | None = None) -> list[FrameDetections]:
    """Three vehicles in parallel lanes 40 px apart at 8 px/frame; ``drop[frame]`` removes vehicles."""
    drop = drop or {}
    out = []
    for f in range(1, n_frames + 1):
        xy = [(100.0 + 8 * f, 100.0 + 40 * v) for v in range(3) if v not in drop.get(f, set())]
        out.append(FrameDetections(f, tuple(Detection(x, y, 1.0, "direct", j) for j, (x, y) in enumerate(xy)),
                                   np.eye(3) if f > 1 else None))
    return out


def test_resume_equals_a_full_run_on_the_changed_detections():
    from wamival.track.multi import resume_multi_tracker

    cfg = TrackConfig(tracker="multi")
    clean = run_multi_tracker(_lanes(15), config=cfg, keep_states=True)
    changed = _lanes(15, {f: {1} for f in range(8, 11)})
    resumed = resume_multi_tracker(clean, changed, from_frame=8, config=cfg)
    full = run_multi_tracker(changed, config=cfg)
    for a, b in zip(resumed.frames, full.frames, strict=True):
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_array_equal(a.mean, b.mean)
        np.testing.assert_array_equal(a.confirmed, b.confirmed)
    assert clean.birth(2) == (1, clean.detections[0].detections[1].key)
    assert clean.born_from(1, clean.detections[0].detections[1].key) == 2


def test_multi_damage_counts_switches_and_other_tracks():
    from types import SimpleNamespace

    from wamival.validate.test import multi_damage

    cfg = TrackConfig(tracker="multi")
    clean = run_multi_tracker(_lanes(16), config=cfg, keep_states=True)
    target_id = clean.holder(np.array([108.0, 100.0]), 1, max_distance=10)
    cache = SimpleNamespace(multi=clean, multi_ids={7: target_id},
                            track=lambda t: clean.track(target_id, from_frame=1))
    same = multi_damage(cache, clean, 7, from_frame=6, same_location_px=10.0)
    assert same == {"track_id": target_id, "target_switches": 0, "other_tracks": 2, "other_damaged": 0,
                    "other_max_px": 0.0}
    # vehicle 2 vanishes from frame 6 on: its track is deleted after delete_misses frames, the others kept
    from wamival.track.multi import resume_multi_tracker

    attacked = resume_multi_tracker(clean, _lanes(16, {f: {2} for f in range(6, 17)}), from_frame=6,
                                    config=cfg)
    hit = multi_damage(cache, attacked, 7, from_frame=6, same_location_px=10.0)
    assert hit["target_switches"] == 0 and hit["other_damaged"] == 1 and hit["other_tracks"] == 2
