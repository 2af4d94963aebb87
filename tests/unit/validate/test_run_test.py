"""Test(s, k) over the replay cache: records, budgets, strategies and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from wamival.validate.adversary import Adversary, Shift, engine_for, make_strategy
from wamival.validate.test import run_test


def _run(tiny_replay, target=10, s=3, k=2, *, strategy="miss", norm="linf", attack_budget=0.1,
         thresholds=(1.0, 1000.0), **adversary):
    attack = Adversary(tiny_replay.models, tiny_replay.config, norm, attack_budget, **adversary)
    return run_test(tiny_replay.cache, target, s, k, strategy=make_strategy(strategy), adversary=attack,
                    thresholds=thresholds, distance="max")


def test_miss_attacks_k_steps_within_the_budget(tiny_replay) -> None:
    r = _run(tiny_replay, s=3, k=3)
    assert r.ok and r.key.s == 3 and r.key.k == 3
    assert r.extra["start_frame"] == tiny_replay.cache.start_frame
    assert [f["step"] for f in r.extra["frames"]] == [3, 4, 5]
    assert 1 <= r.n_perturbed <= 3
    assert 0 < r.linf <= 0.1 + 1e-12
    assert r.coverage is not None and 0 < r.coverage <= 1
    clean = tiny_replay.cache.track(10)
    assert np.array_equal(r.original, clean.xy)
    assert np.array_equal(r.attacked[:2], clean.xy[:2])  # the steps before s are the clean ones
    assert r.violated == (r.distances.max > 1.0, r.distances.max > 1000.0)


@pytest.mark.parametrize(("strategy", "norm", "epsilon"), [("decoy", "linf", 0.1), ("shift", "linf", 0.1),
                                                           ("miss", "l2", 2.0), ("miss", "l0", 0.02)])
def test_every_strategy_and_norm_gives_a_record(tiny_replay, strategy, norm, epsilon) -> None:
    r = _run(tiny_replay, target=11, s=2, k=2, strategy=strategy, norm=norm, attack_budget=epsilon)
    assert r.ok and r.distances.steps == tiny_replay.cache.steps
    if r.n_perturbed:
        assert getattr(r, norm) <= epsilon + 1e-9


def test_bad_input(tiny_replay) -> None:
    with pytest.raises(ValueError, match="lower s or k"):
        _run(tiny_replay, s=8, k=3)
    with pytest.raises(ValueError, match="attack budget must be > 0"):
        _run(tiny_replay, attack_budget=-0.1)
    with pytest.raises(ValueError, match="fraction of a window"):
        Adversary(tiny_replay.models, tiny_replay.config, "l0", 2.0)
    with pytest.raises(ValueError, match="does not search under"):
        engine_for("l2", "lp")
    with pytest.raises(ValueError, match="coverage criterion"):
        Adversary(tiny_replay.models, tiny_replay.config, "linf", 0.1, criterion="kmnc")


def _step_with(track, prefix: str) -> int:
    return next(i + 1 for i, st in enumerate(track.steps)
                if i >= 1 and st.detection_key is not None and st.detection_key.startswith(prefix))


def test_decoy_turns_the_chosen_candidate_into_a_detection(tiny_replay) -> None:
    from wamival.validate.adversary import make_strategy
    from wamival.validate.replay import replay_frame

    cache, config, models = tiny_replay.cache, tiny_replay.config, tiny_replay.models
    s = _step_with(cache.track(10), "direct")
    record = cache.record(cache.frame_of_step(s))
    (attack,) = make_strategy("decoy").choose(record, cache.track(10).steps[s - 1], config=config)
    assert attack.net == "dr" and record.dr_prob[attack.index] < config.refine.dr_threshold
    window, reason = Adversary(models, config, "linf", 0.1).perturb(attack, record.dr_windows[attack.index])
    assert reason == "ok"
    dets = replay_frame(record, {"dr": {attack.index: window}}, models=models, config=config)
    assert attack.index in {d.candidate for d in dets.detections}
    assert attack.index not in {d.candidate for d in record.detections.detections}


def test_shift_moves_the_regressed_peak(tiny_replay) -> None:
    from wamival.validate.adversary import make_strategy
    from wamival.validate.replay import replay_frame

    cache, config, models = tiny_replay.cache, tiny_replay.config, tiny_replay.models
    track = cache.track(11)
    s = _step_with(track, "lp")
    step = track.steps[s - 1]
    record = cache.record(cache.frame_of_step(s))
    (attack,) = make_strategy("shift").choose(record, step, config=config)
    assert attack.net == "lp" and attack.goal == "peak-move"
    window, reason = Adversary(models, config, "linf", 0.1).perturb(attack, record.lp_windows[attack.index])
    assert reason == "ok"
    old = record.detections.detections[step.detection_index]
    dets = replay_frame(record, {"lp": {attack.index: window}}, models=models, config=config)
    from_window = [d for d in dets.detections if d.source == "regressed" and d.window == attack.index]
    assert all(d.peak != old.peak for d in from_window)
    g = config.cnn.lp_output
    assert any(d.peak == attack.new_cell for d in from_window)
    assert divmod(attack.new_cell, g) != divmod(old.peak, g)


def test_the_record_names_the_strategy_and_the_adversarys_setting(tiny_replay) -> None:
    attack = Adversary(tiny_replay.models, tiny_replay.config, "l2", 2.0)
    r = run_test(tiny_replay.cache, 11, 2, 1, strategy=Shift(shift_cells=3), adversary=attack,
                 thresholds=(5.0,), distance="mean", same_location_px=3.0)
    assert (r.key.strategy, r.key.norm, r.key.attack_budget) == ("shift", "l2", 2.0)
    assert r.distance == "mean" and r.distances.same_location_px == 3.0
    assert r.extra["engine"] == "gradient" and r.extra["criterion"] == "nc"


def test_the_adversary_takes_the_settings_it_is_not_given_from_the_configuration(tiny_replay) -> None:
    config = tiny_replay.config.with_overrides(
        ["validate.norm=l2", "validate.attack_budget=2.0", "validate.criterion=ss", "adversary.steps=7",
         "adversary.time_limit_s=3", "adversary.margin=0.5", "adversary.seed=4"])
    a = Adversary(tiny_replay.models, config)
    assert (a.norm, a.attack_budget, a.engine, a.criterion) == ("l2", 2.0, "auto", "ss")
    assert (a.steps, a.time_limit, a.margin, a.seed, a.engine_name) == (7, 3.0, 0.5, 4, "gradient")
    given = Adversary(tiny_replay.models, config, "linf", 0.05, engine="lp", steps=3)
    assert (given.norm, given.attack_budget, given.engine_name, given.steps) == ("linf", 0.05, "lp", 3)
