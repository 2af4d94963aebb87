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
with its dense layer's bounds tightened by CROWN too (seconds): each only where the cheaper fell short.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from wamival.certify.bounds import TOLERANCE, BoundedNetwork, input_box
from wamival.config import Config
from wamival.detect.models import DetectorModels
from wamival.dnntest.model import ModelWrapper

__all__ = ["DRBound", "LPBound", "WindowCertifier", "budget_levels", "neighbourhood"]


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
    """

    def __init__(self, models: DetectorModels, config: Config, *, method: str = "crown",
                 wrappers: dict[str, ModelWrapper] | None = None) -> None:
        if method not in ("crown", "interval"):
            raise ValueError(f"certification method must be crown or interval, got {method!r}")
        self.models, self.config, self.method = models, config, method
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
            self._nets[net] = BoundedNetwork(self.wrappers[net], refine_limit=128 if net == "dr" else 0)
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
        (the default: always).
        """
        net = self.network("dr")
        spec = torch.zeros((1, net.output_size), dtype=torch.float64)
        spec[0, 1], spec[0, 0] = 1.0, -1.0
        box = input_box(window, levels)
        low, high = net.bounds(*box, spec, method="interval")
        bound = DRBound(levels, float(low[0]), float(high[0]), self.dr_threshold)
        centre, half = (bound.low + bound.high) / 2, (bound.high - bound.low) / 2
        if (bound.decided or self.method == "interval" or levels == 0
                or abs(centre - bound.threshold) * crown_reach <= half):
            return bound
        for refine in (0, net.refine_limit):  # CROWN on the output alone first: ~40x cheaper
            low, high = net.bounds(*box, spec, method="crown", refine_limit=refine)
            bound = DRBound(levels, float(low[0]), float(high[0]), self.dr_threshold)
            if bound.decided:
                break
        return bound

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
