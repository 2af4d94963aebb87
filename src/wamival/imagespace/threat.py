"""The image-space threat model: what an attacker who writes frame pixels may change.

Under ``threat = "image"`` the attacker changes the pixels of the attacked frames themselves (the
8-bit imagery the sensor delivers), not each CNN input window on its own. A pixel of frame t then
reaches the current-frame channel of frame t's windows, the previous-frame channels of the next N
frames' windows, the background median of the next L frames and every overlapping window.

Budget (per attacked frame, in grey levels of the uint8 frame):

- ``linf``: every pixel changes by at most ``budget`` levels (0 < budget <= 255; the frames stay
  uint8, so the usable change is ``floor(budget)`` levels);
- ``l2``: the Euclidean norm of the frame's change, in levels, is at most ``budget`` (0 < budget <= 255);
- ``l0``: at most ``budget`` pixels of the frame change, each by any amount (an integer 1..255).

Region: ``frame`` (any pixel), ``patch`` (a square of ``patch_px`` pixels centred on the target's
clean position in that frame) or ``road`` (the patch, restricted to the grid cells of ``road_cell_px``
pixels that some ground-truth vehicle occupies in that frame: the drivable part of the patch).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from wamival.vocab import NORMS, one_of

__all__ = ["IMAGE_REGIONS", "THREATS", "ImageThreat", "check_image_budget", "check_patch_fits"]

#: The threat models a campaign can name.
THREATS: tuple[str, ...] = ("window", "image")
#: Where the image-space attacker may write pixels.
IMAGE_REGIONS: tuple[str, ...] = ("frame", "patch", "road")


def check_image_budget(norm: str, budget: float, *, key: str = "attack_budget") -> None:
    """Raise ``ValueError`` unless ``budget`` is an image-space budget of ``norm`` (see module notes)."""
    if norm not in NORMS:
        raise ValueError(f"{key}: unknown norm {norm!r}; choose {one_of(NORMS)}")
    if not (isinstance(budget, (int, float)) and math.isfinite(budget)):
        raise ValueError(f'{key} = {budget!r} must be a number of grey levels (threat = "image")')
    if norm == "l0":
        if not (1 <= budget <= 255 and float(budget).is_integer()):
            raise ValueError(
                f'{key} = {budget:g} under l0 with threat = "image" is the number of pixels '
                "each attacked frame may change: an integer from 1 to 255"
            )
    elif not 0 < budget <= 255:
        raise ValueError(
            f'{key} = {budget:g} with threat = "image" is in grey levels of the uint8 frames '
            "and must be in (0, 255]"
        )


@dataclass(frozen=True)
class ImageThreat:
    """Where and how hard the image-space attacker searches (the ``[image]`` table of a campaign).

    Attributes
    ----------
    region : {"frame", "patch", "road"}
        Where pixels may change (module notes).
    patch_px : int
        Side of the square patch around the target (``patch`` and ``road``), in pixels, >= 3.
    road_cell_px : int
        Cell size of the ``road`` mask, in pixels, >= 1.
    rounds : int
        Rounds of (optimise the pixels with the windows fixed by the current candidates, then rerun
        the detector on the perturbed frames), >= 1; a round that changes neither the candidates near
        the target nor what the tracker associates ends the search early.
    patience : int
        Rounds in a row that gain nothing on the best round so far (no more attacked frames missed, the
        track not moved 1 px farther) end the search, >= 1: an attack that makes no headway stops paying
        for detector reruns.
    steps : int
        Gradient steps per round, >= 1.
    margin : float
        Logit margin the optimisation asks beyond each threshold, >= 0 (rounding to uint8 and the
        exact warps of the detector eat into it).
    blob_weight : float
        Weight, per grey level, of the relaxed threshold stage in the objective: blob pixels that
        still differ from the background by more than ``candidates.threshold`` (>= 0).
    """

    region: str = "patch"
    patch_px: int = 64
    road_cell_px: int = 8
    rounds: int = 4
    patience: int = 2
    steps: int = 20
    margin: float = 1.0
    blob_weight: float = 0.05

    def __post_init__(self) -> None:
        if self.region not in IMAGE_REGIONS:
            raise ValueError(f"campaign: image.region must be {one_of(IMAGE_REGIONS)}, got {self.region!r}")
        for name, low in (("patch_px", 3), ("road_cell_px", 1), ("rounds", 1), ("patience", 1), ("steps", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"campaign: image.{name} must be an integer >= {low}, got {value!r}")
        for name in ("margin", "blob_weight"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (
                isinstance(value, (int, float)) and math.isfinite(value) and value >= 0
            ):
                raise ValueError(f"campaign: image.{name} must be a number >= 0, got {value!r}")

    @classmethod
    def from_dict(cls, table: Any) -> ImageThreat:
        """Build from the ``[image]`` table; unknown keys and wrong types raise ``ValueError``."""
        if not isinstance(table, dict):
            raise ValueError(
                f"campaign: image must be a table ([image] with region, patch_px, ...), got {table!r}"
            )
        known = {"region", "patch_px", "road_cell_px", "rounds", "patience", "steps", "margin", "blob_weight"}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ValueError(
                f"campaign: unknown key(s) image.{', image.'.join(unknown)}; known: "
                f"{', '.join(sorted(known))}"
            )
        return cls(**table)


def check_patch_fits(
    threat: ImageThreat, shape: tuple[int, int], *, where: str = "campaign", key: str = "image.patch_px"
) -> None:
    """Raise ``ValueError`` when the patch of ``threat`` is larger than frames of ``shape`` (H, W)."""
    if threat.region in ("patch", "road") and threat.patch_px > min(shape):
        raise ValueError(
            f"{where}: {key} = {threat.patch_px} is larger than the frames "
            f"({shape[1]}x{shape[0]} px); use a patch of at most {min(shape)} px"
            + (' or region = "frame"' if key == "image.patch_px" else "")
        )
