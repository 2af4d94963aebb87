"""Gradient engine: projected gradient steps on a condition's surrogate loss (L_inf or L_2 ball)."""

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

__all__ = ["GradientEngine"]


class GradientEngine(Engine):
    """Projected gradient descent on :func:`surrogate_loss`.

    Parameters
    ----------
    steps : int
        Gradient steps per restart.
    step_size : float, optional
        Step length; default ``2.5 * epsilon / steps`` (L_inf: sign steps; L_2: normalised gradient).
    restarts : int
        Parallel starts: the seed itself, then uniform random points of the ball.
    seed : int
        Seed of the random starts.

    The first iterate (of any restart) that meets the condition under a concrete forward pass is
    returned, so the result is never worse than the final iterate.
    """

    name = "gradient"
    norms = ("linf", "l2")

    def __init__(
        self, *, steps: int = 50, step_size: float | None = None, restarts: int = 1, seed: int = 0
    ) -> None:
        if steps < 1 or restarts < 1:
            raise ValueError(f"steps and restarts must be >= 1, got {steps}, {restarts}")
        if step_size is not None and step_size <= 0:
            raise ValueError(f"step_size must be > 0, got {step_size}")
        self.steps = int(steps)
        self.step_size = step_size
        self.restarts = int(restarts)
        self.rng = torch.Generator().manual_seed(seed)

    def _project(
        self, x: torch.Tensor, x0: torch.Tensor, norm: str, eps: float, lo: float, hi: float
    ) -> torch.Tensor:
        d = x - x0
        if norm == "linf":
            d = d.clamp(-eps, eps)
        else:
            n = d.reshape(d.shape[0], -1).norm(dim=1).clamp_min(1e-12)
            d = d * (eps / n).clamp(max=1.0).view(-1, *([1] * (d.ndim - 1)))
        return (x0 + d).clamp(lo, hi)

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
        lo, hi = wrapper.input_range
        refb = repeat_acts(reference, self.restarts)
        x = x0.repeat(self.restarts, *([1] * (x0.ndim - 1)))
        if self.restarts > 1:
            noise = torch.rand(x[1:].shape, generator=self.rng) * 2 - 1
            if norm == "l2":
                noise = noise / noise.reshape(noise.shape[0], -1).norm(dim=1).view(-1, *([1] * (x.ndim - 1)))
            x[1:] = self._project(x[1:] + epsilon * noise, x0, norm, epsilon, lo, hi)
        alpha = self.step_size if self.step_size is not None else 2.5 * epsilon / self.steps
        for step in range(self.steps + 1):
            x = x.detach().requires_grad_(True)
            acts = wrapper.activations(x, grad=True)
            sat = criterion.satisfied(condition, {k: v.detach() for k, v in acts.items()}, refb)
            if sat.any():
                best = int(np.nonzero(sat)[0][0])
                cand = x[best].detach().numpy().astype(np.float32)
                return EngineResult(cand, distance(cand, x0[0], norm), "ok")
            if step == self.steps:
                break
            loss = surrogate_loss(criterion, condition, acts, refb)
            if isinstance(loss, str):
                return EngineResult(None, float("inf"), f"not covered ({loss})")
            (g,) = torch.autograd.grad(loss.sum(), x)
            with torch.no_grad():
                if norm == "linf":
                    x = x - alpha * g.sign()
                else:
                    gn = g.reshape(g.shape[0], -1).norm(dim=1).clamp_min(1e-12)
                    x = x - alpha * g / gn.view(-1, *([1] * (g.ndim - 1)))
                x = self._project(x, x0, norm, epsilon, lo, hi)
        return EngineResult(
            None,
            float("inf"),
            f"not covered (no input found in {self.steps} gradient steps within {norm} {epsilon})",
        )
