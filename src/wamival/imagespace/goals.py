"""What one round of an image-space attack asks of each attacked frame's windows.

A round optimises the pixels through the windows of each attacked frame's *current* record (the
detector's own, on the frames perturbed by the last round). :class:`FrameGoals` names windows of that
record and the side of its threshold each output must reach. Two sources of goals:

- :func:`miss_goals`, the image model's own ``miss``: every candidate inside the zone where the tracker
  looks is pushed to "not a vehicle", every N_lp cell inside the zone of an N_lp window placed for one
  of them below delta_lp, and those blobs are painted with the background (the threshold stage drops
  them). This is stronger than the window model's :class:`~wamival.validate.adversary.Miss`, which
  suppresses the associated detection only: in image space the tracker then takes the next candidate
  of its gate, and a pixel change that suppresses one window also moves its neighbours.
- :func:`strategy_goals`, any window-model :class:`~wamival.validate.adversary.Strategy` (``decoy``,
  ``shift``, ``hijack``, ``miss``): the strategy chooses exactly as under the window model, on the
  frame's clean record and the tracker's step there; each chosen window is then carried to the current
  record by place (:func:`carry_candidate`, :func:`carry_lp_window`), since the candidate and N_lp
  window indices of a perturbed frame are not the clean ones. A choice with no counterpart in the
  current record (its blob vanished) is dropped for the round.

>>> FrameGoals(dr=((3, -1),), lp=(), erase=(), touched=(3,)).pushes_up
True
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from wamival.config import Config
from wamival.types import FrameRecord, TrackStep
from wamival.validate.adversary import Strategy

__all__ = [
    "FrameGoals",
    "carry_candidate",
    "carry_lp_window",
    "lp_cell_centres",
    "miss_goals",
    "strategy_goals",
]

#: Side of an N_dr goal: the vehicle logit pushed below the threshold (not a vehicle) or above it.
BELOW, ABOVE = 1, -1


@dataclass(frozen=True)
class FrameGoals:
    """The goals of one attacked frame in one round (indices into the frame's current record).

    Attributes
    ----------
    dr : tuple of (int, int)
        ``(candidate, side)``: N_dr's vehicle logit of that candidate pushed below ``refine.dr_threshold``
        (side ``BELOW`` = 1) or above it (``ABOVE`` = -1).
    lp : tuple of (int, tuple of int, tuple of int)
        ``(window, cells below, cells above)``: flat heat-map cells of that N_lp window pushed below
        ``refine.lp_threshold``, and cells pushed above it.
    erase : tuple of int
        Candidates whose blobs are painted with the background and kept under ``candidates.threshold``.
    touched : tuple of int
        Candidates around whose blobs the gradient steps may write (the erased ones and every blob a
        goal names).
    """

    dr: tuple[tuple[int, int], ...]
    lp: tuple[tuple[int, tuple[int, ...], tuple[int, ...]], ...]
    erase: tuple[int, ...]
    touched: tuple[int, ...]

    @property
    def pushes_up(self) -> bool:
        """Whether some output is pushed above its threshold (a detection made, not removed)."""
        return any(side == ABOVE for _, side in self.dr) or any(up for _, _, up in self.lp)

    def signature(self) -> tuple:
        """What identifies the goals (a round whose goals and associations repeat ends the search)."""
        return self.dr, self.lp


def lp_cell_centres(config: Config) -> np.ndarray:
    """(G * G, 2): the (x, y) centre of each flat heat-map cell inside an N_lp window, in window pixels."""
    g = config.cnn.lp_output
    cell = config.cnn.lp_window / g
    centres = np.arange(g) * cell + (cell - 1) / 2
    return np.stack(np.meshgrid(centres, centres), axis=-1).reshape(-1, 2)


def miss_goals(record: FrameRecord, centre: np.ndarray, radius: float, *, config: Config) -> FrameGoals:
    """The image model's ``miss`` on one frame (module notes): the zone is the disc of ``radius`` px
    about ``centre`` (x, y), where the tracker looks."""
    near = tuple(np.flatnonzero(np.hypot(*(record.candidates.xy - centre).T) <= radius).tolist())
    cells_xy = lp_cell_centres(config)
    lp = []
    for w, (origin, members) in enumerate(zip(record.lp.origins, record.lp.members, strict=True)):
        if not np.isin(members, near).any():
            continue  # placed for blobs away from the target: not where the tracker looks
        cells = np.flatnonzero(np.hypot(*(cells_xy + origin - centre).T) <= radius)
        if cells.size:
            lp.append((w, tuple(cells.tolist()), ()))
    return FrameGoals(tuple((i, BELOW) for i in near), tuple(lp), near, near)


def carry_candidate(clean: FrameRecord, index: int, record: FrameRecord) -> int | None:
    """The candidate of ``record`` at the place of ``clean``'s candidate ``index``: the one nearest its
    centroid, when that centroid lies inside its bounding box; None when the blob has no counterpart."""
    if not len(record.candidates):
        return None
    xy = clean.candidates.xy[index]
    j = int(np.argmin(np.hypot(*(record.candidates.xy - xy).T)))
    bx, by, bw, bh = record.candidates.bbox[j]
    inside = bx - 1 <= xy[0] <= bx + bw and by - 1 <= xy[1] <= by + bh
    return j if inside else None


def carry_lp_window(
    clean: FrameRecord, window: int, cells: Sequence[int], record: FrameRecord, *, config: Config
) -> tuple[int, tuple[int, ...]] | None:
    """The N_lp window of ``record`` nearest the place of ``clean``'s window ``window`` and the cells
    of it at the places of ``cells`` (flat cells of the clean window); None when ``record`` has no N_lp
    window or none of the places falls inside the nearest one."""
    if not len(record.lp) or not len(cells):
        return None
    origin = clean.lp.origins[window].astype(np.float64)
    j = int(np.argmin(np.hypot(*(record.lp.origins - origin).T)))
    g = config.cnn.lp_output
    cell = config.cnn.lp_window / g
    places = lp_cell_centres(config)[np.asarray(cells, np.int64)] + origin - record.lp.origins[j]
    col, row = np.floor(places / cell).astype(np.int64).T
    ok = (col >= 0) & (col < g) & (row >= 0) & (row < g)
    if not ok.any():
        return None
    return j, tuple(int(c) for c in row[ok] * g + col[ok])


def strategy_goals(
    strategy: Strategy, clean: FrameRecord, step: TrackStep, record: FrameRecord, *, config: Config
) -> FrameGoals:
    """The goals of a window-model strategy on one frame (module notes).

    Parameters
    ----------
    strategy : Strategy
    clean : FrameRecord
        The frame's clean record (what the strategy chooses on, as under the window model).
    step : TrackStep
        The tracker's step on the frame with the frames before it attacked.
    record : FrameRecord
        The frame's current record, whose windows the round optimises.
    """
    dr: dict[int, int] = {}
    lp: dict[int, tuple[set[int], set[int]]] = {}
    erase: set[int] = set()
    touched: set[int] = set()
    for attack in strategy.choose(clean, step, config=config):
        if attack.net == "dr":
            j = carry_candidate(clean, attack.index, record)
            if j is None:
                continue
            dr[j] = BELOW if attack.goal == "not-vehicle" else ABOVE
            touched.add(j)
            if attack.goal == "not-vehicle":
                erase.add(j)
            continue
        below = carry_lp_window(clean, attack.index, attack.cells, record, config=config)
        if below is None:
            continue
        j, cells = below
        up: tuple[int, ...] = ()
        if attack.new_cell >= 0:
            moved = carry_lp_window(clean, attack.index, (attack.new_cell,), record, config=config)
            if moved is None or moved[0] != j:
                continue  # the new peak's place fell outside the window: no move to ask for
            up = moved[1]
        down_set, up_set = lp.setdefault(j, (set(), set()))
        down_set.update(c for c in cells if c not in up)
        up_set.update(up)
        touched.update(int(m) for m in record.lp.members[j])
    return FrameGoals(
        tuple(sorted(dr.items())),
        tuple((w, tuple(sorted(d)), tuple(sorted(u))) for w, (d, u) in sorted(lp.items())),
        tuple(sorted(erase)),
        tuple(sorted(touched)),
    )
