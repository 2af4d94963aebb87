"""The adversary's perturbed windows, judged on what the attacker writes: uint8 windows run through the CNNs.

- The re-quantised window stays within the budget epsilon_0 (L_inf: in grey levels, |delta| <=
  floor(255 epsilon); L_2 in /255 units), with budgets whose level count has a fractional part >= 0.5,
  where rounding alone would step one level outside.
- A ``miss`` on a regressed detection leaves the whole 3x3 neighbourhood of the N_lp peak below
  delta_lp (a neighbouring cell must not become the new peak), checked by running N_lp on the window.
"""

from __future__ import annotations

import numpy as np
import pytest

from wamival.detect.pipeline import run_dr, run_lp
from wamival.validate.adversary import Adversary, make_strategy, perturbation_norms


def _attacks(tiny_replay, target: int, kind: str):
    """Each step (from the third) where ``target``'s associated detection came from ``kind``, in order."""
    cache, config = tiny_replay.cache, tiny_replay.config
    for i, st in enumerate(cache.track(target).steps):
        if i >= 2 and st.detection_key is not None and st.detection_key.startswith(kind):
            record = cache.record(cache.frame_of_step(i + 1))
            (attack,) = make_strategy("miss").choose(record, st, config=config)
            clean = record.dr_windows[attack.index] if attack.net == "dr" else record.lp_windows[attack.index]
            det = record.detections.detections[st.detection_index]
            yield attack, clean, det


def _attack(tiny_replay, target: int, kind: str):
    """The first step (from the third) where ``target``'s associated detection came from ``kind``."""
    for found in _attacks(tiny_replay, target, kind):
        return found
    raise AssertionError(f"target {target} has no {kind} detection to attack")


@pytest.mark.parametrize(("target", "kind"), [(10, "direct"), (11, "lp")])
@pytest.mark.parametrize(("norm", "epsilon", "steps"), [("linf", 6.6 / 255, 1), ("linf", 12.5 / 255, 50),
                                                        ("l2", 0.6, 1)])
def test_quantised_window_is_within_the_budget(tiny_replay, target: int, kind: str, norm: str,
                                               epsilon: float, steps: int) -> None:
    """One gradient step of 2.5 epsilon puts the float candidate ON the budget's boundary (every element
    at +-epsilon, where the window's range allows), the worst case for rounding to grey levels."""
    adversary = Adversary(tiny_replay.models, tiny_replay.config, norm, epsilon, steps=steps)
    # the first attackable step whose window one search within the budget breaks (a small budget may
    # not break every window; the check is on the windows the attacker would write)
    reasons = []
    for attack, clean, _ in _attacks(tiny_replay, target, kind):
        window, reason = adversary.perturb(attack, clean)
        if window is not None:
            break
        reasons.append(reason)
    assert window is not None, reasons
    assert window.dtype == np.uint8 and window.shape == clean.shape
    delta = window.astype(np.int64) - clean.astype(np.int64)
    if norm == "linf":
        assert np.abs(delta).max() <= np.floor(255 * epsilon), "one grey level past the budget"
        assert np.abs(delta).max() / 255 <= epsilon
    else:
        assert np.sqrt(np.sum((delta / 255.0) ** 2)) <= epsilon + 1e-12
    assert perturbation_norms(clean, window)[norm] <= epsilon + 1e-12
    # and the goal holds on the uint8 window itself
    if attack.net == "dr":
        assert run_dr(tiny_replay.models, window[None])[0] < tiny_replay.config.refine.dr_threshold
    else:
        heat = run_lp(tiny_replay.models, window[None])[0]
        assert heat.reshape(-1)[list(attack.cells)].max() < tiny_replay.config.refine.lp_threshold


@pytest.mark.parametrize("epsilon", [0.1, 0.05])
def test_miss_pushes_the_whole_3x3_neighbourhood_of_the_peak_below_delta_lp(tiny_replay, epsilon) -> None:
    attack, clean, det = _attack(tiny_replay, 11, "lp")
    config = tiny_replay.config
    g = config.cnn.lp_output
    r, c = divmod(det.peak, g)
    neighbourhood = [(rr, cc) for rr in range(r - 1, r + 2) for cc in range(c - 1, c + 2)
                     if 0 <= rr < g and 0 <= cc < g]
    assert len(neighbourhood) >= 4
    assert sorted(attack.cells) == sorted(rr * g + cc for rr, cc in neighbourhood)
    heat_clean = run_lp(tiny_replay.models, clean[None])[0]
    assert heat_clean[r, c] >= config.refine.lp_threshold
    window, reason = Adversary(tiny_replay.models, config, "linf", epsilon).perturb(attack, clean)
    assert window is not None, reason
    heat = run_lp(tiny_replay.models, window[None])[0]
    for rr, cc in neighbourhood:
        assert heat[rr, cc] < config.refine.lp_threshold, (rr, cc, float(heat[rr, cc]))
