"""The replay cache under settings other than the defaults it was built with, written from the
survivors of the replay module's mutation run (``tools/mutation.py replay``): the multi-target tracker's
clean run and its replays judged by a fresh run of that tracker over the same detections (the holder of
each target picked by brute force), the paper tracker's tracks under other settings judged by
``run_tracker`` with them, every stored record read back as written, and the cache's errors word for
word.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from wamival.track.multi import run_multi_tracker
from wamival.track.tracker import run_tracker
from wamival.validate.replay import (
    ReplayCache,
    attacked_detections,
    build_cache,
    cache_key,
    load_detections,
    load_record,
    replay,
    replay_run,
    save_record,
)

sys.path.insert(0, str(Path(__file__).parent))
from test_replay import _miss_perturbation, assert_same_track, same_detections  # noqa: E402


def _multi(tiny_replay, directory=None):
    """The cache loaded for the multi-target tracker, with a filter noise other than the default (so a
    tracker run with the default settings would give other tracks)."""
    config = tiny_replay.config.with_overrides(["track.tracker=multi", "track.multi_sigma_q=1.5"])
    return config, ReplayCache.load(directory or tiny_replay.cache.directory, config=config)


def _later_start(tiny_replay, tmp_path, start: int = 8):
    """A copy of the tiny cache whose tracks start on frame ``start`` (same records, fewer steps): the
    multi-target tracks that hold the targets there were born before it."""
    where = _copy_cache(tiny_replay, tmp_path)
    meta = json.loads((where / "meta.json").read_text())
    truth = tiny_replay.scene.frame(start).truth
    meta.update(start_frame=start, steps=meta["last_frame"] - start + 1,
                targets={t: [float(v) for v in truth.position_of(int(t))] for t in meta["targets"]})
    (where / "meta.json").write_text(json.dumps(meta))
    return where


def _brute_force_holder(result, xy: np.ndarray, frame: int, max_distance: float) -> int:
    """The track nearest xy on frame within max_distance, confirmed tracks first, by a plain loop."""
    ft = result.frame(frame)
    best = None
    for confirmed in (True, False):
        for k in range(len(ft.ids)):
            d = float(np.hypot(ft.mean[k, 0] - xy[0], ft.mean[k, 1] - xy[1]))
            if bool(ft.confirmed[k]) == confirmed and d <= max_distance and (best is None or d < best[0]):
                best = (d, int(ft.ids[k]))
        if best is not None:
            return best[1]
    raise AssertionError("no track holds the target")


@pytest.mark.parametrize("later", [False, True])
def test_a_cache_loaded_for_the_multi_tracker_holds_each_target_by_its_nearest_track(tiny_replay, tmp_path,
                                                                                   later: bool) -> None:
    directory = _later_start(tiny_replay, tmp_path) if later else tiny_replay.cache.directory
    config, cache = _multi(tiny_replay, directory)
    base = tiny_replay.cache
    assert cache.directory == directory and cache.frames == base.frames and cache.multi is not None
    fresh = run_multi_tracker([cache.detections[f] for f in cache.frames], config=config.track)
    default = run_multi_tracker([cache.detections[f] for f in cache.frames],
                                config=tiny_replay.config.with_overrides(["track.tracker=multi"]).track)
    assert [ft.frame for ft in cache.multi.frames] == list(cache.frames)
    differs = False
    for target, xy in cache.start_points.items():
        holder = _brute_force_holder(fresh, xy, cache.start_frame, config.track.hold_distance_px)
        assert cache.multi_ids[target] == holder
        want = fresh.track(holder, from_frame=cache.start_frame, max_steps=cache.steps, target_id=target)
        assert_same_track(cache.track(target), want)
        assert cache.track(target).start_frame == cache.start_frame and len(want) == cache.steps
        assert [st.frame for st in want.steps] == list(range(cache.start_frame, cache.last_frame + 1))
        assert not later or cache.multi.birth(holder)[0] < cache.start_frame
        other = default.track(holder, from_frame=cache.start_frame, max_steps=cache.steps, target_id=target)
        differs |= not np.array_equal(other.xy, want.xy)
    assert differs, "the setting must change the tracks for the check to mean something"


def test_the_multi_tracker_replay_of_no_perturbation_is_the_clean_track(tiny_replay) -> None:
    config, cache = _multi(tiny_replay)
    for target in cache.tracks:
        for s in (1, 4, cache.steps):
            track, run = replay_run(cache, {}, models=tiny_replay.models, config=config, target=target, s=s)
            assert_same_track(track, cache.track(target))
            assert run is not None and len(run.frames) == len(cache.multi.frames)


def test_a_multi_tracker_replay_equals_the_tracker_rerun_over_the_attacked_detections(tiny_replay) -> None:
    """The replay resumes the tracker from the attacked frame; the judge runs it from frame 1 over the
    attacked detections and follows the target's track by its id (born before the attack)."""
    config, cache = _multi(tiny_replay)
    target, s = 10, 4
    frame, _, perturbed, _ = _miss_perturbation(tiny_replay, target, s)
    dets = attacked_detections(cache, perturbed, models=tiny_replay.models, config=config)
    assert not same_detections(dets[frame], cache.detections[frame])
    full = run_multi_tracker([dets[f] for f in cache.frames], config=config.track)
    tid = cache.multi_ids[target]
    assert cache.multi.birth(tid)[0] < frame
    want = full.track(tid, from_frame=cache.start_frame, max_steps=cache.steps, target_id=target)
    got, run = replay_run(cache, perturbed, models=tiny_replay.models, config=config, target=target, s=s)
    assert_same_track(got, want)
    clean = cache.track(target)
    assert [st.detection_key for st in got.steps] != [st.detection_key for st in clean.steps]
    assert run.frames[frame - cache.first_frame].frame == frame


def test_paper_tracks_follow_the_settings_the_cache_is_loaded_with(tiny_replay) -> None:
    """The same records loaded with another measurement noise: the clean tracks and an attacked replay
    are run_tracker's with that setting (and not the default's)."""
    config = tiny_replay.config.with_overrides(["track.sigma_r=9.0", "track.gate=3.0"])
    cache = ReplayCache.load(tiny_replay.cache.directory, config=config)
    seq = [cache.detections[f] for f in cache.frames]
    for target, xy in cache.start_points.items():
        want = run_tracker(seq, start_xy=xy, start_frame=cache.start_frame, config=config.track,
                           target_id=target)
        assert_same_track(cache.track(target), want)
        assert not np.array_equal(cache.track(target).xy, tiny_replay.cache.track(target).xy)
    target, s = 10, 4
    frame, _, perturbed, _ = _miss_perturbation(tiny_replay, target, s)
    dets = attacked_detections(cache, perturbed, models=tiny_replay.models, config=config)
    want = run_tracker([dets[f] for f in cache.frames], start_xy=cache.start_points[target],
                       start_frame=cache.start_frame, config=config.track, target_id=target)
    got = replay(cache, perturbed, models=tiny_replay.models, config=config, target=target, s=s)
    np.testing.assert_array_equal(got.xy, want.xy)
    assert [st.detection_key for st in got.steps] == [st.detection_key for st in want.steps]


def test_every_stored_record_reads_back_as_written(tiny_replay, tmp_path) -> None:
    """Each frame (the first has no homography; some have no N_lp window): the record written again
    and read back has every array, its dtype and its detections; the detections alone read the same."""
    cache = tiny_replay.cache
    kinds = set()
    for f in cache.frames:
        record = cache.record(f)
        save_record(record, tmp_path / f"{f}.npz")
        back = load_record(tmp_path / f"{f}.npz")
        assert back.frame == f and back.registration is None
        for name in ("dr_origins", "dr_windows", "dr_prob", "to_lp", "lp_windows", "lp_heatmaps"):
            a, b = getattr(back, name), getattr(record, name)
            assert np.array_equal(a, b) and a.dtype == b.dtype, (f, name)
        for name in ("xy", "area", "bbox"):
            assert np.array_equal(getattr(back.candidates, name), getattr(record.candidates, name)), name
        assert np.array_equal(back.lp.origins, record.lp.origins)
        assert len(back.lp.members) == len(record.lp.members)
        assert all(np.array_equal(a, b) for a, b in zip(back.lp.members, record.lp.members, strict=True))
        assert same_detections(back.detections, record.detections)
        assert same_detections(load_detections(tmp_path / f"{f}.npz"), cache.detections[f])
        assert back.detections.flags == record.detections.flags
        kinds.add((record.detections.cur_from_prev is None, len(record.lp.members) == 0))
    assert cache.record(cache.first_frame).detections.cur_from_prev is None  # nothing before frame 1
    assert {none for none, _ in kinds} == {True, False} and {empty for _, empty in kinds} == {True, False}


def _copy_cache(tiny_replay, tmp_path):
    where = tmp_path / "cache"
    shutil.copytree(tiny_replay.cache.directory, where)
    return where


def test_the_caches_errors_name_the_file_and_the_fix(tiny_replay, tmp_path) -> None:
    config = tiny_replay.config
    where = _copy_cache(tiny_replay, tmp_path)
    meta = json.loads((where / "meta.json").read_text())
    (where / "meta.json").write_text(json.dumps({**meta, "format": 7}))
    here = re.escape(str(where))
    with pytest.raises(ValueError, match=f"^{here} is a replay cache of format 7, this wamival reads 1; "
                                         "delete it and rerun$"):
        ReplayCache.load(where, config=config)
    (where / "meta.json").write_text(json.dumps({k: v for k, v in meta.items() if k != "steps"}))
    with pytest.raises(ValueError, match=r"meta\.json is not a replay cache's meta file "
                                         rf"\(KeyError\('steps'\)\); delete {here} and rerun$"):
        ReplayCache.load(where, config=config)
    (where / "meta.json").write_text("{")
    with pytest.raises(ValueError, match="is not a replay cache's meta file"):
        ReplayCache.load(where, config=config)
    (where / "meta.json").write_text(json.dumps(meta))
    (where / "frames" / "frame000007.npz").unlink()
    with pytest.raises(FileNotFoundError, match=r"^replay cache file .*frame000007\.npz is missing; "
                                                r"rebuild the cache \(delete its directory and rerun the "
                                                r"campaign\)$"):
        ReplayCache.load(where, config=config)
    cache = tiny_replay.cache
    span = f"{cache.first_frame}\\.\\.{cache.last_frame}"
    with pytest.raises(ValueError, match=f"^frame {cache.last_frame + 1} is not in the replay cache "
                                         f"\\(frames {span}\\); attack a step inside the track$"):
        cache.record(cache.last_frame + 1)
    with pytest.raises(ValueError, match=f"^step 0 is outside the track \\(steps 1\\.\\.{cache.steps}\\)"):
        cache.frame_of_step(0)
    assert cache.frame_of_step(cache.steps) == cache.last_frame
    with pytest.raises(ValueError, match=r"^target 99 is not in the replay cache \(targets \[10, 11\]\); "
                                         "rebuild the cache with it$"):
        cache.track(99)
    bad = {cache.start_frame: {"cnn": {}}}
    with pytest.raises(ValueError, match=rf"^perturbation of frame {cache.start_frame} names \['cnn'\]; "
                                         "use 'dr' and 'lp'$"):
        replay(cache, bad, models=tiny_replay.models, config=config, target=10, s=1)


def test_a_cache_of_a_multi_target_that_no_track_holds_is_refused(tiny_replay, tmp_path) -> None:
    where = _copy_cache(tiny_replay, tmp_path)
    meta = json.loads((where / "meta.json").read_text())
    (where / "meta.json").write_text(json.dumps({**meta, "targets": {"5": [3.0, 3.0]}}))
    config = tiny_replay.config.with_overrides(["track.tracker=multi"])
    with pytest.raises(ValueError, match=r"^target 5: no multi-target track within 10 px of its start point "
                                         f"on frame {meta['start_frame']} \\(its detections were missed\\)"):
        ReplayCache.load(where, config=config)


def test_a_cache_is_built_from_the_frames_it_needs_and_records_what_it_was_built_from(tiny_replay,
                                                                                    tmp_path) -> None:
    """A short cache (start 3, 2 steps) over the first frames of the tiny scene: the multi-target
    tracker's warm-up frames before the start are stored, nothing after the last; its meta holds the
    key, the targets and the thread count; a scene too short is refused before anything appears."""
    import torch

    scene, config, models = tiny_replay.scene, tiny_replay.config, tiny_replay.models
    truth = scene.frame(3).truth
    points = {10: truth.position_of(10)}
    key = cache_key("tiny", 3, 2)
    assert key == cache_key("tiny", 3, 2) != cache_key("tiny", 3, 3) and len(key) == 64
    cache = build_cache(scene, tmp_path / "c", config=config, models=models, start_frame=3, steps=2,
                        start_points=points, key=key, show_progress=False)
    assert (cache.first_frame, cache.last_frame, cache.start_frame, cache.steps) == (1, 4, 3, 2)
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["frames", "meta.json"]
    assert sorted(p.name for p in (tmp_path / "c" / "frames").iterdir()) == [
        f"frame{f:06d}.npz" for f in range(1, 5)]
    meta = json.loads((tmp_path / "c" / "meta.json").read_text())
    assert meta["key"] == key == cache.key and meta["torch_threads"] == torch.get_num_threads()
    assert meta["targets"] == {"10": [float(v) for v in points[10]]}
    np.testing.assert_array_equal(cache.start_points[10], points[10])
    for f in cache.frames:
        assert same_detections(cache.detections[f], tiny_replay.cache.detections[f])
    with pytest.raises(ValueError, match=r"^the scene ends before frame 15; tracks of 13 steps from frame 3 "
                                         "need frames up to 15$"):
        build_cache(scene, tmp_path / "d", config=config, models=models, start_frame=3, steps=13,
                    start_points=points, show_progress=False)
    assert not (tmp_path / "d").exists()


def test_a_records_flags_are_read_back(tiny_replay, tmp_path) -> None:
    import dataclasses

    record = tiny_replay.cache.record(tiny_replay.cache.start_frame + 1)
    flagged = dataclasses.replace(record, detections=dataclasses.replace(
        record.detections, flags=("registration_failed", "few_matches")))
    save_record(flagged, tmp_path / "r.npz")
    assert load_record(tmp_path / "r.npz").detections.flags == ("registration_failed", "few_matches")
    assert load_detections(tmp_path / "r.npz").flags == ("registration_failed", "few_matches")


@pytest.mark.parametrize("net", ["dr", "lp"])
def test_a_replayed_window_runs_on_the_configured_precision(tiny_replay, net: str) -> None:
    """With cnn.precision = bf16 the replaced window's output is the bf16 network's (which differs from
    the fp32 one on that window), the other windows keep their stored outputs."""
    from wamival.detect.pipeline import replay_detections, run_dr, run_lp
    from wamival.validate.replay import replay_frame

    config = tiny_replay.config.with_overrides(["cnn.precision=bf16"])
    cache, models = tiny_replay.cache, tiny_replay.models
    source = "direct" if net == "dr" else "regressed"
    record, index = next((r, d.candidate if net == "dr" else d.window)
                         for r in map(cache.record, cache.frames) for d in r.detections.detections
                         if d.source == source)
    windows = record.dr_windows if net == "dr" else record.lp_windows
    run = run_dr if net == "dr" else run_lp
    window = windows[index]  # the clean window: its detection's score is the network's output
    bf16, fp32 = run(models, window[None], config.cnn), run(models, window[None], tiny_replay.config.cnn)
    assert not np.array_equal(bf16, fp32)
    got = replay_frame(record, {net: {index: window}}, models=models, config=config)
    if net == "dr":
        prob = record.dr_prob.copy()
        prob[index] = bf16[0]
        want = replay_detections(record, config=config, dr_prob=prob)
    else:
        heat = record.lp_heatmaps.copy()
        heat[index] = bf16[0]
        want = replay_detections(record, config=config, lp_heatmaps=heat)
    assert same_detections(got, want)
    assert not same_detections(got, record.detections)  # the fp32 outputs would give the clean ones


def _followed(clean_run, attacked_run, target_id: int, from_frame: int, start_xy, start_frame: int,
              hold: float) -> int | None:
    """The documented identity rule, by plain loops: a track born before the attacked frame keeps its id;
    one born on or after it is the attacked run's track born on that frame from the detection with the
    same key; failing that, the track nearest the start point on the start frame (confirmed first)."""
    born = key = None
    for ft in clean_run.frames:
        for k in range(len(ft.ids)):
            if int(ft.ids[k]) == target_id and bool(ft.born[k]) and born is None:
                born = ft.frame
                key = clean_run.detections[ft.frame - clean_run.frames[0].frame].detections[
                    int(ft.detection_index[k])].key
    if born < from_frame:
        return target_id
    ft = attacked_run.frame(born)
    dets = attacked_run.detections[born - attacked_run.frames[0].frame].detections
    for k in range(len(ft.ids)):
        if bool(ft.born[k]) and dets[int(ft.detection_index[k])].key == key:
            return int(ft.ids[k])
    try:
        return _brute_force_holder(attacked_run, start_xy, start_frame, hold)
    except AssertionError:
        return None


def _miss_on_multi(tiny_replay, cache, config, attacked: int, s: int):
    """The miss attack on the detection the multi-target track of ``attacked`` took on step s."""
    from wamival.validate.adversary import Adversary, make_strategy

    frame = cache.frame_of_step(s)
    step = cache.track(attacked).steps[s - 1]
    record = cache.record(frame)
    (attack,) = make_strategy("miss").choose(record, step, config=config)
    clean = record.dr_windows[attack.index] if attack.net == "dr" else record.lp_windows[attack.index]
    window, reason = Adversary(tiny_replay.models, config, "linf", 0.1).perturb(attack, clean)
    assert reason == "ok"
    return frame, {frame: {attack.net: {attack.index: window}}}


@pytest.mark.parametrize(("target", "attacked", "s"), [(10, 10, 1), (10, 11, 1), (11, 10, 1), (10, 10, 3)])
def test_a_multi_tracker_replay_follows_the_targets_track_by_the_identity_rule(tiny_replay, target: int,
                                                                              attacked: int, s: int) -> None:
    """Both targets' multi-target tracks are born on step 1: an attack there reruns their births."""
    config, cache = _multi(tiny_replay)
    frame, perturbed = _miss_on_multi(tiny_replay, cache, config, attacked, s)
    dets = attacked_detections(cache, perturbed, models=tiny_replay.models, config=config)
    full = run_multi_tracker([dets[f] for f in cache.frames], config=config.track)
    tid = _followed(cache.multi, full, cache.multi_ids[target], frame, cache.start_points[target],
                    cache.start_frame, config.track.hold_distance_px)
    got, _ = replay_run(cache, perturbed, models=tiny_replay.models, config=config, target=target, s=s)
    if tid is None:
        assert len(got) == 0 and got.target_id == target and got.start_frame == cache.start_frame
    else:
        assert_same_track(got, full.track(tid, from_frame=cache.start_frame, max_steps=cache.steps,
                                          target_id=target))


def test_the_multi_tracker_identity_rule_is_exercised(tiny_replay) -> None:
    """The identity test above must meet a track born on or after an attacked frame (not only ids kept)."""
    config, cache = _multi(tiny_replay)
    births = [cache.multi.birth(cache.multi_ids[t])[0] for t in cache.tracks]
    assert max(births) >= cache.frame_of_step(1), births


def test_a_record_with_pickled_arrays_is_refused(tiny_replay, tmp_path) -> None:
    """Records are read without unpickling: a file holding an object array is an error, not code run."""
    record = tiny_replay.cache.record(tiny_replay.cache.start_frame)
    save_record(record, tmp_path / "r.npz")
    with np.load(tmp_path / "r.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["flags"] = np.array([{"not": "data"}], dtype=object)
    np.savez(tmp_path / "evil.npz", **arrays)
    with pytest.raises(ValueError, match="allow_pickle=False"):
        load_record(tmp_path / "evil.npz")


def test_many_n_lp_windows_keep_their_members(tiny_replay, tmp_path) -> None:
    """Four N_lp windows of 1, 2, 0 and 3 candidates read back as those groups."""
    import dataclasses

    from wamival.types import LPPlacement

    record = next(r for r in map(tiny_replay.cache.record, tiny_replay.cache.frames) if len(r.lp_windows))
    members = (np.array([0]), np.array([1, 2]), np.zeros(0, np.int64), np.array([3, 4, 5]))
    four = dataclasses.replace(
        record, lp=LPPlacement(np.repeat(record.lp.origins[:1], 4, axis=0), members),
        lp_windows=np.repeat(record.lp_windows[:1], 4, axis=0),
        lp_heatmaps=np.repeat(record.lp_heatmaps[:1], 4, axis=0))
    save_record(four, tmp_path / "r.npz")
    back = load_record(tmp_path / "r.npz")
    assert [m.tolist() for m in back.lp.members] == [[0], [1, 2], [], [3, 4, 5]]
    assert len(back.lp_windows) == 4


def test_a_cache_directory_holds_its_meta_and_its_frames_only(tiny_replay) -> None:
    import os

    assert sorted(os.listdir(tiny_replay.cache.directory)) == ["frames", "meta.json"]


def test_a_perturbation_before_the_first_attacked_step_is_refused(tiny_replay) -> None:
    cache = tiny_replay.cache
    frame = cache.frame_of_step(3)
    with pytest.raises(ValueError, match=f"^perturbation of frame {frame} lies before step 4 \\(frame "
                                         f"{frame + 1}\\); start the replay at the first attacked step$"):
        replay(cache, {frame: {"dr": {}}}, models=tiny_replay.models, config=tiny_replay.config, target=10,
               s=4)
