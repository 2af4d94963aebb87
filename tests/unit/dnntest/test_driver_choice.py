"""The driver's choice of condition, judged by a brute-force replay of its rule: each iteration draws
uniformly (seeded) among the conditions, in ``conditions()`` order, that are neither covered (by the
seeds, for single-input criteria, or by a kept test) nor tried yet."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wamival.dnntest.coverage import make_criterion
from wamival.dnntest.driver import _acts_rows, _choose_seed, generate_tests
from wamival.dnntest.engines import GradientEngine, LPEngine
from wamival.dnntest.model import ModelWrapper


class _Recording:
    """An engine that records the condition of every search and hands it to ``inner``."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.name, self.norms = inner.name, inner.norms
        self.asked: list[str] = []

    def search(self, wrapper, criterion, condition, seed_input, *, norm, epsilon):
        self.asked.append(condition.id)
        return self.inner.search(wrapper, criterion, condition, seed_input, norm=norm, epsilon=epsilon)


@pytest.mark.parametrize(
    ("criterion", "granularity", "engine", "scale", "epsilon"),
    [("nc", "neuron", GradientEngine(steps=20, seed=0), 0.5, 0.3),
     ("ss", "neuron", LPEngine(), 1.0, 0.5)],
)
def test_each_iteration_draws_among_the_open_conditions(tiny_cnn, criterion, granularity, engine, scale,
                                                        epsilon) -> None:
    wrapper = ModelWrapper(tiny_cnn, input_shape=(1, 6, 6))
    x = torch.rand(5, 1, 6, 6, generator=torch.Generator().manual_seed(4)).numpy() * scale
    crit = make_criterion(criterion, wrapper, granularity=granularity)
    engine = _Recording(engine)
    suite = generate_tests(wrapper, x, criterion=crit, engine=engine, norm="linf", epsilon=epsilon, budget=12,
                           seed=7, progress=False)
    assert len(suite.inputs) >= 2  # some draws happen after a kept test moved the coverage
    # the judge: the rule replayed with the same generator, covered sets recomputed from the kept tests
    rng = np.random.default_rng(7)
    acts = wrapper.activations(torch.from_numpy(x))
    ids = [c.id for c in crit.conditions()]
    covered = set() if crit.pairwise else crit.covered_by(acts)
    kept = {c: (suite.inputs[k], int(suite.seed_index[k])) for k, c in enumerate(suite.condition.tolist())}
    tried: set[str] = set()
    for asked in engine.asked:
        open_ids = [c for c in ids if c not in covered and c not in tried]
        expected = open_ids[int(rng.integers(len(open_ids)))]
        assert asked == expected
        tried.add(expected)
        _choose_seed(crit, crit.condition(expected), acts, rng)  # the seed draw uses the same generator
        if expected in kept:
            test, seed = kept[expected]
            tacts = wrapper.activations(torch.from_numpy(test)[None])
            ref = _acts_rows(acts, [seed])
            covered |= crit.covered_by(tacts, ref) if crit.pairwise else crit.covered_by(tacts)
    assert len(engine.asked) == suite.iterations
