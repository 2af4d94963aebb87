import itertools

import numpy as np
import pytest
import torch

from wamival.dnntest.coverage import MCDC, DeepGauge, NeuronCoverage, make_criterion, profile
from wamival.dnntest.model import ModelWrapper


def _mlp_values(net, x: np.ndarray) -> list[np.ndarray]:
    """Pre-activations of the three layers of the tiny MLP, by hand in NumPy."""
    ws = [(net[i].weight.detach().double().numpy(), net[i].bias.detach().double().numpy()) for i in (0, 2, 4)]
    out, h = [], x.astype(np.float64)
    for k, (w, b) in enumerate(ws):
        pre = h @ w.T + b
        out.append(pre)
        h = np.maximum(pre, 0) if k < 2 else pre
    return out


def _inputs(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 2)).astype(np.float32)


def _brute_mcdc(kind: str, vals: list[np.ndarray], groups_of, sigma: float, h: float) -> set[str]:
    names = ["0", "2", "4"]
    out = set()
    n = vals[0].shape[0]
    for k in range(len(vals) - 1):
        groups = groups_of(vals[k].shape[1])
        for a, b in itertools.product(range(n), range(n)):
            v1, v2 = vals[k][a], vals[k][b]
            flip = [(v1[i] > 0) != (v2[i] > 0) for i in range(v1.size)]
            for g_index, g in enumerate(groups):
                if kind in ("ss", "sv"):
                    cond = all(flip[i] for i in g) and not any(flip[i] for i in range(v1.size) if i not in g)
                else:
                    cond = not any(flip) and max(abs(v2[i] - v1[i]) for i in g) <= h
                if not cond:
                    continue
                d1, d2 = vals[k + 1][a], vals[k + 1][b]
                for j in range(d1.size):
                    if kind in ("ss", "ds"):
                        dec = (d1[j] > 0) != (d2[j] > 0)
                    else:
                        same = (d1[j] > 0) == (d2[j] > 0)
                        dec = (
                            same
                            and d1[j] != 0
                            and (abs(d2[j]) >= sigma * abs(d1[j]) or abs(d2[j]) * sigma <= abs(d1[j]))
                        )
                    if dec:
                        out.add(f"{kind}:{names[k]}[{g_index}]->{names[k + 1]}[{j}]")
    return out


def _pairwise_cover(crit, acts):
    n = next(iter(acts.values())).shape[0]
    got = set()
    for a in range(n):
        ref = {k: v[a : a + 1].expand(n, *v.shape[1:]) for k, v in acts.items()}
        got |= crit.covered_by(acts, ref)
    return got


@pytest.mark.parametrize("kind", ["ss", "ds", "sv", "dv"])
@pytest.mark.parametrize("cond_ratio", [None, 0.6])
def test_mcdc_equals_brute_force(tiny_mlp, kind, cond_ratio):
    w = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1, 1))
    x = _inputs(30, 1)
    crit = MCDC(w, kind, granularity="neuron", cond_ratio=cond_ratio, value_ratio=1.5, distance=0.6)
    got = _pairwise_cover(crit, w.activations(torch.from_numpy(x)))

    def groups_of(n: int) -> list[list[int]]:
        size = 1 if cond_ratio is None else max(1, round(cond_ratio * n))
        return [list(range(s, min(s + size, n))) for s in range(0, n, size)]

    want = _brute_mcdc(kind, _mlp_values(tiny_mlp, x), groups_of, 1.5, 0.6)
    assert got == want
    assert 0 < len(want) <= len(crit.conditions())
    assert want <= {c.id for c in crit.conditions()}


def test_neuron_coverage_equals_brute_force(tiny_mlp):
    w = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1, 1))
    x = _inputs(5, 2)
    vals = _mlp_values(tiny_mlp, x)
    for thr in (0.0, 0.3):
        crit = NeuronCoverage(w, threshold=thr)
        want = {
            f"nc:{name}:{j}"
            for k, name in ((0, "0"), (1, "2"))
            for j in range(vals[k].shape[1])
            if any(max(v, 0) > thr for v in vals[k][:, j])
        }
        got = crit.covered_by(w.activations(torch.from_numpy(x)))
        assert got == want
        cov = crit.coverage(got)
        assert cov.total == 5 and cov.ratio == len(want) / 5
        assert sum(c for c, _ in cov.per_layer.values()) == len(want)


def test_feature_granularity_on_cnn(tiny_cnn):
    w = ModelWrapper(tiny_cnn, input_shape=(1, 6, 6))
    x = torch.rand(9, 1, 6, 6, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        pre = [tiny_cnn[:2](x), tiny_cnn[4][0](tiny_cnn[:4](x)), tiny_cnn(x)]
    maps = [
        p.reshape(9, p.shape[1], -1).mean(dim=2).double().numpy() if p.ndim == 4 else p.double().numpy()
        for p in pre
    ]
    relu_maps = [torch.relu(p).reshape(9, p.shape[1], -1).mean(dim=2).numpy() for p in pre[:2]]
    nc = NeuronCoverage(w, threshold=0.05, granularity="feature")
    want_nc = {
        f"nc:{name}:{u}"
        for name, m in zip(("0", "4.0"), relu_maps, strict=True)
        for u in range(m.shape[1])
        if (m[:, u] > 0.05).any()
    }
    assert nc.covered_by(w.activations(x)) == want_nc
    ss = MCDC(w, "ss", granularity="feature")
    got = _pairwise_cover(ss, w.activations(x))
    want = set()
    names = ["0", "4.0", "7"]
    for k in range(2):
        for a, b in itertools.product(range(9), range(9)):
            flip = (maps[k][a] > 0) != (maps[k][b] > 0)
            dflip = (maps[k + 1][a] > 0) != (maps[k + 1][b] > 0)
            for i in np.nonzero(flip)[0]:
                if flip.sum() == 1:
                    want |= {f"ss:{names[k]}[{i}]->{names[k + 1]}[{j}]" for j in np.nonzero(dflip)[0]}
    assert got == want
    assert len(ss.conditions()) == 3 * 4 + 4 * 2


def test_deepgauge_equals_brute_force(tiny_mlp):
    w = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1, 1))
    train, test = _inputs(40, 3) * 0.5, _inputs(12, 4)
    prof = profile(w, train)
    tv, sv = _mlp_values(tiny_mlp, train), _mlp_values(tiny_mlp, test)
    names = ["0", "2", "4"]
    for k in range(3):
        np.testing.assert_allclose(prof.low[names[k]], tv[k].min(axis=0), atol=1e-6)
        np.testing.assert_allclose(prof.high[names[k]], tv[k].max(axis=0), atol=1e-6)
    acts = w.activations(torch.from_numpy(test))
    want = {"kmnc": set(), "nbc": set(), "snac": set(), "topk": set()}
    kk = 4
    for k, name in enumerate(names):
        lo, hi = prof.low[name], prof.high[name]
        v = sv[k]
        for u in range(v.shape[1]):
            for val in v[:, u]:
                if lo[u] <= val <= hi[u]:
                    width = (hi[u] - lo[u]) / kk
                    sec = kk - 1 if val == hi[u] else int(np.floor((val - lo[u]) / width))
                    want["kmnc"].add(f"kmnc:{name}:{u}:{sec}")
                if val < lo[u]:
                    want["nbc"].add(f"nbc:{name}:{u}:low")
                if val > hi[u]:
                    want["nbc"].add(f"nbc:{name}:{u}:high")
                    want["snac"].add(f"snac:{name}:{u}:high")
        for row in v:
            for u in sorted(range(row.size), key=lambda i: -row[i])[:2]:
                want["topk"].add(f"topk:{name}:{u}")
    for kind in want:
        crit = DeepGauge(w, kind, prof, k=kk, top=2)
        assert crit.covered_by(acts) == want[kind], kind
    assert want["nbc"] and want["kmnc"]


@pytest.mark.parametrize("name", ["nc", "ss", "sv", "kmnc", "topk"])
def test_satisfied_agrees_with_covered_by(tiny_mlp, name):
    w = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1, 1))
    x = torch.from_numpy(_inputs(10, 5))
    acts = w.activations(x)
    crit = make_criterion(name, w, granularity="neuron", prof=profile(w, x[:5].numpy()), k=3)
    ref = {k: v[:1].expand(10, *v.shape[1:]) for k, v in acts.items()}
    covered = crit.covered_by(acts, ref) if crit.pairwise else crit.covered_by(acts)
    for c in crit.conditions():
        assert bool(crit.satisfied(c, acts, ref).any()) == (c.id in covered), c.id


def test_sampled_pairs_are_seeded_and_bounded():
    from wamival.detect.cnn import DetectionRefinementNet

    w = ModelWrapper(DetectionRefinementNet(), input_shape=(4, 21, 21))
    feat = MCDC(w, "ss")
    assert len(feat.conditions()) == 32 * 32 + 32 * 64 + 64 * 128 + 128 * 2
    a = MCDC(w, "ss", granularity="neuron", max_pairs=500, seed=3)
    b = MCDC(w, "ss", granularity="neuron", max_pairs=500, seed=3)
    assert a.sampled and 400 <= len(a.conditions()) <= 500
    assert [c.id for c in a.conditions()] == [c.id for c in b.conditions()]
    first = [c for c in a.conditions() if c.cond_layer == "layers.0"]
    assert first
    for c in first:  # 3x3 convolution with padding 1: connected neurons are spatial neighbours
        (_, y, x), (_, yd, xd) = (
            np.unravel_index(c.cond_units[0], (32, 21, 21)),
            np.unravel_index(c.unit, (32, 21, 21)),
        )
        assert abs(int(y) - int(yd)) <= 1 and abs(int(x) - int(xd)) <= 1


def test_bad_parameters():
    from torch import nn

    w = ModelWrapper(nn.Sequential(nn.Linear(2, 2), nn.ReLU(), nn.Linear(2, 2)), input_shape=(2,))
    with pytest.raises(ValueError, match="cond_ratio"):
        MCDC(w, "ss", cond_ratio=1.5)
    with pytest.raises(ValueError, match="granularity"):
        NeuronCoverage(w, granularity="pixel")
    with pytest.raises(ValueError, match="profile"):
        make_criterion("kmnc", w)
    with pytest.raises(ValueError, match="unknown criterion"):
        make_criterion("bogus", w)


def test_criteria_by_name_with_their_defaults(tiny_mlp):
    """``make_criterion`` builds each family on the given network with the documented defaults:
    per-neuron MC/DC keeps at most 20,000 sampled pairs (here fewer exist, so all of them), and
    misclassification's one condition sits on that network's output layer."""
    from wamival.detect.cnn import DetectionRefinementNet
    from wamival.dnntest.coverage import Misclassification

    w = ModelWrapper(tiny_mlp, input_shape=(2,), input_range=(-1, 1))
    mis = make_criterion("misclassify", w)
    assert isinstance(mis, Misclassification) and [c.layer for c in mis.conditions()] == ["4"]
    big = ModelWrapper(DetectionRefinementNet(), input_shape=(4, 21, 21))
    default = make_criterion("ss", big, granularity="neuron", seed=2)
    explicit = MCDC(big, "ss", granularity="neuron", seed=2, max_pairs=20000)
    assert [c.id for c in default.conditions()] == [c.id for c in explicit.conditions()]
    assert default.sampled
