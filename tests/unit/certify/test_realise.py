"""Undecided runs attacked for real: every violation the realiser adds is a replayed attack within budget.

The judges are independent of the realiser: the plain replay of the perturbed windows
(:func:`wamival.validate.replay.replay_run`: the CNNs on the uint8 windows, the detections, the tracker
resumed) and the track distance of :mod:`wamival.validate.distance`; for the outlook, the tracker
resumed on a frame whose only detection is the effect's.
"""

from __future__ import annotations

import numpy as np
import pytest

from wamival.certify.lift import Choice
from wamival.certify.realise import EffectAttack, Realiser
from wamival.certify.run import RunCertifier
from wamival.certify.window import WindowCertifier
from wamival.types import Detection, FrameDetections
from wamival.validate.adversary import Adversary, make_strategy
from wamival.validate.distance import track_distances
from wamival.validate.replay import replay_run, resume_target
from wamival.validate.test import run_test

E = 20.0
BUDGET = 0.1


@pytest.fixture(scope="module")
def certifier(tiny_replay) -> RunCertifier:
    t = tiny_replay
    return RunCertifier(t.cache, WindowCertifier(t.models, t.config), t.config, radii=False)


def _distance(cache, target: int, attacked) -> float:
    clean = cache.track(target)
    return track_distances(
        clean.xy, attacked.xy, same_location_px=10.0,
        original_halt_step=None if clean.halted_at is None else clean.halted_at + 1,
        attacked_halt_step=None if attacked.halted_at is None else attacked.halted_at + 1).max


def _miss_run(t, target: int, s: int, k: int):
    return run_test(t.cache, target, s, k, strategy=make_strategy("miss"),
                    adversary=Adversary(t.models, t.config, "linf", BUDGET), thresholds=(E,), distance="max")


def test_a_run_the_realiser_makes_violated_is_broken_by_its_replayed_windows(tiny_replay, certifier):
    """Target 11, Test(2, 1): the run's own miss attack stays below E, the enumeration finds a path
    above it, and the realiser's attack, replayed on its own, breaks E within the budget."""
    t = tiny_replay
    record = _miss_run(t, 11, 2, 1)
    assert not record.violated[0]
    out = certifier.certify(record)
    assert out.verdicts == ("violated",)
    notes = out.extra["certify"]["realised"]
    lift = certifier.lift(record, E)
    frames = {t.cache.frame_of_step(2)}
    found = Realiser(t.cache, t.models, t.config).realise(
        target=11, steps=range(2, 3), norm="linf", attack_budget=BUDGET,
        choices=[c for c in lift.choices if c.frame in frames], threshold=E, distance="max",
        same_location_px=10.0)
    node = found.node
    assert set(node.perturbed) <= frames
    levels = int(np.floor(255 * BUDGET + 1e-9))
    for frame, nets in node.perturbed.items():
        rec = t.cache.record(frame)
        for net, windows in nets.items():
            for i, window in windows.items():
                clean = (rec.dr_windows if net == "dr" else rec.lp_windows)[i].astype(int)
                assert window.dtype == np.uint8 and np.abs(window.astype(int) - clean).max() <= levels
    attacked, _ = replay_run(t.cache, node.perturbed, models=t.models, config=t.config, target=11, s=2)
    judged = _distance(t.cache, 11, attacked)
    assert judged > E
    assert judged == pytest.approx(notes["distance"], abs=1e-9)


def test_a_path_no_attack_realises_leaves_the_run_unknown(tiny_replay, certifier):
    """Target 11, Test(5, 1): the enumeration's worst path exceeds E, no attack found reaches it; the
    run stays unknown (an unreplayed path is never a violation)."""
    t = tiny_replay
    record = _miss_run(t, 11, 5, 1)
    out = certifier.certify(record)
    notes = out.extra["certify"]
    assert notes["bound"] > E and "exceeds E" in notes["reason"]
    assert notes["realised"]["distance"] <= E
    assert out.verdicts == ("unknown",)


def test_the_outlook_is_the_tracker_resumed_on_that_detection(tiny_replay):
    """The outlook of a detection equals the largest distance of the tracker resumed with that frame's
    detections replaced by that one detection alone (it lies inside the gate, so it is taken)."""
    t = tiny_replay
    cache, target, frame = t.cache, 11, t.cache.frame_of_step(4)
    clean = cache.track(target)
    step = next(st for st in clean.steps if st.frame == frame)
    attack = EffectAttack(cache, target)
    rng = np.random.default_rng(3)
    for _ in range(4):
        z = step.predicted_mean[:2] + rng.normal(0.0, 4.0, 2)
        dets = dict(cache.detections)
        fd = dets[frame]
        dets[frame] = FrameDetections(frame, (Detection(float(z[0]), float(z[1]), 1.0, "direct", 0),),
                                      fd.cur_from_prev, fd.flags)
        attacked, _ = resume_target(cache, target, dets, from_frame=frame, config=t.config)
        taken = next(st for st in attacked.steps if st.frame == frame)
        assert not taken.coasted
        judged = max(float(np.hypot(*(a.mean[:2] - c.mean[:2])))
                     for a, c in zip(attacked.steps, clean.steps, strict=False) if c.frame >= frame)
        assert attack.outlook(step, z, config=t.config) == pytest.approx(judged, abs=1e-9)
    # a path that coasts on the next frame: the outlook resumes with no detection there
    later = frame + 1
    path = EffectAttack(cache, target, {later: Choice(later, "coast")})
    z = step.predicted_mean[:2] + 1.5
    dets = dict(cache.detections)
    fd = dets[frame]
    dets[frame] = FrameDetections(frame, (Detection(float(z[0]), float(z[1]), 1.0, "direct", 0),),
                                  fd.cur_from_prev, fd.flags)
    dets[later] = FrameDetections(later, (), dets[later].cur_from_prev, dets[later].flags)
    attacked, _ = resume_target(cache, target, dets, from_frame=frame, config=t.config)
    assert next(st for st in attacked.steps if st.frame == later).coasted
    judged = max(float(np.hypot(*(a.mean[:2] - c.mean[:2])))
                 for a, c in zip(attacked.steps, clean.steps, strict=False) if c.frame >= frame)
    assert path.outlook(step, z, config=t.config) == pytest.approx(judged, abs=1e-9)
    assert judged != pytest.approx(attack.outlook(step, z, config=t.config), abs=1e-6)


def test_a_coast_effect_suppresses_every_detection_inside_the_gate(tiny_replay):
    """The attacks of a ``coast`` make the tracker coast on the frame when each is met (the replay of
    the perturbed windows is the judge)."""
    t = tiny_replay
    cache, target = t.cache, 10
    frame = cache.frame_of_step(4)
    step = next(st for st in cache.track(target).steps if st.frame == frame)
    assert not step.coasted
    from wamival.certify.realise import Effect
    from wamival.validate.replay import replay_frame

    record = cache.record(frame)
    attacks = EffectAttack.attacks(record, step, Effect("coast"), config=t.config)
    assert attacks
    adversary = Adversary(t.models, t.config, "linf", BUDGET)
    windows: dict = {}
    for a in attacks:
        source = record.dr_windows if a.net == "dr" else record.lp_windows
        w, reason = adversary.perturb(a, source[a.index])
        assert w is not None, reason
        windows.setdefault(a.net, {})[a.index] = w
    dets = dict(cache.detections)
    dets[frame] = replay_frame(record, windows, models=t.models, config=t.config)
    attacked, _ = resume_target(cache, target, dets, from_frame=frame, config=t.config)
    assert next(st for st in attacked.steps if st.frame == frame).coasted
