"""Neuron coverage: unit ``u`` of a hidden (ReLU) layer is covered when its activation ``relu(value)``
(per neuron) or the map's mean ``relu`` (per feature map) exceeds ``threshold``."""

from __future__ import annotations

import numpy as np
import torch

from wamival.dnntest.coverage.base import (
    Acts,
    Condition,
    Criterion,
    Requirement,
    n_units,
    to_numpy,
    unit_values,
)
from wamival.dnntest.model import ModelWrapper

__all__ = ["NeuronCoverage"]


class NeuronCoverage(Criterion):
    """Neuron coverage: relu(value) > ``threshold`` (per feature map: the map's mean relu)."""

    name = "nc"

    def __init__(self, wrapper: ModelWrapper, *, threshold: float = 0.0, granularity: str = "neuron") -> None:
        super().__init__(wrapper, granularity)
        if threshold < 0:
            raise ValueError(f"threshold must be >= 0, got {threshold}")
        self.threshold = float(threshold)
        self._set_conditions(
            [
                Condition(f"nc:{li.name}:{u}", self.name, li.name, u)
                for li in wrapper.layers
                if li.relu
                for u in range(n_units(li, granularity))
            ]
        )

    def _post(self, acts: Acts, layer: str) -> np.ndarray:
        act = torch.relu(acts[layer])
        return to_numpy(unit_values(act, self.wrapper.layer(layer), self.granularity))

    def covered_by(self, acts: Acts, reference: Acts | None = None) -> set[str]:
        out: set[str] = set()
        for li in self.wrapper.layers:
            if li.relu:
                hit = np.nonzero((self._post(acts, li.name) > self.threshold).any(axis=0))[0]
                out.update(f"nc:{li.name}:{u}" for u in hit)
        return out

    def satisfied(self, cond: Condition, acts: Acts, reference: Acts | None = None) -> np.ndarray:
        return self._post(acts, cond.layer)[:, cond.unit] > self.threshold

    def requirements(self, cond: Condition, reference: Acts | None = None) -> list[Requirement] | str:
        info = self.wrapper.layer(cond.layer)
        if info.kind == "conv" and self.granularity == "feature" and reference is not None:
            # mean(relu(u)) >= sum_{i in S} u_i / HW for any set S of the map's neurons; S = the neurons
            # active at the reference (or its largest one) gives a sound, tight linear target.
            u = reference[cond.layer][0, cond.unit].reshape(-1).detach().double().numpy()
            mask = u > 0
            if not mask.any():
                mask = np.arange(u.size) == int(np.argmax(u))
            return [
                Requirement(
                    cond.layer,
                    np.array([cond.unit]),
                    np.array([self.threshold]),
                    np.array([np.inf]),
                    weights=(mask / u.size)[None],
                )
            ]
        # mean(value) > t implies mean(relu(value)) > t, and per neuron the two are the same.
        return [
            Requirement(cond.layer, np.array([cond.unit]), np.array([self.threshold]), np.array([np.inf]))
        ]
