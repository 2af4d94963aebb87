"""The soundness check: silent on sound bounds, and it catches unsound ones (planted here)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from wamival.certify.bounds import BoundedNetwork
from wamival.certify.soundness import check_bounds
from wamival.dnntest.model import ModelWrapper


def _net(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Conv2d(2, 4, 3), nn.ReLU(), nn.MaxPool2d(2), nn.Flatten(),
                         nn.Linear(4 * 3 * 3, 8), nn.ReLU(), nn.Linear(8, 2)).eval()


def _boxes(seed: int, n: int = 40, radius: float = 0.02) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    centres = rng.uniform(0.1, 0.9, (n, 2, 8, 8))
    return torch.from_numpy(centres - radius), torch.from_numpy(centres + radius)


SPEC = np.array([[-1.0, 1.0], [1.0, 0.0]])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("method", ["interval", "crown"])
def test_sound_bounds_pass_and_the_attacks_come_close_to_them(dtype, method):
    net = _net(0)
    lower, upper = _boxes(0)
    bounded = BoundedNetwork(ModelWrapper(net, input_shape=(2, 8, 8)), dtype=dtype, refine_limit=64)
    low, high = bounded.bounds_batch(lower, upper, torch.from_numpy(SPEC), method=method)
    report = check_bounds(net, lower, upper, SPEC, low, high, samples=16, pgd_steps=15)
    assert report.violations == 0 and report.boxes == 40
    assert report.values == 40 * 2 * (16 + 2 * 2)  # points x rows, and two attacks per row
    assert 0.05 < report.reached <= 1.0  # the attacks explore the box: the check is not vacuous


def test_a_bound_that_drops_a_term_is_caught():
    """Bounds computed for the network without its output bias (a dropped term) are unsound for the
    network itself; so are the true bounds shrunk by a tenth of their width about their centre."""
    net = _net(1)
    lower, upper = _boxes(1)
    dropped = copy.deepcopy(net)
    with torch.no_grad():
        dropped[-1].bias.zero_()
    bounded = BoundedNetwork(ModelWrapper(dropped, input_shape=(2, 8, 8)), dtype=torch.float32)
    low, high = bounded.bounds_batch(lower, upper, torch.from_numpy(SPEC))
    report = check_bounds(net, lower, upper, SPEC, low, high, samples=16, pgd_steps=15)
    assert report.violations > 0 and report.worst_excess > 0
    # in small boxes the attacks reach CROWN's bounds (most ReLUs stable): shrinking them is caught
    lower, upper = _boxes(1, radius=0.005)
    true_low, true_high = BoundedNetwork(ModelWrapper(net, input_shape=(2, 8, 8))).bounds_batch(
        lower, upper, torch.from_numpy(SPEC), method="crown")
    centre, half = (true_low + true_high) / 2, (true_high - true_low) / 2
    shrunk = check_bounds(net, lower, upper, SPEC, centre - 0.9 * half, centre + 0.9 * half, samples=16,
                          pgd_steps=15)
    assert shrunk.violations > 0
