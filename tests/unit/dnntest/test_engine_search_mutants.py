"""Engine behaviour that the full mutation run of the engines (``tools/mutation.py engines``) found
unchecked, each judged without the code under test:

- the surrogate loss against a plain-Python sum of hinge violations over the requirement bounds (the
  condition's own bounds, high sides included), per row of a batch, the best alternative taken; per
  feature map against map means of a hand forward pass;
- the gradient engine's random starts against their distributions (uniform in the L_inf box, on the
  L_2 sphere, inside the input range), its projection against the definition of the ball, its step
  length and its default step against hand arithmetic on linear units;
- the L_0 engine's choice of elements against the first-order effect worked out by hand, and its
  budget in whole elements when a round's size does not divide it;
- what every engine reports for a condition that cannot be targeted from the seed, the candidates'
  documented float32, the L_0 distance's threshold, and the LP engine's one torch thread.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch
from scipy import stats
from test_coverage_boundaries import _net as _identity_net
from test_engine_results import _cnn_values
from torch import nn

from wamival.dnntest.coverage import MCDC, Misclassification, NeuronCoverage, make_criterion
from wamival.dnntest.engines import GradientEngine, L0Engine, LPEngine, distance, surrogate_loss
from wamival.dnntest.model import ModelWrapper

MARGIN = 1e-3  # surrogate_loss's default margin


def _linear(w: list[float], b: float, input_range: tuple[float, float] = (0.0, 1.0)) -> ModelWrapper:
    """One linear unit ``w . x + b`` followed by a ReLU (the NC condition ``nc:0:0`` is ``w . x + b > t``)."""
    net = nn.Sequential(nn.Linear(len(w), 1), nn.ReLU())
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([w]))
        net[0].bias.fill_(b)
    return ModelWrapper(net.eval(), input_shape=(len(w),), input_range=input_range)


def _mlp_values(net: nn.Sequential, x: np.ndarray) -> dict[str, np.ndarray]:
    """Pre-activations of the tiny MLP's layers "0", "2", "4" (B, n), by hand."""
    out, h = {}, x.astype(np.float64)
    for i in (0, 2, 4):
        pre = h @ net[i].weight.detach().double().numpy().T + net[i].bias.detach().double().numpy()
        out[str(i)] = pre
        h = np.maximum(pre, 0)
    return out


def _hinge_loss(options, values: dict[str, np.ndarray], weights_of=None) -> tuple[np.ndarray, set[int], bool]:
    """The documented surrogate loss by plain loops: per row, for each alternative the sum over its
    requirements' units of max(0, low + m - v) (finite low) and max(0, v - high + m) (finite high),
    then the smallest over the alternatives. Also returns which alternatives were the best for some
    row, and whether a finite high bound ever contributed (so the check is not vacuous)."""
    rows = next(iter(values.values())).shape[0]
    best = np.full(rows, np.inf)
    chosen = np.zeros(rows, int)
    high_used = False
    for a, reqs in enumerate(options):
        for b in range(rows):
            total = 0.0
            for r in reqs:
                for i, u in enumerate(r.units.tolist()):
                    v = values[r.layer][b, u]
                    if math.isfinite(r.low[i]):
                        total += max(0.0, r.low[i] + MARGIN - v)
                    if math.isfinite(r.high[i]):
                        part = max(0.0, v - r.high[i] + MARGIN)
                        high_used |= part > 0
                        total += part
            if total < best[b]:
                best[b], chosen[b] = total, a
    return best, set(chosen.tolist()), high_used


@pytest.mark.parametrize("name", ["ss", "ds", "sv", "dv"])
def test_surrogate_loss_is_the_hinge_sum_per_row_and_the_best_alternative(tiny_mlp, name: str) -> None:
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = make_criterion(name, wrapper, granularity="neuron")
    x = np.random.default_rng(3).uniform(-1, 1, (8, 2)).astype(np.float32)
    acts = wrapper.activations(torch.from_numpy(x))
    values = _mlp_values(tiny_mlp, x)
    seed = np.array([[0.3, -0.2]], np.float32)
    reference = wrapper.activations(torch.from_numpy(seed))
    refb = {k: v.expand(len(x), *v.shape[1:]) for k, v in reference.items()}
    highs = distinct_rows = 0
    alternatives_won: set[int] = set()
    for cond in crit.conditions():
        options = crit.alternatives(cond, reference)
        if isinstance(options, str):
            continue
        want, won, high_used = _hinge_loss(options, values)
        got = surrogate_loss(crit, cond, acts, refb)
        np.testing.assert_allclose(got.detach().double().numpy(), want, rtol=1e-5, atol=1e-5, err_msg=cond.id)
        highs += high_used
        distinct_rows += len(np.unique(np.round(want, 9))) > 1
        alternatives_won |= won if len(options) > 1 else set()
    assert highs and distinct_rows, "no finite high bound or no row-dependent loss: the check is vacuous"
    if name in ("sv", "dv"):  # two alternatives (the value grows or shrinks): each is the best somewhere
        assert alternatives_won == {0, 1}


def test_misclassification_loss_takes_each_reference_rows_label(tiny_mlp) -> None:
    """Row b: the logit of reference row b's label minus the best other logit of row b."""
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = Misclassification(wrapper)
    x = np.array([[0.9, -0.9], [-0.9, 0.9], [0.1, 0.2]], np.float32)
    ref_x = np.array([[0.9, -0.9], [0.75, 0.75], [0.75, 0.75]], np.float32)
    logits, ref_logits = _mlp_values(tiny_mlp, x)["4"], _mlp_values(tiny_mlp, ref_x)["4"]
    labels = ref_logits.argmax(axis=1)
    assert len(set(labels.tolist())) == 2, "the reference rows must have different labels"
    want = logits[np.arange(3), labels] - logits[np.arange(3), 1 - labels]
    got = surrogate_loss(crit, crit.conditions()[0], wrapper.activations(torch.from_numpy(x)),
                         wrapper.activations(torch.from_numpy(ref_x)))
    np.testing.assert_allclose(got.detach().double().numpy(), want, rtol=1e-5, atol=1e-6)


def test_surrogate_loss_per_feature_map_bounds_map_means(tiny_cnn) -> None:
    """Per-map sign-sign on the tiny CNN: the requirements bound spatial means of whole maps, which a
    hand forward pass gives; per-neuron values in their place would give another loss."""
    wrapper = ModelWrapper(tiny_cnn, input_shape=(1, 6, 6))
    crit = MCDC(wrapper, "ss", granularity="feature")
    x = torch.rand(5, 1, 6, 6, generator=torch.Generator().manual_seed(2)).numpy()
    hand = _cnn_values(tiny_cnn, x)
    means = {k: v.reshape(len(x), v.shape[1], -1).mean(axis=2) if v.ndim == 4 else v for k, v in hand.items()}
    acts = wrapper.activations(torch.from_numpy(x))
    reference = {k: v[:1] for k, v in acts.items()}
    refb = {k: v.expand(len(x), *v.shape[1:]) for k, v in reference.items()}
    checked = 0
    for cond in crit.conditions():
        options = crit.alternatives(cond, reference)
        if isinstance(options, str) or any(r.weights is not None for reqs in options for r in reqs):
            continue
        want, _, _ = _hinge_loss(options, means)
        got = surrogate_loss(crit, cond, acts, refb).detach().double().numpy()
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5, err_msg=cond.id)
        checked += want.max() > 0
    assert checked >= 3


def _first_start(engine: GradientEngine, x0: np.ndarray, norm: str, eps: float,
                 input_range: tuple[float, float] = (0.0, 1.0)) -> np.ndarray:
    """The engine's first random start: on a network whose unit |x - x0|_1 > 0 holds everywhere but at
    the seed, restart 0 (the seed) misses the condition and restart 1 meets it before any step."""
    n = x0.size
    net = nn.Sequential(nn.Linear(n, 2 * n), nn.ReLU(), nn.Linear(2 * n, 1), nn.ReLU())
    with torch.no_grad():
        net[0].weight.copy_(torch.cat([torch.eye(n), -torch.eye(n)]))
        net[0].bias.copy_(torch.from_numpy(np.concatenate([-x0, x0])))
        net[2].weight.fill_(1.0)
        net[2].bias.zero_()
    wrapper = ModelWrapper(net.eval(), input_shape=(n,), input_range=input_range)
    crit = NeuronCoverage(wrapper, threshold=0.0)
    res = engine.search(wrapper, crit, crit.condition("nc:2:0"), x0, norm=norm, epsilon=eps)
    assert res.reason == "ok"
    return res.candidate.astype(np.float64)


def test_linf_random_starts_are_uniform_in_the_box() -> None:
    """Each element of a start differs from the seed by a uniform draw from [-eps, eps] (a KS test over
    50 seeds x 16 elements; the seed sits far enough inside the range that nothing is clipped)."""
    x0, eps = np.full(16, 0.5, np.float32), 0.2
    starts = [_first_start(GradientEngine(steps=1, restarts=2, seed=s), x0, "linf", eps) for s in range(50)]
    d = (np.concatenate(starts) - np.tile(x0, 50)) / eps
    assert np.all(np.abs(d) <= 1 + 1e-6)
    assert stats.kstest(d, stats.uniform(loc=-1, scale=2).cdf).pvalue > 1e-3
    assert np.mean(np.abs(d) > 0.999) < 0.01  # no mass piled up on the box's faces


def test_l2_random_starts_lie_on_the_sphere_each_on_its_own() -> None:
    """An L_2 start is the seed plus eps times a unit vector (two elements, so an unnormalised uniform
    draw would mostly fall inside the ball); three restarts, so a norm taken over the whole batch shows."""
    x0, eps = np.array([0.5, 0.5], np.float32), 0.3
    for s in range(20):
        start = _first_start(GradientEngine(steps=1, restarts=3, seed=s), x0, "l2", eps)
        assert np.linalg.norm(start - x0) == pytest.approx(eps, rel=1e-5)


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_random_starts_stay_inside_the_input_range(norm: str) -> None:
    x0, eps = np.array([0.02, 0.98, 0.5], np.float32), 0.2
    starts = np.stack([_first_start(GradientEngine(steps=1, restarts=2, seed=s), x0, norm, eps)
                       for s in range(20)])
    assert starts.min() >= 0.0 and starts.max() <= 1.0
    assert starts[:, 0].min() == 0.0 and starts[:, 1].max() == 1.0  # clipped, not only drawn inside


def test_linf_search_reaches_the_corner_of_the_box() -> None:
    """x0 + x1 - 1.19 > 0 from (0.5, 0.5) needs both elements up by more than 0.095: only the corner of
    the L_inf box of 0.1 (an L_2 projection of the same steps gives at most 0.1 * sqrt(2) in the sum)."""
    wrapper = _linear([1.0, 1.0], -1.19)
    crit = NeuronCoverage(wrapper)
    res = GradientEngine(steps=20, step_size=0.03).search(
        wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32), norm="linf", epsilon=0.1)
    assert res.reason == "ok" and res.distance == pytest.approx(0.1, abs=1e-6)
    np.testing.assert_allclose(res.candidate, [0.6, 0.6], atol=1e-6)


def test_linf_projection_bounds_both_sides_of_the_seed() -> None:
    """The unit grows as the input falls (1.7 - x0 - x1 > 0 needs the sum below 0.7, i.e. each element
    down by 0.15): out of reach of the L_inf ball of 0.1, however long the steps."""
    wrapper = _linear([-1.0, -1.0], 0.7 + 1.0)
    crit = NeuronCoverage(wrapper, threshold=1.0)
    res = GradientEngine(steps=10, step_size=0.2).search(
        wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32), norm="linf", epsilon=0.1)
    assert res.candidate is None and res.distance == math.inf
    assert res.reason == "not covered (no input found in 10 gradient steps within linf 0.1)"


def test_l2_step_inside_the_ball_keeps_its_length() -> None:
    """One normalised step of 0.05 on x0 + x1 - 1.05 > 0 from (0.5, 0.5) lands at distance exactly 0.05,
    well inside the ball of 0.3 (not pushed out towards its surface)."""
    wrapper = _linear([1.0, 1.0], -1.05)
    crit = NeuronCoverage(wrapper)
    res = GradientEngine(steps=10, step_size=0.05).search(
        wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32), norm="l2", epsilon=0.3)
    assert res.reason == "ok" and res.distance == pytest.approx(0.05, abs=1e-6)
    np.testing.assert_allclose(res.candidate, 0.5 + 0.05 / np.sqrt(2), atol=1e-6)


def test_l2_steps_are_normalised_per_restart() -> None:
    """1-D input, x - 0.53 > 0 from 0.5 with three restarts in the L_2 ball of 0.4: a random start is
    0.5 +- 0.4 (0.9 meets the condition at once, 0.1 does not); when neither does, the seed's restart
    meets it after its first step of exactly 0.05, whatever the other restarts' gradients."""
    wrapper = _linear([1.0], -0.53)
    crit = NeuronCoverage(wrapper)
    seen = set()
    for s in range(12):
        res = GradientEngine(steps=10, step_size=0.05, restarts=3, seed=s).search(
            wrapper, crit, crit.conditions()[0], np.array([0.5], np.float32), norm="l2", epsilon=0.4)
        assert res.reason == "ok"
        assert res.distance == pytest.approx(0.4, abs=1e-6) or res.distance == pytest.approx(0.05, abs=1e-6)
        seen.add(round(res.distance, 3))
    assert seen == {0.05, 0.4}, "both cases must occur for the check to mean something"


def test_l2_steps_with_several_restarts_on_a_wider_input() -> None:
    """Five elements, three restarts: each restart's step is its own gradient over its own norm, so the
    seed's restart moves along (1, ..., 1) / sqrt(5) by 0.02 per step and first has sum(x) > 3.5 after
    23 steps (1.0 / sqrt(5) / 0.02 = 22.4), at distance 0.46 (no random start on the sphere of 0.5 gets
    that far along the diagonal with this seed)."""
    wrapper = _linear([1.0] * 5, -3.5)
    crit = NeuronCoverage(wrapper)
    x0 = np.full(5, 0.5, np.float32)
    res = GradientEngine(steps=40, step_size=0.02, restarts=3, seed=1).search(
        wrapper, crit, crit.conditions()[0], x0, norm="l2", epsilon=0.5)
    assert res.reason == "ok" and res.distance == pytest.approx(0.46, abs=1e-5)
    np.testing.assert_allclose(res.candidate - x0, 0.46 / np.sqrt(5), atol=1e-5)


def test_sign_steps_leave_elements_without_gradient_where_they_are() -> None:
    """x0 - 0.68 > 0 from (0.5, 0.5) with L_inf sign steps of 0.05: element 0 rises to 0.7 in 4 steps,
    element 1 (zero weight, zero gradient, sign 0) stays at 0.5."""
    wrapper = _linear([1.0, 0.0], -0.68)
    crit = NeuronCoverage(wrapper)
    res = GradientEngine(steps=10, step_size=0.05).search(
        wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32), norm="linf", epsilon=0.3)
    assert res.reason == "ok"
    np.testing.assert_allclose(res.candidate, [0.7, 0.5], atol=1e-6)


def test_default_step_is_two_and_a_half_epsilon_over_the_steps() -> None:
    """steps = 10, epsilon = 0.2: the default step is 0.05, so x0 + x1 - 1.08 > 0 from (0.5, 0.5) is met
    after one sign step, at L_inf distance 0.05."""
    wrapper = _linear([1.0, 1.0], -1.08)
    crit = NeuronCoverage(wrapper)
    res = GradientEngine(steps=10).search(wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32),
                                          norm="linf", epsilon=0.2)
    assert res.reason == "ok" and res.distance == pytest.approx(0.05, abs=1e-6)


@pytest.mark.parametrize(("steps", "found"), [(2, False), (3, True)])
def test_the_last_gradient_step_is_taken_and_checked(steps: int, found: bool) -> None:
    """Sign steps of 0.05 from (0.5, 0.5) on x0 + x1 - 1.25 > 0: the sum is 1 + 0.1 k after k steps, so
    the condition is met after exactly 3 steps."""
    wrapper = _linear([1.0, 1.0], -1.25)
    crit = NeuronCoverage(wrapper)
    res = GradientEngine(steps=steps, step_size=0.05).search(
        wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32), norm="linf", epsilon=0.5)
    assert (res.reason == "ok") == found
    if found:
        assert res.distance == pytest.approx(0.15, abs=1e-6)
    else:
        assert res.reason == "not covered (no input found in 2 gradient steps within linf 0.5)"


def _undefined_value_change() -> tuple[ModelWrapper, MCDC, object, np.ndarray]:
    """Sign-value on a net whose decision unit 2[1] = x0 + x1 - 0.5 is exactly 0 at the seed (0, 0.5):
    the value change is undefined there, so the condition cannot be targeted."""
    wrapper = _identity_net([[1.0, 0.0], [1.0, 1.0]], [0.0, -0.5])
    crit = MCDC(wrapper, "sv", granularity="neuron")
    return wrapper, crit, crit.condition("sv:0[0]->2[1]"), np.array([0.0, 0.5], np.float32)


@pytest.mark.parametrize(("engine", "norm", "eps"), [(GradientEngine(steps=5), "linf", 0.3),
                                                     (GradientEngine(steps=5), "l2", 0.3),
                                                     (L0Engine(), "l0", 2.0), (LPEngine(), "linf", 0.3)])
def test_a_condition_that_cannot_be_targeted_is_reported(engine, norm: str, eps: float) -> None:
    wrapper, crit, cond, seed = _undefined_value_change()
    res = engine.search(wrapper, crit, cond, seed, norm=norm, epsilon=eps)
    assert res.candidate is None and res.distance == math.inf
    assert res.reason == ("not covered (value change undefined: the decision unit is exactly 0 at the "
                          "reference)")


@pytest.mark.parametrize(("engine", "norm", "eps"), [(GradientEngine(steps=20), "linf", 0.2),
                                                     (L0Engine(), "l0", 2.0), (LPEngine(), "linf", 0.2)])
def test_candidates_are_float32(engine, norm: str, eps: float) -> None:
    wrapper = _linear([1.0, 1.0], -1.1)
    crit = NeuronCoverage(wrapper)
    res = engine.search(wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32), norm=norm,
                        epsilon=eps)
    assert res.reason == "ok" and res.candidate.dtype == np.float32 and res.candidate.shape == (2,)


def test_l0_moves_elements_whose_gradient_is_small_and_positive() -> None:
    """From x = (1, 1), 1.2 - 0.5 (x0 + x1) > 0.45 needs one element at 0: the loss gradient is +0.5 on
    each element (below 1), so the element goes to the low end of the range."""
    wrapper = _linear([-0.5, -0.5], 1.2)
    crit = NeuronCoverage(wrapper, threshold=0.45)
    res = L0Engine().search(wrapper, crit, crit.conditions()[0], np.ones(2, np.float32), norm="l0",
                            epsilon=1.0)
    assert res.reason == "ok" and res.distance == 1.0 and sorted(res.candidate.tolist()) == [0.0, 1.0]


def test_l0_ranks_elements_by_their_first_order_effect() -> None:
    """Same weights, x = (0.9, 0.1): moving element 1 to 1 adds 0.9 to the unit, element 0 only 0.1;
    x0 + x1 - 1.5 > 0 within one element needs element 1 (g * (end - x) ranks it first)."""
    wrapper = _linear([1.0, 1.0], -1.5)
    crit = NeuronCoverage(wrapper)
    res = L0Engine().search(wrapper, crit, crit.conditions()[0], np.array([0.9, 0.1], np.float32),
                            norm="l0", epsilon=1.0)
    assert res.reason == "ok"
    np.testing.assert_array_equal(res.candidate, np.array([0.9, 1.0], np.float32))


def test_l0_never_exceeds_its_budget_when_rounds_do_not_divide_it() -> None:
    """Rounds of 2 elements, a budget of 3, a unit that needs 4 elements at 1 (sum(x) > 3.5 from 0): the
    second round may change only one element, so nothing is found."""
    wrapper = _linear([1.0] * 6, -3.5)
    crit = NeuronCoverage(wrapper)
    res = L0Engine(per_round=2).search(wrapper, crit, crit.conditions()[0], np.zeros(6, np.float32),
                                       norm="l0", epsilon=3.0)
    assert res.candidate is None and res.distance == math.inf
    assert res.reason == "not covered (no input found changing at most 3 elements)"


def test_l0_never_changes_an_element_the_unit_does_not_depend_on() -> None:
    """Rounds of 3 elements, a unit depending on element 0 alone: the round changes element 0 only."""
    wrapper = _linear([1.0, 0.0, 0.0], -0.5)
    crit = NeuronCoverage(wrapper)
    res = L0Engine(per_round=3).search(wrapper, crit, crit.conditions()[0], np.zeros(3, np.float32),
                                       norm="l0", epsilon=3.0)
    assert res.reason == "ok" and res.distance == 1.0
    np.testing.assert_array_equal(res.candidate, np.array([1.0, 0.0, 0.0], np.float32))


def test_l0_stops_when_no_element_helps() -> None:
    """A unit no input element reaches (zero weights, bias below the threshold): no element improves the
    loss, so the search ends at once with the budget's reason."""
    wrapper = _linear([0.0, 0.0], -1.0)
    crit = NeuronCoverage(wrapper)
    res = L0Engine().search(wrapper, crit, crit.conditions()[0], np.zeros(2, np.float32), norm="l0",
                            epsilon=2.0)
    assert res.candidate is None and res.distance == math.inf
    assert res.reason == "not covered (no input found changing at most 2 elements)"


def test_l0_distance_counts_differences_above_one_ten_millionth() -> None:
    a = np.zeros(3)
    assert distance(a, np.array([1e-7, 1e-7 + 1e-12, 0.0]), "l0") == 1.0


def test_a_bad_seed_is_named_in_the_error() -> None:
    wrapper = _linear([1.0, 1.0], -1.0)
    crit = NeuronCoverage(wrapper)
    with pytest.raises(ValueError, match=r"^seed_input must have shape \(N, 2\)"):
        GradientEngine().search(wrapper, crit, crit.conditions()[0], np.zeros(3, np.float32), norm="linf",
                                epsilon=0.1)


class _ThreadCounting(NeuronCoverage):
    """NC that records torch's thread count whenever an engine asks whether its condition is met."""

    seen: list[int]

    def satisfied(self, cond, acts, reference=None):
        self.seen.append(torch.get_num_threads())
        return super().satisfied(cond, acts, reference)


def test_the_lp_engine_searches_on_one_thread_and_restores_the_count() -> None:
    wrapper = _linear([1.0, 1.0], -1.1)
    crit = _ThreadCounting(wrapper)
    crit.seen = []
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        res = LPEngine().search(wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32), norm="linf",
                                epsilon=0.2)
        assert res.reason == "ok" and crit.seen and set(crit.seen) == {1}
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize(("engine", "norm"), [(LPEngine(), "l2"), (LPEngine(), "l0"), (L0Engine(), "linf"),
                                              (GradientEngine(), "l0")])
def test_an_engine_refuses_a_norm_it_does_not_search(engine, norm: str) -> None:
    """Every norm of the vocabulary, but not one the engine declares: a clear error naming its norms."""
    wrapper = _linear([1.0, 1.0], -1.1)
    crit = NeuronCoverage(wrapper)
    allowed = re.escape(str(engine.norms))
    with pytest.raises(ValueError, match=f"^norm must be one of {allowed} for this engine, got '{norm}'$"):
        engine.search(wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32), norm=norm,
                      epsilon=1.0)
