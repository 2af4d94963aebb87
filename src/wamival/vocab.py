"""The package's vocabulary: every name a configuration, a campaign file or the command line may use.

Norms, engines, strategies, coverage criteria, track distances and interval methods are listed once,
here; the configuration, the campaign file, the command line and the stages check names against these
tuples. What a name *means* lives with its code: the norms an engine searches under are declared by
the engine class (``Engine.norms``) and read from it by :func:`engine_norms`.

Importing this module imports nothing heavy (no torch): :func:`engine_norms` loads the engines on
first use.

>>> from wamival import vocab
>>> vocab.NORMS
('linf', 'l2', 'l0')
>>> vocab.auto_engine("l0")
'l0'
>>> vocab.engine_norms("gradient")
('linf', 'l2')
"""

from __future__ import annotations

__all__ = [
    "ADVERSARY_CRITERIA",
    "CRITERIA",
    "DEEPGAUGE_KINDS",
    "DISTANCES",
    "ENGINES",
    "INTERVALS",
    "MCDC_KINDS",
    "NORMS",
    "SEARCH_METHODS",
    "SEARCH_STRATEGIES",
    "STRATEGIES",
    "auto_engine",
    "engine_norms",
    "one_of",
]

#: Perturbation norms: L_inf, L_2 and L_0 (the fraction of a window's elements that change).
NORMS: tuple[str, ...] = ("linf", "l2", "l0")
#: The DNN test generator's engines (the classes in :mod:`wamival.dnntest.engines`, by their ``name``).
ENGINES: tuple[str, ...] = ("gradient", "lp", "l0")
#: The adversary's strategies (:mod:`wamival.validate.adversary`): which windows, towards what goal.
STRATEGIES: tuple[str, ...] = ("miss", "decoy", "shift")
#: Strategies of the schedule search (:mod:`wamival.search`): the per-frame ones and ``hijack``, which
#: needs a chosen neighbouring vehicle (so a grid campaign's ``strategies`` cannot list it).
SEARCH_STRATEGIES: tuple[str, ...] = (*STRATEGIES, "hijack")
#: Schedule search methods: greedy (beam of width 1), beam, and exhaustive enumeration (the exact
#: reference on short horizons).
SEARCH_METHODS: tuple[str, ...] = ("greedy", "beam", "exhaustive")
#: The MC/DC family for DNNs: sign-sign, distance-sign, sign-value, distance-value.
MCDC_KINDS: tuple[str, ...] = ("ss", "ds", "sv", "dv")
#: The DeepGauge family (needs profiled activation ranges): k-multisection, neuron boundary, strong
#: neuron activation, top-k.
DEEPGAUGE_KINDS: tuple[str, ...] = ("kmnc", "nbc", "snac", "topk")
#: Every coverage criterion of the test generator (``misclassify``: the oracle as a criterion).
CRITERIA: tuple[str, ...] = ("nc", *MCDC_KINDS, *DEEPGAUGE_KINDS, "misclassify")
#: Criteria an adversary measures on its perturbed windows (those that need no profiling data).
ADVERSARY_CRITERIA: tuple[str, ...] = ("nc", *MCDC_KINDS)
#: Track distances (:mod:`wamival.validate.distance`), in report order.
DISTANCES: tuple[str, ...] = ("sum", "mean", "max", "count")
#: Binomial confidence intervals of the violation rates.
INTERVALS: tuple[str, ...] = ("wilson", "clopper-pearson")


def one_of(names: tuple[str, ...]) -> str:
    """``a, b or c``: the names of a vocabulary in an error message."""
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def engine_norms(engine: str) -> tuple[str, ...]:
    """The norms ``engine`` searches under, as its class declares them."""
    from wamival.dnntest.engines import ENGINE_CLASSES

    if engine not in ENGINE_CLASSES:
        raise ValueError(f"unknown engine {engine!r}; choose auto, {one_of(ENGINES)}")
    return tuple(ENGINE_CLASSES[engine].norms)


def auto_engine(norm: str) -> str:
    """The engine ``auto`` picks for ``norm``: the first engine (in :data:`ENGINES` order) that searches
    under it (gradient for L_inf and L_2, l0 for L_0)."""
    if norm not in NORMS:
        raise ValueError(f"unknown norm {norm!r}; choose {one_of(NORMS)}")
    return next(e for e in ENGINES if norm in engine_norms(e))
