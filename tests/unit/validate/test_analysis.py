import math

import numpy as np
import pytest
from scipy import stats

from wamival.validate.analysis import (
    analyse,
    binomial_interval,
    convergence_case,
    heat_map,
    monotonicity,
)
from wamival.validate.records import RunKey, RunRecord

SETTING = ("miss", "linf", 0.1)


def make_record(target, s, k, offsets, *, strategy="miss", coverage=None, thresholds=(5.0,)):
    """A straight original track and an attacked one displaced along y by ``offsets`` (pixels)."""
    n = len(offsets)
    original = np.stack([np.arange(n, dtype=float), np.full(n, 10.0 * target)], axis=1)
    attacked = original + np.stack([np.zeros(n), np.asarray(offsets, float)], axis=1)
    return RunRecord.from_tracks(RunKey(target, s, k, strategy, "linf", 0.1), original, attacked,
                                 same_location_px=1.0, thresholds=thresholds, distance="max",
                                 coverage=coverage)


@pytest.mark.parametrize("method, scipy_method", [("wilson", "wilson"), ("clopper-pearson", "exact")])
@pytest.mark.parametrize("k, n", [(0, 10), (3, 10), (10, 10), (1, 1), (17, 64), (250, 1000)])
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_binomial_interval_agrees_with_scipy(method, scipy_method, k, n, confidence):
    ref = stats.binomtest(k, n).proportion_ci(confidence_level=confidence, method=scipy_method)
    low, high = binomial_interval(k, n, confidence=confidence, method=method)
    assert low == pytest.approx(ref.low, abs=1e-10)
    assert high == pytest.approx(ref.high, abs=1e-10)


def test_binomial_interval_bad_input():
    with pytest.raises(ValueError, match="trials >= 1"):
        binomial_interval(0, 0)
    with pytest.raises(ValueError, match="successes <= trials"):
        binomial_interval(5, 4)
    with pytest.raises(ValueError, match="interval method"):
        binomial_interval(1, 4, method="jeffreys")


def test_heat_map_means_over_targets():
    records = [
        make_record(1, 2, 1, [0, 0, 2, 0, 0]),  # max 2
        make_record(2, 2, 1, [0, 0, 4, 0, 0]),  # max 4
        make_record(1, 3, 1, [0, 0, 0, 6, 0]),
        make_record(1, 2, 2, [0, 0, 1, 9, 0]),
        RunRecord.failure(RunKey(2, 3, 1, "miss", "linf", 0.1), "ValueError: x"),
        make_record(1, 2, 1, [0, 0, 50, 0, 0], strategy="decoy"),  # other setting
    ]
    hm = heat_map(records, setting=SETTING, distance="max")
    assert hm.starts == (2, 3) and hm.lengths == (1, 2)
    np.testing.assert_array_equal(hm.mean, [[3.0, 6.0], [9.0, np.nan]])
    np.testing.assert_array_equal(hm.count, [[2, 1], [1, 0]])
    hm_sum = heat_map(records, setting=SETTING, distance="sum")
    assert hm_sum.mean[1, 0] == 10.0
    with pytest.raises(ValueError, match="unknown track distance"):
        heat_map(records, setting=SETTING, distance="median")


def test_convergence_known_answers():
    # attack on steps 3-4; after it the distance is 3, 0.5, 0: converged at step 6, 2 steps after the attack
    c = convergence_case(make_record(1, 3, 2, [0, 0, 5, 8, 3, 0.5, 0]))
    assert c.deviated and c.judged and c.converged
    assert (c.convergence_step, c.steps_to_converge, c.last, c.max) == (6, 2, 0.0, 8.0)
    # a dip below epsilon that does not last does not count
    c = convergence_case(make_record(1, 2, 1, [0, 4, 0.5, 3, 0.5, 0.2]))
    assert (c.convergence_step, c.steps_to_converge) == (5, 3)
    # back within epsilon right after the attack
    c = convergence_case(make_record(1, 2, 1, [0, 7, 1.0, 0.0]))
    assert (c.convergence_step, c.steps_to_converge) == (3, 1)
    # still away at the last step
    c = convergence_case(make_record(1, 2, 1, [0, 4, 4, 2]))
    assert c.deviated and c.judged and not c.converged and c.convergence_step is None
    assert c.last_over_max == 0.5
    # never deviated
    c = convergence_case(make_record(1, 2, 1, [0, 1.0, 0.5]))
    assert not c.deviated and c.converged and c.max == 1.0
    # attacked up to the last step: nothing left to judge
    c = convergence_case(make_record(1, 2, 2, [0, 5, 5]))
    assert c.deviated and not c.judged and not c.converged


def test_convergence_of_a_failed_run_is_refused():
    with pytest.raises(ValueError, match="failed"):
        convergence_case(RunRecord.failure(RunKey(1, 2, 1, "miss", "linf", 0.1), "boom"))


def test_monotonicity_finds_test_9_2_above_test_9_3():
    records = [
        make_record(1, 9, 1, [0] * 8 + [5, 0, 0, 0]),
        make_record(1, 9, 2, [0] * 8 + [5, 20, 0, 0]),
        make_record(1, 9, 3, [0] * 8 + [5, 8, 3, 0]),  # deviates less than Test(9,2)
        make_record(2, 9, 1, [0] * 8 + [2, 0, 0, 0]),
        make_record(2, 9, 2, [0] * 8 + [2, 4, 0, 0]),
        make_record(2, 9, 3, [0] * 8 + [2, 4, 6, 0]),
    ]
    m = monotonicity(records, setting=SETTING, distance="max")
    assert (m.pairs, m.less) == (4, 1)
    (case,) = m.cases
    assert (case.target, case.s, case.k, case.value_k, case.value_k_plus_1) == (1, 9, 2, 20.0, 8.0)
    # grid means: k=1: 3.5, k=2: 12, k=3: 7 -> one decreasing pair of two
    assert m.grid_pairs == 2
    assert m.grid_less == ((9, 2, 12.0, 7.0),)
    ref = stats.binomtest(1, 4).proportion_ci(confidence_level=0.95, method="wilson")
    assert (m.low, m.high) == pytest.approx((ref.low, ref.high))


def test_monotonicity_does_not_count_drops_within_the_tolerance():
    # target 1: max 120.0 then 119.8 (a 0.2 px drop: a tie); target 2: 30.0 then 29.0 (a real 1 px drop)
    records = [
        make_record(1, 5, 2, [0] * 4 + [120.0, 0, 0]),
        make_record(1, 5, 3, [0] * 4 + [119.8, 0, 0]),
        make_record(2, 5, 2, [0] * 4 + [30.0, 0, 0]),
        make_record(2, 5, 3, [0] * 4 + [29.0, 0, 0]),
    ]
    m = monotonicity(records, setting=SETTING, distance="max")
    assert m.tolerance == 0.5
    assert (m.pairs, m.less, m.ties) == (2, 1, 1)
    assert [(c.target, c.value_k, c.value_k_plus_1) for c in m.cases] == [(2, 30.0, 29.0)]
    # grid means: 75.0 -> 74.4, a 0.6 px drop, above the tolerance
    assert m.grid_less == ((5, 2, 75.0, pytest.approx(74.4)),)
    # without a tolerance every strict decrease counts; with 1 px neither the pairs nor the means do
    strict = monotonicity(records, setting=SETTING, distance="max", tolerance=0.0)
    assert (strict.less, strict.ties) == (2, 0)
    loose = monotonicity(records, setting=SETTING, distance="max", tolerance=1.0)
    assert (loose.less, loose.ties, loose.grid_less) == (0, 2, ())
    assert analyse(records, q2_tolerance=0.0).monotonicity[0].less == 2
    for bad in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="Q2 tolerance"):
            monotonicity(records, setting=SETTING, distance="max", tolerance=bad)


def test_q2_tolerance_is_in_steps_under_count():
    # count: steps farther than 1 px; 3 then 2 steps is a whole-step decrease and counts
    records = [make_record(1, 2, 1, [0, 5, 5, 5, 0]), make_record(1, 2, 2, [0, 5, 5, 0, 0])]
    m = monotonicity(records, setting=SETTING, distance="count")
    assert (m.pairs, m.less) == (1, 1)


def test_analyse_end_to_end():
    records = [
        make_record(1, 2, 1, [0, 6, 0, 0, 0], coverage=0.2),  # max 6 > E=5, converges
        make_record(2, 2, 1, [0, 3, 2, 2, 2], coverage=0.4),  # max 3, does not converge
        make_record(1, 2, 2, [0, 6, 9, 3, 0.5], coverage=0.6),  # max 9 > E, converges at step 5
        make_record(2, 2, 2, [0, 0.5, 0.2, 0, 0]),  # never deviates
        RunRecord.failure(RunKey(3, 2, 1, "miss", "linf", 0.1), "RuntimeError: no window"),
    ]
    a = analyse(records)
    assert (a.runs, a.failed, a.targets, a.settings) == (5, 1, (1, 2, 3), (SETTING,))
    assert a.distance == "max" and a.thresholds == (5.0,)
    (v,) = a.violations
    assert (v.violated, v.cases, v.fraction) == (2, 4, 0.5)
    ref = stats.binomtest(2, 4).proportion_ci(confidence_level=0.95, method="wilson")
    assert (v.low, v.high) == pytest.approx((ref.low, ref.high))
    (q1,) = a.convergence
    assert (q1.runs, q1.deviated, q1.judged, q1.converged) == (4, 3, 3, 2)
    assert q1.median_steps == 1.5 and q1.max_steps == 2
    assert q1.mean_last_over_max == pytest.approx((0 + 2 / 3 + 0.5 / 9) / 3)
    (cov,) = a.coverage
    assert (cov.runs, cov.minimum, cov.maximum) == (3, 0.2, 0.6) and cov.mean == pytest.approx(0.4)
    assert a.failures == ((RunKey(3, 2, 1, "miss", "linf", 0.1), "RuntimeError: no window"),)
    assert len(a.heat_maps) == 4
    other = analyse(records, distance="count", thresholds=[0.5, 2.5], method="clopper-pearson")
    assert [(v.threshold, v.violated) for v in other.violations] == [(0.5, 3), (2.5, 2)]  # counts 1, 4, 3, 0
    assert not math.isnan(other.violations[0].low)
