"""Neuron coverage: a unit of a layer that a nonlinear operation reads is covered when it is
*activated*: the operation's output exceeds its output at 0 by more than ``threshold``,
``f(value) - f(0) > threshold`` (per feature map: the map's mean of ``f(value) - f(0)``), with ``f``
the operation itself as the model calls it (:meth:`ModelWrapper.activation`).

What that means per operation (``t`` = threshold >= 0):

- ReLU, LeakyReLU / PReLU with a positive slope, ELU, CELU, SELU, GELU, SiLU, Mish, Hardswish, Tanh,
  Hardtanh: ``f(0) = 0``, so activated is ``f(value) > t``; at ``t = 0`` that is ``value > 0`` for each
  of them (GELU's, SiLU's and Mish's outputs are negative below 0);
- Sigmoid (``f(0) = 0.5``), Hardsigmoid (0.5), Softplus (ln 2): the output rises above its value at 0
  by more than ``t``; e.g. Sigmoid is activated at ``value > logit(0.5 + t)`` and never for ``t >= 0.5``;
- ReLU6, Hardtanh, Tanh, Sigmoid, Hardsigmoid saturate: a threshold at or above their ceiling minus
  ``f(0)`` cannot be met, and such conditions say so;
- an operation the wrapper cannot call on its own: the value itself, ``value > t``.

The requirements (what the engines aim at) are sound: per neuron ``value > v_t``, where ``v_t >= 0`` is
the smallest float32 value with ``f(v_t) - f(0) > t``, found by bisection on the layer's own ``f``
(each operation above increases for values >= 0); per feature map, for ReLU the reference's active set
(``mean(relu(u)) >= sum over S of u / HW``), for another operation every neuron of the map above its
``v_t``.
"""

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
    """Neuron coverage: ``f(value) - f(0) > threshold`` with ``f`` the layer's nonlinear operation (per
    feature map: the map's mean); see the module docstring."""

    name = "nc"

    def __init__(self, wrapper: ModelWrapper, *, threshold: float = 0.0, granularity: str = "neuron") -> None:
        super().__init__(wrapper, granularity)
        if threshold < 0:
            raise ValueError(f"threshold must be >= 0, got {threshold}")
        self.threshold = float(threshold)
        #: condition ids by layer, in unit order (covered_by indexes them)
        self._ids = {li.name: [f"nc:{li.name}:{u}" for u in range(n_units(li, granularity))]
                     for li in wrapper.layers if li.relu}
        self._set_conditions([Condition(cid, self.name, layer, u)
                              for layer, ids in self._ids.items() for u, cid in enumerate(ids)])
        self._onsets: dict[str, np.ndarray | str] = {}

    def _activation(self, acts: Acts, layer: str) -> torch.Tensor:
        """``f(value) - f(0)`` of a batch (B, *layer shape)."""
        what, f = self.wrapper.activation(layer)
        v = acts[layer]
        if what == "ReLU":
            return torch.relu(v)
        with torch.no_grad():
            return f(v) - f(torch.zeros_like(v[:1]))

    def _post(self, acts: Acts, layer: str) -> np.ndarray:
        act = self._activation(acts, layer)
        return to_numpy(unit_values(act, self.wrapper.layer(layer), self.granularity))

    def onset(self, layer: str) -> np.ndarray | str:
        """Per neuron of ``layer`` (flat, C order) the value ``v_t`` above which it is activated; a string
        when the operation never rises that far above its value at 0 (the threshold is unreachable)."""
        if layer not in self._onsets:
            self._onsets[layer] = self._find_onset(layer)
        return self._onsets[layer]

    def _find_onset(self, layer: str) -> np.ndarray | str:
        what, f = self.wrapper.activation(layer)
        info = self.wrapper.layer(layer)
        t = self.threshold
        if what in ("ReLU", "identity"):
            return np.full(info.size, t)

        def rise(v: torch.Tensor) -> torch.Tensor:
            with torch.no_grad():
                return (f(v[None]) - f(torch.zeros((1, *info.shape), dtype=torch.float32)))[0].reshape(-1)

        # float32, as the network computes (the concrete check has the last word)
        lo = torch.zeros(info.shape, dtype=torch.float32)
        hi = torch.ones(info.shape, dtype=torch.float32)
        for _ in range(40):  # up to 2^40: beyond that the operation is taken to saturate below t
            done = rise(hi) > t
            if bool(done.all()):
                break
            hi = torch.where(done.reshape(info.shape), hi, 2 * hi)
        else:
            return (f"{what} never rises more than threshold {t} above its value at 0 for some units of "
                    f"{layer}; lower the threshold")
        for _ in range(60):
            mid = (lo + hi) / 2
            above = (rise(mid) > t).reshape(info.shape)
            hi, lo = torch.where(above, mid, hi), torch.where(above, lo, mid)
        return hi.reshape(-1).double().numpy()

    def covered_by(self, acts: Acts, reference: Acts | None = None) -> set[str]:
        out: set[str] = set()
        for layer, ids in self._ids.items():
            hit = np.nonzero((self._post(acts, layer) > self.threshold).any(axis=0))[0]
            out.update(map(ids.__getitem__, hit.tolist()))
        return out

    def satisfied(self, cond: Condition, acts: Acts, reference: Acts | None = None) -> np.ndarray:
        return self._post(acts, cond.layer)[:, cond.unit] > self.threshold

    def requirements(self, cond: Condition, reference: Acts | None = None) -> list[Requirement] | str:
        info = self.wrapper.layer(cond.layer)
        relu = self.wrapper.activation(cond.layer)[0] in ("ReLU", "identity")
        per_map = info.kind == "conv" and self.granularity == "feature"
        if relu and per_map and reference is not None:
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
        if relu:
            # mean(value) > t implies mean(relu(value)) > t, and per neuron the two are the same.
            return [
                Requirement(cond.layer, np.array([cond.unit]), np.array([self.threshold]), np.array([np.inf]))
            ]
        onset = self.onset(cond.layer)
        if isinstance(onset, str):
            return onset
        if not per_map:
            return [Requirement(cond.layer, np.array([cond.unit]), onset[[cond.unit]], np.array([np.inf]))]
        # every neuron of the map activated implies the map's mean activated
        hw = int(np.prod(info.shape[1:]))
        idx = cond.unit * hw + np.arange(hw)
        return [Requirement(cond.layer, np.full(hw, cond.unit), onset[idx], np.full(hw, np.inf),
                            weights=np.eye(hw))]
