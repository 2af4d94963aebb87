"""The parameters of one synthetic scene (the configuration's realism section, a frame size and a frame
rate), and the presets.

Units: the ground sampling distance ``gsd_m`` (metres per pixel of the ground plane at frame scale,
0.5 m as in WPAFB 2009's r1 level) converts metres to pixels; speeds are pixels per frame (one frame =
0.8 s at 1.25 Hz, so 25 px/frame = 15.6 m/s = 56 km/h); heights are metres above the ground plane.
The realism parameters and their defaults are :class:`wamival.config.RealismConfig` (the ``[realism]``
section); a preset only chooses the frame size.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from wamival.config import FRAME_RATE_HZ, RealismConfig

__all__ = ["PRESET_SHAPES", "PRESETS", "preset", "SceneParams"]


@dataclass(frozen=True)
class SceneParams(RealismConfig):
    """The parameters of one synthetic scene: the realism section of the configuration
    (:class:`~wamival.config.RealismConfig`, every realism default written there) with the frame size
    and the frame rate. Frozen; presets are instances (see :data:`PRESETS` and :func:`preset`).
    """

    height: int = 2048
    width: int = 2048
    frame_rate_hz: float = FRAME_RATE_HZ

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (self.height >= 64 and self.width >= 64):
            raise ValueError("scene parameter height/width must be >= 64 px")
        if not self.frame_rate_hz > 0:
            raise ValueError("scene parameter frame_rate_hz must be > 0")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of a frame."""
        return (self.height, self.width)

    def replace(self, **changes: Any) -> SceneParams:
        """A copy with some parameters changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (tuples as lists) for scene.json."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SceneParams:
        """Inverse of :meth:`to_dict`; unknown keys are an error naming them."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ValueError(f"unknown scene parameter(s) {', '.join(unknown)}; known: {', '.join(names)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


#: The presets' frame sizes (H, W): ``small`` for tests, ``default`` for the demo, ``wpafb`` the size of a
#: WPAFB 2009 frame.
PRESET_SHAPES: dict[str, tuple[int, int]] = {"small": (1024, 1024), "default": (2048, 2048),
                                             "wpafb": (10000, 12000)}
#: The presets with the default realism.
PRESETS: dict[str, SceneParams] = {name: SceneParams(height=h, width=w)
                                   for name, (h, w) in PRESET_SHAPES.items()}


def preset(name: str, *, realism: RealismConfig | None = None,
           frame_rate_hz: float = FRAME_RATE_HZ) -> SceneParams:
    """The preset ``name`` (its frame size) with ``realism`` (default: the defaults); ``ValueError``
    listing the presets for an unknown name."""
    if name not in PRESET_SHAPES:
        raise ValueError(f"unknown scene preset {name!r}; choose one of {', '.join(PRESET_SHAPES)}")
    h, w = PRESET_SHAPES[name]
    values = {f.name: getattr(realism or RealismConfig(), f.name) for f in dataclasses.fields(RealismConfig)}
    return SceneParams(**values, height=h, width=w, frame_rate_hz=frame_rate_hz)
