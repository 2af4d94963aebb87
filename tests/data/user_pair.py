"""A user's CNN pair for the tracker (a test fixture imported as ``user_pair:make_pair``): a small
residual N_dr and a small N_lp with the shipped pair's contract ((B, 4, 21, 21) -> (B, 2) and
(B, 4, 45, 45) -> (B, 225)); neither declares ``window`` or ``n_previous``, so the configuration's
``cnn`` section fills them in."""

from __future__ import annotations

import torch
from torch import nn


class ResidualDR(nn.Module):
    """conv 8 + BN + ReLU, a residual block of two 3x3 convs, max-pool 2, adaptive average pool to 5x5,
    linear 2."""

    def __init__(self, channels: int = 4) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(channels, 8, 3, padding=1), nn.BatchNorm2d(8), nn.ReLU())
        self.conv1 = nn.Conv2d(8, 8, 3, padding=1)
        self.bn1 = nn.BatchNorm2d(8)
        self.conv2 = nn.Conv2d(8, 8, 3, padding=1)
        self.bn2 = nn.BatchNorm2d(8)
        self.pool = nn.MaxPool2d(2)
        self.squeeze = nn.AdaptiveAvgPool2d(5)
        self.fc = nn.Linear(8 * 25, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.stem(x)
        h = torch.relu(self.bn2(self.conv2(torch.relu(self.bn1(self.conv1(h))))) + h)
        return self.fc(torch.flatten(self.squeeze(self.pool(h)), 1))


class SmallLP(nn.Module):
    """conv 8 + ReLU, max-pool 3 (45 -> 15), conv 1x1 to one map: a 15x15 heat map, flattened."""

    def __init__(self, channels: int = 4) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(channels, 8, 3, padding=1), nn.ReLU(), nn.MaxPool2d(3),
                                  nn.Conv2d(8, 1, 1), nn.Flatten())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


def make_pair() -> tuple[nn.Module, nn.Module]:
    torch.manual_seed(0)
    return ResidualDR(), SmallLP()


def make_wrong_channels() -> tuple[nn.Module, nn.Module]:
    return ResidualDR(channels=3), SmallLP()


def make_wrong_output() -> dict[str, nn.Module]:
    return {"dr": ResidualDR(), "lp": nn.Sequential(nn.Conv2d(4, 1, 3), nn.Flatten())}
