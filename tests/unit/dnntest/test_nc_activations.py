"""Neuron coverage on smooth activations: 'activated' is the operation's own rise above its value at 0
(``f(value) - f(0) > threshold``), checked against a forward pass and the activation formulas written
out by hand (numpy), not the wrapper's or torch's activations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.optimize import brentq
from torch import nn

from wamival.dnntest.coverage import NeuronCoverage
from wamival.dnntest.engines import GradientEngine
from wamival.dnntest.model import ModelWrapper

_erf = np.vectorize(math.erf)


def _sigmoid(v: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-v))


#: layer -> (the activation by hand, what torch calls it in the net below)
BY_HAND = {
    "fc1": lambda v: 0.5 * v * (1.0 + _erf(v / math.sqrt(2.0))),  # GELU
    "fc2": lambda v: v * _sigmoid(v),  # SiLU
    "fc3": _sigmoid,
    "fc4": np.tanh,
    "fc5": lambda v: np.log1p(np.exp(v)),  # Softplus
    "fc6": lambda v: 0.5 * v * (1 + np.tanh(math.sqrt(2 / math.pi) * (v + 0.044715 * v**3))),  # tanh GELU
    "fc7": lambda v: np.where(v > 0, v, 0.2 * v),  # LeakyReLU(0.2)
}


class SmoothNet(nn.Module):
    """Linear layers with a different activation after each: modules, functions and a method."""

    def __init__(self) -> None:
        super().__init__()
        for k in range(1, 8):
            setattr(self, f"fc{k}", nn.Linear(6 if k == 1 else 8, 8))
        self.out = nn.Linear(8, 3)
        self.gelu, self.silu, self.soft, self.leaky = nn.GELU(), nn.SiLU(), nn.Softplus(), nn.LeakyReLU(0.2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.gelu(self.fc1(x))
        h = self.silu(self.fc2(h))
        h = torch.sigmoid(self.fc3(h))
        h = self.fc4(h).tanh()
        h = self.soft(self.fc5(h))
        h = F.gelu(self.fc6(h), approximate="tanh")
        h = self.leaky(self.fc7(h))
        return self.out(h)


def _net() -> SmoothNet:
    torch.manual_seed(3)
    net = SmoothNet().eval()
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.Linear):
                m.weight.mul_(2.0)
    return net


def _pre_activations(net: SmoothNet, x: np.ndarray) -> dict[str, np.ndarray]:
    """Every layer's value by hand (float64 numpy)."""
    out, h = {}, x.astype(np.float64)
    for k in range(1, 8):
        lin = getattr(net, f"fc{k}")
        v = h @ lin.weight.detach().double().numpy().T + lin.bias.detach().double().numpy()
        out[f"fc{k}"] = v
        h = BY_HAND[f"fc{k}"](v)
    return out


@pytest.mark.parametrize("threshold", [0.0, 0.1, 0.3, 0.6])
def test_nc_on_smooth_activations_equals_brute_force(threshold: float) -> None:
    net = _net()
    wrapper = ModelWrapper(net, input_shape=(6,), input_range=(-3.0, 3.0))
    x = np.random.default_rng(0).uniform(-3, 3, size=(40, 6)).astype(np.float32)
    nc = NeuronCoverage(wrapper, threshold=threshold)
    got = nc.covered_by(wrapper.activations(torch.from_numpy(x)))
    want = set()
    for layer, v in _pre_activations(net, x).items():
        f = BY_HAND[layer]
        rise = f(v) - f(np.zeros(1))
        # away from the boundary float32 and float64 agree; units within 1e-5 of it are left out
        want |= {f"nc:{layer}:{u}" for u in np.nonzero((rise > threshold + 1e-5).any(axis=0))[0]}
        unsure = {f"nc:{layer}:{u}" for u in np.nonzero((np.abs(rise - threshold) <= 1e-5).any(axis=0))[0]}
        got -= unsure - want
    assert got == want
    if threshold > 0:  # the ReLU rule (value > threshold) is not what the smooth layers mean
        relu_rule = {f"nc:{layer}:{u}" for layer, v in _pre_activations(net, x).items()
                     for u in np.nonzero((v > threshold).any(axis=0))[0]}
        assert relu_rule != want


def test_nc_onsets_are_the_analytic_ones_and_sound() -> None:
    net = _net()
    wrapper = ModelWrapper(net, input_shape=(6,), input_range=(-3.0, 3.0))
    t = 0.3
    nc = NeuronCoverage(wrapper, threshold=t)
    analytic = {
        "fc1": brentq(lambda v: BY_HAND["fc1"](np.array(v)) - t, 0, 5),
        "fc2": brentq(lambda v: BY_HAND["fc2"](np.array(v)) - t, 0, 5),
        "fc3": math.log((0.5 + t) / (0.5 - t)),  # logit(0.5 + t)
        "fc4": math.atanh(t),
        "fc5": math.log(math.expm1(t + math.log(2.0))),
        "fc7": t,
    }
    for layer, v_t in analytic.items():
        onset = nc.onset(layer)
        assert onset == pytest.approx(np.full(8, v_t), rel=1e-5, abs=1e-6), layer
        req = nc.requirements(nc.condition(f"nc:{layer}:0"))[0]
        assert req.low[0] == pytest.approx(v_t, rel=1e-5, abs=1e-6)
    # saturating operations: sigmoid and tanh never rise 0.6 / 1.1 above their value at 0
    assert isinstance(NeuronCoverage(wrapper, threshold=0.6).requirements(nc.condition("nc:fc3:0")), str)
    assert isinstance(NeuronCoverage(wrapper, threshold=1.1).requirements(nc.condition("nc:fc4:0")), str)


def test_gradient_engine_activates_a_gelu_unit_past_its_onset() -> None:
    net = _net()
    wrapper = ModelWrapper(net, input_shape=(6,), input_range=(-3.0, 3.0))
    nc = NeuronCoverage(wrapper, threshold=0.3)
    x = np.random.default_rng(1).uniform(-3, 3, size=(30, 6)).astype(np.float32)
    acts = wrapper.activations(torch.from_numpy(x))
    # a GELU unit whose pre-activation reaches past the ReLU rule's 0.3 but not past GELU's onset
    v = acts["fc1"].numpy()
    onset = float(nc.onset("fc1")[0])
    rows, units = np.nonzero((v > 0.3) & (v < onset - 0.01))
    assert rows.size, "the seed batch should hold a unit between the two rules"
    row, unit = int(rows[0]), int(units[0])
    assert not nc.satisfied(nc.condition(f"nc:fc1:{unit}"), {k: a[[row]] for k, a in acts.items()})[0]
    res = GradientEngine(steps=200, seed=0).search(wrapper, nc, nc.condition(f"nc:fc1:{unit}"), x[row],
                                                   norm="linf", epsilon=0.5)
    assert res.candidate is not None
    value = _pre_activations(net, res.candidate[None])["fc1"][0, unit]
    assert BY_HAND["fc1"](np.array(value)) > 0.3
