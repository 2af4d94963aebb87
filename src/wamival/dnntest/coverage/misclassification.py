"""Misclassification as a criterion: one condition, met when the output's arg-max changes."""

from __future__ import annotations

import numpy as np

from wamival.dnntest.coverage.base import Acts, Condition, Criterion, Requirement, to_numpy
from wamival.dnntest.model import ModelWrapper

__all__ = ["Misclassification"]


class Misclassification(Criterion):
    """One condition, ``misclassify``: the arg-max of the output differs from the reference's."""

    name = "misclassify"
    pairwise = True

    def __init__(self, wrapper: ModelWrapper) -> None:
        super().__init__(wrapper, "neuron")
        self._set_conditions([Condition("misclassify", self.name, wrapper.layers[-1].name, -1)])

    def covered_by(self, acts: Acts, reference: Acts | None = None) -> set[str]:
        return {"misclassify"} if self.satisfied(self._conditions[0], acts, reference).any() else set()

    def satisfied(self, cond: Condition, acts: Acts, reference: Acts | None = None) -> np.ndarray:
        if reference is None:
            raise ValueError("misclassification needs the reference activations")
        out = self.wrapper.layers[-1].name
        ref = to_numpy(reference[out]).reshape(reference[out].shape[0], -1).argmax(axis=1)
        return to_numpy(acts[out]).reshape(acts[out].shape[0], -1).argmax(axis=1) != ref

    def requirements(self, cond: Condition, reference: Acts | None = None) -> list[Requirement] | str:
        return "misclassification is a margin, not a bound on one unit"
