"""MC/DC on a concatenation graph (DenseNet-style): each decision layer is paired with every layer that
feeds it through the concatenation, not only the previous one. Pairs and coverage are judged by brute
force: the connections read off the weights by hand, the layer values by explicit loops (numpy)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from wamival.dnntest.coverage import make_criterion
from wamival.dnntest.model import ModelWrapper


class _TinyConcat(nn.Module):
    """(1, 4, 4) -> a = relu(conv1 x) (2 maps); b = relu(conv2 a) (2 maps); h = cat(a, b) (4 maps);
    c = relu(conv3 h) (1x1, 2 maps) -> linear 2."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(1, 2, 3, padding=1)
        self.conv2 = nn.Conv2d(2, 2, 3, padding=1)
        self.conv3 = nn.Conv2d(4, 2, 1)
        self.fc = nn.Linear(2 * 4 * 4, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = F.relu(self.conv1(x))
        b = F.relu(self.conv2(a))
        c = F.relu(self.conv3(torch.cat([a, b], 1)))
        return self.fc(torch.flatten(c, 1))


def _net() -> _TinyConcat:
    torch.manual_seed(11)
    net = _TinyConcat().eval()
    with torch.no_grad():
        net.conv3.weight[0, 1] = 0.0  # conv3 map 0 does not read conv1 map 1
        net.conv3.weight[1, 2] = 0.0  # conv3 map 1 does not read conv2 map 0
        net.conv2.weight[1, 0] = 0.0  # conv2 map 1 does not read conv1 map 0
    return net


def _by_hand(net: _TinyConcat, x: np.ndarray) -> dict[str, np.ndarray]:
    p = {k: v.detach().double().numpy() for k, v in net.state_dict().items()}

    def conv3x3(inp: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
        pad = np.pad(inp, ((0, 0), (1, 1), (1, 1)))
        out = np.zeros((w.shape[0], 4, 4))
        for o, i, r, c in itertools.product(range(w.shape[0]), range(w.shape[1]), range(4), range(4)):
            out[o, r, c] += np.sum(pad[i, r : r + 3, c : c + 3] * w[o, i])
        return out + b[:, None, None]

    h1 = conv3x3(x, p["conv1.weight"], p["conv1.bias"])
    h2 = conv3x3(np.maximum(h1, 0), p["conv2.weight"], p["conv2.bias"])
    cat = np.concatenate([np.maximum(h1, 0), np.maximum(h2, 0)])
    h3 = np.einsum("oi,ihw->ohw", p["conv3.weight"][:, :, 0, 0], cat) + p["conv3.bias"][:, None, None]
    out = p["fc.weight"] @ np.maximum(h3, 0).reshape(-1) + p["fc.bias"]
    return {"conv1": h1, "conv2": h2, "conv3": h3, "fc": out}


def _connected(net: _TinyConcat, granularity: str, cond: str, cu: int, dec: str, du: int) -> bool:
    """Whether decision unit du of ``dec`` reads unit cu of ``cond`` through non-zero weights."""
    w2 = net.conv2.weight.detach().numpy()
    w3 = net.conv3.weight.detach().numpy()[:, :, 0, 0]
    if granularity == "feature":
        if (cond, dec) == ("conv1", "conv2"):
            return bool(np.any(w2[du, cu] != 0))
        if (cond, dec) == ("conv1", "conv3"):
            return w3[du, cu] != 0
        if (cond, dec) == ("conv2", "conv3"):
            return w3[du, 2 + cu] != 0
        return (cond, dec) == ("conv3", "fc")
    (ci, cr, cc), (di, dr, dc) = np.unravel_index(cu, (2, 4, 4)), np.unravel_index(du, (2, 4, 4))
    if (cond, dec) == ("conv1", "conv2"):
        return abs(cr - dr) <= 1 and abs(cc - dc) <= 1 and w2[di, ci, cr - dr + 1, cc - dc + 1] != 0
    if (cond, dec) == ("conv1", "conv3"):
        return (cr, cc) == (dr, dc) and w3[di, ci] != 0
    if (cond, dec) == ("conv2", "conv3"):
        return (cr, cc) == (dr, dc) and w3[di, 2 + ci] != 0
    return (cond, dec) == ("conv3", "fc")


@pytest.mark.parametrize("granularity", ["neuron", "feature"])
def test_mcdc_pairs_and_coverage_on_a_concat_graph_equal_brute_force(granularity: str) -> None:
    net = _net()
    w = ModelWrapper(net, input_shape=(1, 4, 4), input_range=(-1.0, 1.0))
    assert w.feeders("conv3") == ["conv1", "conv2"]  # both sources of the concatenation
    ss = make_criterion("ss", w, granularity=granularity, max_pairs=10**6)
    n = {"conv1": 32, "conv2": 32, "conv3": 32, "fc": 2} if granularity == "neuron" else {
        "conv1": 2, "conv2": 2, "conv3": 2, "fc": 2}
    links = (("conv1", "conv2"), ("conv1", "conv3"), ("conv2", "conv3"), ("conv3", "fc"))
    want_ids = {f"ss:{c}[{a}]->{d}[{b}]" for c, d in links for a in range(n[c]) for b in range(n[d])
                if _connected(net, granularity, c, a, d, b)}
    assert {c.id for c in ss.conditions()} == want_ids
    # the gaps planted in the weights are no conditions
    missing = ({"ss:conv1[1]->conv3[0]", "ss:conv2[0]->conv3[1]", "ss:conv1[0]->conv2[1]"}
               if granularity == "feature" else {"ss:conv1[16]->conv3[0]", "ss:conv2[0]->conv3[16]"})
    assert not missing & {c.id for c in ss.conditions()}

    rng = np.random.default_rng(3)
    refs = rng.uniform(-1, 1, (60, 1, 4, 4))
    tests = np.clip(refs + rng.normal(0, 0.15, refs.shape), -1, 1)
    hand = [(_by_hand(net, r), _by_hand(net, t)) for r, t in zip(refs, tests, strict=True)]

    def values(h: dict[str, np.ndarray], layer: str) -> np.ndarray:
        v = h[layer]
        per_map = granularity == "feature" and v.ndim == 3
        return v.reshape(v.shape[0], -1).mean(axis=1) if per_map else v.reshape(-1)

    covered = set()
    for h1, h2 in hand:
        for cid in want_ids:
            cond = ss.condition(cid)
            flip = (values(h1, cond.cond_layer) > 0) != (values(h2, cond.cond_layer) > 0)
            d1, d2 = values(h1, cond.layer)[cond.unit], values(h2, cond.layer)[cond.unit]
            if flip[cond.cond_units[0]] and flip.sum() == 1 and (d1 > 0) != (d2 > 0):
                covered.add(cid)
    acts_ref = w.activations(torch.as_tensor(refs, dtype=torch.float32))
    acts_test = w.activations(torch.as_tensor(tests, dtype=torch.float32))
    assert ss.covered_by(acts_test, acts_ref) == covered
    assert any("->conv3" in cid and cid.startswith("ss:conv1") for cid in covered) or granularity == "feature"
