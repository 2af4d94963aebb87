"""The engine interface and what all engines share: distances, checks and the surrogate loss."""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from wamival.dnntest.coverage import Acts, Condition, Criterion, Misclassification
from wamival.dnntest.model import ModelWrapper
from wamival.vocab import NORMS

__all__ = [
    "NORMS",
    "Engine",
    "EngineResult",
    "check_search_args",
    "distance",
    "repeat_acts",
    "surrogate_loss",
    "torch_threads",
]



@dataclass(frozen=True)
class EngineResult:
    """``candidate``: one input (*input_shape) float32, or None; ``distance`` to the seed in the norm
    (inf when None); ``reason``: why no candidate came, or "ok"."""

    candidate: np.ndarray | None
    distance: float
    reason: str


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, then restore the previous count. For batch-1
    work (one candidate, one linearisation) threads cost more than they gain (BENCHMARKS.md, "DNN test
    generation", measures the LP engine with one thread and with two)."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def check_search_args(norm: str, epsilon: float, allowed: tuple[str, ...] = NORMS) -> None:
    """Raise ValueError for an unknown or unsupported norm or an epsilon <= 0."""
    if norm not in allowed:
        raise ValueError(f"norm must be one of {allowed} for this engine, got {norm!r}")
    if not epsilon > 0:
        raise ValueError(f"epsilon must be > 0, got {epsilon}")


def distance(a: np.ndarray | torch.Tensor, b: np.ndarray | torch.Tensor, norm: str) -> float:
    """Distance between two inputs: L_inf, L_2, or L_0 (number of elements that differ by > 1e-7)."""
    d = (torch.as_tensor(a, dtype=torch.float64) - torch.as_tensor(b, dtype=torch.float64)).reshape(-1)
    if norm == "linf":
        return float(d.abs().max()) if d.numel() else 0.0
    if norm == "l2":
        return float(d.norm())
    if norm == "l0":
        return float((d.abs() > 1e-7).sum())
    raise ValueError(f"norm must be linf, l2 or l0, got {norm!r}")


def surrogate_loss(
    criterion: Criterion, cond: Condition, acts: Acts, reference: Acts, margin: float = 1e-3
) -> torch.Tensor | str:
    """A loss (B,) that is 0 once the condition's requirements hold with ``margin`` (the smallest over
    the criterion's alternatives); a string when the condition cannot be targeted from this reference.
    For misclassification: the reference label's logit minus the best other logit."""
    if isinstance(criterion, Misclassification):
        out = acts[criterion.wrapper.layers[-1].name].reshape(acts[cond.layer].shape[0], -1)
        label = reference[cond.layer].reshape(reference[cond.layer].shape[0], -1).argmax(dim=1)
        label = label.expand(out.shape[0]) if label.numel() == 1 else label
        own = out.gather(1, label[:, None])[:, 0]
        other = out.scatter(1, label[:, None], -torch.inf).max(dim=1).values
        return own - other
    options = criterion.alternatives(cond, reference)
    if isinstance(options, str):
        return options
    best = None
    for reqs in options:
        total = _requirement_loss(criterion, reqs, acts, margin)
        best = total if best is None else torch.minimum(best, total)
    return best


def _requirement_loss(criterion: Criterion, reqs: list, acts: Acts, margin: float) -> torch.Tensor:
    total = torch.zeros(next(iter(acts.values())).shape[0], dtype=torch.float64)
    for r in reqs:
        v = r.values(acts, criterion.wrapper.layer(r.layer), criterion.granularity).double()
        low, high = torch.as_tensor(r.low), torch.as_tensor(r.high)
        fin_lo, fin_hi = torch.isfinite(low), torch.isfinite(high)
        if fin_lo.any():
            total = total + torch.relu(low[fin_lo] + margin - v[:, fin_lo]).sum(dim=1)
        if fin_hi.any():
            total = total + torch.relu(v[:, fin_hi] - high[fin_hi] + margin).sum(dim=1)
    return total


def repeat_acts(acts: Acts, n: int) -> Acts:
    """Repeat one input's activations to a batch of n."""
    return {k: v.expand(n, *v.shape[1:]) for k, v in acts.items()}


class Engine(ABC):
    """Generate one test input for one condition from one seed input.

    :meth:`search` is the public verb and the same for every engine: it checks the arguments once
    (:meth:`_check_params`: the norm is one the engine supports, epsilon > 0, plus whatever an engine
    adds), checks the seed against the wrapper's input shape and range, computes the seed's activations
    (with ``threads`` torch threads when an engine sets it) and hands both to the engine's
    :meth:`_search`.
    """

    name: str = ""
    norms: tuple[str, ...] = NORMS
    #: torch intra-op threads for a search (None: leave the count as it is)
    threads: int | None = None

    def search(
        self,
        wrapper: ModelWrapper,
        criterion: Criterion,
        condition: Condition,
        seed_input: np.ndarray,
        *,
        norm: str,
        epsilon: float,
    ) -> EngineResult:
        """Look for an input within ``epsilon`` of ``seed_input`` (*input_shape, inside the wrapper's
        input range) that meets ``condition`` (pairwise criteria: with the seed as reference)."""
        self._check_params(norm=norm, epsilon=epsilon)
        threads = contextlib.nullcontext() if self.threads is None else torch_threads(self.threads)
        with threads:
            x0 = wrapper.check_inputs(np.asarray(seed_input)[None], "seed_input")
            reference = wrapper.activations(x0)
            return self._search(wrapper, criterion, condition, x0, reference, norm=norm, epsilon=epsilon)

    def _check_params(self, *, norm: str, epsilon: float) -> None:
        """Raise ValueError for search arguments this engine cannot take; engines may add checks."""
        check_search_args(norm, epsilon, self.norms)

    @abstractmethod
    def _search(
        self,
        wrapper: ModelWrapper,
        criterion: Criterion,
        condition: Condition,
        x0: torch.Tensor,
        reference: Acts,
        *,
        norm: str,
        epsilon: float,
    ) -> EngineResult:
        """The engine's search from the checked seed ``x0`` (1, *input_shape) float32, whose
        activations are ``reference``; the arguments are already checked."""
