"""The replay cache: identities of an attacked replay against the clean run and a full recompute."""

from __future__ import annotations

import numpy as np
import pytest

from wamival.detect.pipeline import detect_scene, replay_detections, run_dr, run_lp
from wamival.track.tracker import Track, run_tracker
from wamival.validate.adversary import Adversary, make_strategy
from wamival.validate.replay import ReplayCache, attacked_detections, load_record, replay, save_record


def assert_same_track(a: Track, b: Track) -> None:
    assert len(a) == len(b)
    assert a.start_frame == b.start_frame and a.target_id == b.target_id
    for x, y in zip(a.steps, b.steps, strict=True):
        assert x.frame == y.frame and x.detection_key == y.detection_key
        assert x.coasted == y.coasted and x.halted == y.halted
        for name in ("mean", "covariance", "predicted_mean", "predicted_covariance"):
            assert np.array_equal(getattr(x, name), getattr(y, name)), name
        assert np.array_equal(np.float64(x.distance), np.float64(y.distance), equal_nan=True)


def same_detections(a, b) -> bool:
    return (a.frame == b.frame and a.detections == b.detections and a.flags == b.flags
            and (a.cur_from_prev is None) == (b.cur_from_prev is None)
            and (a.cur_from_prev is None or np.array_equal(a.cur_from_prev, b.cur_from_prev)))


def test_empty_perturbation_gives_the_clean_track_bit_for_bit(tiny_replay) -> None:
    cache = tiny_replay.cache
    for target in cache.tracks:
        for s in range(1, cache.steps + 1):
            got = replay(cache, {}, models=tiny_replay.models, config=tiny_replay.config, target=target, s=s)
            assert_same_track(got, cache.track(target))


def test_clean_tracks_are_those_of_a_fresh_detector_run(tiny_replay) -> None:
    cache = tiny_replay.cache
    records = detect_scene([tiny_replay.scene.frame(f) for f in range(1, cache.last_frame + 1)],
                           config=tiny_replay.config, models=tiny_replay.models, progress=False)
    fresh = [r.detections for r in records if r.frame >= cache.start_frame]
    for fd in fresh:
        assert same_detections(fd, cache.detections[fd.frame])
    for target, track in cache.tracks.items():
        expected = run_tracker(fresh, start_xy=cache.start_points[target], start_frame=cache.start_frame,
                               config=tiny_replay.config.track, target_id=target)
        assert_same_track(track, expected)
        assert sum(st.detection_key is not None for st in track.steps) >= cache.steps - 2


def test_record_round_trip(tiny_replay, tmp_path) -> None:
    record = tiny_replay.cache.record(tiny_replay.cache.start_frame + 2)
    save_record(record, tmp_path / "r.npz")
    back = load_record(tmp_path / "r.npz")
    for name in ("dr_origins", "dr_windows", "dr_prob", "to_lp", "lp_windows", "lp_heatmaps"):
        assert np.array_equal(getattr(back, name), getattr(record, name)) and \
            getattr(back, name).dtype == getattr(record, name).dtype
    assert np.array_equal(back.candidates.bbox, record.candidates.bbox)
    assert all(np.array_equal(a, b) for a, b in zip(back.lp.members, record.lp.members, strict=True))
    assert same_detections(back.detections, record.detections)
    assert same_detections(replay_detections(back, config=tiny_replay.config), record.detections)


def _miss_perturbation(tiny_replay, target: int, s: int):
    cache, config = tiny_replay.cache, tiny_replay.config
    frame = cache.frame_of_step(s)
    step = cache.track(target).steps[s - 1]
    assert step.detection_key is not None
    record = cache.record(frame)
    (attack,) = make_strategy("miss").choose(record, step, config=config)
    clean = record.dr_windows[attack.index] if attack.net == "dr" else record.lp_windows[attack.index]
    adversary = Adversary(tiny_replay.models, config, "linf", 0.1)
    window, reason = adversary.perturb(attack, clean)
    assert reason == "ok" and window is not None
    assert np.abs(window.astype(int) - clean.astype(int)).max() <= int(0.1 * 255)
    return frame, step, {frame: {attack.net: {attack.index: window}}}, attack


@pytest.mark.parametrize(("target", "net"), [(10, "dr"), (11, "lp")])
def test_a_successful_miss_leaves_every_other_frame_untouched(tiny_replay, target: int, net: str) -> None:
    cache, config, models = tiny_replay.cache, tiny_replay.config, tiny_replay.models
    track = cache.track(target)
    s = next(i + 1 for i, st in enumerate(track.steps) if i >= 2 and st.detection_key is not None
             and st.detection_key.startswith("direct" if net == "dr" else "lp"))
    frame, step, perturbed, attack = _miss_perturbation(tiny_replay, target, s)
    assert attack.net == net
    dets = attacked_detections(cache, perturbed, models=models, config=config)
    clean_det = cache.detections[frame].detections[step.detection_index]
    # the associated detection is gone: nothing is left within a pixel of it
    left = dets[frame].xy
    assert len(left) == 0 or np.hypot(*(left - [clean_det.x, clean_det.y]).T).min() > 1.0
    for f in cache.frames:
        if f != frame:
            assert dets[f] is cache.detections[f]
    attacked = replay(cache, perturbed, models=models, config=config, target=target, s=s)
    assert_same_track(Track(attacked.steps[:s - 1], track.start_frame, track.start_xy, target),
                      Track(track.steps[:s - 1], track.start_frame, track.start_xy, target))
    assert attacked.steps[s - 1].detection_key != step.detection_key


def test_replay_equals_the_run_recomputed_from_the_frames(tiny_replay) -> None:
    """The attacked replay against a full detector pass whose CNNs see the same perturbed windows."""
    cache, config, models = tiny_replay.cache, tiny_replay.config, tiny_replay.models
    target, s = 10, 4
    frame, _, perturbed, attack = _miss_perturbation(tiny_replay, target, s)
    records = detect_scene([tiny_replay.scene.frame(f) for f in range(1, cache.last_frame + 1)],
                           config=config, models=models, progress=False)
    full = []
    for r in records:
        if r.frame < cache.start_frame:
            continue
        if r.frame == frame:
            idx = attack.index
            if attack.net == "dr":
                windows = r.dr_windows.copy()
                windows[idx] = perturbed[frame]["dr"][idx]
                full.append(replay_detections(r, config=config, dr_prob=run_dr(models, windows)))
            else:
                windows = r.lp_windows.copy()
                windows[idx] = perturbed[frame]["lp"][idx]
                full.append(replay_detections(r, config=config, lp_heatmaps=run_lp(models, windows)))
        else:
            full.append(r.detections)
    expected = run_tracker(full, start_xy=cache.start_points[target], start_frame=cache.start_frame,
                           config=config.track, target_id=target)
    got = replay(cache, perturbed, models=models, config=config, target=target, s=s)
    # the full pass runs a frame's windows in one batch, the replay the perturbed ones alone: equal up to
    # the CNNs' float differences between batch sizes
    assert np.allclose(got.xy, expected.xy, rtol=0, atol=1e-4)
    assert [st.detection_key for st in got.steps] == [st.detection_key for st in expected.steps]


def test_bad_input_is_a_clear_error(tiny_replay, tmp_path) -> None:
    cache, config, models = tiny_replay.cache, tiny_replay.config, tiny_replay.models
    with pytest.raises(ValueError, match="outside the track"):
        replay(cache, {}, models=models, config=config, target=10, s=cache.steps + 1)
    with pytest.raises(ValueError, match="not in the replay cache"):
        replay(cache, {}, models=models, config=config, target=999, s=2)
    frame = cache.frame_of_step(3)
    with pytest.raises(ValueError, match="before step"):
        replay(cache, {frame: {"dr": {}}}, models=models, config=config, target=10, s=4)
    with pytest.raises(ValueError, match="uint8"):
        replay(cache, {frame: {"dr": {0: np.zeros((4, 21, 21), np.float32)}}}, models=models, config=config,
               target=10, s=3)
    with pytest.raises(FileNotFoundError, match="build the replay cache"):
        ReplayCache.load(tmp_path / "nothing", config=config)


def test_window_indices_and_shapes_are_checked_at_the_boundary(tiny_replay) -> None:
    """One past the last window of either network is out of range (a clear error naming the range, not
    an IndexError), and a window of the wrong shape names the network it was meant for."""
    from wamival.validate.replay import replay_frame

    cache, config, models = tiny_replay.cache, tiny_replay.config, tiny_replay.models
    record = next(cache.record(f) for f in cache.frames if len(cache.record(f).lp_windows))
    for net, windows in (("dr", record.dr_windows), ("lp", record.lp_windows)):
        name = "N_dr" if net == "dr" else "N_lp"
        n = len(windows)
        exact = f"^frame {record.frame}: {name} window index out of range 0\\.\\.{n - 1}$"
        with pytest.raises(ValueError, match=exact):
            replay_frame(record, {net: {n: windows[0]}}, models=models, config=config)
        with pytest.raises(ValueError, match=f"{name} window index out of range"):
            replay_frame(record, {net: {-1: windows[0]}}, models=models, config=config)
        with pytest.raises(ValueError, match=f"^an {name} window must be uint8 of shape"):
            replay_frame(record, {net: {0: windows[0][:, :-1]}}, models=models, config=config)
        assert replay_frame(record, {net: {n - 1: windows[n - 1]}}, models=models, config=config) is not None
