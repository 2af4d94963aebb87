"""The LP engine's deterministic limit (``max_solves``): LP solves per search, independent of the clock."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wamival.dnntest.coverage import NeuronCoverage, make_criterion
from wamival.dnntest.driver import run_dnntest
from wamival.dnntest.engines import LPEngine, make_engine
from wamival.dnntest.model import ModelWrapper


def _searches(engine: LPEngine, wrapper: ModelWrapper, crit, x: np.ndarray, n: int):
    out = []
    for cond in crit.conditions()[:n]:
        before = len(engine.solve_times)
        res = engine.search(wrapper, crit, cond, x, norm="linf", epsilon=0.3)
        out.append((res, len(engine.solve_times) - before))
    return out


@pytest.mark.parametrize("max_solves", [1, 2])
def test_no_search_solves_more_lps_than_its_limit(tiny_cnn, max_solves: int) -> None:
    wrapper = ModelWrapper(tiny_cnn, input_shape=(1, 6, 6))
    crit = NeuronCoverage(wrapper, threshold=0.1)
    x = torch.rand(1, 6, 6, generator=torch.Generator().manual_seed(3)).numpy() * 0.2
    engine = LPEngine(time_limit=600.0, max_solves=max_solves)
    results = _searches(engine, wrapper, crit, x, 12)
    assert all(n <= max_solves for _, n in results)
    assert any(n == max_solves for _, n in results), "the limit should bind on some search"
    for res, n in results:
        if res.candidate is None and n == max_solves and "limit" in res.reason:
            assert f"LP-solve limit of {max_solves}" in res.reason


def test_results_under_the_solve_limit_do_not_depend_on_the_clock(tiny_cnn) -> None:
    """With the solve limit binding first, a 60 s and a 600 s clock give the same searches."""
    wrapper = ModelWrapper(tiny_cnn, input_shape=(1, 6, 6))
    crit = NeuronCoverage(wrapper, threshold=0.1)
    x = torch.rand(1, 6, 6, generator=torch.Generator().manual_seed(3)).numpy() * 0.2
    a = _searches(LPEngine(time_limit=60.0, max_solves=4), wrapper, crit, x, 10)
    b = _searches(LPEngine(time_limit=600.0, max_solves=4), wrapper, crit, x, 10)
    for (ra, na), (rb, nb) in zip(a, b, strict=True):
        assert na == nb and ra.reason == rb.reason
        assert (ra.candidate is None) == (rb.candidate is None)
        if ra.candidate is not None:
            np.testing.assert_array_equal(ra.candidate, rb.candidate)


def test_a_one_solve_search_finds_the_analytic_answer() -> None:
    """One LP solves a single linear layer exactly: the minimal L_inf is gap / sum |w|."""
    from torch import nn

    net = nn.Sequential(nn.Linear(3, 1), nn.ReLU())
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([[0.5, -1.0, 0.25]]))
        net[0].bias.fill_(-0.4)
    wrapper = ModelWrapper(net.eval(), input_shape=(3,))
    crit = NeuronCoverage(wrapper)
    x0 = np.full(3, 0.5, np.float32)
    engine = LPEngine(max_solves=1, margin=1e-4)
    res = engine.search(wrapper, crit, crit.conditions()[0], x0, norm="linf", epsilon=0.5)
    assert res.reason == "ok" and len(engine.solve_times) == 1
    gap = 1e-4 - (0.5 * 0.5 - 0.5 + 0.25 * 0.5 - 0.4)
    assert res.distance == pytest.approx(gap / 1.75, abs=1e-6)


def test_driver_runs_with_the_solve_limit_repeat_exactly(tiny_mlp) -> None:
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    x = np.random.default_rng(2).uniform(-1, 1, (5, 2)).astype(np.float32)
    suites = [run_dnntest(wrapper, x, criterion=make_criterion("ss", wrapper, granularity="neuron"),
                          engine=make_engine("lp", time_limit=120.0, max_solves=3), norm="linf",
                          epsilon=0.3, budget=12, seed=4, progress=False) for _ in range(2)]
    np.testing.assert_array_equal(suites[0].inputs, suites[1].inputs)
    assert suites[0].not_covered == suites[1].not_covered
    assert suites[0].coverage == suites[1].coverage


@pytest.mark.parametrize("bad", [0, -3])
def test_bad_limit_is_a_clear_error(bad: int) -> None:
    with pytest.raises(ValueError, match="max_solves must be >= 1"):
        LPEngine(max_solves=bad)


def test_defaults_and_an_exact_only_search_that_cannot_succeed(tiny_mlp) -> None:
    """The documented defaults (1 s per search, no solve limit); with the exact phase only
    (``exact_share = 1``) a condition out of reach within epsilon ends as "not covered (why)" at an
    infinite distance, the way the driver records it. Unit 2 of layer 0 is -x0 - 0.5 x1 + 0.7 > 0.1 at
    the seed (0.9, 0.9) only if x moves by 0.5 or more (-0.65 now, 1.5 per unit of L_inf)."""
    engine = LPEngine()
    assert (engine.time_limit, engine.max_solves) == (1.0, None)
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = NeuronCoverage(wrapper, threshold=0.1)
    x = np.array([0.9, 0.9], np.float32)
    res = LPEngine(exact_share=1.0, time_limit=60.0).search(wrapper, crit, crit.condition("nc:0:2"), x,
                                                             norm="linf", epsilon=0.01)
    assert res.candidate is None and res.distance == float("inf")
    assert res.reason.startswith("not covered (") and res.reason.endswith(")"), res.reason
    reach = LPEngine(exact_share=1.0, time_limit=60.0).search(wrapper, crit, crit.condition("nc:0:2"), x,
                                                               norm="linf", epsilon=1.0)
    assert reach.candidate is not None and reach.distance <= 1.0
