"""Engine contracts: distances by known answers, argument checks with their messages, the thread count
restored, seeded restarts, the L_0 budget counted in whole elements, and the surrogate loss by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from wamival.dnntest.coverage import Misclassification, NeuronCoverage
from wamival.dnntest.engines import GradientEngine, L0Engine, LPEngine, distance, surrogate_loss
from wamival.dnntest.engines.base import check_search_args, torch_threads
from wamival.dnntest.model import ModelWrapper


def test_distances_by_known_answers() -> None:
    a = np.zeros(4)
    b = np.array([3.0, -4.0, 0.0, 0.0])
    assert distance(a, b, "linf") == 4.0 and distance(a, b, "l2") == 5.0 and distance(a, b, "l0") == 2.0
    # L_0 counts elements that differ by more than 1e-7
    assert distance(a, np.array([5e-8, 2e-7, -2e-7, 0.0]), "l0") == 2.0
    assert distance(np.zeros(0), np.zeros(0), "linf") == 0.0
    with pytest.raises(ValueError, match="norm must be linf, l2 or l0, got 'l1'"):
        distance(a, b, "l1")


def test_search_argument_checks() -> None:
    check_search_args("l2", 0.5)
    with pytest.raises(ValueError, match=r"norm must be one of \('linf',\) for this engine, got 'l2'"):
        check_search_args("l2", 0.5, ("linf",))
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="epsilon must be > 0"):
            check_search_args("linf", bad)


def test_torch_threads_restores_the_count_even_on_errors() -> None:
    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), torch_threads(1):
        raise RuntimeError("inside")
    assert torch.get_num_threads() == before


@pytest.mark.parametrize(("kwargs", "match"), [({"steps": 0}, "steps and restarts must be >= 1"),
                                               ({"restarts": 0}, "steps and restarts must be >= 1"),
                                               ({"step_size": 0.0}, "step_size must be > 0")])
def test_gradient_engine_parameters(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        GradientEngine(**kwargs)


def _linear(w: list[float], b: float) -> ModelWrapper:
    net = nn.Sequential(nn.Linear(len(w), 1), nn.ReLU())
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([w]))
        net[0].bias.fill_(b)
    return ModelWrapper(net.eval(), input_shape=(len(w),))


def test_seeded_restarts_repeat_and_stay_in_the_ball() -> None:
    wrapper = _linear([1.0, 1.0, 1.0, 1.0], -2.6)
    crit = NeuronCoverage(wrapper)
    x0 = np.full(4, 0.5, np.float32)
    runs = [GradientEngine(steps=5, restarts=4, seed=9).search(wrapper, crit, crit.conditions()[0], x0,
                                                                norm="l2", epsilon=0.5) for _ in range(2)]
    assert runs[0].reason == "ok" and np.array_equal(runs[0].candidate, runs[1].candidate)
    assert np.linalg.norm(runs[0].candidate - x0) <= 0.5 + 1e-6
    # from the seed alone the L_2 ball of 0.5 reaches sum 2.0 + 0.5 * 2 = 3.0 > 2.6
    single = GradientEngine(steps=20).search(wrapper, crit, crit.conditions()[0], x0, norm="l2", epsilon=0.5)
    assert single.reason == "ok"
    assert float(np.sum(single.candidate)) > 2.6 and single.distance <= 0.5 + 1e-6


def test_step_size_is_the_step_length() -> None:
    """One sign step of 0.05 per element from 0.5 on x0 + x1 - 1.08 > 0: the first iterate past it is
    after one step (sum 1.1), at L_inf distance exactly 0.05."""
    wrapper = _linear([1.0, 1.0], -1.08)
    crit = NeuronCoverage(wrapper)
    res = GradientEngine(steps=10, step_size=0.05).search(
        wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32), norm="linf", epsilon=0.3)
    assert res.reason == "ok" and res.distance == pytest.approx(0.05, abs=1e-6)
    np.testing.assert_allclose(res.candidate, [0.55, 0.55], atol=1e-6)


@pytest.mark.parametrize(("budget", "found"), [(2.0, False), (2.9, False), (3.0, True)])
def test_l0_budget_is_whole_elements(budget: float, found: bool) -> None:
    """x0 = 0 on 5 elements, unit = sum(x) - 2.5: each changed element goes to 1, so 3 are needed."""
    wrapper = _linear([1.0] * 5, -2.5)
    crit = NeuronCoverage(wrapper)
    res = L0Engine().search(wrapper, crit, crit.conditions()[0], np.zeros(5, np.float32), norm="l0",
                            epsilon=budget)
    assert (res.candidate is not None) == found
    if found:
        assert res.distance == 3.0 and sorted(res.candidate.tolist()) == [0, 0, 1, 1, 1]
    else:
        assert "not covered" in res.reason


def test_l0_parameters() -> None:
    with pytest.raises(ValueError, match="per_round must be >= 1"):
        L0Engine(per_round=0)
    wrapper = _linear([1.0, 1.0], -0.5)
    crit = NeuronCoverage(wrapper)
    with pytest.raises(ValueError, match="under l0, epsilon is a number of input elements and must be >= 1"):
        L0Engine().search(wrapper, crit, crit.conditions()[0], np.zeros(2, np.float32), norm="l0",
                          epsilon=0.5)
    four = _linear([1.0] * 4, -1.5)
    crit4 = NeuronCoverage(four)
    two = L0Engine(per_round=2).search(four, crit4, crit4.conditions()[0], np.zeros(4, np.float32), norm="l0",
                                       epsilon=3.0)
    assert two.reason == "ok" and two.distance == 2.0


def test_surrogate_loss_by_hand(tiny_mlp) -> None:
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    x = torch.tensor([[0.3, -0.4], [0.9, 0.1]])
    acts = wrapper.activations(x)
    crit = NeuronCoverage(wrapper, threshold=0.2)
    cond = crit.condition("nc:0:0")
    ref = {k: v[:1] for k, v in acts.items()}
    v = acts["0"][:, 0].double()
    want = torch.relu(0.2 + 1e-3 - v)
    torch.testing.assert_close(surrogate_loss(crit, cond, acts, ref), want)
    mis = Misclassification(wrapper)
    logits = acts["4"].double()
    label = int(logits[0].argmax())
    own, other = logits[:, label], logits[:, 1 - label]
    torch.testing.assert_close(surrogate_loss(mis, mis.conditions()[0], acts, ref).double(), own - other)


def test_lp_engine_parameters() -> None:
    with pytest.raises(ValueError, match="time_limit and margin must be > 0"):
        LPEngine(time_limit=0)
    with pytest.raises(ValueError, match="exact_share must be in"):
        LPEngine(exact_share=1.5)


def test_engine_defaults() -> None:
    """50 gradient steps, seed 0, one L_0 element per round, and one step is a valid setting."""
    wrapper = _linear([1.0, 1.0], -5.0)  # unreachable from [0, 1]^2
    crit = NeuronCoverage(wrapper)
    res = GradientEngine().search(wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32),
                                  norm="linf", epsilon=0.1)
    assert res.candidate is None and "no input found in 50 gradient steps within linf 0.1" in res.reason
    assert GradientEngine(steps=1).steps == 1
    # x0 + random starts in the ball meet sum(x) > 2.45 before any gradient step, so the candidate is
    # the first random start that does: it depends on the seed, and the default seed is 0
    near = _linear([1.0, 1.0, 1.0], -2.45)
    crit3 = NeuronCoverage(near)
    x0 = np.full(3, 0.8, np.float32)

    def start(**kw):
        return GradientEngine(steps=3, restarts=4, **kw).search(near, crit3, crit3.conditions()[0], x0,
                                                                 norm="linf", epsilon=0.15)

    a, b, c = start(), start(seed=0), start(seed=1)
    assert a.reason == "ok" and np.array_equal(a.candidate, b.candidate)
    assert not np.array_equal(a.candidate, c.candidate)
    one = _linear([1.0] * 4, -0.5)
    crit4 = NeuronCoverage(one)
    res = L0Engine().search(one, crit4, crit4.conditions()[0], np.zeros(4, np.float32), norm="l0",
                            epsilon=3.0)
    assert res.reason == "ok" and res.distance == 1.0
