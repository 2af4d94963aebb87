"""Oracles: does a generated test input behave wrongly compared with its seed?"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

from wamival.dnntest.model import ModelWrapper

__all__ = ["ClassifierOracle", "HeatmapOracle", "Oracle", "heatmap_peaks"]


class Oracle(ABC):
    """Judge a test input against the seed it was made from (the engine already bounds the distance)."""

    @abstractmethod
    def is_adversarial(self, wrapper: ModelWrapper, seed_input: np.ndarray, test_input: np.ndarray) -> bool:
        """Both inputs of shape (*input_shape)."""


class ClassifierOracle(Oracle):
    """A classifier's arg-max label changes."""

    def is_adversarial(self, wrapper: ModelWrapper, seed_input: np.ndarray, test_input: np.ndarray) -> bool:
        out = wrapper.predict(torch.as_tensor(np.stack([seed_input, test_input]), dtype=torch.float32))
        labels = out.reshape(2, -1).argmax(dim=1)
        return bool(labels[0] != labels[1])


def heatmap_peaks(heat: np.ndarray, threshold: float) -> set[tuple[int, int]]:
    """Local maxima (3x3 neighbourhood) of a heat map (H, W) strictly above ``threshold``, as
    (x, y) = (column, row) cells."""
    t = torch.as_tensor(heat, dtype=torch.float64)[None, None]
    peak = (t == F.max_pool2d(t, 3, 1, 1)) & (t > threshold)
    rows, cols = np.nonzero(peak[0, 0].numpy())
    return {(int(c), int(r)) for r, c in zip(rows, cols, strict=False)}


class HeatmapOracle(Oracle):
    """A heat-map regressor: the set of predicted locations (local maxima above ``delta``) changes, or
    the heat map moves by more than ``max_change`` (max absolute difference).

    Parameters
    ----------
    postprocess : callable
        Model output (B, ...) -> heat maps (B, H, W), e.g. ``wamival.detect.cnn.heatmap`` for N_lp
        (sigmoid of the 225 logits reshaped to 15 x 15).
    delta : float
        Peak threshold (delta_lp).
    max_change : float
        Largest allowed absolute change of any heat-map cell.
    """

    def __init__(
        self,
        postprocess: Callable[[torch.Tensor], torch.Tensor],
        *,
        delta: float = 0.5,
        max_change: float = 0.5,
    ) -> None:
        if max_change <= 0:
            raise ValueError(f"max_change must be > 0, got {max_change}")
        self.postprocess = postprocess
        self.delta = float(delta)
        self.max_change = float(max_change)

    def is_adversarial(self, wrapper: ModelWrapper, seed_input: np.ndarray, test_input: np.ndarray) -> bool:
        out = wrapper.predict(torch.as_tensor(np.stack([seed_input, test_input]), dtype=torch.float32))
        heat = self.postprocess(out).detach().double().numpy()
        if heat.ndim != 3:
            raise ValueError(f"postprocess must return heat maps of shape (B, H, W), got {heat.shape}")
        if heatmap_peaks(heat[0], self.delta) != heatmap_peaks(heat[1], self.delta):
            return True
        return bool(np.abs(heat[0] - heat[1]).max() > self.max_change)
