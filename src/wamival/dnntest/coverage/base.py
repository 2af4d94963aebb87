"""What every coverage criterion shares: conditions, requirements, coverage records and units.

Units. A layer is looked at either per *neuron* or per *feature map* (``granularity="feature"``,
conv layers only; linear layers always use neurons). A neuron's value is its pre-activation (the value
after batch norm whose sign ReLU decides); a feature map's value is the spatial mean of its
neurons' pre-activations. The *sign* of a unit is ``value > 0``.

Every criterion has ``conditions()``, ``covered_by(activations, reference=None)``,
``satisfied(condition, activations, reference=None)``, ``requirements(condition, reference)`` and
``coverage(covered)``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np
import torch

from wamival.dnntest.model import LayerInfo, ModelWrapper

__all__ = [
    "Acts",
    "Condition",
    "Coverage",
    "Criterion",
    "Requirement",
    "check_granularity",
    "n_units",
    "to_numpy",
    "unit_values",
]

Acts = dict[str, torch.Tensor]


@dataclass(frozen=True)
class Condition:
    """One test condition. ``layer``/``unit``: the target (decision) unit; for MC/DC pairs
    ``cond_layer``/``cond_units`` name the condition feature; ``section`` a k-multisection index or
    a boundary side (0 low, 1 high)."""

    id: str
    criterion: str
    layer: str
    unit: int
    cond_layer: str | None = None
    cond_units: tuple[int, ...] = ()
    section: int = -1


@dataclass(frozen=True)
class Requirement:
    """A conjunction of bounds on unit values that implies a condition: for each ``units[i]`` of
    ``layer``, ``low[i] < value <= high[i]`` (infinite bounds allowed). ``lazy`` marks bounds that only
    keep what the reference already has (the engines may add them on demand). ``weights`` (conv layers
    only, shape (len(units), H * W)) replaces a unit's value by a weighted sum of its map's neurons."""

    layer: str
    units: np.ndarray
    low: np.ndarray
    high: np.ndarray
    lazy: bool = False
    weights: np.ndarray | None = None

    def values(self, acts: Acts, info: LayerInfo, granularity: str) -> torch.Tensor:
        """The constrained values (B, len(units)) of a batch."""
        act = acts[self.layer]
        idx = torch.as_tensor(self.units, dtype=torch.long)
        if self.weights is None:
            return unit_values(act, info, granularity)[:, idx]
        maps = act.reshape(act.shape[0], act.shape[1], -1)[:, idx, :]
        return (maps.double() * torch.as_tensor(self.weights)).sum(dim=2)


@dataclass
class Coverage:
    """Coverage figures: ``per_layer[name] = (covered, total)``; ``covered`` / ``uncovered`` ids."""

    criterion: str
    per_layer: dict[str, tuple[int, int]]
    covered: set[str]
    uncovered: set[str]
    total: int = field(init=False)
    ratio: float = field(init=False)

    def __post_init__(self) -> None:
        self.total = len(self.covered) + len(self.uncovered)
        self.ratio = len(self.covered) / self.total if self.total else 0.0

    def to_dict(self) -> dict[str, object]:
        return {
            "criterion": self.criterion,
            "overall": {"covered": len(self.covered), "total": self.total, "ratio": self.ratio},
            "per_layer": {
                k: {"covered": c, "total": t, "ratio": c / t if t else 0.0}
                for k, (c, t) in self.per_layer.items()
            },
        }


def unit_values(act: torch.Tensor, info: LayerInfo, granularity: str) -> torch.Tensor:
    """Unit values of one layer: act (B, *info.shape) -> (B, n_units) (feature maps: spatial mean)."""
    if info.kind == "conv" and granularity == "feature":
        return act.reshape(act.shape[0], act.shape[1], -1).mean(dim=2)
    return act.reshape(act.shape[0], -1)


def n_units(info: LayerInfo, granularity: str) -> int:
    """Number of units of a layer at ``granularity``."""
    return info.shape[0] if info.kind == "conv" and granularity == "feature" else info.size


def check_granularity(granularity: str) -> None:
    """Raise ValueError unless ``granularity`` is ``neuron`` or ``feature``."""
    if granularity not in ("neuron", "feature"):
        raise ValueError(f"granularity must be 'neuron' or 'feature', got {granularity!r}")


class Criterion(ABC):
    """A coverage criterion: a fixed list of conditions over a wrapper's layers."""

    name: str = ""
    #: whether a condition is met by a pair (reference, test) rather than one input
    pairwise: bool = False

    def __init__(self, wrapper: ModelWrapper, granularity: str) -> None:
        check_granularity(granularity)
        self.wrapper = wrapper
        self.granularity = granularity
        self._conditions: list[Condition] = []
        self._by_id: dict[str, Condition] = {}

    def _set_conditions(self, conditions: list[Condition]) -> None:
        self._conditions = conditions
        self._by_id = {c.id: c for c in conditions}

    def conditions(self) -> list[Condition]:
        """All test conditions, in a stable order with stable ids."""
        return list(self._conditions)

    def condition(self, cid: str) -> Condition:
        return self._by_id[cid]

    def values(self, acts: Acts, layer: str) -> torch.Tensor:
        """Unit values (B, n_units) of ``layer``."""
        return unit_values(acts[layer], self.wrapper.layer(layer), self.granularity)

    @abstractmethod
    def covered_by(self, acts: Acts, reference: Acts | None = None) -> set[str]:
        """Ids of the conditions some input of the batch covers (pairwise: row b of ``acts`` with row b
        of ``reference``)."""

    @abstractmethod
    def satisfied(self, cond: Condition, acts: Acts, reference: Acts | None = None) -> np.ndarray:
        """Whether each input of the batch (pairwise: with the reference row) meets ``cond``: (B,) bool."""

    @abstractmethod
    def requirements(self, cond: Condition, reference: Acts | None = None) -> list[Requirement] | str:
        """Bounds on unit values that imply ``cond`` (``reference``: one input's activations), or a
        string saying why this condition cannot be targeted from that reference."""

    def alternatives(self, cond: Condition, reference: Acts | None = None) -> list[list[Requirement]] | str:
        """Requirement sets any one of which implies ``cond`` (a disjunction); by default one."""
        reqs = self.requirements(cond, reference)
        return reqs if isinstance(reqs, str) else [reqs]

    def coverage(self, covered: set[str]) -> Coverage:
        """The coverage record of a set of covered ids."""
        per: dict[str, list[int]] = {}
        for c in self._conditions:
            entry = per.setdefault(c.layer, [0, 0])
            entry[1] += 1
            entry[0] += c.id in covered
        ids = set(self._by_id)
        return Coverage(self.name, {k: (v[0], v[1]) for k, v in per.items()}, covered & ids, ids - covered)


def to_numpy(t: torch.Tensor) -> np.ndarray:
    """A tensor as a float64 ndarray (detached, on the CPU)."""
    return t.detach().cpu().double().numpy()
