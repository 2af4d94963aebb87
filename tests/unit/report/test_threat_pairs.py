"""Which window and image settings the threats page sets side by side: same strategy, norm and budget."""

from __future__ import annotations

from types import SimpleNamespace

from wamival.report.threats import paired_settings


def test_settings_pair_on_strategy_norm_and_255_times_the_window_budget() -> None:
    window = SimpleNamespace(settings=[("miss", "linf", 0.1), ("decoy", "linf", 0.1), ("miss", "l2", 0.1),
                                       ("miss", "linf", 0.05)])
    image = SimpleNamespace(settings=[("miss", "linf", 25.5), ("decoy", "linf", 25.0),
                                      ("shift", "linf", 25.5), ("miss", "linf", 12.0)])
    # 255 x 0.1 = 25.5 (25.0 is within half a level), 255 x 0.05 = 12.75 is not within half a level of 12
    assert paired_settings(window, image) == [
        (("miss", "linf", 0.1), ("miss", "linf", 25.5)),
        (("decoy", "linf", 0.1), ("decoy", "linf", 25.0)),
    ]
