"""Run verdicts on the tiny replay: known answers, and the lift's bound against every outcome tried.

The judge of the lift is the real pipeline: random CNN outputs substituted on the attacked frames go
through the detector's own blob rules and peaks (``replay_detections``) and the tracker's own resume,
and the distance they reach must never exceed the bound the enumeration proved.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wamival.certify.bounds import BoundedNetwork
from wamival.certify.run import RunCertifier
from wamival.certify.window import WindowCertifier
from wamival.detect.pipeline import replay_detections
from wamival.dnntest.engines import make_engine
from wamival.types import FrameDetections
from wamival.validate.adversary import Adversary, WindowAttack, make_strategy
from wamival.validate.distance import track_distances
from wamival.validate.records import RunKey, RunRecord
from wamival.validate.replay import resume_target
from wamival.validate.test import run_test


@pytest.fixture(scope="module")
def certifier(tiny_replay) -> RunCertifier:
    t = tiny_replay
    return RunCertifier(t.cache, WindowCertifier(t.models, t.config), t.config)


def _placeholder(cache, key: RunKey, thresholds=(20.0,)) -> RunRecord:
    xy = cache.track(key.target).xy
    return RunRecord.from_tracks(key, xy, xy, same_location_px=10.0, thresholds=thresholds, distance="max")


@pytest.mark.parametrize("target", [10, 11])
def test_below_one_grey_level_no_attack_changes_anything_and_every_run_is_certified(tiny_replay, certifier,
                                                                                    target):
    t = tiny_replay
    record = run_test(t.cache, target, 3, 2, strategy=make_strategy("miss"),
                      adversary=Adversary(t.models, t.config, "linf", 0.003), thresholds=(0.5, 20.0),
                      distance="max")
    assert record.distances.max == 0.0  # 0.003 * 255 < 1: no uint8 window differs
    out = certifier.certify(record)
    assert out.verdicts == ("certified", "certified")
    assert out.extra["certify"]["bound"] == pytest.approx(0.0, abs=1e-3)  # float slack only


def _random_outcome(record, rng: np.random.Generator, config) -> object:
    """Any N_dr decisions and any heat maps: what an unbounded attacker of the frame's windows makes."""
    dr = rng.choice([0.0, 1.0], size=len(record.dr_prob), p=[0.4, 0.6]).astype(np.float32)
    heat = rng.uniform(0.0, 0.2, record.lp_heatmaps.shape).astype(np.float32)
    g = heat.shape[1]
    for w in range(len(heat)):
        for _ in range(rng.integers(0, 4)):
            heat[w, rng.integers(0, g), rng.integers(0, g)] = rng.uniform(0.4, 1.0)
    return replay_detections(record, config=config, dr_prob=dr, lp_heatmaps=heat)


@pytest.mark.parametrize(("target", "s", "k"), [(10, 3, 1), (10, 4, 2), (11, 3, 1), (11, 5, 2)])
def test_the_enumerated_bound_contains_every_outcome_of_an_unbounded_attacker(tiny_replay, certifier,
                                                                             target, s, k):
    t = tiny_replay
    cache = t.cache
    key = RunKey(target, s, k, "miss", "l0", 0.5)  # L_0: no window bounded, every effect possible
    result = certifier.lift(_placeholder(cache, key), np.inf)
    assert result.reason == "" and result.paths >= 1
    clean = cache.track(target)
    rng = np.random.default_rng(target * 100 + s * 10 + k)
    first = cache.frame_of_step(s)
    frames = [cache.frame_of_step(st) for st in range(s, s + k)]
    worst = 0.0
    for trial in range(60):
        dets = dict(cache.detections)
        for f in frames:
            # trial 0: every detection of the attacked frames suppressed
            dets[f] = (_random_outcome(cache.record(f), rng, t.config) if trial else
                       FrameDetections(f, (), dets[f].cur_from_prev, dets[f].flags))
        attacked, _ = resume_target(cache, target, dets, from_frame=first, config=t.config)
        d = track_distances(clean.xy, attacked.xy, same_location_px=10.0,
                            original_halt_step=None if clean.halted_at is None else clean.halted_at + 1,
                            attacked_halt_step=None if attacked.halted_at is None else attacked.halted_at + 1)
        worst = max(worst, d.max)
        assert d.max <= result.bound + 1e-6, (trial, d.max, result.bound)
    assert worst > 0  # the outcomes tried did move the track: the check is not vacuous


def test_a_run_the_enumeration_cannot_bound_below_e_is_not_certified(tiny_replay, certifier):
    key = RunKey(11, 3, 2, "miss", "l0", 0.5)
    full = certifier.lift(_placeholder(tiny_replay.cache, key), np.inf)
    below = certifier.lift(_placeholder(tiny_replay.cache, key), full.bound / 2)
    assert not below.certified and below.bound > full.bound / 2 and "exceeds E" in below.reason


@pytest.mark.slow
def test_windows_proved_by_the_bounds_are_never_broken_by_the_engines(tiny_replay):
    """The gradient engine (several restarts) and the LP engine never meet a goal the bounds proved
    unreachable, on N_dr windows of three frames (a continuous budget of 0.026 grey levels, where
    CROWN proves about half of the shipped N_dr's windows)."""
    t = tiny_replay
    adversary = Adversary(t.models, t.config, "linf", 0.1)
    wrapper = adversary.wrapper("dr")
    bounded = BoundedNetwork(wrapper, refine_limit=128)
    spec = torch.tensor([[-1.0, 1.0]], dtype=torch.float64)
    threshold = float(np.log(t.config.refine.dr_threshold / (1 - t.config.refine.dr_threshold)))
    eps = 0.0001
    engines = [make_engine("gradient", seed=seed, steps=40) for seed in range(3)]
    engines.append(make_engine("lp", time_limit=2.0))
    proved = tried = 0
    for frame in (7, 10):
        record = t.cache.record(frame)
        for i in range(min(len(record.dr_windows), 8)):
            clean = record.dr_windows[i].astype(np.float32) / 255.0
            box = torch.from_numpy(np.clip(clean - eps, 0, 1)).double(), torch.from_numpy(
                np.clip(clean + eps, 0, 1)).double()
            low, high = bounded.bounds(*box, spec)
            kept = record.dr_prob[i] >= t.config.refine.dr_threshold
            if not (low[0] > threshold if kept else high[0] < threshold):
                continue
            proved += 1
            goal = adversary.goal(WindowAttack("dr", i, "not-vehicle" if kept else "vehicle"), clean, 0.0)
            for engine in engines:
                tried += 1
                result = engine.search(wrapper, goal, goal.conditions()[0], clean, norm="linf", epsilon=eps)
                if result.candidate is None:
                    continue
                assert np.max(np.abs(result.candidate - clean)) <= eps + 1e-6
                acts = wrapper.activations(torch.from_numpy(result.candidate[None]))
                assert not goal.satisfied(goal.conditions()[0], acts)[0]
    assert proved >= 5 and tried >= 20


def test_each_threshold_gets_its_own_verdict(tiny_replay, certifier):
    key = RunKey(11, 3, 2, "miss", "l0", 0.5)
    full = certifier.lift(_placeholder(tiny_replay.cache, key), np.inf)
    record = _placeholder(tiny_replay.cache, key, thresholds=(full.bound / 2, 2 * full.bound))
    assert certifier.certify(record).verdicts == ("unknown", "certified")


def test_a_user_pair_the_bounds_do_not_cover_is_certified_with_every_window_unbounded(tiny_replay):
    from torch import nn

    from wamival.detect.models import DetectorModels

    t = tiny_replay
    torch.manual_seed(0)
    gelu_dr = nn.Sequential(nn.Conv2d(4, 2, 3), nn.GELU(), nn.Flatten(), nn.Linear(2 * 19 * 19, 2)).eval()
    models = DetectorModels(gelu_dr, t.models.lp, {})
    certifier = RunCertifier(t.cache, WindowCertifier(models, t.config), t.config)
    key = RunKey(10, 3, 1, "miss", "linf", 0.1)
    out = certifier.certify(_placeholder(t.cache, key, thresholds=(1e6,)))
    assert "GELU" in out.extra["certify"]["unbounded_networks"]
    assert out.verdicts == ("certified",)  # E = 1e6 px: no path of a 9-step track gets that far
    unbounded = RunCertifier(t.cache, WindowCertifier(t.models, t.config), t.config)
    same = unbounded.lift(_placeholder(t.cache, RunKey(10, 3, 1, "miss", "l0", 0.5)), np.inf)
    assert out.extra["certify"]["bound"] == pytest.approx(same.bound)  # exactly the L_0 enumeration
