"""The multi-target tracker's look-ahead (``track.multi_lookahead``): each choice priced with its best
continuation over the next frames.

Judges: a brute-force enumeration of every path (a miss or one gated detection per frame) with the
single-state Kalman functions and the likelihood cost written out by hand; ground truth on hand-built
scenes (the clutter point is not the vehicle); a full rerun for the resumed replay.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from wamival.config import Config, TrackConfig
from wamival.track.imm import mix, mixture_log_likelihoods, mode_log_likelihoods, mode_probabilities
from wamival.track.kalman import (
    carry_state,
    constant_velocity_model,
    mahalanobis,
    measurement_model,
    predict,
    update,
)
from wamival.track.multi import MultiTargetTracker, resume_multi_tracker, run_multi_tracker
from wamival.types import Detection, FrameDetections


def _frame(f: int, xy: list[tuple[float, float]], h: np.ndarray | None = None) -> FrameDetections:
    return FrameDetections(f, tuple(Detection(x, y, 1.0, "direct", j) for j, (x, y) in enumerate(xy)),
                           np.eye(3) if h is None else h)


def _brute_force(mean: np.ndarray, cov: np.ndarray, future: list[FrameDetections], cfg: TrackConfig) -> float:
    """The least cost over every path, each step -2 ln of P_D N(z; Hx, S) / lambda for a detection
    inside the gate, -2 ln(1 - P_D (1 - exp(-g^2 / 2))) for a miss."""
    f_mat, q = constant_velocity_model(1.0, cfg.multi_sigma_q)
    h_mat, r = measurement_model(cfg.multi_sigma_r)
    lam = cfg.clutter_per_mpx * 1e-6
    miss_cost = -2 * np.log(1 - cfg.prob_detect * (1 - np.exp(-cfg.multi_gate**2 / 2)))
    best = np.inf
    for path in itertools.product(*[[None, *range(len(fd))] for fd in future]):
        m, p, total = mean, cov, 0.0
        for fd, choice in zip(future, path, strict=True):
            m, p = carry_state(m, p, fd.cur_from_prev, carry_velocity=cfg.carry_velocity)
            m, p = predict(m, p, F=f_mat, Q=q)
            if choice is None:
                total += miss_cost
                continue
            z = fd.xy[choice]
            d = mahalanobis(m, p, z, H=h_mat, R=r)
            if not d < cfg.multi_gate:
                total = np.inf
                break
            s = p[:2, :2] + r
            total += (d**2 + np.log(np.linalg.det(s)) + 2 * np.log(2 * np.pi)
                      - 2 * np.log(cfg.prob_detect / lam))
            m, p = update(m, p, z, H=h_mat, R=r)
        best = min(best, total)
    return best


@pytest.mark.parametrize("seed", range(6))
def test_the_continuation_is_the_cheapest_of_every_path(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cfg = TrackConfig(tracker="multi", multi_motion="cv", multi_lookahead=3, multi_lookahead_branches=10,
                      multi_sigma_q=2.0)
    tracker = MultiTargetTracker(cfg)
    shift = np.array([[1.0, 0.01, 2.0], [-0.01, 1.0, -1.0], [0.0, 0.0, 1.0]])
    hyps = []
    for _ in range(3):
        a = rng.normal(0, 1, (4, 4))
        hyps.append((np.r_[rng.uniform(90, 110, 2), rng.normal(0, 3, 2)], a @ a.T + np.eye(4)))
    future = []
    for k in range(3):
        centre = np.array([100.0, 100.0]) + 3 * (k + 1)
        future.append(_frame(2 + k, [tuple(p) for p in centre + rng.normal(0, 4, (3, 2))], shift))
    means, covs = np.stack([m for m, _ in hyps]), np.stack([p for _, p in hyps])
    got = tracker._continuation(means[:, None], covs[:, None], np.ones((3, 1)), future)
    want = [_brute_force(m, p, future, cfg) for m, p in hyps]
    np.testing.assert_allclose(got, want, rtol=1e-9)
    assert np.isfinite(want).all() and min(want) < 3 * -2 * np.log(1 - 0.8)  # some path takes detections


def _brute_force_imm(means: np.ndarray, covs: np.ndarray, probs: np.ndarray, future: list[FrameDetections],
                     tracker: MultiTargetTracker) -> float:
    """The least cost over every path of one IMM hypothesis (modal means (M, 4), covariances (M, 4, 4),
    mode probabilities (M,)), one path at a time through the IMM's public steps (checked against
    filterpy in test_imm.py): carry, mix, predict each mode; a detection is allowed inside the gate of
    the widest mode and costs -2 ln of P_D sum_m c_m N_m(z) / lambda, a miss -2 ln(1 - P_D P_G)."""
    cfg = tracker.config
    lam = cfg.clutter_per_mpx * 1e-6
    miss_cost = -2 * np.log(1 - cfg.prob_detect * (1 - np.exp(-cfg.multi_gate**2 / 2)))
    n_modes = len(probs)
    best = np.inf
    for path in itertools.product(*[[None, *range(len(fd))] for fd in future]):
        m, p, c, total = means, covs, probs, 0.0
        for fd, choice in zip(future, path, strict=True):
            m, p = (np.stack(x) for x in zip(*(carry_state(m[j], p[j], fd.cur_from_prev,
                                                          carry_velocity=cfg.carry_velocity)
                                              for j in range(n_modes)), strict=True))
            m, p, c = (a[0] for a in mix(m[None], p[None], c[None], transition=tracker.transition))
            m, p = (np.stack(x) for x in zip(*(predict(m[j], p[j], F=tracker.F, Q=tracker.Q[j])
                                              for j in range(n_modes)), strict=True))
            if choice is None:
                total += miss_cost
                continue
            z = fd.xy[choice]
            widest = int(np.argmax([np.linalg.det(p[j][:2, :2] + tracker.R) for j in range(n_modes)]))
            h_mat, _ = measurement_model(cfg.multi_sigma_r)
            if not mahalanobis(m[widest], p[widest], z, H=h_mat, R=tracker.R) < cfg.multi_gate:
                total = np.inf
                break
            log_n = mode_log_likelihoods(m[None], p[None], z[None], R=tracker.R)
            total += -2 * (mixture_log_likelihoods(c[None], log_n)[0] + np.log(cfg.prob_detect / lam))
            c = mode_probabilities(c[None], log_n)[0]
            m, p = (np.stack(x) for x in zip(*(update(m[j], p[j], z, H=h_mat, R=tracker.R)
                                              for j in range(n_modes)), strict=True))
        best = min(best, total)
    return best


@pytest.mark.parametrize("seed", range(4))
def test_the_imm_continuation_is_the_cheapest_of_every_path(seed: int) -> None:
    """The IMM with the likelihood cost (the defaults), whose continuation takes its costs from the modes
    alone (no moment-matched prediction): the least cost of every path enumerated one at a time."""
    rng = np.random.default_rng(100 + seed)
    cfg = TrackConfig(tracker="multi", multi_motion="imm", multi_cost="likelihood", multi_lookahead=3,
                      multi_lookahead_branches=10)
    tracker = MultiTargetTracker(cfg)
    shift = np.array([[1.0, 0.01, 2.0], [-0.01, 1.0, -1.0], [0.0, 0.0, 1.0]])
    means, covs, probs = [], [], []
    for _ in range(3):
        centre, vel = rng.uniform(90, 110, 2), rng.normal(0, 3, 2)
        modal = [np.r_[centre + rng.normal(0, 1, 2), vel + rng.normal(0, 1, 2)] for _ in range(2)]
        means.append(np.stack(modal))
        roots = rng.normal(0, 1, (2, 4, 4))
        covs.append(np.stack([a @ a.T + np.eye(4) * (1 + 3 * j) for j, a in enumerate(roots)]))
        probs.append(np.array([0.7, 0.3]) if seed % 2 else np.array([0.95, 0.05]))
    future = []
    for k in range(3):
        centre = np.array([100.0, 100.0]) + 3 * (k + 1)
        future.append(_frame(2 + k, [tuple(p) for p in centre + rng.normal(0, 4, (3, 2))], shift))
    means, covs, probs = np.stack(means), np.stack(covs), np.stack(probs)
    got = tracker._continuation(means, covs, probs, future)
    want = [_brute_force_imm(means[i], covs[i], probs[i], future, tracker) for i in range(3)]
    np.testing.assert_allclose(got, want, rtol=1e-9)
    assert np.isfinite(want).all() and min(want) < 3 * -2 * np.log(1 - 0.8)  # some path takes detections


def _coast_past_clutter(lookahead: int) -> tuple[object, int]:
    """A vehicle at 10 px/frame along y = 200, confirmed on frames 1-6, missed on frame 7 where a clutter
    point lies 6 px off its line, detected again on frames 8-10."""
    frames = []
    for f in range(1, 11):
        xy = [] if f == 7 else [(100.0 + 10 * f, 200.0)]
        if f == 7:
            xy.append((100.0 + 10 * f, 206.0))
        frames.append(_frame(f, xy, None if f == 1 else np.eye(3)))
    cfg = Config().with_overrides(["track.tracker=multi", f"track.multi_lookahead={lookahead}"]).track
    return run_multi_tracker(frames, config=cfg), 1


def test_the_look_ahead_coasts_past_clutter_the_single_frame_assignment_takes() -> None:
    single, vid = _coast_past_clutter(0)
    ahead, _ = _coast_past_clutter(2)
    # one frame at a time the clutter point is the likeliest choice; seen with frames 8 and 9 it is not
    assert single.frame(7).detection_index[single.frame(7).ids == vid].tolist() == [0]
    assert ahead.frame(7).detection_index[ahead.frame(7).ids == vid].tolist() == [-1]
    for f in (8, 9, 10):
        ft = ahead.frame(f)
        assert ft.detection_index[ft.ids == vid].tolist() == [0]
    steps = ahead.track(vid).steps
    assert abs(steps[6].mean[1] - 200.0) < abs(single.track(vid).steps[6].mean[1] - 200.0)


def _lane_change(changed: bool) -> list[FrameDetections]:
    """The scene above; ``changed``: from frame 8 on the vehicle drives on at y = 206, where the point of
    frame 7 was (so that point was the vehicle after all)."""
    out = []
    for f in range(1, 11):
        y = 206.0 if (f == 7 or (changed and f >= 8)) else 200.0
        out.append(_frame(f, [(100.0 + 10 * f, y)], None if f == 1 else np.eye(3)))
    return out


def test_a_resumed_run_redoes_the_frames_whose_look_ahead_saw_the_change() -> None:
    """The detections change from frame 8 on; frames 6 and 7 looked at frame 8, so a resume from frame 8
    equals a full rerun only if it restarts from frame 6: frame 7's choice flips."""
    cfg = Config().with_overrides(["track.tracker=multi", "track.multi_lookahead=2"]).track
    clean = run_multi_tracker(_lane_change(False), config=cfg, keep_states=True)
    resumed = resume_multi_tracker(clean, _lane_change(True), from_frame=8, config=cfg)
    full = run_multi_tracker(_lane_change(True), config=cfg)
    assert clean.frame(7).detection_index[0] == -1 and full.frame(7).detection_index[0] == 0
    for a, b in zip(resumed.frames, full.frames, strict=True):
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_array_equal(a.mean, b.mean)
        np.testing.assert_array_equal(a.detection_index, b.detection_index)


@pytest.mark.parametrize(("assignment", "message"), [
    ("track.multi_lookahead=6", "config: track.multi_lookahead must be in 0..5"),
    ("track.multi_lookahead=-1", "config: track.multi_lookahead must be in 0..5"),
    ("track.multi_lookahead_branches=0", "config: track.multi_lookahead_branches must be >= 1"),
    ("track.multi_lookahead_tracks=new", "config: track.multi_lookahead_tracks must be all or confirmed"),
])
def test_bad_look_ahead_keys_name_the_key(assignment: str, message: str) -> None:
    with pytest.raises(ValueError) as info:
        Config().with_overrides([assignment])
    assert str(info.value).startswith(message), str(info.value)


def test_a_future_frame_out_of_order_is_an_error() -> None:
    tracker = MultiTargetTracker(TrackConfig(tracker="multi", multi_lookahead=2))
    with pytest.raises(ValueError, match="frames out of order: frame 4 after frame 2"):
        tracker.step(_frame(1, [(1.0, 1.0)], None), [_frame(2, [(2.0, 2.0)]), _frame(4, [(3.0, 3.0)])])
