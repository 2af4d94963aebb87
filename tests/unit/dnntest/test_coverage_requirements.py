"""The criteria's requirements (the bounds the engines target) are sound: an input whose unit values,
computed by hand in NumPy, meet every bound of one alternative meets the condition. Each criterion is
checked on the tiny MLP over many random inputs against a reference, with a count showing the check
is not vacuous; a few requirement sets are checked against their definition by hand; and the
misclassification criterion by known logits.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wamival.dnntest.coverage import MCDC, Misclassification, make_criterion, profile
from wamival.dnntest.model import ModelWrapper

NAMES = ("0", "2", "4")


def _values(net, x: np.ndarray) -> dict[str, np.ndarray]:
    """Pre-activations of the tiny MLP's three layers (B, n), by hand."""
    out, h = {}, x.astype(np.float64)
    for k, i in enumerate((0, 2, 4)):
        w, b = net[i].weight.detach().double().numpy(), net[i].bias.detach().double().numpy()
        pre = h @ w.T + b
        out[NAMES[k]] = pre
        h = np.maximum(pre, 0) if k < 2 else pre
    return out


def _meets(reqs, values: dict[str, np.ndarray]) -> np.ndarray:
    ok = np.ones(next(iter(values.values())).shape[0], bool)
    for r in reqs:
        v = values[r.layer][:, r.units]
        ok &= np.all((v > r.low) & (v <= r.high), axis=1)
    return ok


@pytest.mark.parametrize(("name", "kwargs"), [
    ("nc", {"threshold": 0.0}), ("nc", {"threshold": 0.3}),
    ("ss", {}), ("ds", {}), ("sv", {}), ("dv", {}),
    ("kmnc", {"k": 3}), ("nbc", {}), ("snac", {}),
    ("topk", {"top": 1}), ("topk", {"top": 2}),
])
def test_meeting_the_requirements_meets_the_condition(tiny_mlp, name: str, kwargs: dict) -> None:
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    rng = np.random.default_rng(7)
    train = rng.uniform(-0.5, 0.5, (30, 2)).astype(np.float32)
    crit = make_criterion(name, wrapper, granularity="neuron", prof=profile(wrapper, train), **kwargs)
    x = rng.uniform(-1, 1, (400, 2)).astype(np.float32)
    vals = _values(tiny_mlp, x)
    acts = wrapper.activations(torch.from_numpy(x))
    met = 0
    for x_ref in rng.uniform(-1, 1, (3, 2)).astype(np.float32):
        ref1 = wrapper.activations(torch.from_numpy(x_ref[None]))
        ref = {k: v.expand(len(x), *v.shape[1:]) for k, v in ref1.items()}
        for cond in crit.conditions():
            options = crit.alternatives(cond, ref1)
            if isinstance(options, str):
                continue
            sat = crit.satisfied(cond, acts, ref if crit.pairwise else None)
            for reqs in options:
                inside = _meets(reqs, vals)
                met += int(inside.sum())
                assert np.all(sat[inside]), f"{cond.id}: inputs meeting its requirements miss it"
    assert met > 0, "no input met any requirement: the check would be vacuous"


def test_neuron_coverage_requirement_is_the_threshold_on_the_unit(tiny_mlp) -> None:
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = make_criterion("nc", wrapper, threshold=0.25)
    (req,) = crit.requirements(crit.condition("nc:2:1"))
    assert req.layer == "2" and req.units.tolist() == [1]
    assert req.low.tolist() == [0.25] and req.high.tolist() == [np.inf] and not req.lazy


def test_sign_sign_requirements_flip_the_condition_and_keep_the_rest(tiny_mlp) -> None:
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = make_criterion("ss", wrapper, granularity="neuron")
    x_ref = np.array([[0.5, -0.2]], np.float32)
    v = _values(tiny_mlp, x_ref)
    ref = wrapper.activations(torch.from_numpy(x_ref))
    cond = crit.condition("ss:0[1]->2[0]")
    flip, keep, decision = crit.requirements(cond, ref)
    assert flip.units.tolist() == [1] and not flip.lazy
    pos = v["0"][0, 1] > 0
    assert (flip.low[0], flip.high[0]) == ((-np.inf, 0.0) if pos else (0.0, np.inf))
    assert keep.lazy and keep.units.tolist() == [0, 2]
    for u, lo, hi in zip(keep.units, keep.low, keep.high, strict=True):
        assert (lo, hi) == ((0.0, np.inf) if v["0"][0, u] > 0 else (-np.inf, 0.0))
    d = v["2"][0, 0]
    assert decision.layer == "2" and (decision.low[0], decision.high[0]) == (
        (-np.inf, 0.0) if d > 0 else (0.0, np.inf))


def test_value_change_has_a_growing_and_a_shrinking_alternative(tiny_mlp) -> None:
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = make_criterion("sv", wrapper, granularity="neuron")
    x_ref = np.array([[0.5, -0.2]], np.float32)
    d = _values(tiny_mlp, x_ref)["2"][0, 0]
    grow, shrink = crit.alternatives(crit.condition("sv:0[1]->2[0]"),
                                     wrapper.activations(torch.from_numpy(x_ref)))
    sigma = crit.value_ratio
    want_grow = (sigma * d, np.inf) if d > 0 else (-np.inf, sigma * d)
    want_shrink = (0.0, d / sigma) if d > 0 else (d / sigma, 0.0)
    np.testing.assert_allclose([grow[-1].low[0], grow[-1].high[0]], want_grow, rtol=1e-6)
    np.testing.assert_allclose([shrink[-1].low[0], shrink[-1].high[0]], want_shrink, rtol=1e-6)


def test_misclassification_by_known_logits(tiny_mlp) -> None:
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = Misclassification(wrapper)
    (cond,) = crit.conditions()
    assert cond.id == "misclassify" and cond.layer == "4"
    grid = np.random.default_rng(2).uniform(-1, 1, (200, 2)).astype(np.float32)
    grid_labels = _values(tiny_mlp, grid)["4"].argmax(axis=1)
    other = int(np.nonzero(grid_labels != grid_labels[0])[0][0])
    x = np.stack([grid[0], grid[other], grid[1]])
    labels = _values(tiny_mlp, x)["4"].argmax(axis=1)
    acts = wrapper.activations(torch.from_numpy(x))
    ref = wrapper.activations(torch.from_numpy(x[:1]))
    ref3 = {k: v.expand(3, *v.shape[1:]) for k, v in ref.items()}
    assert crit.satisfied(cond, acts, ref3).tolist() == [False, True, bool(labels[2] != labels[0])]
    assert crit.covered_by(acts, ref3) == {"misclassify"}
    assert crit.covered_by({k: v[:1] for k, v in acts.items()}, ref) == set()
    with pytest.raises(ValueError, match="reference"):
        crit.satisfied(cond, acts)
    assert isinstance(crit.requirements(cond, ref), str)


def test_requirement_values_per_unit_and_weighted_over_a_map() -> None:
    from torch import nn

    from wamival.dnntest.coverage import Requirement

    net = nn.Sequential(nn.Conv2d(1, 2, 1), nn.ReLU(), nn.Flatten(), nn.Linear(8, 1))
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([1.0, -2.0]).reshape(2, 1, 1, 1))
        net[0].bias.zero_()
    wrapper = ModelWrapper(net.eval(), input_shape=(1, 2, 2), input_range=(-1.0, 1.0))
    x = torch.tensor([[[[0.5, -0.25], [1.0, 0.0]]], [[[0.0, 0.0], [0.0, 0.5]]]])
    acts = wrapper.activations(x)
    info = wrapper.layer("0")
    # per feature map: the spatial mean of the pre-activations; map 1 is -2 x the input
    per_map = Requirement("0", np.array([1, 0]), np.zeros(2), np.ones(2)).values(acts, info, "feature")
    np.testing.assert_allclose(per_map.numpy(), [[-0.625, 0.3125], [-0.25, 0.125]])
    per_neuron = Requirement("0", np.array([0, 3, 5]), np.zeros(3), np.ones(3)).values(acts, info, "neuron")
    np.testing.assert_allclose(per_neuron.numpy(), [[0.5, 0.0, 0.5], [0.0, 0.5, 0.0]])
    weights = np.array([[0.5, 0.0, 0.0, 0.5], [0.0, 1.0, 1.0, 0.0]])
    weighted = Requirement("0", np.array([0, 1]), np.zeros(2), np.ones(2), weights=weights).values(
        acts, info, "feature")
    np.testing.assert_allclose(weighted.numpy(), [[0.25, -1.5], [0.25, 0.0]])


def test_coverage_record_to_dict(tiny_mlp) -> None:
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = make_criterion("nc", wrapper)
    record = crit.coverage({"nc:0:0", "nc:0:2", "nc:2:1", "not-a-condition"}).to_dict()
    assert record == {
        "criterion": "nc",
        "overall": {"covered": 3, "total": 5, "ratio": 0.6},
        "per_layer": {"0": {"covered": 2, "total": 3, "ratio": 2 / 3},
                      "2": {"covered": 1, "total": 2, "ratio": 0.5}},
    }
    empty = crit.coverage(set()).to_dict()
    assert empty["overall"] == {"covered": 0, "total": 5, "ratio": 0.0}


def test_feature_map_coverage_requirement_is_sound_on_the_tiny_cnn(tiny_cnn) -> None:
    """Per feature map the requirement is a weighted sum of the neurons active at the reference (or its
    largest one): mean(relu(u)) >= sum over them of u / HW, so meeting it meets the condition."""
    wrapper = ModelWrapper(tiny_cnn, input_shape=(1, 6, 6))
    crit = make_criterion("nc", wrapper, granularity="feature", threshold=0.05)
    rng = torch.Generator().manual_seed(5)
    x = torch.rand(300, 1, 6, 6, generator=rng)
    acts = wrapper.activations(x)
    met = 0
    for x_ref in torch.rand(3, 1, 6, 6, generator=rng) * 0.3:
        ref = wrapper.activations(x_ref[None])
        for cond in crit.conditions():
            (req,) = crit.requirements(cond, ref)
            u = ref[cond.layer][0, cond.unit].reshape(-1).double().numpy()
            if wrapper.layer(cond.layer).kind == "conv":
                mask = u > 0 if (u > 0).any() else np.arange(u.size) == int(np.argmax(u))
                np.testing.assert_allclose(req.weights, (mask / u.size)[None])
            maps = acts[cond.layer][:, cond.unit].reshape(len(x), -1).double().numpy()
            value = maps @ req.weights[0] if req.weights is not None else maps.mean(axis=1)
            inside = value > req.low[0]
            met += int(inside.sum())
            assert np.all(crit.satisfied(cond, acts)[inside]), cond.id
    assert met > 0


# -- the requirement sets by definition, case by case ------------------------------------------------
from test_coverage_boundaries import _net as _identity_net  # noqa: E402  (x -> I x -> ReLU -> A x + b -> ...)


def _bounds(req) -> list[tuple[float, float]]:
    return [(float(lo), float(hi)) for lo, hi in zip(req.low, req.high, strict=True)]


def _key(reqs) -> list[tuple]:
    return [(r.layer, r.units.tolist(), _bounds(r), r.lazy) for r in reqs]


def test_deepgauge_requirements_by_definition() -> None:
    from wamival.dnntest.coverage import DeepGauge, Profile

    w = _identity_net([[1.0, 0.0], [0.0, 1.0]], [0.0, 0.0])
    prof = Profile("neuron", {"0": np.array([0.0, 3000.0]), "2": np.zeros(2), "4": np.zeros(1)},
                   {"0": np.array([1.0, 3001.0]), "2": np.ones(2), "4": np.ones(1)})
    kmnc = DeepGauge(w, "kmnc", prof, k=4)
    (req,) = kmnc.requirements(kmnc.condition("kmnc:0:0:2"))
    assert req.layer == "0" and req.units.tolist() == [0]
    np.testing.assert_allclose(_bounds(req), [(0.5 + 0.25e-3, 0.75 - 0.25e-3)])
    nbc = DeepGauge(w, "nbc", prof)
    for unit, lo, hi in ((0, 0.0, 1.0), (1, 3000.0, 3001.0)):
        (low_req,) = nbc.requirements(nbc.condition(f"nbc:0:{unit}:low"))
        (high_req,) = nbc.requirements(nbc.condition(f"nbc:0:{unit}:high"))
        (snac_req,) = DeepGauge(w, "snac", prof).requirements(DeepGauge(w, "snac", prof).condition(
            f"snac:0:{unit}:high"))
        (below, top), = _bounds(low_req)
        assert below == -np.inf and lo - 1e-5 * max(1.0, lo) <= top < lo  # just below the range
        # the float32 value at that bound is still below the range (a margin relative to |low|)
        assert np.float32(top) < np.float32(lo)
        assert _bounds(high_req) == _bounds(snac_req) == [(hi, np.inf)]
    topk = DeepGauge(w, "topk", prof, top=1)
    assert topk.requirements(topk.condition("topk:0:0")) == "top-k needs the reference activations"
    ref = w.activations(torch.tensor([[0.75, 0.25]]))
    req, keep = topk.requirements(topk.condition("topk:0:1"), ref)
    assert req.units.tolist() == [1] and _bounds(req) == [(0.75, np.inf)]  # above unit 0 at the reference
    # ... and unit 0, which moves with the input too, kept at or below that value (it is there already)
    assert keep.units.tolist() == [0] and _bounds(keep) == [(-np.inf, 0.75)] and keep.lazy
    # top = 1 and a layer of two units: one other unit, which is exactly ``top`` of them (not fewer)
    req, keep = topk.requirements(topk.condition("topk:2:0"), ref)
    assert _bounds(req) == [(0.25, np.inf)] and keep.units.tolist() == [1]
    assert DeepGauge(w, "topk", prof, top=2).requirements(topk.condition("topk:2:0"), ref) == (
        "the layer has no more than k units: always covered")
    wide = DeepGauge(_identity_net([[1.0, 0.0], [0.0, 1.0]], [0.0, 0.0]), "topk", Profile(
        "neuron", {"0": np.zeros(2), "2": np.zeros(2), "4": np.zeros(1)},
        {"0": np.ones(2), "2": np.ones(2), "4": np.ones(1)}), top=1)
    assert _bounds(wide.requirements(wide.condition("topk:0:0"), ref)[0]) == [(0.25, np.inf)]


def test_sign_sign_requirements_when_the_reference_sits_on_zero() -> None:
    """Reference x = (0, 0.5): unit 0 of layer 0 is exactly 0, which is not positive, so flipping it
    means making it > 0; decision 2[1] = 0 + 0.5 - 0.5 = 0 exactly must become > 0 too (ss, ds)."""
    w = _identity_net([[1.0, 0.0], [1.0, 1.0]], [0.0, -0.5])
    ref = w.activations(torch.tensor([[0.0, 0.5]]))
    ss = make_criterion("ss", w, granularity="neuron")
    flip, keep, decision = ss.requirements(ss.condition("ss:0[0]->2[1]"), ref)
    assert _bounds(flip) == [(0.0, np.inf)] and keep.units.tolist() == [1] and keep.lazy
    assert _bounds(keep) == [(0.0, np.inf)]  # unit 1 = 0.5 > 0 stays positive
    assert _bounds(decision) == [(0.0, np.inf)]
    ds = MCDC(w, "ds", granularity="neuron", distance=0.25)
    cond, keep, decision = ds.requirements(ds.condition("ds:0[0]->2[1]"), ref)
    assert _bounds(cond) == [(-0.25, 0.0)]  # stays non-positive, within the distance
    assert keep.units.tolist() == [1] and keep.lazy and _bounds(keep) == [(0.0, np.inf)]
    assert _bounds(decision) == [(0.0, np.inf)]
    (only,) = ss.alternatives(ss.condition("ss:0[0]->2[1]"), ref)
    assert _key(only) == _key(ss.requirements(ss.condition("ss:0[0]->2[1]"), ref))


def test_sign_sign_requirements_for_positive_and_negative_units() -> None:
    """Reference x = (0.5, -0.25): layer 0 is (0.5, -0.25); decisions 2 = (0.5, 0.5 + 0 - 0.75 = -0.25)."""
    w = _identity_net([[1.0, 0.0], [1.0, 1.0]], [0.0, -0.75])
    ref = w.activations(torch.tensor([[0.5, -0.25]]))
    ss = make_criterion("ss", w, granularity="neuron")
    flip, keep, decision = ss.requirements(ss.condition("ss:0[0]->2[1]"), ref)
    assert _bounds(flip) == [(-np.inf, 0.0)]  # positive unit: flip = make it <= 0
    assert _bounds(keep) == [(-np.inf, 0.0)]  # the negative unit stays non-positive
    assert _bounds(decision) == [(0.0, np.inf)]  # -0.25 must become positive
    flip, keep, decision = ss.requirements(ss.condition("ss:0[1]->2[1]"), ref)
    assert _bounds(flip) == [(0.0, np.inf)] and _bounds(keep) == [(0.0, np.inf)]
    assert _bounds(ss.requirements(ss.condition("ss:0[0]->2[0]"), ref)[-1]) == [(-np.inf, 0.0)]
    ds = MCDC(w, "ds", granularity="neuron", distance=0.125)
    (cond, keep, decision), = ds.alternatives(ds.condition("ds:0[1]->2[1]"), ref)
    assert _bounds(cond) == [(-0.375, -0.125)] and _bounds(keep) == [(0.0, np.inf)]
    with pytest.raises(ValueError, match="^MC/DC requirements need the reference activations$"):
        ss.requirements(ss.condition("ss:0[0]->2[1]"))
    with pytest.raises(ValueError, match="^MC/DC conditions are met by pairs of inputs: pass the reference "
                                         "activations$"):
        ss.satisfied(ss.condition("ss:0[0]->2[1]"), ref)


@pytest.mark.parametrize("d_row", [[0.5, 0.0], [0.125, 0.0], [0.0, 0.0]])
def test_value_change_alternatives_for_each_sign_of_the_decision(d_row: list[float]) -> None:
    """Decision 2[0] = x0 + 0 x1 - 0.25 at the reference: 0.25 (> 0), -0.125 (< 0, |d| < 1) or -0.25.
    sigma = 2: growing is |d2| >= 2 |d| on the same side, shrinking |d2| <= |d| / 2."""
    w = _identity_net([[1.0, 0.0], [0.0, 1.0]], [-0.25, 0.0])
    ref = w.activations(torch.tensor([d_row]))
    d = d_row[0] - 0.25
    sv = MCDC(w, "sv", granularity="neuron", value_ratio=2.0)
    grow, shrink = sv.alternatives(sv.condition("sv:0[0]->2[0]"), ref)
    want_grow = (2 * d, np.inf) if d > 0 else (-np.inf, 2 * d)
    want_shrink = (0.0, d / 2) if d > 0 else (d / 2, 0.0)
    assert _bounds(grow[-1]) == [want_grow] and _bounds(shrink[-1]) == [want_shrink]
    dv = MCDC(w, "dv", granularity="neuron", value_ratio=2.0, distance=0.25)
    assert len(dv.alternatives(dv.condition("dv:0[0]->2[0]"), ref)) == 2


def test_value_change_from_a_decision_of_exactly_zero_is_undefined() -> None:
    w = _identity_net([[1.0, 0.0], [0.0, 1.0]], [-0.25, 0.0])
    ref = w.activations(torch.tensor([[0.25, 0.5]]))  # decision 2[0] = 0.25 - 0.25 = 0
    for kind in ("sv", "dv"):
        crit = make_criterion(kind, w, granularity="neuron")
        cond = crit.condition(f"{kind}:0[0]->2[0]")
        reason = "value change undefined: the decision unit is exactly 0 at the reference"
        assert crit.requirements(cond, ref) == reason
        assert crit.alternatives(cond, ref) == reason


def test_sign_change_criteria_have_one_alternative(tiny_mlp) -> None:
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    ref = wrapper.activations(torch.tensor([[0.5, -0.2]]))
    for kind in ("ss", "ds"):
        crit = make_criterion(kind, wrapper, granularity="neuron")
        for cond in crit.conditions():
            (only,) = crit.alternatives(cond, ref)
            assert _key(only) == _key(crit.requirements(cond, ref)), cond.id


def test_feature_map_alternatives_use_the_reference(tiny_cnn) -> None:
    """Per feature map the NC requirement weights the neurons active at the reference, so the one
    alternative of the default ``alternatives`` is the requirement from that reference."""
    wrapper = ModelWrapper(tiny_cnn, input_shape=(1, 6, 6))
    crit = make_criterion("nc", wrapper, granularity="feature", threshold=0.05)
    x = torch.rand(2, 1, 6, 6, generator=torch.Generator().manual_seed(3))
    for i in range(2):
        ref = wrapper.activations(x[i:i + 1])
        cond = crit.conditions()[0]
        (alt,), (req,) = crit.alternatives(cond, ref), crit.requirements(cond, ref)
        np.testing.assert_array_equal(alt[0].weights, req.weights)
    refs = [wrapper.activations(x[i:i + 1]) for i in range(2)]
    assert not np.array_equal(crit.requirements(cond, refs[0])[0].weights,
                              crit.requirements(cond, refs[1])[0].weights), "the two references look alike"


def test_misclassification_against_a_reference_per_row(tiny_mlp) -> None:
    """Each test row against its own reference row (labels by hand): the condition is one arg-max
    change of the output layer, not of a hidden layer's."""
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = Misclassification(wrapper)
    (cond,) = crit.conditions()
    assert (cond.criterion, cond.unit) == ("misclassify", -1)
    rng = np.random.default_rng(11)
    x, r = (rng.uniform(-1, 1, (300, 2)).astype(np.float32) for _ in range(2))
    vals_x, vals_r = _values(tiny_mlp, x), _values(tiny_mlp, r)
    want = vals_x["4"].argmax(axis=1) != vals_r["4"].argmax(axis=1)
    hidden = vals_x["2"].argmax(axis=1) != vals_r["2"].argmax(axis=1)
    assert want.any() and not want.all() and (want != hidden).any(), "inputs that cannot tell"
    acts, ref = wrapper.activations(torch.from_numpy(x)), wrapper.activations(torch.from_numpy(r))
    assert crit.satisfied(cond, acts, ref).tolist() == want.tolist()
    with pytest.raises(ValueError, match="^misclassification needs the reference activations$"):
        crit.satisfied(cond, acts)
    assert crit.requirements(cond, ref) == "misclassification is a margin, not a bound on one unit"


def test_coverage_of_no_conditions_is_zero() -> None:
    from wamival.dnntest.coverage import Coverage

    record = Coverage("ss", {}, set(), set())
    assert (record.total, record.ratio) == (0, 0.0)
    assert record.to_dict() == {"criterion": "ss", "overall": {"covered": 0, "total": 0, "ratio": 0.0},
                                "per_layer": {}}
