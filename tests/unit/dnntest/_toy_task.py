"""A small synthetic classification task, for tests and benchmarks of the test generator on a network
architecture without trained weights (``bench/dnntest_speed.py`` imports it from here)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


def blob_task(n: int, *, channels: int = 4, size: int = 21, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Noise windows, half of them with a blob at the centre of every channel.

    Returns
    -------
    x : ndarray of shape (n, channels, size, size), float32 in [0, 1]
        Uniform noise in [0.3, 0.7]; label-1 windows add a Gaussian blob (sigma 2 px, amplitude +-0.3,
        bright or dark) at a centre jittered by up to 3 px.
    y : ndarray of shape (n,), int64
        1 when the blob is present.
    """
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.3, 0.7, size=(n, channels, size, size)).astype(np.float32)
    y = (np.arange(n) % 2).astype(np.int64)
    rng.shuffle(y)
    rows, cols = np.mgrid[0:size, 0:size]
    for i in np.nonzero(y)[0]:
        cy, cx = size // 2 + rng.integers(-3, 4, size=2)
        amp = 0.3 * rng.choice([-1.0, 1.0])
        blob = amp * np.exp(-((rows - cy) ** 2 + (cols - cx) ** 2) / (2 * 2.0**2))
        x[i] += blob.astype(np.float32)
    return np.clip(x, 0.0, 1.0), y


def train_classifier(
    model: nn.Module,
    x: np.ndarray,
    y: np.ndarray,
    *,
    steps: int = 200,
    batch: int = 32,
    lr: float = 1e-3,
    seed: int = 0,
) -> nn.Module:
    """Train ``model`` briefly with Adam and cross-entropy (seeded); returns it in eval mode."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    for _ in range(steps):
        idx = torch.randint(0, xt.shape[0], (batch,), generator=gen)
        opt.zero_grad()
        loss = nn.functional.cross_entropy(model(xt[idx]), yt[idx])
        loss.backward()
        opt.step()
    return model.eval()
