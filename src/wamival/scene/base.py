"""The one interface every source of WAMI imagery implements: a sequence of frames with ground truth.

Convention: frames are numbered from 1; images are (H, W) uint8, row-major (row = y, column = x);
``Frame.cur_from_prev`` is the TRUE homography from frame t-1 into frame t (None for frame 1 or where
unknown). Every later stage (detector, tracker, validation) runs on any :class:`Scene`.
"""

from __future__ import annotations

import abc
from collections.abc import Iterator
from typing import Any

from wamival.scene.homographies import Homographies
from wamival.types import Frame

__all__ = ["Scene"]


class Scene(abc.ABC):
    """A finite sequence of grey-level frames, each with its ground truth and true homography."""

    @property
    @abc.abstractmethod
    def shape(self) -> tuple[int, int]:
        """(H, W) of every frame in pixels."""

    @abc.abstractmethod
    def __len__(self) -> int:
        """Number of frames."""

    @abc.abstractmethod
    def frame(self, index: int) -> Frame:
        """Frame ``index`` (1-based; ``IndexError`` outside 1..len)."""

    @property
    @abc.abstractmethod
    def homographies(self) -> Homographies | None:
        """True frame-to-frame homographies (row k maps frame k into k + 1), or None when unknown."""

    @property
    @abc.abstractmethod
    def frame_rate_hz(self) -> float:
        """Frames per second."""

    @abc.abstractmethod
    def metadata(self) -> dict[str, Any]:
        """Plain, JSON-serialisable description of the scene (source, parameters, version)."""

    def __iter__(self) -> Iterator[Frame]:
        """Frames 1..len in order (sources may override this with a faster sequential path)."""
        for index in range(1, len(self) + 1):
            yield self.frame(index)

    def _check_index(self, index: int) -> int:
        n = len(self)
        if not isinstance(index, int) or isinstance(index, bool) or not 1 <= index <= n:
            raise IndexError(f"frame {index!r} does not exist; frames are numbered 1..{n}")
        return index
