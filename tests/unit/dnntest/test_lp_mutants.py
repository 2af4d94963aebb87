"""The LP engine against an independent encoding of its LP, and the rules of its phases, written from
the survivors of the LP engine's mutation run (``tools/mutation.py lp``).

The judge of the exact phase is scipy's ``linprog`` over the seed's whole linear region, built without
the engine: at the seed a piecewise-linear network is affine, so every ReLU input, every max-pool input
and the condition's unit is its value at the seed plus its Jacobian (torch autograd on the module
itself) times the perturbation; the region keeps every ReLU input's sign and every pool window's
arg-max. The smallest L_inf perturbation in that region that lifts the unit above the threshold (plus
the engine's margin) is what the exact phase must return, and an infeasible region must end the search
without a candidate when the exact phase is all there is.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.optimize import linprog
from torch import nn

from wamival.dnntest.coverage import MCDC, NeuronCoverage, make_criterion
from wamival.dnntest.engines import LPEngine
from wamival.dnntest.model import ModelWrapper

MARGIN = 1e-4  # LPEngine's default margin


def _mlp_pieces(net: nn.Sequential, x: torch.Tensor) -> dict[str, object]:
    """Tiny MLP (conftest): ReLU inputs by the layer they follow, no pools, layer values by name."""
    p0 = net[0](x)
    p2 = net[2](torch.relu(p0))
    p4 = net[4](torch.relu(p2))
    return {"relu": {"0": p0, "2": p2}, "pool": [], "layers": {"0": p0, "2": p2, "4": p4}}


def _cnn_pieces(net: nn.Sequential, x: torch.Tensor) -> dict[str, object]:
    """Tiny CNN (conftest): conv + BN, ReLU, 2x2 max-pool, conv, ReLU, linear."""
    f1 = net[1](net[0](x))
    a1 = torch.relu(f1)
    f2 = net[4][0](net[3](a1))
    out = net[7](torch.relu(f2).flatten(1))
    return {"relu": {"0": f1, "4.0": f2}, "pool": [a1], "layers": {"0": f1, "4.0": f2, "7": out}}


ORDER = {"0": 0, "2": 1, "4": 2, "4.0": 1, "7": 2}


def _affine(fn, x0: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Value (m,) and Jacobian (m, n) of a flat function of the flat input at x0."""
    flat = x0.reshape(-1).double()

    def f(v):
        return fn(v.reshape(x0.shape)).reshape(-1)

    return f(flat).detach().numpy(), torch.autograd.functional.jacobian(f, flat).numpy()


def _region_optimum(pieces_of, netd, x0: np.ndarray, layer: str, unit: int, thr: float, eps: float,
                    lo: float, hi: float, free: np.ndarray) -> float | None:
    """min t over the seed's linear region with unit > thr + margin, |d| <= t <= eps, range kept, only
    the ``free`` elements moved (scipy); None when that LP is infeasible. ``netd``: the network in
    float64."""
    x = torch.from_numpy(x0[None]).double()
    n = x0.size
    rows, rhs = [], []
    upstream = [k for k in pieces_of(netd, x)["relu"] if ORDER[k] < ORDER[layer]]
    for k in upstream:
        v, jac = _affine(lambda z, k=k: pieces_of(netd, z)["relu"][k], x)
        sense = np.where(v > 0, -1.0, 1.0)  # active: -(v + J d) <= 0; inactive: v + J d <= 0
        rows.append(sense[:, None] * jac)
        rhs.append(-sense * v)
    if ORDER[layer] >= 1:  # the pool (CNN) sits between the first and the second ReLU layers
        for p in range(len(pieces_of(netd, x)["pool"])):
            v, jac = _affine(lambda z, p=p: pieces_of(netd, z)["pool"][p], x)
            a = pieces_of(netd, x)["pool"][p]
            _, idx = F.max_pool2d(a, 2, 2, return_indices=True)
            chans, area = a.shape[1], a.shape[2] * a.shape[3]
            for c in range(chans):
                for chosen in idx[0, c].reshape(-1).tolist():
                    i, j = divmod(chosen, a.shape[3])
                    top, left = 2 * (i // 2), 2 * (j // 2)
                    for other in [(top + di) * a.shape[3] + left + dj for di in (0, 1) for dj in (0, 1)]:
                        if other != chosen:  # a_other - a_chosen <= 0
                            rows.append((jac[c * area + other] - jac[c * area + chosen])[None])
                            rhs.append(np.array([v[c * area + chosen] - v[c * area + other]]))
    v, jac = _affine(lambda z: pieces_of(netd, z)["layers"][layer], x)
    rows.append(-jac[unit][None])
    rhs.append(np.array([v[unit] - thr - MARGIN]))
    a = np.vstack(rows)
    a_ub = np.vstack([np.hstack([a, np.zeros((len(a), 1))]),
                      np.hstack([np.eye(n), -np.ones((n, 1))]), np.hstack([-np.eye(n), -np.ones((n, 1))])])
    b_ub = np.concatenate([np.concatenate(rhs), np.zeros(2 * n)])
    bounds = [(lo - xi, hi - xi) if f else (0.0, 0.0)
              for xi, f in zip(x0.reshape(-1).astype(np.float64), free, strict=True)] + [(0.0, eps)]
    cost = np.zeros(n + 1)
    cost[-1] = 1.0
    res = linprog(cost, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
    return float(res.x[-1]) if res.status == 0 else None


def _cnn_support(net: nn.Sequential, unit: int) -> np.ndarray:
    """(36,) bool: the input elements a unit of the CNN's layer "4.0" is wired to (the engine leaves the
    others at the seed), from the same layers with absolute weights, no biases and averaging pools."""
    x = torch.ones(1, 1, 6, 6, dtype=torch.float64, requires_grad=True)
    scale = (net[1].weight / torch.sqrt(net[1].running_var + net[1].eps)).abs().double()
    h = F.conv2d(x, net[0].weight.abs().double(), padding=1) * scale[None, :, None, None]
    h = F.conv2d(F.avg_pool2d(h, 2), net[4][0].weight.abs().double(), padding=1)
    (g,) = torch.autograd.grad(h.reshape(-1)[unit], x)
    return g.reshape(-1).numpy() > 0


CASES = [
    pytest.param("mlp", "2", id="mlp-hidden"),
    pytest.param("cnn", "4.0", id="cnn-conv-through-the-pool"),
]


@pytest.mark.parametrize(("net_name", "layer"), CASES)
def test_the_exact_phase_is_the_minimum_over_the_seeds_linear_region(tiny_mlp, tiny_cnn, net_name: str,
                                                                     layer: str) -> None:
    if net_name == "mlp":
        net, pieces_of, shape, (lo, hi) = tiny_mlp, _mlp_pieces, (2,), (-1.0, 1.0)
    else:
        net, pieces_of, shape, (lo, hi) = tiny_cnn, _cnn_pieces, (1, 6, 6), (0.0, 1.0)
    wrapper = ModelWrapper(net, input_shape=shape, input_range=(lo, hi))
    netd = copy.deepcopy(net).double()
    rng = np.random.default_rng(5)
    engine = LPEngine(exact_share=1.0, relinearise=1, time_limit=30.0)
    feasible = infeasible = 0
    for _ in range(8):
        x0 = rng.uniform(lo, hi, shape).astype(np.float32)
        with torch.no_grad():
            values = pieces_of(netd, torch.from_numpy(x0[None]).double())["layers"][layer][0].numpy()
        flat = values.reshape(-1)
        for unit in sorted(rng.choice(flat.size, min(3, flat.size), replace=False).tolist()):
            v = flat[unit]
            thr = max(float(v), 0.0) + 0.05
            crit = NeuronCoverage(wrapper, threshold=thr)
            cond = crit.condition(f"nc:{layer}:{unit}")
            free = np.ones(x0.size, bool) if net_name == "mlp" else _cnn_support(net, unit)
            want = _region_optimum(pieces_of, netd, x0, layer, unit, thr, 0.4, lo, hi, free)
            res = engine.search(wrapper, crit, cond, x0, norm="linf", epsilon=0.4)
            if want is None:
                infeasible += 1
                assert res.candidate is None and res.distance == math.inf, (unit, res)
                why = "infeasible: no perturbation with L_inf <= 0.4 meets the condition under the seed's"
                assert res.reason.startswith(f"not covered ({why} activation pattern"), res.reason
                continue
            feasible += 1
            assert res.reason == "ok", (unit, want, res.reason)
            assert res.distance == pytest.approx(want, abs=2e-5), (unit, want)
            cand = res.candidate
            assert cand.dtype == np.float32 and cand.min() >= lo and cand.max() <= hi
            with torch.no_grad():
                got = pieces_of(netd, torch.from_numpy(cand[None]).double())["layers"][layer]
            assert float(got.reshape(-1)[unit]) > thr
    assert feasible >= 3 and infeasible >= 1, (feasible, infeasible)


@pytest.mark.parametrize("name", ["ss", "ds"])
def test_exact_first_layer_flips_are_found_in_one_linearisation(tiny_mlp, name: str) -> None:
    """MC/DC on the first layer: the region where the condition's unit has flipped and the others kept
    their signs is one linear piece, encoded exactly once the flipped unit's ReLU state is set to its
    new value. So whenever dense sampling of the ball meets the condition at 5 points or more, the exact
    phase alone, from the seed's linearisation only, finds it; each candidate is checked by a hand
    forward pass of the condition's definition."""
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = make_criterion(name, wrapper, granularity="neuron")
    engine = LPEngine(exact_share=1.0, relinearise=1, time_limit=30.0)
    w0, b0 = (tiny_mlp[0].weight.detach().double().numpy(), tiny_mlp[0].bias.detach().double().numpy())
    w2, b2 = (tiny_mlp[2].weight.detach().double().numpy(), tiny_mlp[2].bias.detach().double().numpy())
    found = 0
    for x0 in (np.array([0.1, 0.2], np.float32), np.array([-0.4, 0.5], np.float32),
               np.array([0.6, -0.3], np.float32)):
        eps = 0.5
        grid = np.stack(np.meshgrid(*[np.linspace(-eps, eps, 81)] * 2), -1).reshape(-1, 2) + x0
        grid = np.clip(grid, -1, 1).astype(np.float32)
        ref = wrapper.activations(torch.from_numpy(x0[None]))
        refb = {k: v.expand(len(grid), *v.shape[1:]) for k, v in ref.items()}
        grid_acts = wrapper.activations(torch.from_numpy(grid))
        for cond in crit.conditions():
            if cond.cond_layer != "0" or crit.satisfied(cond, grid_acts, refb).sum() < 5:
                continue
            res = engine.search(wrapper, crit, cond, x0, norm="linf", epsilon=eps)
            assert res.reason == "ok", (cond.id, res.reason)
            found += 1
            h0, c0 = x0 @ w0.T + b0, res.candidate.astype(np.float64) @ w0.T + b0
            i, j = cond.cond_units[0], cond.unit
            flipped = (h0 > 0) != (c0 > 0)
            d0, d1 = np.maximum(h0, 0) @ w2.T + b2, np.maximum(c0, 0) @ w2.T + b2
            if name == "ss":
                assert flipped[i] and flipped.sum() == 1, cond.id
            else:
                assert not flipped.any() and abs(c0[i] - h0[i]) <= crit.distance + 1e-6, cond.id
            assert (d0[j] > 0) != (d1[j] > 0), cond.id  # the decision's sign changes
    assert found >= 2


class _Only(MCDC):
    """MC/DC whose alternatives are only the ``keep``-th of the real ones (the value grows or shrinks)."""

    keep = 0

    def alternatives(self, cond, reference=None):
        options = super().alternatives(cond, reference)
        return options if isinstance(options, str) else options[self.keep:self.keep + 1]


def test_a_disjunction_gives_the_best_of_its_alternatives(tiny_mlp) -> None:
    """Sign-value and distance-value are met by the value growing or by it shrinking: the engine's
    result is the closer of the two searches' candidates, found whenever either is."""
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    one_only = first_closer = 0
    for name in ("sv", "dv"):
        crit = MCDC(wrapper, name, granularity="neuron")
        parts = []
        for keep in (0, 1):
            only = _Only(wrapper, name, granularity="neuron")
            only.keep = keep
            parts.append(only)
        for x0 in np.random.default_rng(0).uniform(-1, 1, (8, 2)).astype(np.float32):
            for cond in crit.conditions():
                res, *each = [LPEngine(exact_share=1.0, relinearise=1, time_limit=30.0).search(
                    wrapper, c, c.condition(cond.id), x0, norm="linf", epsilon=0.5) for c in (crit, *parts)]
                dists = [e.distance for e in each if e.candidate is not None]
                if not dists:
                    assert res.candidate is None and res.distance == math.inf
                    continue
                one_only += len(dists) == 1
                first_closer += len(dists) == 2 and dists[0] < dists[1] - 1e-6
                assert res.reason == "ok", (cond.id, [e.reason for e in each])
                assert res.distance == pytest.approx(min(dists), abs=1e-7), cond.id
    assert one_only >= 1 and first_closer >= 1, "the cases that tell the best from the last must occur"


def test_reasons_name_the_phase_that_ended_the_search(tiny_mlp) -> None:
    """Out of reach within epsilon: with both phases the sequential phase has the last word, and says
    so; with the exact phase alone, the seed's activation pattern is named."""
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = NeuronCoverage(wrapper, threshold=0.1)
    x = np.array([0.9, 0.9], np.float32)
    both = LPEngine(time_limit=30.0).search(wrapper, crit, crit.condition("nc:0:2"), x, norm="linf",
                                            epsilon=0.01)
    assert both.candidate is None and both.distance == math.inf
    assert both.reason == ("not covered (infeasible: no perturbation with L_inf <= 0.01 meets the condition "
                           "under the linearised network (sequential LP))")
    exact = LPEngine(exact_share=1.0, time_limit=30.0).search(wrapper, crit, crit.condition("nc:0:2"), x,
                                                              norm="linf", epsilon=0.01)
    assert exact.reason == ("not covered (infeasible: no perturbation with L_inf <= 0.01 meets the condition "
                            "under the seed's activation pattern)")


def test_the_edges_of_the_engines_settings_are_accepted() -> None:
    """One cutting-plane round, one linearisation, no exact phase, no sequential phase, a margin growth
    of 1 are settings; an unknown solver names the setting it was given for."""
    LPEngine(max_rounds=1, relinearise=1, exact_share=0.0, slp_steps=0, margin_growth=1.0)
    LPEngine(exact_share=1.0)
    for key in ("method", "slp_method"):
        with pytest.raises(ValueError, match=f"^{key} must be one of "):
            LPEngine(**{key: "simplex"})
    for bad in ({"max_rounds": 0}, {"relinearise": 0}, {"margin": 0.0}, {"time_limit": -1.0}):
        with pytest.raises(ValueError, match="^time_limit and margin must be > 0, max_rounds and relinearise "
                                             ">= 1$"):
            LPEngine(**bad)
    with pytest.raises(ValueError, match="slp_steps >= 0"):
        LPEngine(slp_steps=-1)


def _sum_above(threshold: float) -> tuple[ModelWrapper, NeuronCoverage]:
    """NC on one unit x0 + x1 of a (2,) input in [0, 1]: the condition x0 + x1 > threshold."""
    net = nn.Sequential(nn.Linear(2, 1), nn.ReLU())
    with torch.no_grad():
        net[0].weight.fill_(1.0)
        net[0].bias.fill_(0.0)
    wrapper = ModelWrapper(net.eval(), input_shape=(2,))
    return wrapper, NeuronCoverage(wrapper, threshold=threshold)


def test_a_one_round_engine_still_solves_a_condition_without_pattern_rows() -> None:
    """A first-layer unit has no pattern to keep: one cutting-plane round solves it (x0 + x1 > 1.2 from
    (0.5, 0.5): both up by 0.1 + margin / 2)."""
    wrapper, crit = _sum_above(1.2)
    res = LPEngine(max_rounds=1).search(wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32),
                                        norm="linf", epsilon=0.3)
    assert res.reason == "ok" and res.distance == pytest.approx(0.1 + MARGIN / 2, abs=1e-6)


def test_the_sequential_phase_leaves_the_seeds_linear_region(tiny_mlp) -> None:
    """A hidden unit that the seed's linear region cannot lift far enough (the region LP is infeasible)
    but that many points of the ball lift (a dense grid): the sequential-LP phase, which drops the
    pattern constraints, finds an input meeting it by a hand forward pass."""
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    netd = copy.deepcopy(tiny_mlp).double()
    x0 = np.random.default_rng(5).uniform(-1, 1, 2).astype(np.float32)
    with torch.no_grad():
        v0 = float(_mlp_pieces(netd, torch.from_numpy(x0[None]).double())["layers"]["2"][0, 0])
    thr, eps = max(v0, 0.0) + 0.05, 0.4
    assert _region_optimum(_mlp_pieces, netd, x0, "2", 0, thr, eps, -1.0, 1.0, np.ones(2, bool)) is None
    grid = np.stack(np.meshgrid(*[np.linspace(-eps, eps, 81)] * 2), -1).reshape(-1, 2) + x0
    grid = grid[np.all(np.abs(grid) <= 1.0, axis=1)]
    with torch.no_grad():
        lifted = _mlp_pieces(netd, torch.from_numpy(grid))["layers"]["2"][:, 0].numpy() > thr + 1e-3
    assert lifted.sum() >= 100
    crit = NeuronCoverage(wrapper, threshold=thr)
    res = LPEngine(exact_share=0.0, time_limit=30.0).search(wrapper, crit, crit.condition("nc:2:0"), x0,
                                                            norm="linf", epsilon=eps)
    assert res.reason == "ok" and res.distance <= eps + 1e-6
    with torch.no_grad():
        got = float(_mlp_pieces(netd, torch.from_numpy(res.candidate[None]).double())["layers"]["2"][0, 0])
    assert got > thr


def _first_layer_sign_sign_met(net: nn.Sequential, x0: np.ndarray, cand: np.ndarray, i: int, j: int) -> bool:
    """Sign-sign (0[i] -> 2[j]) by hand: unit i of layer 0 alone changes sign, and 2[j] changes sign."""
    w0, b0 = net[0].weight.detach().double().numpy(), net[0].bias.detach().double().numpy()
    w2, b2 = net[2].weight.detach().double().numpy(), net[2].bias.detach().double().numpy()
    h0, h1 = x0.astype(np.float64) @ w0.T + b0, cand.astype(np.float64) @ w0.T + b0
    flipped = (h0 > 0) != (h1 > 0)
    d0, d1 = np.maximum(h0, 0) @ w2.T + b2, np.maximum(h1, 0) @ w2.T + b2
    return bool(flipped[i] and flipped.sum() == 1 and (d0[j] > 0) != (d1[j] > 0))


def test_one_sequential_step_cuts_in_the_keep_bounds_its_solution_breaks(tiny_mlp) -> None:
    """A single sequential-LP step (no exact phase): its LP starts with the flip and decision rows only,
    and each cutting-plane round adds the "keep the sign" bounds of the other units that the solution
    breaks, so these first-layer sign-sign conditions are met in that one step (checked by hand)."""
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = make_criterion("ss", wrapper, granularity="neuron")
    seeds = np.random.default_rng(0).uniform(-1, 1, (10, 2)).astype(np.float32)
    for s, cond_id in ((2, "ss:0[0]->2[0]"), (3, "ss:0[1]->2[0]"), (4, "ss:0[0]->2[1]"), (8, "ss:0[1]->2[0]"),
                       (8, "ss:0[1]->2[1]"), (0, "ss:0[0]->2[1]")):
        cond = crit.condition(cond_id)
        res = LPEngine(exact_share=0.0, slp_steps=1, time_limit=30.0).search(
            wrapper, crit, cond, seeds[s], norm="linf", epsilon=0.5)
        assert res.reason == "ok", (s, cond_id, res.reason)
        assert _first_layer_sign_sign_met(tiny_mlp, seeds[s], res.candidate, cond.cond_units[0], cond.unit)


def test_the_engines_defaults_and_its_lp_row_counts() -> None:
    """The documented defaults; each LP solved records its rows: on one linear unit of 3 inputs, the 2 x 3
    distance rows and the condition's row, one LP (no pattern to cut in)."""
    engine = LPEngine()
    assert (engine.time_limit, engine.max_solves, engine.max_rounds, engine.relinearise, engine.margin,
            engine.max_rows, engine.exact_share, engine.slp_steps, engine.margin_growth, engine.method,
            engine.slp_method) == (1.0, None, 40, 3, 1e-4, 400, 0.5, 8, 4.0, "highs", "parametric")
    net = nn.Sequential(nn.Linear(3, 1), nn.ReLU())
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([[0.5, -1.0, 0.25]]))
        net[0].bias.fill_(-0.4)
    wrapper = ModelWrapper(net.eval(), input_shape=(3,))
    crit = NeuronCoverage(wrapper)
    res = engine.search(wrapper, crit, crit.conditions()[0], np.full(3, 0.5, np.float32), norm="linf",
                        epsilon=0.5)
    assert res.reason == "ok" and engine.lp_rows == [7] and len(engine.solve_times) == 1
    with pytest.raises(ValueError, match="time_limit and margin must be > 0"):
        LPEngine(time_limit=0.0)
    with pytest.raises(ValueError, match="^method must be one of highs, highs-ds, highs-ipm, got 'simplex'$"):
        LPEngine(method="simplex")
    with pytest.raises(ValueError, match="^slp_method must be one of highs, highs-ds, highs-ipm, parametric, "
                                         "got 'simplex'$"):
        LPEngine(slp_method="simplex")


def test_a_search_leaves_stdout_and_stderr_where_they_were(capfd) -> None:
    """HiGHS's banner is sent to /dev/null while each solver is made; the process's file descriptors 1
    and 2 point where they did before."""
    import os

    net = nn.Sequential(nn.Linear(2, 1), nn.ReLU())
    wrapper = ModelWrapper(net.eval(), input_shape=(2,))
    crit = NeuronCoverage(wrapper)
    for slp in ("parametric", "highs-ipm"):
        engine = LPEngine(exact_share=0.0, slp_method=slp)
        engine.search(wrapper, crit, crit.conditions()[0], np.full(2, 0.5, np.float32), norm="linf",
                      epsilon=0.3)
    os.write(1, b"to stdout\n")
    os.write(2, b"to stderr\n")
    out, err = capfd.readouterr()
    assert out == "to stdout\n" and err == "to stderr\n"


def test_per_map_conditions_with_the_exact_phase_alone_run_it() -> None:
    """Per-map conditions skip the exact phase unless it is all there is (exact_share = 1): then it runs,
    and out of reach it names the seed's pattern; with the default share the sequential phase runs."""
    from test_engines import _two_map_net

    wrapper = ModelWrapper(_two_map_net(), input_shape=(1, 2, 2))
    crit = make_criterion("ss", wrapper, granularity="feature")
    (cond,) = crit.conditions()
    x0 = np.full((1, 2, 2), 0.45, np.float32)
    exact = LPEngine(exact_share=1.0).search(wrapper, crit, cond, x0, norm="linf", epsilon=0.05)
    assert exact.candidate is None and "under the seed's activation pattern" in exact.reason
    both = LPEngine().search(wrapper, crit, cond, x0, norm="linf", epsilon=0.05)
    assert both.candidate is None and "sequential LP" in both.reason


def test_a_seed_just_below_the_range_is_a_valid_start_of_the_sequential_phase() -> None:
    """The input check allows a seed 1e-6 outside the range; the sequential LP's box still holds 0 (the
    seed itself), so x0 + x1 > 1.2 from (-5e-7, 0.7) is found (element 0 up by 0.5)."""
    wrapper, crit = _sum_above(1.2)
    res = LPEngine(exact_share=0.0).search(wrapper, crit, crit.conditions()[0],
                                           np.array([-5e-7, 0.7], np.float32), norm="linf", epsilon=0.6)
    assert res.reason == "ok" and float(res.candidate.sum()) > 1.2


def test_the_parametric_lp_counts_its_solves_and_keeps_to_its_clock() -> None:
    import scipy.sparse as sp

    from wamival.dnntest.engines.lp import _LinfRowsLP

    x0 = np.full(3, 0.5)
    lp = _LinfRowsLP(0.0 - x0, 1.0 - x0, np.zeros(3), 0.4)
    lp.add_rows(sp.csr_matrix(np.array([[-1.0, -1.0, -1.0]])), np.array([-0.3]))  # sum(x' - x0) >= 0.3
    assert lp.solve(1e-9) == ("time limit", None)
    lp = _LinfRowsLP(0.0 - x0, 1.0 - x0, np.zeros(3), 0.4)
    lp.add_rows(sp.csr_matrix(np.array([[1.0, 1.0, 1.0]])), np.array([0.2]))  # met at the seed: one solve
    status, z = lp.solve(10.0)
    assert status == "optimal" and z[-1] == 0.0 and lp.runs == 1
    # two batches of rows over d = x' - x0, the second needing t > 0: sum(d) >= 0.3, d_0 >= 0.15
    lp = _LinfRowsLP(0.0 - x0, 1.0 - x0, np.zeros(3), 0.4)
    lp.add_rows(sp.csr_matrix(np.array([[1.0, 1.0, 1.0]])), np.array([0.6]))
    lp.add_rows(sp.csr_matrix(np.array([[-1.0, -1.0, -1.0], [-1.0, 0.0, 0.0]])), np.array([-0.3, -0.15]))
    status, z = lp.solve(10.0)
    assert lp.n_rows == 3 and status == "optimal" and z[-1] == pytest.approx(0.15, abs=1e-9)
    assert lp.runs >= 2  # t = 0, then the steps to the root


def _shrinking_map() -> tuple[ModelWrapper, MCDC]:
    """(1, 2, 2) -> 1x1 conv a = x - 0.5 -> ReLU -> 2x2 conv d = 0.1 - mean(relu(a)): per-map sign-value
    on (a -> d). From x = (0.5, 0.5, 0.5, 0) the map is off; flipping it on while d shrinks to at most
    half (0 <= d' <= 0.05) needs mean(relu(a)) in [0.05, 0.1]. The exact phase encodes the flipped map
    as wholly on, mean(a) in [0.05, 0.1]: its minimal answer lifts every element by 0.175 and leaves one
    neuron off, where relu(a) > a, so the concrete d' is below 0 and the answer is not confirmed."""
    net = nn.Sequential(nn.Conv2d(1, 1, 1), nn.ReLU(), nn.Conv2d(1, 1, 2))
    with torch.no_grad():
        net[0].weight.fill_(1.0)
        net[0].bias.fill_(-0.5)
        net[2].weight.fill_(-0.25)
        net[2].bias.fill_(0.1)
    wrapper = ModelWrapper(net.eval(), input_shape=(1, 2, 2))
    return wrapper, MCDC(wrapper, "sv", granularity="feature")


@pytest.mark.parametrize("max_solves", [None, 4])
def test_an_unconfirmed_exact_answer_moves_the_linearisation_point(max_solves) -> None:
    wrapper, crit = _shrinking_map()
    x0 = np.array([[[0.5, 0.5], [0.5, 0.0]]], np.float32)
    cond = crit.conditions()[0]
    solves = []
    for relinearise in (1, 3):
        engine = LPEngine(exact_share=1.0, relinearise=relinearise, time_limit=30.0, max_solves=max_solves)
        res = engine.search(wrapper, crit, cond, x0, norm="linf", epsilon=0.4)
        assert res.candidate is None and res.distance == math.inf
        assert "the LP solution is not confirmed by the concrete forward pass" in res.reason
        solves.append(len(engine.solve_times))
    assert solves[1] > solves[0]  # the later linearisation points were solved too
    if max_solves is not None:
        assert solves[1] <= max_solves


def test_no_sequential_step_runs_when_there_are_none() -> None:
    """Per-map sign-sign (test_engines' known answer) goes straight to the sequential phase: with no step
    it ends at once without a candidate; one step finds it."""
    from test_engines import _two_map_net

    wrapper = ModelWrapper(_two_map_net(), input_shape=(1, 2, 2))
    crit = make_criterion("ss", wrapper, granularity="feature")
    (cond,) = crit.conditions()
    x0 = np.full((1, 2, 2), 0.45, np.float32)
    none = LPEngine(slp_steps=0)
    assert none.search(wrapper, crit, cond, x0, norm="linf", epsilon=0.2).candidate is None
    assert none.solve_times == []
    one = LPEngine(slp_steps=1).search(wrapper, crit, cond, x0, norm="linf", epsilon=0.2)
    assert one.reason == "ok"
