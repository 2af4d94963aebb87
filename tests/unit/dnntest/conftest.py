"""Small hand-built networks shared by the dnntest tests (fixtures); ``_toy_task`` (a synthetic
classification task) is importable from here."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).parent))


def _tiny_mlp() -> nn.Sequential:
    """2 -> 3 -> 2 -> 2 ReLU network with fixed weights."""
    net = nn.Sequential(nn.Linear(2, 3), nn.ReLU(), nn.Linear(3, 2), nn.ReLU(), nn.Linear(2, 2))
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([[1.0, -1.0], [0.5, 1.0], [-1.0, -0.5]]))
        net[0].bias.copy_(torch.tensor([0.0, -0.6, 0.7]))
        net[2].weight.copy_(torch.tensor([[1.0, -2.0, 1.0], [-1.0, 1.0, 0.5]]))
        net[2].bias.copy_(torch.tensor([0.1, -0.2]))
        net[4].weight.copy_(torch.tensor([[1.0, -1.0], [-1.0, 1.0]]))
        net[4].bias.copy_(torch.tensor([0.0, 0.05]))
    return net.eval()


def _tiny_cnn(seed: int = 0) -> nn.Sequential:
    """(1, 6, 6) -> conv 3 + BN + ReLU -> max-pool 2 -> conv 4 + ReLU -> linear 2 (seeded weights,
    non-trivial batch-norm statistics)."""
    torch.manual_seed(seed)
    net = nn.Sequential(
        nn.Conv2d(1, 3, 3, padding=1),
        nn.BatchNorm2d(3),
        nn.ReLU(),
        nn.MaxPool2d(2),
        nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.ReLU()),
        nn.Flatten(),
        nn.Dropout(0.1),
        nn.Linear(4 * 3 * 3, 2),
    )
    with torch.no_grad():
        net[1].running_mean.copy_(torch.tensor([0.1, -0.2, 0.05]))
        net[1].running_var.copy_(torch.tensor([0.5, 2.0, 1.5]))
        net[1].weight.copy_(torch.tensor([1.2, 0.7, -0.9]))
        net[1].bias.copy_(torch.tensor([0.1, 0.0, -0.1]))
    return net.eval()


@pytest.fixture
def tiny_mlp() -> nn.Sequential:
    return _tiny_mlp()


@pytest.fixture
def tiny_cnn() -> nn.Sequential:
    return _tiny_cnn()
