"""The Q1 / Q2 answers in words: the figures of known campaigns said as the report says them."""

import numpy as np

from wamival.report.answers import q1_sentence, q2_sentence, setting_label
from wamival.validate.analysis import analyse, monotonicity
from wamival.validate.records import RunKey, RunRecord

SETTING = ("miss", "linf", 0.1)


def make_record(target, s, k, offsets):
    """A straight original track and an attacked one displaced along y by ``offsets`` (pixels)."""
    n = len(offsets)
    original = np.stack([np.arange(n, dtype=float), np.full(n, 10.0 * target)], axis=1)
    attacked = original + np.stack([np.zeros(n), np.asarray(offsets, float)], axis=1)
    return RunRecord.from_tracks(RunKey(target, s, k, "miss", "linf", 0.1), original, attacked,
                                 same_location_px=1.0, thresholds=(5.0,), distance="max")


def test_setting_label():
    assert setting_label(SETTING) == "miss linf budget 0.1"


def test_q2_names_the_largest_drop():
    records = [
        make_record(1, 9, 1, [0] * 8 + [5, 0, 0, 0]),
        make_record(1, 9, 2, [0] * 8 + [5, 20, 0, 0]),
        make_record(1, 9, 3, [0] * 8 + [5, 8, 3, 0]),  # deviates less than Test(9,2)
        make_record(2, 9, 1, [0] * 8 + [2, 0, 0, 0]),
        make_record(2, 9, 2, [0] * 8 + [2, 4, 0, 0]),
        make_record(2, 9, 3, [0] * 8 + [2, 4, 6, 0]),
    ]
    sentence = q2_sentence(monotonicity(records, setting=SETTING, distance="max"))
    assert "in 1 of 4 pairs (25 %" in sentence
    assert "target 1, Test(9,2) = 20.0 px > Test(9,3) = 8.0 px" in sentence
    assert "by more than 0.5 px" in sentence
    assert "does not always deviate more" in sentence


def test_q2_counts_ties_apart():
    records = [
        make_record(1, 5, 2, [0] * 4 + [120.0, 0, 0]),
        make_record(1, 5, 3, [0] * 4 + [119.8, 0, 0]),
        make_record(2, 5, 2, [0] * 4 + [30.0, 0, 0]),
        make_record(2, 5, 3, [0] * 4 + [29.0, 0, 0]),
    ]
    sentence = q2_sentence(monotonicity(records, setting=SETTING, distance="max"))
    assert "in 1 of 2 pairs" in sentence and "(1 pair was equal within 0.5 px and not counted" in sentence


def test_q2_tolerance_is_said_in_steps_under_count():
    records = [make_record(1, 2, 1, [0, 5, 5, 5, 0]), make_record(1, 2, 2, [0, 5, 5, 0, 0])]
    assert "by more than 0.5 steps" in q2_sentence(monotonicity(records, setting=SETTING, distance="count"))


def test_q2_without_pairs():
    m = monotonicity([make_record(1, 2, 1, [0, 5, 0])], setting=SETTING, distance="max")
    assert q2_sentence(m) == ("Q2 (miss linf budget 0.1): the grid has no pair Test(s, k), Test(s, k+1) "
                              "of the same target to compare.")


def test_q1_says_how_many_converged_and_how_fast():
    records = [
        make_record(1, 2, 1, [0, 6, 0, 0, 0]),  # converges 1 step after the attack
        make_record(2, 2, 1, [0, 3, 2, 2, 2]),  # does not converge
        make_record(1, 2, 2, [0, 6, 9, 3, 0.5]),  # converges 2 steps after
        make_record(2, 2, 2, [0, 0.5, 0.2, 0, 0]),  # never deviates
    ]
    sentence = q1_sentence(analyse(records).convergence[0])
    assert sentence.startswith("Q1 (miss linf budget 0.1): 3 of 4 attacked tracks deviated by more than 1 px")
    assert "2 (67 %" in sentence and "median of 1.5 steps" in sentence and "(at most 2)" in sentence
    assert sentence.endswith("The tracker mostly absorbs the CNN's deficits.")


def test_q1_without_deviation():
    a = analyse([make_record(1, 2, 1, [0, 0.5, 0])])
    assert "none of the 1 attacked tracks deviated" in q1_sentence(a.convergence[0])
