"""Coverage criteria over a :class:`~wamival.dnntest.model.ModelWrapper`'s neuron layers, one module per
family:

- :mod:`~wamival.dnntest.coverage.base`: :class:`Condition`, :class:`Requirement`, :class:`Coverage`,
  the :class:`Criterion` interface and the units (neurons or feature maps);
- :mod:`~wamival.dnntest.coverage.neuron`: neuron coverage (``nc``);
- :mod:`~wamival.dnntest.coverage.mcdc`: the MC/DC family for DNNs (``ss``, ``ds``, ``sv``, ``dv``);
- :mod:`~wamival.dnntest.coverage.deepgauge`: DeepGauge (``kmnc``, ``nbc``, ``snac``, ``topk``) from
  profiled activation ranges (:func:`profile`);
- :mod:`~wamival.dnntest.coverage.misclassification`: the output's arg-max changes (``misclassify``).

:func:`make_criterion` builds one by name.
"""

from __future__ import annotations

from wamival.dnntest.coverage.base import (
    Acts,
    Condition,
    Coverage,
    Criterion,
    Requirement,
    n_units,
    unit_values,
)
from wamival.dnntest.coverage.deepgauge import DEEPGAUGE_KINDS, DeepGauge, Profile, profile
from wamival.dnntest.coverage.mcdc import MCDC, MCDC_KINDS
from wamival.dnntest.coverage.misclassification import Misclassification
from wamival.dnntest.coverage.neuron import NeuronCoverage
from wamival.dnntest.model import ModelWrapper
from wamival.vocab import CRITERIA, one_of

__all__ = [
    "DEEPGAUGE_KINDS",
    "MCDC",
    "MCDC_KINDS",
    "Acts",
    "Condition",
    "Coverage",
    "Criterion",
    "DeepGauge",
    "Misclassification",
    "NeuronCoverage",
    "Profile",
    "Requirement",
    "make_criterion",
    "n_units",
    "profile",
    "unit_values",
]


def make_criterion(
    name: str,
    wrapper: ModelWrapper,
    *,
    granularity: str | None = None,
    threshold: float = 0.0,
    cond_ratio: float | None = None,
    prof: Profile | None = None,
    seed: int = 0,
    k: int = 10,
    top: int = 2,
    max_pairs: int = 20000,
) -> Criterion:
    """A criterion by name: nc, ss, ds, sv, dv, kmnc, nbc, snac, topk, misclassify."""
    if name == "nc":
        return NeuronCoverage(wrapper, threshold=threshold, granularity=granularity or "neuron")
    if name in MCDC_KINDS:
        return MCDC(
            wrapper,
            name,
            granularity=granularity or "feature",
            cond_ratio=cond_ratio,
            seed=seed,
            max_pairs=max_pairs,
        )
    if name in DEEPGAUGE_KINDS:
        if prof is None:
            raise ValueError(f"criterion {name} needs activation ranges: pass a profile (profile inputs)")
        return DeepGauge(wrapper, name, prof, k=k, top=top)
    if name == "misclassify":
        return Misclassification(wrapper)
    raise ValueError(f"unknown criterion {name!r}; choose {one_of(CRITERIA)}")
