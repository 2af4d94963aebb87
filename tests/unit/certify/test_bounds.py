"""The certification bounds against exact answers: a MILP on tiny networks, brute force, attacks.

The judge is never the bounds code: the MILP (scipy's HiGHS) encodes the network from its torch modules
(convolutions turned into dense matrices by applying them to unit vectors), with big-M constants from
the weights' norms, so an unsound bound is caught whatever the bounding code does.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import Bounds, LinearConstraint, milp
from torch import nn

from wamival.certify.bounds import BoundedNetwork, input_box
from wamival.dnntest.model import ModelWrapper


def tiny_net(seed: int, *, pool: bool = True, residual: bool = False) -> nn.Module:
    torch.manual_seed(seed)

    class Tiny(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.conv = nn.Conv2d(1, 2, 3, padding=1)
            self.bn = nn.BatchNorm2d(2)
            self.conv2 = nn.Conv2d(2, 2, 3, padding=1)
            self.pool = nn.MaxPool2d(2) if pool else nn.Identity()
            side = 3 if pool else 6
            self.fc = nn.Linear(2 * side * side, 4)
            self.out = nn.Linear(4, 3)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            h = torch.relu(self.bn(self.conv(x)))
            if residual:
                h = torch.relu(self.conv2(h) + h)
            h = self.pool(h)
            return self.out(torch.relu(self.fc(h.flatten(1))))

    net = Tiny()
    with torch.no_grad():  # non-trivial batch-norm statistics, so folding is exercised
        net.bn.running_mean.uniform_(-0.2, 0.2)
        net.bn.running_var.uniform_(0.5, 2.0)
        net.bn.weight.uniform_(0.5, 1.5)
        net.bn.bias.uniform_(-0.2, 0.2)
    return net.eval()


def dense(module: nn.Module, in_shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """An affine torch module (conv, linear, conv + bn) as a dense matrix on flattened vectors."""
    n = int(np.prod(in_shape))
    with torch.no_grad():
        zero = module(torch.zeros((1, *in_shape), dtype=torch.float64)).reshape(-1)
        basis = torch.eye(n, dtype=torch.float64).reshape(n, *in_shape)
        cols = module(basis).reshape(n, -1) - zero
    return cols.T.numpy(), zero.numpy()


class Milp:
    """A MILP over flattened layer values: x (input), then one block of variables per layer. Each
    variable carries its own interval (dense numpy interval arithmetic, independent of the code under
    test), which gives every ReLU and max-pool its big-M constants."""

    def __init__(self, lower: np.ndarray, upper: np.ndarray) -> None:
        self.lb, self.ub, self.integer = list(lower), list(upper), [0] * len(lower)
        self.rows: list[tuple[dict[int, float], float, float]] = []

    def new(self, lo: np.ndarray, hi: np.ndarray, integer: int = 0) -> np.ndarray:
        start = len(self.lb)
        self.lb += list(lo)
        self.ub += list(hi)
        self.integer += [integer] * len(lo)
        return np.arange(start, start + len(lo))

    def box(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.lb)[v], np.array(self.ub)[v]

    def affine(self, x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
        lo, hi = self.box(x)
        c, r = (lo + hi) / 2, (hi - lo) / 2
        z = self.new(w @ c + b - np.abs(w) @ r - 1e-9, w @ c + b + np.abs(w) @ r + 1e-9)
        for i in range(w.shape[0]):  # z_i - w_i x = b_i
            coef = {int(z[i]): 1.0}
            for j in np.flatnonzero(w[i]):
                coef[int(x[j])] = coef.get(int(x[j]), 0.0) - float(w[i, j])
            self.rows.append((coef, float(b[i]), float(b[i])))
        return z

    def relu(self, z: np.ndarray) -> np.ndarray:
        lo, hi = self.box(z)
        y = self.new(np.zeros(len(z)), np.maximum(hi, 0))
        for zi, yi, low, u in zip(z, y, lo, hi, strict=True):
            if low >= 0:
                self.rows.append(({int(yi): 1.0, int(zi): -1.0}, 0.0, 0.0))
            elif u <= 0:
                self.rows.append(({int(yi): 1.0}, 0.0, 0.0))
            else:
                a = int(self.new(np.zeros(1), np.ones(1), integer=1)[0])
                self.rows.append(({int(yi): 1.0, int(zi): -1.0}, 0.0, np.inf))          # y >= z
                self.rows.append(({int(yi): 1.0, int(zi): -1.0, a: -low}, -np.inf, -low))  # y <= z - l(1-a)
                self.rows.append(({int(yi): 1.0, a: -u}, -np.inf, 0.0))                # y <= u a
        return y

    def maxpool(self, x: np.ndarray, shape: tuple[int, int, int], k: int = 2) -> np.ndarray:
        c, h, w = shape
        idx = x.reshape(c, h, w)
        out = []
        for ch in range(c):
            for r in range(0, h - h % k, k):
                for s in range(0, w - w % k, k):
                    members = idx[ch, r:r + k, s:s + k].reshape(-1)
                    lo, hi = self.box(members)
                    y = int(self.new(lo.max(keepdims=True), hi.max(keepdims=True))[0])
                    d = self.new(np.zeros(len(members)), np.ones(len(members)), integer=1)
                    self.rows.append(({int(j): 1.0 for j in d}, 1.0, 1.0))
                    big = hi.max() - lo.min()
                    for mi, di in zip(members, d, strict=True):
                        self.rows.append(({y: 1.0, int(mi): -1.0}, 0.0, np.inf))  # y >= x_i
                        # y <= x_i + big (1 - d_i)
                        self.rows.append(({y: 1.0, int(mi): -1.0, int(di): big}, -np.inf, big))
                    out.append(y)
        return np.array(out)

    def solve(self, objective: dict[int, float]) -> float:
        n = len(self.lb)
        c = np.zeros(n)
        for j, v in objective.items():
            c[j] = v
        mat = np.zeros((len(self.rows), n))
        lo, hi = np.zeros(len(self.rows)), np.zeros(len(self.rows))
        for r, (coef, a, b) in enumerate(self.rows):
            for j, v in coef.items():
                mat[r, j] = v
            lo[r], hi[r] = a, b
        res = milp(c, constraints=LinearConstraint(mat, lo, hi), integrality=np.array(self.integer),
                   bounds=Bounds(np.array(self.lb), np.array(self.ub)), options={"mip_rel_gap": 1e-9})
        assert res.success, res.message
        return float(res.fun)


def exact_extremes(net: nn.Module, lower: np.ndarray, upper: np.ndarray, spec: np.ndarray,
                   *, pool: bool, residual: bool) -> tuple[np.ndarray, np.ndarray]:
    net = net.double()
    m = Milp(lower.reshape(-1), upper.reshape(-1))
    x = np.arange(lower.size)
    conv_bn = nn.Sequential(net.conv, net.bn)
    w, b = dense(conv_bn, (1, 6, 6))
    h = m.relu(m.affine(x, w, b))
    if residual:
        w2, b2 = dense(net.conv2, (2, 6, 6))
        z = m.affine(h, w2 + np.eye(len(h)), b2)
        h = m.relu(z)
    if pool:
        h = m.maxpool(h, (2, 6, 6))
    w3, b3 = dense(net.fc, (h.size,))
    h = m.relu(m.affine(h, w3, b3))
    w4, b4 = dense(net.out, (4,))
    out = m.affine(h, w4, b4)
    lows, highs = [], []
    for row in spec:
        obj = {int(o): float(v) for o, v in zip(out, row, strict=True) if v}
        lows.append(m.solve(obj))
        highs.append(-m.solve({j: -v for j, v in obj.items()}))
    return np.array(lows), np.array(highs)


CASES = [(seed, pool, residual, dtype) for seed in (0, 1, 2)
         for pool, residual in ((True, False), (False, True)) for dtype in (torch.float64, torch.float32)]


@pytest.mark.parametrize(("seed", "pool", "residual", "dtype"), CASES)
def test_bounds_contain_the_milp_extremes_and_crown_lies_within_interval(seed, pool, residual, dtype):
    net = tiny_net(seed, pool=pool, residual=residual)
    rng = np.random.default_rng(seed)
    centre = rng.uniform(0.2, 0.8, (1, 6, 6))
    radius = 0.03
    lower, upper = centre - radius, centre + radius
    spec = np.array([[1.0, 0, 0], [0, 0, 1.0], [1.0, -1.0, 0]])
    bounded = BoundedNetwork(ModelWrapper(net, input_shape=(1, 6, 6)), refine_limit=10_000, dtype=dtype)
    box = torch.from_numpy(lower), torch.from_numpy(upper)
    ilo, ihi = bounded.bounds(*box, torch.from_numpy(spec), method="interval")
    clo, chi = bounded.bounds(*box, torch.from_numpy(spec), method="crown")
    elo, ehi = exact_extremes(net, lower, upper, spec, pool=pool, residual=residual)
    tol = 1e-6
    assert np.all(clo <= elo + tol) and np.all(ehi <= chi + tol), (clo, elo, ehi, chi)
    assert np.all(ilo <= clo + tol) and np.all(chi <= ihi + tol)
    # and the exact extremes are reached: the MILP is not just a loose bound itself
    with torch.no_grad():
        samples = torch.from_numpy(rng.uniform(lower, upper, (4000, 1, 6, 6)))
        values = net.double()(samples).numpy() @ spec.T
    assert np.all(values.min(0) >= elo - tol) and np.all(values.max(0) <= ehi + tol)


def test_crown_is_tighter_than_interval_where_relus_are_unstable():
    net = tiny_net(4, pool=False, residual=True)
    x = np.random.default_rng(4).uniform(0.2, 0.8, (1, 6, 6))
    bounded = BoundedNetwork(ModelWrapper(net, input_shape=(1, 6, 6)))
    box = torch.from_numpy(x - 0.2), torch.from_numpy(x + 0.2)
    ilo, ihi = bounded.bounds(*box, method="interval")
    clo, chi = bounded.bounds(*box, method="crown")
    assert np.all(ilo <= clo) and np.all(chi <= ihi)
    assert np.sum(ihi - ilo) > 1.2 * np.sum(chi - clo)


def test_bounds_are_exact_on_a_degenerate_box():
    net = tiny_net(3)
    x = np.random.default_rng(3).uniform(0, 1, (1, 6, 6))
    bounded = BoundedNetwork(ModelWrapper(net, input_shape=(1, 6, 6)))
    lo, hi = bounded.bounds(torch.from_numpy(x), torch.from_numpy(x))
    with torch.no_grad():
        y = net.double()(torch.from_numpy(x[None])).numpy()[0]
    np.testing.assert_allclose(lo, y, atol=1e-9)
    np.testing.assert_allclose(hi, y, atol=1e-9)


def test_input_box_is_every_uint8_window_within_the_levels_clipped_to_the_pixel_range():
    w = np.array([[[0, 1, 128, 254, 255]]], np.uint8)
    lo, hi = input_box(w, 2)
    np.testing.assert_allclose(lo.numpy() * 255, [[[0, 0, 126, 252, 253]]])
    np.testing.assert_allclose(hi.numpy() * 255, [[[2, 3, 130, 255, 255]]])
    with pytest.raises(ValueError, match="uint8"):
        input_box(w.astype(np.float32), 2)
    with pytest.raises(ValueError, match="levels"):
        input_box(w, -1)


def _amplifier(seed: int) -> nn.Module:
    """Large weights and biases that cancel: the float32 rounding of a forward pass is ~1e-3 here."""
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Conv2d(1, 8, 3), nn.ReLU(), nn.Flatten(), nn.Linear(8 * 16, 16), nn.ReLU(),
                        nn.Linear(16, 3)).double().eval()
    with torch.no_grad():
        for m in net:
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                m.weight.mul_(300.0)
                m.bias.uniform_(-50.0, 50.0)
    return net


@pytest.mark.parametrize("method", ["interval", "crown"])
def test_float32_bounds_contain_the_exact_network_despite_their_rounding(method):
    """On networks whose float32 passes are off by ~1e-3, float32 bounds of point boxes (and of tiny
    ones) contain the network evaluated in float64 at those points: the rounding allowance covers the
    float32 arithmetic (with it removed, KAPPA = 0, this fails)."""
    rng = np.random.default_rng(0)
    for seed in range(3):
        net = _amplifier(seed)
        bounded = BoundedNetwork(ModelWrapper(net, input_shape=(1, 6, 6)), dtype=torch.float32,
                                 refine_limit=10_000)
        # float32 numbers, so the point boxes are not widened by rounding them into float32
        points = rng.uniform(0, 1, (24, 1, 6, 6)).astype(np.float32).astype(np.float64)
        for radius in (0.0, 1e-7):
            low, high = bounded.bounds_batch(torch.from_numpy(points - radius),
                                             torch.from_numpy(points + radius), method=method)
            with torch.no_grad():
                exact = net(torch.from_numpy(points)).numpy()
            assert np.all(low <= exact) and np.all(exact <= high), (seed, radius, (exact - low).min(),
                                                                   (high - exact).min())
        with torch.no_grad():  # and the check has teeth: float32 itself is off here
            fast = net.float()(torch.from_numpy(points).float()).double().numpy()
            net.double()
        assert np.abs(fast - exact).max() > 1e-5


def test_a_batch_of_boxes_is_bounded_as_each_box_alone():
    net = tiny_net(5)
    bounded = BoundedNetwork(ModelWrapper(net, input_shape=(1, 6, 6)), dtype=torch.float32)
    rng = np.random.default_rng(5)
    centres = rng.uniform(0.2, 0.8, (5, 1, 6, 6))
    radii = rng.uniform(0.0, 0.05, (5, 1, 1, 1))
    low, high = bounded.bounds_batch(torch.from_numpy(centres - radii), torch.from_numpy(centres + radii))
    for b in range(5):
        lo, hi = bounded.bounds(torch.from_numpy(centres[b] - radii[b]),
                                torch.from_numpy(centres[b] + radii[b]))
        np.testing.assert_allclose(low[b], lo, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(high[b], hi, rtol=1e-5, atol=1e-5)


def test_float32_bounds_refuse_reduced_precision_products():
    bounded = BoundedNetwork(ModelWrapper(tiny_net(6), input_shape=(1, 6, 6)), dtype=torch.float32)
    x = torch.zeros((1, 6, 6), dtype=torch.float64)
    before = torch.get_float32_matmul_precision()
    try:
        torch.set_float32_matmul_precision("medium")
        with pytest.raises(ValueError, match="highest"):
            bounded.bounds(x, x)
    finally:
        torch.set_float32_matmul_precision(before)
