"""The hijack strategy: lead a track onto a neighbouring vehicle and keep it there."""

from __future__ import annotations

import numpy as np
import pytest

from wamival.search.schedule import Action, PerturbationCache, ScheduleEvaluator
from wamival.search.target import choose_neighbour, neighbour_path
from wamival.validate.adversary import Adversary, Hijack, Miss, make_strategy
from wamival.validate.replay import replay_frame


def _truths(tiny_replay):
    cache = tiny_replay.cache
    return {f: tiny_replay.scene.frame(f).truth for f in range(cache.start_frame, cache.last_frame + 1)}


def _step(tiny_replay, target, step):
    cache = tiny_replay.cache
    return cache.record(cache.frame_of_step(step)), cache.track(target).steps[step - 1]


def test_a_track_already_on_the_neighbour_is_left_alone(tiny_replay) -> None:
    record, st = _step(tiny_replay, 10, 3)
    d = record.detections.detections[st.detection_index]
    held = Hijack({record.frame: np.array([d.x + 3.0, d.y - 2.0])})
    assert held.choose(record, st, config=tiny_replay.config) == []
    assert Hijack({}).choose(record, st, config=tiny_replay.config) == []  # no neighbour on this frame


def test_away_from_the_neighbour_the_detection_is_suppressed_and_the_best_lure_promoted(tiny_replay) -> None:
    config = tiny_replay.config
    record, st = _step(tiny_replay, 10, 3)
    neighbour = st.predicted_mean[:2] + np.array([40.0, 25.0])
    attacks = Hijack({record.frame: neighbour}).choose(record, st, config=config)
    miss = Miss().choose(record, st, config=config)
    assert attacks[: len(miss)] == miss
    # the judge: every rejected candidate inside the gate and nearer the neighbour than the prediction
    s = st.predicted_covariance[:2, :2] + config.track.sigma_r**2 * np.eye(2)
    xy = record.candidates.xy
    delta = xy - st.predicted_mean[:2]
    mahal = np.sqrt(np.einsum("ni,ij,nj->n", delta, np.linalg.inv(s), delta))
    to_n = np.linalg.norm(xy - neighbour, axis=1)
    own = record.detections.detections[st.detection_index].candidate
    ok = [
        i
        for i in range(len(xy))
        if record.dr_prob[i] < config.refine.dr_threshold
        and i != own
        and mahal[i] <= config.track.gate
        and to_n[i] < np.linalg.norm(st.predicted_mean[:2] - neighbour)
    ]
    lures = [a for a in attacks[len(miss) :]]
    if ok:
        assert [(a.net, a.goal) for a in lures] == [("dr", "vehicle")]
        assert lures[0].index == min(ok, key=lambda i: to_n[i])
    else:
        assert lures == []


def test_a_neighbour_in_the_same_lp_window_gets_the_peak(tiny_replay) -> None:
    """Target 11 is regressed by N_lp, and vehicle 44 drives behind it inside the same N_lp windows: the
    peak is moved onto 44's blob, and the perturbed window yields a detection on 44."""
    config, models, cache = tiny_replay.config, tiny_replay.models, tiny_replay.cache
    truths = _truths(tiny_replay)
    cell = config.cnn.lp_window / config.cnn.lp_output
    moved = 0
    for st in cache.track(11).steps[1:]:
        if not (st.detection_key or "").startswith("lp"):
            continue
        record = cache.record(st.frame)
        d = record.detections.detections[st.detection_index]
        neighbour = truths[st.frame].position_of(44)
        members = record.lp.members[d.window]
        blobs = record.candidates.xy[members[record.to_lp[members]]]
        # the judge: 44 sits on one of the window's blobs, two cells or more from the peak
        on_blob = np.min(np.hypot(*(blobs - neighbour).T)) <= 3.0
        far = np.max(np.abs(neighbour - [d.x, d.y])) >= 2 * cell + cell / 2
        if not (on_blob and far):
            continue
        (attack,) = Hijack({st.frame: neighbour}).choose(record, st, config=config)
        assert (attack.net, attack.index, attack.goal) == ("lp", d.window, "peak-move")
        window, reason = Adversary(models, config, "linf", 0.1).perturb(
            attack, record.lp_windows[attack.index]
        )
        if reason != "ok":
            continue
        dets = replay_frame(record, {"lp": {attack.index: window}}, models=models, config=config)
        assert min(np.hypot(e.x - neighbour[0], e.y - neighbour[1]) for e in dets.detections) <= 2 * cell
        moved += 1
    assert moved >= 1


def test_one_attacked_frame_hijacks_target_11_onto_its_neighbour_for_good(tiny_replay) -> None:
    """Known answer on the tiny scene: vehicle 44 follows target 11 about 19 px away; one hijacked frame
    moves the track onto it and it stays within same_location_px of it to the end of the track."""
    cache, config = tiny_replay.cache, tiny_replay.config
    truths = _truths(tiny_replay)
    frames = list(range(cache.frame_of_step(2), cache.last_frame + 1))
    assert choose_neighbour(truths, 11, frames) == 44
    path = neighbour_path(truths, 44, frames)
    ev = ScheduleEvaluator(
        cache,
        11,
        {"hijack": make_strategy("hijack", neighbour_xy=path)},
        PerturbationCache(Adversary(tiny_replay.models, config, "linf", 0.1)),
        "max",
        config.validate.same_location_px,
    )
    clean = cache.track(11)
    off = [np.hypot(*(clean.steps[i].mean[:2] - path[f])) for i, f in enumerate(clean.frames) if f in path]
    assert min(off) > config.validate.same_location_px  # the clean track never holds the neighbour
    node = ev.evaluate([Action(3, "hijack")])
    assert node.frames == 1
    later = [np.hypot(*(s.mean[:2] - path[s.frame])) for s in node.track.steps[3:]]
    assert max(later) <= config.validate.same_location_px


def test_hijack_needs_a_neighbour(tiny_replay) -> None:
    with pytest.raises(ValueError, match="neighbouring vehicle"):
        make_strategy("hijack")
    with pytest.raises(ValueError, match="unknown strategy 'warp'"):
        make_strategy("warp")
