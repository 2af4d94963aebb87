"""The image-space schedule evaluator over a stand-in attack: one attack per schedule, actions whose
frame the attack left unchanged dropped, and the search methods run over it unchanged."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from wamival.config import Config
from wamival.imagespace import attack as attack_module
from wamival.imagespace.attack import ImageAttack
from wamival.imagespace.search import ImageScheduleEvaluator
from wamival.imagespace.threat import ImageThreat
from wamival.search.methods import run_search
from wamival.search.schedule import Action


class _Track:
    def __init__(self, xy: np.ndarray) -> None:
        self.xy, self.halted_at, self.start_xy = xy, None, xy[0]

    def __len__(self) -> int:
        return len(self.xy)


START, STEPS = 6, 8
CLEAN = _Track(np.zeros((STEPS, 2)))


def _cache():
    return SimpleNamespace(track=lambda target: CLEAN, frame_of_step=lambda step: START + step - 1,
                           last_frame=START + STEPS - 1, start_frame=START)


@pytest.fixture
def attacks(monkeypatch: pytest.MonkeyPatch) -> list:
    """Stand-in image attack: frames 9 and 11 cannot be changed; each changed frame moves the track
    10 px from its step on, so the distance of a schedule is 10 px per changed frame."""
    calls: list = []

    def fake_attack(cache, scene, target, frames, *, strategy, **kw):
        calls.append((tuple(frames), dict(strategy)))
        changed = [f for f in frames if f not in (9, 11)]
        xy = np.zeros((STEPS, 2))
        for f in changed:
            xy[f - START:, 0] += 10.0
        return ImageAttack({f: np.zeros((2, 2), np.uint8) for f in changed},
                           {f: np.full((2, 2), 3.0) for f in changed}, {f: (0, 0, 2, 2) for f in changed},
                           {}, _Track(xy), [], [])

    monkeypatch.setattr(attack_module, "image_attack", fake_attack)
    monkeypatch.setattr(attack_module, "warm_start", lambda *a, **k: None)
    return calls


def _evaluator() -> ImageScheduleEvaluator:
    return ImageScheduleEvaluator.build(_cache(), None, 7, {"miss": "miss"}, models=None, config=Config(),
                                        threat=ImageThreat(), norm="linf", budget=25.0, distance="max",
                                        same_location_px=10.0)


def test_each_schedule_is_one_attack_of_its_frames_together(attacks: list) -> None:
    ev = _evaluator()
    node = ev.evaluate([Action(5, "miss"), Action(2, "miss")])
    assert attacks == [((7, 10), {7: "miss", 10: "miss"})]
    assert node.steps == (2, 5) and node.value == 20.0
    assert [(w.frame, w.net, w.linf) for w in node.windows] == [(7, "image", 3 / 255), (10, "image", 3 / 255)]
    assert ev.evaluate([Action(2, "miss"), Action(5, "miss")]) is node and len(attacks) == 1  # memoised
    assert ev.perturbations.searches == 1 and ev.evaluate([]) is ev.root() and ev.root().value == 0.0


def test_an_action_on_a_frame_left_unchanged_is_no_attack(attacks: list) -> None:
    ev = _evaluator()
    one = ev.evaluate([Action(2, "miss")])
    assert ev.extend(one, Action(4, "miss")) is None  # step 4 is frame 9: unchanged
    both = ev.evaluate([Action(2, "miss"), Action(4, "miss")])
    assert both.steps == (2,) and both.value == 10.0
    with pytest.raises(ValueError, match="not after the schedule's last step"):
        ev.extend(one, Action(1, "miss"))
    with pytest.raises(ValueError, match="unknown strategy 'decoy'"):
        ev.evaluate([Action(3, "decoy")])


def test_greedy_search_finds_the_fewest_frames_over_the_image_evaluator(attacks: list) -> None:
    ev = _evaluator()
    result = run_search(ev, tuple(range(2, 8)), ("miss",), method="greedy", max_frames=3, threshold=15.0)
    # one changed frame moves the track 10 px (<= E), two 20 px: the fewest frames above E is 2
    assert result.min_frames == 2 and result.best.value == 20.0
    assert not {9, 11} & {w.frame for w in result.best.windows}


def test_budget_is_checked_as_an_image_budget() -> None:
    with pytest.raises(ValueError, match=r"--epsilon = 300 with threat = \"image\""):
        ImageScheduleEvaluator.build(_cache(), None, 7, {"miss": "miss"}, models=None, config=Config(),
                                     threat=ImageThreat(), norm="linf", budget=300.0, distance="max",
                                     same_location_px=10.0)
