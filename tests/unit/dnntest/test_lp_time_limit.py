"""HiGHS holds ``time_limit`` against an instance's run time summed over its solves; the LP engine's
models are re-solved (cutting-plane rounds, Newton steps), so each solve must get the run time so far
plus the seconds the search has left, not those seconds alone."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from wamival.dnntest.engines.lp import _LinfRowsLP, _WarmLP


def test_a_warm_resolve_gets_its_seconds_after_a_long_first_solve() -> None:
    """Real HiGHS: a re-solve with rows added finishes in the seconds it is given even after a long first
    solve on the same instance."""
    rng = np.random.default_rng(0)
    n, m = 400, 200
    a = sp.csr_matrix(rng.normal(size=(m, n + 1)))
    bounds = np.stack([-np.ones(n + 1), np.ones(n + 1)], axis=1)
    lp = _WarmLP(rng.normal(size=n + 1), bounds, a, rng.random(m), "simplex")
    assert lp.solve(60.0)[0] == "optimal"
    first = lp.h.getRunTime()
    assert first > 0.005  # the first solve took measurable time
    # a second solve with far less to do than the first, given 0.9 of the first's run time: enough, but
    # a limit of those seconds alone is already spent
    lp.add_rows(sp.csr_matrix(rng.normal(size=(20, n))), -rng.random(20))
    assert lp.solve(0.9 * first)[0] == "optimal"


class _SlowClock:
    """A HiGHS instance whose reported run time is 1,000 s ahead (as after long earlier solves); records
    each time limit it is given, minus the run time it reports."""

    def __init__(self, h) -> None:
        self._h = h
        self.limits: list[float] = []

    def getRunTime(self) -> float:  # noqa: N802 (HiGHS's name)
        return self._h.getRunTime() + 1000.0

    def setOptionValue(self, name, value):  # noqa: N802
        if name == "time_limit":
            self.limits.append(value - self.getRunTime())
            value = value - 1000.0  # what the real instance's own clock needs
        return self._h.setOptionValue(name, value)

    def __getattr__(self, name):
        return getattr(self._h, name)


def test_each_newton_step_gets_the_run_time_plus_what_is_left() -> None:
    rng = np.random.default_rng(1)
    n = 40
    x0 = rng.random(n)
    lp = _LinfRowsLP(0.0 - x0, 1.0 - x0, np.zeros(n), 1.0)
    lp.h = clock = _SlowClock(lp.h)
    lp.add_rows(sp.csr_matrix(rng.normal(size=(3, n))), -0.2 * np.ones(3))
    status, _ = lp.solve(30.0)
    assert status == "optimal" and lp.runs >= 2
    assert len(clock.limits) == lp.runs
    assert all(25.0 < left <= 30.0 for left in clock.limits)

