"""An empirical check of bounds: random points and PGD attacks inside each box never leave them.

The judge is the torch module itself, evaluated in float64 (the bounds claim to contain the network in
exact arithmetic; float64 is that up to ~1e-12 here), never the bounding code. For each box of a batch
it evaluates random points (uniform inside, and vertices: every element at one end of its interval) and
the end points of projected sign-gradient ascents and descents (PGD, in float32 for speed, restarted from
random points) on every bounded function, and counts the values outside their bounds. It cannot prove
bounds sound (the MILP on tiny networks, ``tests/unit/certify/test_bounds.py``, is the exact judge); it
finds unsound ones cheaply on thousands of windows of the real networks.

>>> import numpy as np, torch
>>> from wamival.certify.bounds import BoundedNetwork
>>> from wamival.certify.soundness import check_bounds
>>> from wamival.dnntest.model import ModelWrapper
>>> _ = torch.manual_seed(0)
>>> net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2)).eval()
>>> lower = torch.zeros((3, 4), dtype=torch.float64)
>>> upper = lower + 0.1
>>> low, high = BoundedNetwork(ModelWrapper(net, input_shape=(4,))).bounds_batch(lower, upper)
>>> report = check_bounds(net, lower, upper, np.eye(2), low, high, samples=16, pgd_steps=10)
>>> report.violations, report.boxes
(0, 3)
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

__all__ = ["SoundnessReport", "check_bounds"]


@dataclass(frozen=True)
class SoundnessReport:
    """What :func:`check_bounds` found.

    Attributes
    ----------
    boxes : int
    values : int
        Function values evaluated (points x rows).
    violations : int
        Values outside their bounds (by more than the tolerance): must be 0 for sound bounds.
    worst_excess : float
        The largest amount by which a value left its bounds (<= 0 when none did).
    reached : float
        The median over boxes and rows of the fraction of the bound interval the attacks reached
        (``(max - min) / (high - low)``): how tight the bounds are (1: exact).
    """

    boxes: int
    values: int
    violations: int
    worst_excess: float
    reached: float


def _project(x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    return torch.maximum(torch.minimum(x, hi), lo)


def check_bounds(model: nn.Module, lower: torch.Tensor, upper: torch.Tensor, spec: np.ndarray,
                 low: np.ndarray, high: np.ndarray, *, samples: int = 32, pgd_steps: int = 20,
                 restarts: int = 1, seed: int = 0, tolerance: float = 1e-9) -> SoundnessReport:
    """Check ``low <= spec @ model(x) <= high`` on sampled and attacked x of each box.

    Parameters
    ----------
    model : nn.Module
        The network (copied; the copy runs in float64 for the judgement, float32 for the attacks).
    lower, upper : Tensor of shape (B, *input shape)
        The boxes.
    spec : ndarray of shape (R, output size)
    low, high : ndarray of shape (B, R)
        The bounds to check.
    samples : int
        Random points per box (half uniform, half vertices).
    pgd_steps, restarts : int
        Sign-gradient steps of each attack, and attacks per direction per row per box.
    seed : int
    tolerance : float
        Values within this of a bound count as inside (float64 evaluation error).
    """
    lower = torch.as_tensor(lower, dtype=torch.float64)
    upper = torch.as_tensor(upper, dtype=torch.float64)
    spec64 = torch.as_tensor(np.asarray(spec), dtype=torch.float64)
    low_t, high_t = torch.as_tensor(low, dtype=torch.float64), torch.as_tensor(high, dtype=torch.float64)
    b, r = low_t.shape
    judge = copy.deepcopy(model).double().eval()
    fast = copy.deepcopy(model).float().eval()
    gen = torch.Generator().manual_seed(seed)
    seen_min = torch.full((b, r), np.inf, dtype=torch.float64)
    seen_max = torch.full((b, r), -np.inf, dtype=torch.float64)
    count = 0

    def judge_points(x: torch.Tensor) -> None:
        nonlocal seen_min, seen_max, count
        with torch.no_grad():
            values = judge(x.reshape(-1, *x.shape[2:])).reshape(b, x.shape[1], -1) @ spec64.T  # (B, P, R)
        seen_min = torch.minimum(seen_min, values.amin(dim=1))
        seen_max = torch.maximum(seen_max, values.amax(dim=1))
        count += values.numel()

    width = upper - lower
    lo1, w1 = lower[:, None], width[:, None]
    half = max(samples // 2, 1)
    uniform = lo1 + w1 * torch.rand((b, half, *lower.shape[1:]), generator=gen, dtype=torch.float64)
    vertex = lo1 + w1 * torch.randint(0, 2, (b, samples - half, *lower.shape[1:]), generator=gen).double()
    judge_points(torch.cat([uniform, vertex], dim=1))
    lo32, hi32 = lower.float(), upper.float()
    for row in range(r):
        for direction in (1.0, -1.0):
            for _ in range(restarts):
                x = (lower + width * torch.rand(lower.shape, generator=gen, dtype=torch.float64)).float()
                step = width.float() / 4
                for k in range(pgd_steps):
                    x = x.detach().requires_grad_(True)
                    value = (fast(x) @ spec64[row].float()).sum()
                    (grad,) = torch.autograd.grad(direction * value, x)
                    x = _project(x + step * grad.sign() * (0.5 ** (k * 3 / max(pgd_steps, 1))), lo32, hi32)
                # the end point in the judge's precision, inside the box (the float32 cast may leave it)
                judge_points(_project(x.detach().double(), lower, upper)[:, None])
    excess = torch.maximum(low_t - seen_min, seen_max - high_t)
    violations = int((excess > tolerance).sum())
    span = (high_t - low_t).clamp(min=1e-300)
    reached = float(((seen_max - seen_min) / span).median())
    return SoundnessReport(b, count, violations, float(excess.max()), reached)
