"""L_0 engine: change the fewest input elements, each pushed to an end of the input range."""

from __future__ import annotations

import numpy as np
import torch

from wamival.dnntest.coverage import Acts, Condition, Criterion
from wamival.dnntest.engines.base import (
    Engine,
    EngineResult,
    distance,
    repeat_acts,
    surrogate_loss,
)
from wamival.dnntest.model import ModelWrapper

__all__ = ["L0Engine"]


class L0Engine(Engine):
    """Greedy pixel search under L_0: ``epsilon`` is the most input elements that may change.

    Each round ranks the unchanged elements by the first-order effect on the surrogate loss of moving
    them to the range end the gradient points to, ``g_i * (end_i - x_i)``, changes the best
    ``per_round`` of them, and stops as soon as a concrete forward pass meets the condition.
    """

    name = "l0"
    norms = ("l0",)

    def __init__(self, *, per_round: int = 1) -> None:
        if per_round < 1:
            raise ValueError(f"per_round must be >= 1, got {per_round}")
        self.per_round = int(per_round)

    def _check_params(self, *, norm: str, epsilon: float) -> None:
        super()._check_params(norm=norm, epsilon=epsilon)
        if int(np.floor(epsilon)) < 1:
            raise ValueError(
                f"under l0, epsilon is a number of input elements and must be >= 1, got {epsilon}"
            )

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
        budget = int(np.floor(epsilon))
        lo, hi = wrapper.input_range
        x = x0.clone()
        changed = torch.zeros(x.numel(), dtype=torch.bool)
        while True:
            xg = x.detach().requires_grad_(True)
            acts = wrapper.activations(xg, grad=True)
            if criterion.satisfied(condition, {k: v.detach() for k, v in acts.items()}, reference)[0]:
                cand = x[0].numpy().astype(np.float32)
                return EngineResult(cand, distance(cand, x0[0], "l0"), "ok")
            if int(changed.sum()) >= budget:
                break
            loss = surrogate_loss(criterion, condition, acts, repeat_acts(reference, 1))
            if isinstance(loss, str):
                return EngineResult(None, float("inf"), f"not covered ({loss})")
            (g,) = torch.autograd.grad(loss.sum(), xg)
            g = g.reshape(-1)
            flat = x.reshape(-1)
            end = torch.where(g > 0, torch.full_like(flat, lo), torch.full_like(flat, hi))
            effect = g * (end - flat)
            effect[changed] = 0.0
            n = min(self.per_round, budget - int(changed.sum()))
            order = torch.argsort(effect)[:n]
            order = order[effect[order] < 0]
            if order.numel() == 0:
                break
            flat = flat.clone()
            flat[order] = end[order]
            changed[order] = True
            x = flat.reshape(x.shape)
        return EngineResult(
            None, float("inf"), f"not covered (no input found changing at most {budget} elements)"
        )
