"""The DeepGauge family (Ma et al., ASE 2018), from ranges [low, high] of every unit profiled on
training data (:func:`profile`): k-multisection (``kmnc``: [low, high] cut into k equal sections,
section i covered when a value falls in it), neuron boundary (``nbc``: value < low, value > high),
strong neuron activation (``snac``: value > high) and top-k (``topk``: the unit is among the k largest
of its layer).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from wamival.dnntest.coverage.base import (
    Acts,
    Condition,
    Criterion,
    Requirement,
    check_granularity,
    n_units,
    to_numpy,
    unit_values,
)
from wamival.dnntest.model import ModelWrapper
from wamival.vocab import DEEPGAUGE_KINDS

__all__ = ["DEEPGAUGE_KINDS", "DeepGauge", "Profile", "profile"]



@dataclass(frozen=True)
class Profile:
    """Per-unit value ranges seen on training data: ``low[layer]``, ``high[layer]`` of shape (n_units,)."""

    granularity: str
    low: dict[str, np.ndarray]
    high: dict[str, np.ndarray]


def profile(
    wrapper: ModelWrapper,
    inputs: np.ndarray | torch.Tensor,
    *,
    granularity: str = "neuron",
    batch_size: int = 256,
) -> Profile:
    """Profile every unit's value range on ``inputs`` (N, *input_shape), inside the input range."""
    check_granularity(granularity)
    x = wrapper.check_inputs(inputs, "profile inputs")
    if x.shape[0] == 0:
        raise ValueError("profile inputs must hold at least one input")
    low: dict[str, np.ndarray] = {}
    high: dict[str, np.ndarray] = {}
    for s in range(0, x.shape[0], batch_size):
        acts = wrapper.activations(x[s : s + batch_size])
        for li in wrapper.layers:
            v = to_numpy(unit_values(acts[li.name], li, granularity))
            low[li.name] = np.minimum(low.get(li.name, np.inf), v.min(axis=0))
            high[li.name] = np.maximum(high.get(li.name, -np.inf), v.max(axis=0))
    return Profile(granularity, low, high)


class DeepGauge(Criterion):
    """DeepGauge criteria ``kmnc``, ``nbc``, ``snac``, ``topk`` over hidden and output layers."""

    def __init__(self, wrapper: ModelWrapper, kind: str, prof: Profile, *, k: int = 10, top: int = 2) -> None:
        super().__init__(wrapper, prof.granularity)
        if kind not in DEEPGAUGE_KINDS:
            raise ValueError(f"DeepGauge kind must be kmnc, nbc, snac or topk, got {kind!r}")
        if k < 1 or top < 1:
            raise ValueError(f"k and top must be >= 1, got k={k}, top={top}")
        self.name = self.kind = kind
        self.prof = prof
        self.k = int(k)
        self.top = int(top)
        conds: list[Condition] = []
        for li in wrapper.layers:
            n = n_units(li, self.granularity)
            if kind == "kmnc":
                conds += [
                    Condition(f"kmnc:{li.name}:{u}:{i}", kind, li.name, u, section=i)
                    for u in range(n)
                    for i in range(self.k)
                ]
            elif kind == "nbc":
                conds += [
                    Condition(f"nbc:{li.name}:{u}:{s}", kind, li.name, u, section=i)
                    for u in range(n)
                    for i, s in enumerate(("low", "high"))
                ]
            elif kind == "snac":
                conds += [
                    Condition(f"snac:{li.name}:{u}:high", kind, li.name, u, section=1) for u in range(n)
                ]
            else:
                conds += [Condition(f"topk:{li.name}:{u}", kind, li.name, u) for u in range(n)]
        self._set_conditions(conds)

    def _hits(self, v: np.ndarray, layer: str) -> np.ndarray:
        """(B, n_units, n_sections) bool: which condition of each unit each input meets."""
        lo, hi = self.prof.low[layer], self.prof.high[layer]
        if self.kind == "kmnc":
            width = (hi - lo) / self.k
            with np.errstate(divide="ignore", invalid="ignore"):
                sec = np.where(width > 0, np.floor((v - lo) / width), 0.0)
            sec = np.where(v == hi, self.k - 1, sec)
            inside = (v >= lo) & (v <= hi)
            return inside[..., None] & (sec[..., None] == np.arange(self.k))
        if self.kind == "nbc":
            return np.stack([v < lo, v > hi], axis=-1)
        if self.kind == "snac":
            return (v > hi)[..., None]
        order = np.argsort(-v, axis=1, kind="stable")[:, : self.top]
        top = np.zeros(v.shape, dtype=bool)
        np.put_along_axis(top, order, True, axis=1)
        return top[..., None]

    def covered_by(self, acts: Acts, reference: Acts | None = None) -> set[str]:
        out: set[str] = set()
        for li in self.wrapper.layers:
            hits = self._hits(to_numpy(self.values(acts, li.name)), li.name).any(axis=0)
            for u, i in zip(*np.nonzero(hits), strict=False):
                out.add(self._id(li.name, int(u), int(i)))
        return out

    def _id(self, layer: str, u: int, i: int) -> str:
        if self.kind == "kmnc":
            return f"kmnc:{layer}:{u}:{i}"
        if self.kind == "nbc":
            return f"nbc:{layer}:{u}:{('low', 'high')[i]}"
        return f"snac:{layer}:{u}:high" if self.kind == "snac" else f"topk:{layer}:{u}"

    def satisfied(self, cond: Condition, acts: Acts, reference: Acts | None = None) -> np.ndarray:
        hits = self._hits(to_numpy(self.values(acts, cond.layer)), cond.layer)
        col = {"kmnc": cond.section, "nbc": cond.section}.get(self.kind, 0)
        return hits[:, cond.unit, col]

    def requirements(self, cond: Condition, reference: Acts | None = None) -> list[Requirement] | str:
        lo, hi = float(self.prof.low[cond.layer][cond.unit]), float(self.prof.high[cond.layer][cond.unit])
        if self.kind == "kmnc":
            w = (hi - lo) / self.k
            if w <= 0:
                return "zero-width profiled range"
            a, b = lo + cond.section * w, lo + (cond.section + 1) * w
            bounds = (a + 1e-3 * w, b - 1e-3 * w)
        elif self.kind in ("nbc", "snac") and cond.section == 0:
            bounds = (-np.inf, lo - 1e-6 * max(1.0, abs(lo)))
        elif self.kind in ("nbc", "snac"):
            bounds = (hi, np.inf)
        else:
            if reference is None:
                return "top-k needs the reference activations"
            v = to_numpy(self.values(reference, cond.layer))[0]
            others = np.delete(np.arange(v.size), cond.unit)
            if others.size < self.top:
                return "the layer has no more than k units: always covered"
            # the other units move with the input too: the unit above c, the reference's top-th largest
            # other value, and every other unit but the top - 1 largest kept at or below c, puts at most
            # top - 1 units ahead of it
            below = others[np.argsort(v[others], kind="stable")][: others.size - self.top + 1]
            c = float(v[below[-1]])
            n = below.size
            return [Requirement(cond.layer, np.array([cond.unit]), np.array([c]), np.array([np.inf])),
                    Requirement(cond.layer, below, np.full(n, -np.inf), np.full(n, c), lazy=True)]
        return [Requirement(cond.layer, np.array([cond.unit]), np.array([bounds[0]]), np.array([bounds[1]]))]
