"""The three window properties, proved over the attacker's whole box, and a window's certified radius.

What an attacker of the 8-bit imagery can feed a CNN within the budget epsilon (L_inf, in ``window /
255`` units) is every uint8 window within ``floor(255 * epsilon)`` grey levels of the clean one, clipped
to 0..255: exactly what the adversary's quantisation writes (:mod:`wamival.validate.adversary` rounds
its float search to grey levels and clips the change to that many levels). The bounds hold over the real
box spanned by those windows (:func:`wamival.certify.bounds.input_box`), so a property proved here holds
for every input the attacker can write, and for every real input between them. Under L_2 the same box
contains the ball (an L_2 change of epsilon changes no element by more than epsilon), so the L_inf
certificate of the same budget covers it; L_0 (any value on a few elements) is not certified.

Properties (``refine.dr_threshold`` c_dr and ``refine.lp_threshold`` delta_lp, as logits):

- N_dr keeps "vehicle": ``logit_vehicle - logit_not >= logit(c_dr)`` on the whole box;
- no rejected candidate becomes a vehicle: ``logit_vehicle - logit_not < logit(c_dr)`` on the box;
- an N_lp peak stays: its logit stays above logit(delta_lp) and above each of its 8 neighbours' (so the
  peak can neither fall below delta_lp nor move to a neighbouring cell).

Each must hold with :data:`~wamival.certify.bounds.TOLERANCE` to spare. Interval bounds are tried first
(milliseconds), then CROWN on the output alone (tens of milliseconds on N_dr), then, for N_dr, CROWN
with its dense layer's bounds tightened by CROWN too (about 0.4 s in float32): each only where the
cheaper fell short, and the last only where bounds :data:`REFINE_REACH` times tighter than the output-only
CROWN's would decide (refining the dense layer tightens them 1.5x on the shipped N_dr: a window further
off is not proved by it, and skipping it changes no verdict's soundness, only what may be proved). The
bounds run in float32 with the rounding allowance of :mod:`wamival.certify.bounds` (``dtype``), and
:meth:`WindowCertifier.dr_many` bounds many N_dr windows in one batch (the run certifier asks for all the
candidates near a prediction at once).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from wamival.certify.bounds import TOLERANCE, BoundedNetwork, input_box
from wamival.config import Config
from wamival.detect.models import DetectorModels
from wamival.dnntest.model import ModelWrapper

__all__ = ["DRBound", "LPBound", "REFINE_REACH", "WindowCertifier", "budget_levels", "neighbourhood"]

#: The refined CROWN stage of N_dr runs only where bounds this many times tighter than the output-only
#: CROWN's would decide the window (it tightens them about 1.5x on the shipped N_dr).
REFINE_REACH = 3.0


def _logit(p: float) -> float:
    return float(np.log(p / (1.0 - p)))


def budget_levels(norm: str, attack_budget: float) -> int | None:
    """Grey levels per element the attacker may change under ``norm`` and ``attack_budget``; None under
    L_0, which the box does not cover."""
    if norm == "l0":
        return None
    return int(np.floor(255.0 * attack_budget + 1e-9))


def neighbourhood(cell: int, side: int) -> list[int]:
    """The flat indices of the up-to-8 cells around ``cell`` of a (side, side) heat map."""
    r, c = divmod(cell, side)
    return [(r + dr) * side + c + dc for dr in (-1, 0, 1) for dc in (-1, 0, 1)
            if (dr or dc) and 0 <= r + dr < side and 0 <= c + dc < side]


@dataclass(frozen=True)
class DRBound:
    """Bounds on N_dr's logit difference ``vehicle - not`` over the box of ``levels`` grey levels."""

    levels: int
    low: float
    high: float
    threshold: float

    @property
    def keeps_vehicle(self) -> bool:
        return self.low >= self.threshold + TOLERANCE

    @property
    def stays_rejected(self) -> bool:
        return self.high < self.threshold - TOLERANCE

    @property
    def decided(self) -> bool:
        return self.keeps_vehicle or self.stays_rejected


@dataclass(frozen=True)
class LPBound:
    """Bounds on N_lp's heat-map logits over the box of ``levels`` grey levels.

    Attributes
    ----------
    low, high : ndarray of shape (G * G,)
        Per-cell logit bounds.
    stays : dict of int to bool
        For each peak asked about: it stays a peak above delta_lp (see the module notes).
    threshold : float
        logit(delta_lp).
    """

    levels: int
    low: np.ndarray
    high: np.ndarray
    threshold: float
    side: int
    stays: dict[int, bool] = field(default_factory=dict)

    def possible_peaks(self) -> np.ndarray:
        """Cells that may be a peak above delta_lp somewhere in the box (over-approximated)."""
        cells = []
        for q in np.flatnonzero(self.high > self.threshold - TOLERANCE):
            if all(self.high[q] >= self.low[n] - TOLERANCE for n in neighbourhood(int(q), self.side)):
                cells.append(int(q))
        return np.array(cells, np.int64)


class WindowCertifier:
    """Bounds on the two networks' windows: interval first, CROWN where that falls short.

    Parameters
    ----------
    models : DetectorModels
    config : Config
        ``cnn`` (window shapes), ``refine`` (the thresholds).
    method : {"crown", "interval"}
        ``interval`` never runs CROWN.
    wrappers : dict, optional
        Shared model wrappers (``"dr"``, ``"lp"``), as the adversary builds them.
    dtype : torch.dtype
        The bounds' working precision (float32, the fast one, or float64); both sound.
    refine_reach : float
        The refined CROWN stage of N_dr runs where bounds this many times tighter than the output-only
        CROWN's would decide the window (``inf``: always, session 3's certifier).
    """

    def __init__(self, models: DetectorModels, config: Config, *, method: str = "crown",
                 wrappers: dict[str, ModelWrapper] | None = None, dtype: torch.dtype = torch.float32,
                 refine_reach: float = REFINE_REACH) -> None:
        if method not in ("crown", "interval"):
            raise ValueError(f"certification method must be crown or interval, got {method!r}")
        self.models, self.config, self.method, self.dtype = models, config, method, dtype
        self.refine_reach = float(refine_reach)
        self.wrappers = {} if wrappers is None else wrappers
        self._nets: dict[str, BoundedNetwork] = {}
        self._boundable: str | None = None
        self.dr_threshold = _logit(config.refine.dr_threshold)
        self.lp_threshold = _logit(config.refine.lp_threshold)

    def network(self, net: str) -> BoundedNetwork:
        if net not in self._nets:
            if net not in self.wrappers:
                cnn = self.config.cnn
                model = self.models.dr if net == "dr" else self.models.lp
                size = cnn.dr_window if net == "dr" else cnn.lp_window
                self.wrappers[net] = ModelWrapper(model, input_shape=(cnn.n_previous + 1, size, size))
            # N_dr's dense layer (128) is refined by CROWN; N_lp's (256) would cost 512 backward rows
            self._nets[net] = BoundedNetwork(self.wrappers[net], refine_limit=128 if net == "dr" else 0,
                                             dtype=self.dtype)
        return self._nets[net]

    def boundable(self) -> str:
        """``""`` when both networks can be bounded, else why not (a user pair with an operation
        outside the piecewise-linear set, e.g. GELU)."""
        if self._boundable is None:
            try:
                for net in ("dr", "lp"):
                    self.network(net)
                self._boundable = ""
            except ValueError as exc:
                self._boundable = str(exc)
        return self._boundable

    def dr(self, window: np.ndarray, levels: int, *, crown_reach: float = np.inf) -> DRBound:
        """Bounds on one N_dr window (N + 1, S, S) uint8 within ``levels`` grey levels.

        CROWN runs where interval bounds do not decide and ``crown_reach`` times tighter ones would
        (the default: always); the refined stage as the module notes say.
        """
        return self.dr_many([window], levels, crown_reach=crown_reach)[0]

    def dr_many(self, windows: list[np.ndarray], levels: int, *,
                crown_reach: float = np.inf) -> list[DRBound]:
        """:meth:`dr` of many windows: each stage bounds, in one batch, the windows still undecided."""
        net = self.network("dr")
        spec = torch.zeros((1, net.output_size), dtype=torch.float64)
        spec[0, 1], spec[0, 0] = 1.0, -1.0
        boxes = [input_box(w, levels) for w in windows]
        lower = torch.stack([b[0] for b in boxes]) if boxes else torch.zeros((0, *net.input_shape))
        upper = torch.stack([b[1] for b in boxes]) if boxes else torch.zeros((0, *net.input_shape))
        out: list[DRBound | None] = [None] * len(windows)

        def stage(todo: list[int], **kwargs) -> list[int]:
            """Bound the windows ``todo`` (indices) and keep each bound; the ones left undecided."""
            if not todo:
                return []
            low, high = net.bounds_batch(lower[todo], upper[todo], spec, **kwargs)
            for j, i in enumerate(todo):
                out[i] = DRBound(levels, float(low[j, 0]), float(high[j, 0]), self.dr_threshold)
            return [i for i in todo if not out[i].decided]

        def within(i: int, reach: float) -> bool:
            """Bounds ``reach`` times tighter about their centre would decide window i."""
            b = out[i]
            return reach == np.inf or abs((b.low + b.high) / 2 - b.threshold) * reach > (b.high - b.low) / 2

        todo = stage(list(range(len(windows))), method="interval")
        if self.method == "interval" or levels == 0:
            return out
        todo = stage([i for i in todo if within(i, crown_reach)], method="crown", refine_limit=0)
        for i in todo:  # the refined stage: one window at a time (its unstable neurons are its own)
            if within(i, self.refine_reach):
                stage([i], method="crown")
        return out

    def lp(self, window: np.ndarray, levels: int, peaks: tuple[int, ...] = ()) -> LPBound:
        """Bounds on one N_lp window (N + 1, S, S) uint8 within ``levels`` grey levels, and whether each
        of ``peaks`` (flat cells) stays a peak above delta_lp."""
        net = self.network("lp")
        side = self.config.cnn.lp_output
        box = input_box(window, levels)
        low, high = net.bounds(*box, method="interval")
        bound = LPBound(levels, low, high, self.lp_threshold, side, self._stays(low, high, peaks))
        if all(bound.stays.values()) or self.method == "interval" or levels == 0:
            return bound
        rows, index = [], []
        n = net.output_size
        for p in peaks:
            row = torch.zeros(n, dtype=torch.float64)
            row[p] = 1.0
            rows.append(row)
            index.append((p, None))
            for q in neighbourhood(p, side):
                row = torch.zeros(n, dtype=torch.float64)
                row[p], row[q] = 1.0, -1.0
                rows.append(row)
                index.append((p, q))
        clow, _ = net.bounds(*box, torch.stack(rows), method="crown")
        stays = {p: True for p in peaks}
        for (p, q), value in zip(index, clow, strict=True):
            need = self.lp_threshold if q is None else 0.0
            if value < need + TOLERANCE:
                stays[p] = False
        return LPBound(levels, low, high, self.lp_threshold, side, stays)

    def _stays(self, low: np.ndarray, high: np.ndarray, peaks: tuple[int, ...]) -> dict[int, bool]:
        side = self.config.cnn.lp_output
        return {p: bool(low[p] >= self.lp_threshold + TOLERANCE
                        and all(low[p] >= high[q] + TOLERANCE for q in neighbourhood(p, side)))
                for p in peaks}

    def radius(self, net: str, window: np.ndarray, goal: str, *, max_levels: int,
               peak: int = -1) -> int:
        """The largest number of grey levels (0..max_levels) within which ``goal`` is proved: for N_dr
        ``not-vehicle`` (keeps "vehicle" proved) or ``vehicle`` (stays rejected proved), for N_lp
        ``peak-below`` / ``peak-move`` (``peak`` stays). 0 when only the clean window is proved."""

        def proved(levels: int) -> bool:
            if net == "dr":
                b = self.dr(window, levels)
                return b.keeps_vehicle if goal == "not-vehicle" else b.stays_rejected
            return self.lp(window, levels, (peak,)).stays[peak]

        if not proved(0):
            return -1
        lo, hi = 0, 1
        while hi <= max_levels and proved(hi):  # grow, then bisect: most windows fail at 1 level
            lo, hi = hi, hi * 2
        hi = min(hi, max_levels + 1)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if proved(mid) else (lo, mid)
        return lo
