"""Engine results judged by an independent forward pass, not by the criterion under test.

Each engine searches conditions that the seed does NOT cover; every candidate it returns is run
through a NumPy re-implementation of the network built from the module's weights (convolution by
explicit loops, batch norm from its running statistics, max-pool, ReLU) and must meet the condition by
its published definition (NC: relu(value) > threshold; misclassification: another arg-max), lie
inside the input range and within epsilon of the seed in the engine's norm, with the distance it
reports.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wamival.dnntest.coverage import Misclassification, NeuronCoverage
from wamival.dnntest.engines import GradientEngine, L0Engine, LPEngine
from wamival.dnntest.model import ModelWrapper


def _conv(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3x3 'same' cross-correlation of a batch x (B, C, H, W) with w (O, C, 3, 3): (B, O, H, W)."""
    pad = np.pad(x, ((0, 0), (0, 0), (1, 1), (1, 1)))
    patches = np.lib.stride_tricks.sliding_window_view(pad, (3, 3), axis=(2, 3))  # (B, C, H, W, 3, 3)
    return np.einsum("bchwij,ocij->bohw", patches, w) + b[None, :, None, None]


def _cnn_values(net, x: np.ndarray) -> dict[str, np.ndarray]:
    """Neuron-layer values of the tiny CNN (conftest) for inputs (B, 1, 6, 6), by hand."""
    p = {k: v.detach().double().numpy() for k, v in net.state_dict().items()}
    ch = (slice(None), slice(None), None, None)
    bn = (_conv(x.astype(np.float64), p["0.weight"], p["0.bias"]) - p["1.running_mean"][ch[1:]]) \
        / np.sqrt(p["1.running_var"][ch[1:]] + net[1].eps) * p["1.weight"][ch[1:]] + p["1.bias"][ch[1:]]
    a = np.maximum(bn, 0)
    pooled = a.reshape(len(x), 3, 3, 2, 3, 2).max(axis=(3, 5))
    v2 = _conv(pooled, p["4.0.weight"], p["4.0.bias"])
    out = np.maximum(v2, 0).reshape(len(x), -1) @ p["7.weight"].T + p["7.bias"]
    return {"0": bn, "4.0": v2, "7": out}


def _mlp_logits(net, x: np.ndarray) -> np.ndarray:
    h = x.astype(np.float64)
    for i in (0, 2, 4):
        h = h @ net[i].weight.detach().double().numpy().T + net[i].bias.detach().double().numpy()
        if i < 4:
            h = np.maximum(h, 0)
    return h


def _nc_met(values: dict[str, np.ndarray], layer: str, unit: int, granularity: str, thr: float) -> np.ndarray:
    """(B,) bool: relu(value) > thr for the unit (per feature map: the map's mean relu)."""
    v = np.maximum(values[layer], 0)
    flat = v.reshape(v.shape[0], v.shape[1], -1).mean(axis=2) if granularity == "feature" \
        else v.reshape(v.shape[0], -1)
    return flat[:, unit] > thr


def _seeds(n: int, scale: float = 0.2, seed: int = 11) -> np.ndarray:
    return torch.rand(n, 1, 6, 6, generator=torch.Generator().manual_seed(seed)).numpy() * scale


ENGINES = [
    pytest.param(LPEngine(time_limit=3.0), "linf", 0.5, id="lp-linf"),
    pytest.param(GradientEngine(steps=60, seed=3), "linf", 0.5, id="gradient-linf"),
    pytest.param(GradientEngine(steps=60, seed=3), "l2", 3.0, id="gradient-l2"),
    pytest.param(L0Engine(), "l0", 12.0, id="l0"),
]


def _distance(a: np.ndarray, b: np.ndarray, norm: str) -> float:
    d = (a.astype(np.float64) - b.astype(np.float64)).reshape(-1)
    if norm == "linf":
        return float(np.abs(d).max())
    if norm == "l2":
        return float(np.sqrt(np.sum(d * d)))
    return float(np.count_nonzero(np.abs(d) > 1e-7))


@pytest.mark.parametrize(("engine", "norm", "eps"), ENGINES)
@pytest.mark.parametrize(("granularity", "threshold", "scale"), [("neuron", 0.1, 0.2), ("feature", 0.0, 0.0)])
def test_nc_candidates_meet_their_condition_by_a_hand_forward_pass(tiny_cnn, engine, norm, eps, granularity,
                                                                    threshold, scale) -> None:
    wrapper = ModelWrapper(tiny_cnn, input_shape=(1, 6, 6))
    crit = NeuronCoverage(wrapper, threshold=threshold, granularity=granularity)
    seed = _seeds(1, scale=scale)[0]  # scale 0: the all-black input, where no feature map is active
    seed_values = _cnn_values(tiny_cnn, seed[None])
    # conditions the seed leaves open that some input of the range reaches (so a search can succeed)
    reach = _cnn_values(tiny_cnn, _seeds(500, scale=1.0, seed=12))
    open_conds = [c for c in crit.conditions()
                  if not _nc_met(seed_values, c.layer, c.unit, granularity, threshold)[0]
                  and _nc_met(reach, c.layer, c.unit, granularity, threshold).any()]
    assert len(open_conds) >= 3, "the seed must leave reachable conditions to cover"
    picked = [open_conds[i] for i in np.random.default_rng(4).choice(len(open_conds), min(6, len(open_conds)),
                                                                     replace=False)]
    found = 0
    for cond in picked:
        res = engine.search(wrapper, crit, cond, seed, norm=norm, epsilon=eps)
        if res.candidate is None:
            continue
        found += 1
        cand = res.candidate
        assert cand.shape == seed.shape and cand.min() >= 0.0 and cand.max() <= 1.0
        dist = _distance(cand, seed, norm)
        assert dist <= eps + 1e-6 and dist == pytest.approx(res.distance, abs=1e-5)
        assert _nc_met(_cnn_values(tiny_cnn, cand[None]), cond.layer, cond.unit, granularity, threshold)[0], \
            cond.id
    assert found >= 2, f"{engine.name} found only {found} of {len(picked)} candidates"


MLP_ENGINES = [
    pytest.param(GradientEngine(steps=60, seed=3), "linf", 0.4, id="gradient-linf"),
    pytest.param(GradientEngine(steps=60, seed=3), "l2", 0.6, id="gradient-l2"),
    pytest.param(L0Engine(), "l0", 1.0, id="l0"),
]


@pytest.mark.parametrize(("engine", "norm", "eps"), MLP_ENGINES)
def test_misclassification_by_a_hand_forward_pass(tiny_mlp, engine, norm, eps) -> None:
    wrapper = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1.0, 1.0))
    crit = Misclassification(wrapper)
    seeds = np.random.default_rng(8).uniform(-1, 1, (12, 2)).astype(np.float32)
    found = 0
    for seed in seeds:
        label = int(np.argmax(_mlp_logits(tiny_mlp, seed[None])[0]))
        res = engine.search(wrapper, crit, crit.conditions()[0], seed, norm=norm, epsilon=eps)
        if res.candidate is None:
            continue
        found += 1
        assert _distance(res.candidate, seed, norm) <= eps + 1e-6
        assert np.all(np.abs(res.candidate) <= 1.0)
        assert int(np.argmax(_mlp_logits(tiny_mlp, res.candidate[None])[0])) != label
    assert found >= 2


def test_hand_forward_passes_agree_with_the_modules(tiny_cnn, tiny_mlp) -> None:
    """The oracles themselves: the same logits as PyTorch's forward (so that a wrong oracle shows here)."""
    x = _seeds(3, scale=1.0)
    with torch.no_grad():
        logits = tiny_cnn(torch.from_numpy(x)).double().numpy()
        mlp = tiny_mlp(torch.tensor([[0.3, -0.7], [-0.2, 0.9]])).double().numpy()
    np.testing.assert_allclose(_cnn_values(tiny_cnn, x)["7"], logits, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(_mlp_logits(tiny_mlp, np.array([[0.3, -0.7], [-0.2, 0.9]])), mlp, atol=1e-6)
