"""Test-generation engines: one condition and one seed input in, a candidate input and its distance out."""

from wamival.dnntest.engines.base import Engine, EngineResult, distance, surrogate_loss
from wamival.dnntest.engines.gradient import GradientEngine
from wamival.dnntest.engines.l0 import L0Engine
from wamival.dnntest.engines.lp import LPEngine

__all__ = [
    "ENGINE_CLASSES",
    "Engine",
    "EngineResult",
    "GradientEngine",
    "L0Engine",
    "LPEngine",
    "distance",
    "make_engine",
    "surrogate_loss",
]


#: The engines by name; each class declares the norms it searches under (``norms``).
ENGINE_CLASSES: dict[str, type[Engine]] = {cls.name: cls for cls in (GradientEngine, LPEngine, L0Engine)}


def make_engine(
    name: str, *, seed: int = 0, steps: int = 50, time_limit: float = 1.0, max_solves: int | None = None
) -> Engine:
    """An engine by name: ``gradient``, ``lp`` or ``l0``."""
    if name == "gradient":
        return GradientEngine(steps=steps, seed=seed)
    if name == "lp":
        return LPEngine(time_limit=time_limit, max_solves=max_solves)
    if name == "l0":
        return L0Engine()
    raise ValueError(f"unknown engine {name!r}; choose gradient, lp or l0")
