"""The two CNNs of the detector (PyTorch).

Convention: inputs are float32 tensors of shape (B, N + 1, S, S): channel 0 is the current frame's
window, channels 1..N the same window in the N previous frames aligned to the current one (most
recent first); grey levels are scaled to [0, 1] by dividing by 255 (the same in training and inference,
see :func:`normalise_windows`). Both networks return raw scores (logits); :func:`vehicle_probability`
and :func:`heatmap` turn them into N_dr's probability and N_lp's 15x15 heat map.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

__all__ = [
    "DetectionRefinementNet",
    "heatmap",
    "LocationPredictionNet",
    "normalise_windows",
    "vehicle_probability",
]


def _conv_block(c_in: int, c_out: int) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, kernel_size=3, padding=1), nn.BatchNorm2d(c_out), nn.ReLU()]


class DetectionRefinementNet(nn.Module):
    """N_dr: (B, N + 1, 21, 21) windows -> (B, 2) logits for (not vehicle, vehicle).

    conv 32 + BN + ReLU, conv 32 + BN + ReLU, max-pool 2, conv 64 + BN + ReLU,
    linear 128 + BN + ReLU, linear 2.
    """

    def __init__(self, n_previous: int = 3, window: int = 21) -> None:
        super().__init__()
        self.n_previous = n_previous
        self.window = window
        pooled = window // 2
        self.layers = nn.Sequential(
            *_conv_block(n_previous + 1, 32),
            *_conv_block(32, 32),
            nn.MaxPool2d(2),
            *_conv_block(32, 64),
            nn.Flatten(),
            nn.Linear(64 * pooled * pooled, 128),
            nn.BatchNorm1d(128),
            nn.ReLU(),
            nn.Linear(128, 2),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class LocationPredictionNet(nn.Module):
    """N_lp: (B, N + 1, 45, 45) windows -> (B, 225) logits of a 15x15 heat map (row-major).

    conv 32, conv 32, max-pool 2, conv 64, conv 64 (each with BN + ReLU), linear 256 + BN + ReLU,
    linear 225.
    """

    def __init__(self, n_previous: int = 3, window: int = 45, output: int = 15) -> None:
        super().__init__()
        self.n_previous = n_previous
        self.window = window
        self.output = output
        pooled = window // 2
        self.layers = nn.Sequential(
            *_conv_block(n_previous + 1, 32),
            *_conv_block(32, 32),
            nn.MaxPool2d(2),
            *_conv_block(32, 64),
            *_conv_block(64, 64),
            nn.Flatten(),
            nn.Linear(64 * pooled * pooled, 256),
            nn.BatchNorm1d(256),
            nn.ReLU(),
            nn.Linear(256, output * output),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


def normalise_windows(windows: np.ndarray) -> torch.Tensor:
    """uint8 windows of shape (B, C, S, S) -> float32 tensor in [0, 1] (divide by 255)."""
    return torch.from_numpy(np.ascontiguousarray(windows, dtype=np.float32) / 255.0)


def vehicle_probability(logits: torch.Tensor) -> torch.Tensor:
    """N_dr logits (B, 2) -> probability of "vehicle", shape (B,)."""
    return torch.softmax(logits, dim=1)[:, 1]


def heatmap(logits: torch.Tensor, output: int = 15) -> torch.Tensor:
    """N_lp logits (B, output**2) -> heat map in [0, 1], shape (B, output, output)."""
    return torch.sigmoid(logits).reshape(-1, output, output)
