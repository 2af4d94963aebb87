"""The wrapper on general graphs (ResNet-style, DenseNet-style), judged by forward hooks on the modules,
the Jacobian from torch.func, and a brute-force coverage count on a tiny residual net."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from graph_nets import ResidualCNN, randomise_batch_norms, tiny_densenet, tiny_resnet
from torch import nn

from wamival.dnntest.coverage import make_criterion
from wamival.dnntest.engines import make_engine
from wamival.dnntest.engines.lp import _forward
from wamival.dnntest.model import ModelWrapper

#: for each layer, (module, "in" / "out", call number): where a forward hook sees its value
RESNET_LAYERS = {
    "conv1": ("bn1", "out", 0),
    "layer1.0.conv1": ("layer1.0.bn1", "out", 0),
    "layer1.0.conv2": ("layer1.0.bn2", "out", 0),
    "layer1.0.add": ("layer1.0.relu", "in", 1),
    "layer2.0.conv1": ("layer2.0.bn1", "out", 0),
    "layer2.0.conv2": ("layer2.0.bn2", "out", 0),
    "layer2.0.downsample.0": ("layer2.0.downsample.1", "out", 0),
    "layer2.0.add": ("layer2.0.relu", "in", 1),
    "fc": ("fc", "out", 0),
}
def _dense_block(block: str) -> dict[str, tuple[str, str, int]]:
    return {f"{block}.{i}.{name}": (f"{block}.{i}.{module}", "out", 0)
            for i in (0, 1) for name, module in (("norm1", "norm1"), ("conv1", "norm2"), ("conv2", "conv2"))}


DENSENET_LAYERS = {
    "stem": ("stem", "out", 0),
    **_dense_block("block1"),
    "transition.0": ("transition.0", "out", 0),
    "transition.2": ("transition.2", "out", 0),
    **_dense_block("block2"),
    "norm": ("norm", "out", 0),
    "classifier": ("classifier", "out", 0),
}


Where = dict[str, tuple[str, str, int]]


def _hooked(net: nn.Module, where: Where, x: torch.Tensor) -> dict[str, torch.Tensor]:
    """Layer values as hooks on the modules see them (inputs before the call: a ReLU may be in place)."""
    seen: dict[tuple[str, str], list[torch.Tensor]] = {}
    modules = dict(net.named_modules())
    handles = []
    for name in {m for m, _, _ in where.values()}:

        def pre(_m: nn.Module, inputs: tuple, name: str = name) -> None:
            seen.setdefault((name, "in"), []).append(inputs[0].clone())

        def post(_m: nn.Module, _inputs: tuple, output: torch.Tensor, name: str = name) -> None:
            seen.setdefault((name, "out"), []).append(output.clone())

        handles += [modules[name].register_forward_pre_hook(pre), modules[name].register_forward_hook(post)]
    try:
        net(x)
    finally:
        for h in handles:
            h.remove()
    return {layer: seen[(m, side)][k] for layer, (m, side, k) in where.items()}


@pytest.mark.parametrize(("make", "where"), [(tiny_resnet, RESNET_LAYERS), (tiny_densenet, DENSENET_LAYERS)])
def test_traced_activations_equal_forward_hooks(make, where) -> None:
    net = make(1)
    w = ModelWrapper(net, input_shape=(1, 8, 8))
    assert [li.name for li in w.layers] == list(where)
    x = torch.rand(5, 1, 8, 8, generator=torch.Generator().manual_seed(2))
    acts = w.activations(x)
    want = _hooked(net, where, x)
    for name in where:
        assert torch.max(torch.abs(acts[name] - want[name])) <= 1e-6, name
    assert torch.max(torch.abs(w.predict(x) - net(x))) <= 1e-6


def test_residual_layers_feed_both_branches() -> None:
    w = ModelWrapper(tiny_resnet(), input_shape=(1, 8, 8))
    assert w.feeders("layer1.0.add") == ["conv1", "layer1.0.conv2"]
    assert w.feeders("layer2.0.add") == ["layer2.0.conv2", "layer2.0.downsample.0"]
    assert w.feeders("layer2.0.downsample.0") == ["layer1.0.add"]
    w = ModelWrapper(tiny_densenet(), input_shape=(1, 8, 8))
    assert w.feeders("transition.0") == ["stem", "block1.0.conv2", "block1.1.conv2"]


@pytest.mark.parametrize(("make", "where"), [(tiny_resnet, RESNET_LAYERS), (tiny_densenet, DENSENET_LAYERS)])
def test_lp_encoding_is_the_jacobian_at_the_seed(make, where) -> None:
    """Each layer's affine map in the LP encoding (activation pattern fixed at the seed) equals the
    network's Jacobian there (torch.func on the modules, read through hooks)."""
    net = make(3).double()
    w = ModelWrapper(net, input_shape=(1, 8, 8))
    graph = w.affine_graph()
    x0 = torch.rand(1, 1, 8, 8, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    vals, pat = _forward(graph, x0, None, len(graph.ops) - 1)
    for name in where:
        node = graph.layer_node[name]
        n = int(np.prod(w.layer(name).shape))
        rows = graph.transpose(node, torch.eye(n, dtype=torch.float64).reshape(n, *w.layer(name).shape),
                               masks=pat.masks, pool_idx=pat.pool_idx).reshape(n, -1)
        jac = torch.func.jacrev(lambda x, name=name: _hooked(net, {name: where[name]}, x)[name])(x0)
        assert torch.max(torch.abs(rows - jac.reshape(n, -1))) <= 1e-5, name
        assert torch.max(torch.abs(vals[node] - _hooked(net, where, x0)[name])) <= 1e-9, name


class _TinyResidual(nn.Module):
    """(1, 4, 4) -> a = relu(conv1 x); s = conv2(a) + a; relu(s) -> linear 2."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(1, 2, 3, padding=1)
        self.conv2 = nn.Conv2d(2, 2, 3, padding=1)
        self.fc = nn.Linear(2 * 4 * 4, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = F.relu(self.conv1(x))
        s = self.conv2(a) + a
        return self.fc(torch.flatten(F.relu(s), 1))


def _tiny_residual() -> _TinyResidual:
    torch.manual_seed(5)
    net = _TinyResidual().eval()
    with torch.no_grad():
        net.conv2.weight[1, 0] = 0.0  # a structural gap: map 1 of conv2 does not read map 0 of conv1
        net.conv2.weight[0, 0, 1, 1] = 0.0  # add(0, y, x) reads conv1(0, y, x) only through the skip
    return net


def _by_hand(net: _TinyResidual, x: np.ndarray) -> dict[str, np.ndarray]:
    """The tiny net's layer values by explicit loops (float64)."""

    def conv(inp: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
        c_out, c_in = w.shape[:2]
        pad = np.pad(inp, ((0, 0), (1, 1), (1, 1)))
        out = np.zeros((c_out, 4, 4))
        for o, i, r, c in itertools.product(range(c_out), range(c_in), range(4), range(4)):
            out[o, r, c] += np.sum(pad[i, r : r + 3, c : c + 3] * w[o, i])
        return out + b[:, None, None]

    p = {k: v.detach().double().numpy() for k, v in net.state_dict().items()}
    h1 = conv(x, p["conv1.weight"], p["conv1.bias"])
    h2 = conv(np.maximum(h1, 0), p["conv2.weight"], p["conv2.bias"])
    s = h2 + np.maximum(h1, 0)
    out = p["fc.weight"] @ np.maximum(s, 0).reshape(-1) + p["fc.bias"]
    return {"conv1": h1, "conv2": h2, "add": s, "fc": out}


def test_coverage_on_a_tiny_residual_net_equals_brute_force() -> None:
    net = _tiny_residual()
    w = ModelWrapper(net, input_shape=(1, 4, 4))
    assert [li.name for li in w.layers] == ["conv1", "conv2", "add", "fc"]
    rng = np.random.default_rng(7)
    refs = rng.random((40, 1, 4, 4)) * 2 - 1
    tests = refs + rng.normal(0, 0.08, refs.shape)
    hand_ref = [_by_hand(net, x) for x in refs]
    hand_test = [_by_hand(net, x) for x in tests]
    acts_ref = w.activations(torch.as_tensor(refs, dtype=torch.float32))
    acts_test = w.activations(torch.as_tensor(tests, dtype=torch.float32))

    # neuron coverage: the layers that feed a ReLU (conv1, add); a unit is covered when relu(v) > 0.25
    nc = make_criterion("nc", w, threshold=0.25)
    want = {f"nc:{name}:{u}" for h in hand_ref for name in ("conv1", "add")
            for u in np.nonzero(np.maximum(h[name], 0).reshape(-1) > 0.25)[0]}
    assert nc.covered_by(acts_ref) == want and 0 < len(want) < len(nc.conditions())

    # sign-sign MC/DC per neuron: the pairs are exactly the structurally connected ones
    ss = make_criterion("ss", w, granularity="neuron", max_pairs=10**6)
    w2 = net.conv2.weight.detach().numpy()

    def connected(cond: str, cu: int, dec: str, du: int) -> bool:
        (ci, cr, cc), (di, dr, dc) = np.unravel_index(cu, (2, 4, 4)), np.unravel_index(du, (2, 4, 4))
        near = abs(cr - dr) <= 1 and abs(cc - dc) <= 1
        via_conv2 = near and w2[di, ci, cr - dr + 1, cc - dc + 1] != 0
        if (cond, dec) == ("conv1", "conv2"):
            return via_conv2
        if (cond, dec) == ("conv2", "add"):
            return (ci, cr, cc) == (di, dr, dc)
        if (cond, dec) == ("conv1", "add"):  # the skip only: the path through conv2 is conv2's pair
            return (ci, cr, cc) == (di, dr, dc)
        return (cond, dec) == ("add", "fc")

    sizes = {"conv1": 32, "conv2": 32, "add": 32, "fc": 2}
    pairs = [(c, d) for c, d in (("conv1", "conv2"), ("conv1", "add"), ("conv2", "add"), ("add", "fc"))]
    want_ids = {f"ss:{c}[{a}]->{d}[{b}]" for c, d in pairs for a in range(sizes[c]) for b in range(sizes[d])
                if connected(c, a, d, b)}
    assert {c.id for c in ss.conditions()} == want_ids
    covered = set()
    for h1, h2 in zip(hand_ref, hand_test, strict=True):
        for cid in want_ids:
            cond = ss.condition(cid)
            v1, v2 = h1[cond.cond_layer].reshape(-1), h2[cond.cond_layer].reshape(-1)
            flip = (v1 > 0) != (v2 > 0)
            d1, d2 = h1[cond.layer].reshape(-1)[cond.unit], h2[cond.layer].reshape(-1)[cond.unit]
            if flip[cond.cond_units[0]] and flip.sum() == 1 and (d1 > 0) != (d2 > 0):
                covered.add(cid)
    assert ss.covered_by(acts_test, acts_ref) == covered and covered


def test_lp_engine_covers_conditions_on_a_residual_cnn() -> None:
    torch.manual_seed(0)
    net = randomise_batch_norms(ResidualCNN(), 0)
    w = ModelWrapper(net, input_shape=(4, 21, 21))
    seed = np.random.default_rng(1).random((4, 21, 21)).astype(np.float32)
    nc = make_criterion("nc", w)
    ref = w.activations(torch.from_numpy(seed[None]))
    done = nc.covered_by(ref)
    todo = [c for c in nc.conditions() if c.id not in done and c.layer == "block2.add"][:3]
    engine = make_engine("lp", time_limit=20.0)
    found = 0
    for cond in todo:
        res = engine.search(w, nc, cond, seed, norm="linf", epsilon=0.1)
        if res.candidate is not None:
            found += 1
            acts = w.activations(torch.from_numpy(res.candidate[None]))
            assert nc.satisfied(cond, acts)[0] and res.distance <= 0.1 + 1e-6
            assert np.all(res.candidate >= 0) and np.all(res.candidate <= 1)
    assert found >= 1


def test_lp_engine_names_an_operation_it_cannot_encode() -> None:
    net = nn.Sequential(nn.Conv2d(1, 2, 3), nn.GELU(), nn.Flatten(), nn.Linear(2 * 4 * 4, 2)).eval()
    w = ModelWrapper(net, input_shape=(1, 6, 6))
    nc = make_criterion("nc", w)
    seed = np.full((1, 6, 6), 0.5, np.float32)
    with pytest.raises(ValueError, match=r"GELU at '1' is not one.*gradient and l0 engines"):
        make_engine("lp").search(w, nc, nc.conditions()[0], seed, norm="linf", epsilon=0.1)
    res = make_engine("gradient").search(w, nc, nc.conditions()[0], seed, norm="linf", epsilon=0.5)
    assert res.reason
