"""Coverage conditions exactly at their thresholds, on a network where nothing is covered yet.

An identity network (Linear(2, 2) = I, ReLU, Linear(2, 2) = I, ReLU, Linear(2, 1)) makes every unit
value an input element, exactly (the inputs are dyadic, so float32 arithmetic is exact). Each test puts
a value ON a criterion's boundary, where the published definitions decide (NC: relu(v) > t, strictly;
sign: v > 0; MC/DC distance: |v2 - v1| <= h; value change: |v2| >= sigma |v1|; DeepGauge: nbc / snac
strictly outside [low, high], kmnc sections closed at the top end) and checks both ``satisfied`` and
``covered_by`` against the hand-derived answer, then moves the value one step across the boundary.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from wamival.dnntest.coverage import MCDC, DeepGauge, NeuronCoverage, Profile
from wamival.dnntest.model import ModelWrapper

STEP = 2.0**-12  # one small dyadic step across a boundary


def _net(second: list[list[float]], second_bias: list[float]) -> ModelWrapper:
    """x -> I x -> ReLU -> ``second`` x + ``second_bias`` -> ReLU -> sum: exact on dyadic inputs."""
    net = nn.Sequential(nn.Linear(2, 2), nn.ReLU(), nn.Linear(2, 2), nn.ReLU(), nn.Linear(2, 1))
    with torch.no_grad():
        net[0].weight.copy_(torch.eye(2))
        net[0].bias.zero_()
        net[2].weight.copy_(torch.tensor(second))
        net[2].bias.copy_(torch.tensor(second_bias))
        net[4].weight.copy_(torch.tensor([[1.0, 1.0]]))
        net[4].bias.zero_()
    return ModelWrapper(net.eval(), input_shape=(2,), input_range=(-1.0, 1.0))


@pytest.fixture
def wrapper() -> ModelWrapper:
    """Both hidden layers equal the input (where positive)."""
    return _net([[1.0, 0.0], [0.0, 1.0]], [0.0, 0.0])


@pytest.fixture
def mixing() -> ModelWrapper:
    """Layer 2: unit 0 = relu(x0), unit 1 = relu(x0) + relu(x1) - 0.75 (both depend on x0)."""
    return _net([[1.0, 0.0], [1.0, 1.0]], [0.0, -0.75])


def _acts(wrapper, rows: list[list[float]]):
    return wrapper.activations(torch.tensor(rows, dtype=torch.float32))


def _ref(wrapper, row: list[float], n: int):
    acts = _acts(wrapper, [row])
    return {k: v.expand(n, *v.shape[1:]) for k, v in acts.items()}


@pytest.mark.parametrize("threshold", [0.0, 0.25, 0.5])
def test_neuron_coverage_at_its_threshold_is_not_covered(wrapper, threshold: float) -> None:
    crit = NeuronCoverage(wrapper, threshold=threshold)
    at = _acts(wrapper, [[threshold, -0.5], [threshold, 0.0]])
    assert crit.covered_by(at) == set()
    for cond in crit.conditions():
        assert not crit.satisfied(cond, at).any(), cond.id
    above = _acts(wrapper, [[threshold + STEP, threshold]])
    assert crit.covered_by(above) == {"nc:0:0", "nc:2:0"}
    cond = crit.condition("nc:0:0")
    assert crit.satisfied(cond, above).tolist() == [True]
    assert crit.satisfied(crit.condition("nc:0:1"), above).tolist() == [False]


def test_neuron_coverage_per_feature_map_at_its_threshold() -> None:
    net = nn.Sequential(nn.Conv2d(1, 1, 1), nn.ReLU(), nn.Flatten(), nn.Linear(4, 1))
    with torch.no_grad():
        net[0].weight.fill_(1.0)
        net[0].bias.zero_()
    w = ModelWrapper(net.eval(), input_shape=(1, 2, 2), input_range=(-1.0, 1.0))
    crit = NeuronCoverage(w, threshold=0.25, granularity="feature")
    # map mean of relu = (1 + 0 + 0 + 0) / 4 = 0.25 exactly: on the threshold
    at = w.activations(torch.tensor([[[[1.0, -1.0], [0.0, -0.5]]]]))
    assert crit.covered_by(at) == set() and not crit.satisfied(crit.condition("nc:0:0"), at)[0]
    above = w.activations(torch.tensor([[[[1.0, STEP * 4], [0.0, -0.5]]]]))
    assert crit.covered_by(above) == {"nc:0:0"}


def test_a_value_of_exactly_zero_is_not_positive_for_sign_sign(mixing) -> None:
    crit = MCDC(mixing, "ss", granularity="neuron")
    # reference: x0 = 0.5 > 0; test: x0 exactly 0, so unit 0 of layer 0 changes sign, and so do both
    # decision units (0.5 -> 0 and 0.25 -> -0.25); x0 = STEP changes nothing's sign in layer 0
    ref = _ref(mixing, [0.5, 0.5], 2)
    tests = _acts(mixing, [[0.0, 0.5], [STEP, 0.5]])
    for cid in ("ss:0[0]->2[0]", "ss:0[0]->2[1]"):
        assert crit.satisfied(crit.condition(cid), tests, ref).tolist() == [True, False], cid
    assert crit.covered_by(_acts(mixing, [[0.0, 0.5]]), _ref(mixing, [0.5, 0.5], 1)) == {
        "ss:0[0]->2[0]", "ss:0[0]->2[1]"}
    assert crit.covered_by(_acts(mixing, [[STEP, 0.5]]), _ref(mixing, [0.5, 0.5], 1)) == set()


@pytest.mark.parametrize(("row", "want"), [([0.75, 0.125], True), ([0.75 + STEP, 0.125], False),
                                           ([0.25, 0.125], False)])
def test_mcdc_distance_bound_is_inclusive(mixing, row: list[float], want: bool) -> None:
    """h = 0.25: x0 moves by exactly h (covered) or by h + STEP (not); decision 2[1] goes -0.125 -> 0.125.
    x0 = 0.25 also moves by h, but 2[1] goes to -0.375: no sign change, not covered."""
    crit = MCDC(mixing, "ds", granularity="neuron", distance=0.25)
    cond = crit.condition("ds:0[0]->2[1]")
    ref = _ref(mixing, [0.5, 0.125], 1)
    assert crit.satisfied(cond, _acts(mixing, [row]), ref).tolist() == [want]
    assert ("ds:0[0]->2[1]" in crit.covered_by(_acts(mixing, [row]), ref)) == want


@pytest.mark.parametrize(("row", "want"), [([0.375, 0.125], True), ([0.375, 0.125 + STEP], False),
                                           ([0.5, 0.1875], True), ([0.5, 0.1875 - STEP], False)])
def test_value_change_ratio_is_inclusive(mixing, row: list[float], want: bool) -> None:
    """sigma = 2 from d1 = -0.125 (decision 2[1]): d2 = -0.25 (grown by exactly sigma) and d2 = -0.0625
    (shrunk by exactly sigma) are value changes; one STEP less change is not."""
    crit = MCDC(mixing, "dv", granularity="neuron", distance=0.25, value_ratio=2.0)
    cond = crit.condition("dv:0[0]->2[1]")
    ref = _ref(mixing, [0.5, 0.125], 1)
    assert crit.satisfied(cond, _acts(mixing, [row]), ref).tolist() == [want]
    assert ("dv:0[0]->2[1]" in crit.covered_by(_acts(mixing, [row]), ref)) == want


def _profile(low: float, high: float) -> Profile:
    lows = {"0": np.full(2, low), "2": np.full(2, low), "4": np.full(1, 2 * low)}
    highs = {"0": np.full(2, high), "2": np.full(2, high), "4": np.full(1, 2 * high)}
    return Profile("neuron", lows, highs)


def test_boundary_criteria_are_strictly_outside_the_profiled_range(wrapper) -> None:
    prof = _profile(0.125, 0.5)
    on = _acts(wrapper, [[0.125, 0.5]])
    for kind in ("nbc", "snac"):
        crit = DeepGauge(wrapper, kind, prof)
        assert crit.covered_by(on) == set(), kind
        assert not any(crit.satisfied(c, on)[0] for c in crit.conditions()), kind
    out = _acts(wrapper, [[0.125 - STEP, 0.5 + STEP]])
    assert DeepGauge(wrapper, "nbc", prof).covered_by(out) == {"nbc:0:0:low", "nbc:0:1:high",
                                                               "nbc:2:0:low", "nbc:2:1:high"}
    assert DeepGauge(wrapper, "snac", prof).covered_by(out) == {"snac:0:1:high", "snac:2:1:high"}


def test_multisection_edges(wrapper) -> None:
    """[0, 1] in k = 4 sections: 0 is section 0, 0.25 starts section 1, 1 (the top) is section 3."""
    crit = DeepGauge(wrapper, "kmnc", _profile(0.0, 1.0), k=4)
    for value, section in ((0.0, 0), (0.25 - STEP, 0), (0.25, 1), (0.75, 3), (1.0, 3)):
        covered = crit.covered_by(_acts(wrapper, [[value, -1.0]]))
        assert {c for c in covered if c.startswith("kmnc:0:0:")} == {f"kmnc:0:0:{section}"}, value
        assert crit.satisfied(crit.condition(f"kmnc:0:0:{section}"), _acts(wrapper, [[value, -1.0]]))[0]
    # -1 lies below the range of unit 1: no section of it
    assert not {c for c in crit.covered_by(_acts(wrapper, [[0.5, -1.0]])) if c.startswith("kmnc:0:1:")}


# -- profiling and the DeepGauge conditions, against the definitions by hand -------------------------
def test_profile_is_the_range_over_every_batch(wrapper) -> None:
    """The identity network's unit values (pre-activations) are x, relu(x) and the sum of relu(x): the
    profiled range is their min / max over all inputs, whatever the batch size; the extremes sit in the
    first and last inputs, so a pass that skips either is seen."""
    from wamival.dnntest.coverage import profile

    x = np.array([[1.0, -0.5], [0.25, 0.5], [0.5, 0.25], [0.125, 0.75], [0.0, 0.875]], np.float32)
    relu = np.maximum(x, 0)
    for batch_size in (1, 2, 256):
        prof = profile(wrapper, x, batch_size=batch_size)
        for layer, v in (("0", x), ("2", relu)):
            np.testing.assert_array_equal(prof.low[layer], v.min(axis=0))
            np.testing.assert_array_equal(prof.high[layer], v.max(axis=0))
        np.testing.assert_array_equal(prof.low["4"], [relu.sum(axis=1).min()])
        np.testing.assert_array_equal(prof.high["4"], [relu.sum(axis=1).max()])
    one = profile(wrapper, x[:1])
    np.testing.assert_array_equal(one.low["0"], x[0])
    with pytest.raises(ValueError, match="^profile inputs must hold at least one input$"):
        profile(wrapper, x[:0])
    with pytest.raises(ValueError, match="profile inputs"):
        profile(wrapper, np.zeros((2, 3), np.float32))


def test_profile_per_feature_map_is_the_range_of_the_map_means() -> None:
    from wamival.dnntest.coverage import profile

    net = nn.Sequential(nn.Conv2d(1, 2, 1), nn.ReLU(), nn.Flatten(), nn.Linear(8, 1))
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([1.0, -2.0]).reshape(2, 1, 1, 1))
        net[0].bias.zero_()
    w = ModelWrapper(net.eval(), input_shape=(1, 2, 2), input_range=(-1.0, 1.0))
    x = np.array([[[[0.5, -0.25], [1.0, 0.0]]], [[[0.0, 0.0], [0.0, 0.5]]]], np.float32)
    prof = profile(w, x, granularity="feature")
    means = x.reshape(2, 4).mean(axis=1)  # map 0 = x, map 1 = -2 x (pre-activations)
    np.testing.assert_allclose(prof.low["0"], [means.min(), (-2 * means).min()])
    np.testing.assert_allclose(prof.high["0"], [means.max(), (-2 * means).max()])
    crit = DeepGauge(w, "snac", prof)
    assert [c.id for c in crit.conditions() if c.layer == "0"] == ["snac:0:0:high", "snac:0:1:high"]


def test_deepgauge_conditions_by_kind(tiny_mlp) -> None:
    """Units 3, 2, 2 per layer: k sections per unit (10 unless given), low and high for nbc, high for
    snac (the same conditions as nbc's high ones), one per unit for top-k; every condition's kind is
    its criterion's."""
    w = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1, 1))
    prof = Profile("neuron", {n: np.full(u, -1.0) for n, u in (("0", 3), ("2", 2), ("4", 2))},
                   {n: np.full(u, 1.0) for n, u in (("0", 3), ("2", 2), ("4", 2))})
    kmnc = DeepGauge(w, "kmnc", prof)
    assert len(kmnc.conditions()) == 7 * 10 and kmnc.k == 10
    assert [c.section for c in kmnc.conditions()[:10]] == list(range(10))
    assert len(DeepGauge(w, "kmnc", prof, k=1).conditions()) == 7
    nbc, snac = DeepGauge(w, "nbc", prof), DeepGauge(w, "snac", prof)
    assert [c.id for c in nbc.conditions()[:4]] == ["nbc:0:0:low", "nbc:0:0:high", "nbc:0:1:low",
                                                    "nbc:0:1:high"]
    assert len(nbc.conditions()) == 14
    high = [(c.id.replace("nbc", "snac"), c.layer, c.unit, c.section) for c in nbc.conditions()
            if c.id.endswith(":high")]
    assert [(c.id, c.layer, c.unit, c.section) for c in snac.conditions()] == high
    topk = DeepGauge(w, "topk", prof, top=1)
    assert [c.id for c in topk.conditions()] == [f"topk:{n}:{u}" for n, k in (("0", 3), ("2", 2), ("4", 2))
                                                 for u in range(k)]
    assert [c.unit for c in topk.conditions()] == [0, 1, 2, 0, 1, 0, 1]
    for crit in (kmnc, nbc, snac, topk):
        assert {c.criterion for c in crit.conditions()} == {crit.kind}
    for bad in ({"k": 0}, {"top": 0}):
        with pytest.raises(ValueError, match="^k and top must be >= 1, got k=.*, top=.*$"):
            DeepGauge(w, "kmnc", prof, **bad)
    with pytest.raises(ValueError, match="^DeepGauge kind must be kmnc, nbc, snac or topk, got 'nc'$"):
        DeepGauge(w, "nc", prof)


def test_top_k_on_one_input_is_its_k_largest_units(tiny_mlp) -> None:
    """One input at a time (a union over many inputs can hide a reversed order): the units it covers
    are its ``top`` largest values of each layer, by hand; two by default."""
    from test_coverage import _mlp_values  # the tiny MLP's pre-activations by hand

    w = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1, 1))
    prof = Profile("neuron", {n: np.zeros(u) for n, u in (("0", 3), ("2", 2), ("4", 2))},
                   {n: np.ones(u) for n, u in (("0", 3), ("2", 2), ("4", 2))})
    x = np.array([[0.5, -0.2], [-0.7, 0.4], [0.1, 0.9]], np.float32)
    vals = _mlp_values(tiny_mlp, x)
    for top, crit in ((2, DeepGauge(w, "topk", prof)), (1, DeepGauge(w, "topk", prof, top=1))):
        for i in range(len(x)):
            acts = w.activations(torch.from_numpy(x[i:i + 1]))
            want = {f"topk:{n}:{u}" for n, v in zip(("0", "2", "4"), vals, strict=True)
                    for u in np.argsort(-v[i])[:top]}
            assert crit.covered_by(acts) == want, (top, i)
            for c in crit.conditions():
                got = crit.satisfied(c, acts)
                assert got.shape == (1,) and bool(got[0]) == (c.id in want), c.id


def test_satisfied_is_one_verdict_per_input_for_every_kind(wrapper) -> None:
    prof = _profile(0.125, 0.5)
    acts = _acts(wrapper, [[0.0, 0.25], [0.75, 0.25], [0.25, 1.0]])
    for kind in ("kmnc", "nbc", "snac", "topk"):
        crit = DeepGauge(wrapper, kind, prof, k=2, top=1)
        for c in crit.conditions():
            assert crit.satisfied(c, acts).shape == (3,), (kind, c.id)
    snac = DeepGauge(wrapper, "snac", prof)
    assert snac.satisfied(snac.condition("snac:0:0:high"), acts).tolist() == [False, True, False]


def test_multisection_of_a_zero_width_range(wrapper) -> None:
    """A unit that took one value while profiled: that value is its top section (closed at the top),
    any other value none, and no division by zero is reported (warnings are errors here)."""
    prof = Profile("neuron", {"0": np.array([0.25, 0.0]), "2": np.array([0.25, 0.0]), "4": np.array([0.0])},
                   {"0": np.array([0.25, 1.0]), "2": np.array([0.25, 1.0]), "4": np.array([2.0])})
    crit = DeepGauge(wrapper, "kmnc", prof, k=4)
    on = crit.covered_by(_acts(wrapper, [[0.25, -1.0]]))
    assert {c for c in on if c.startswith("kmnc:0:0:")} == {"kmnc:0:0:3"}
    off = crit.covered_by(_acts(wrapper, [[0.25 + STEP, -1.0], [0.25 - STEP, -1.0]]))
    assert not {c for c in off if c.startswith("kmnc:0:0:")}
    assert crit.requirements(crit.condition("kmnc:0:0:3")) == "zero-width profiled range"
    assert crit.alternatives(crit.condition("kmnc:0:0:3")) == "zero-width profiled range"


def test_a_reference_value_of_exactly_zero_is_not_positive_for_sign_sign(mixing) -> None:
    """The mirror case: the reference has x0 = 0 (unit 0 of layer 0 not positive), the test 0.5 > 0:
    a sign change, and both decisions change sign (0 -> 0.5, -0.25 -> 0.25)."""
    crit = MCDC(mixing, "ss", granularity="neuron")
    ref, test = _ref(mixing, [0.0, 0.5], 1), _acts(mixing, [[0.5, 0.5]])
    for cid in ("ss:0[0]->2[0]", "ss:0[0]->2[1]"):
        assert crit.satisfied(crit.condition(cid), test, ref).tolist() == [True], cid
    assert crit.covered_by(test, ref) == {"ss:0[0]->2[0]", "ss:0[0]->2[1]"}
