"""The image attack's patience: rounds that gain nothing on the best round so far, counted by hand."""

from __future__ import annotations

import pytest

from wamival.imagespace.attack import stalled_rounds


@pytest.mark.parametrize(
    "history, expected",
    [
        ([(0, 0.0)], 0),  # round 0 has nothing to gain on
        ([(0, 0.0), (0, 2.0)], 0),  # 2 px farther than the best (0 px): a gain
        ([(0, 0.0), (0, 1.0)], 1),  # exactly 1 px farther is no gain
        ([(0, 0.0), (0, 0.8), (0, 1.5)], 2),  # the best moved to 0.8 px, and 1.5 is within 1 px of it
        ([(0, 0.0), (0, 0.5), (1, 0.1)], 0),  # one more frame missed is a gain at any distance
        ([(2, 30.0), (1, 80.0)], 0),  # 50 px farther is a gain though a frame fewer is missed
        ([(2, 30.0), (1, 80.0), (2, 30.5), (2, 31.0)], 2),  # best (2, 30.0) -> (2, 30.5) -> (2, 31.0)
        ([(0, 0.0), (0, 0.2), (0, 0.4), (0, 5.0), (0, 5.1)], 1),
    ],
)
def test_stalled_rounds_counts_the_trailing_rounds_without_gain(history, expected) -> None:
    assert stalled_rounds(history) == expected
