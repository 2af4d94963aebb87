"""From window bounds to a run: every tracker path the attacker can cause, and the worst distance.

The paper's tracker uses one detection per frame: the nearest (Mahalanobis) within the gate, or none.
So whatever the attacker does to a frame's windows, its only effect on the track is which detection
the tracker takes there (and where that detection lies), or that it coasts. :func:`worst_distance`
enumerates those effects exhaustively (as Huang et al. enumerate attacked paths) from the first
attacked step to the end of the track:

- On an attacked frame the possible detections (:class:`PossibleDetection`) are over-approximated from
  the window bounds (:mod:`wamival.certify.window`): a candidate whose "not a vehicle" is not proved may
  be a direct detection at its centroid; an N_lp window with a member that may be kept may put a
  regressed detection anywhere its heat map may peak, within ``refine.peak_margin_px`` of that member's
  box (a box of locations). A detection is *certain* when it exists in every outcome: a candidate proved
  to stay a vehicle that no other candidate near it can join (so it stays a direct detection).
- On the other frames the detections are the clean ones, certain and exact.
- At every step the tracker's state is a nominal state plus a zonotope of deviations (a generator
  matrix: every location box a detection took adds its half-widths through the Kalman gain). The gate
  decides per branch: a detection is a branch where its Mahalanobis distance, widened by the deviation
  and its box, may be within the gate and no certain detection is surely nearer; coasting is a branch
  where no certain detection is surely within the gate. A box detection's branch keeps only the part of
  its box the gate can accept.

The camera-motion carry is the tracker's own (:func:`wamival.track.kalman.carry_state`) for the nominal
state; the deviation goes through its Jacobian, plus a bound on the remainder that is exact for the
projective map (``h(p) - h(p0) - J0 d = -J0 d (c.d) / (w0 + c.d)``, c the homography's perspective row)
and an interval bound on the velocity's Jacobian. The covariance, gain and gate are those of the nominal
state: exact for affine homographies; for projective ones their dependence on the position (relative
size ``|c| * deviation``, about 1e-6 on the demo scene) is not bounded.

A branch's track distance is bounded step by step by the nominal distance plus the deviation bound; the
run is certified when every branch stays at or below E. The enumeration stops at the first branch above
E (the run is then not certified by this argument) or after ``max_branches`` paths (unknown).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from wamival.config import TrackConfig
from wamival.track.kalman import carry_state, constant_velocity_model, measurement_model
from wamival.types import FrameDetections, Track

__all__ = ["Choice", "LiftResult", "PossibleDetection", "clean_possibilities", "distance_bound",
           "worst_distance"]

#: Pixels added to the deviation at every step, and to every gate decision's margin (as Mahalanobis
#: distance): the nominal state here and the tracker's own differ by float rounding (~1e-12 px).
FLOAT_SLACK_PX = 1e-6


@dataclass(frozen=True)
class PossibleDetection:
    """A detection that may exist on an attacked frame, anywhere in the box ``centre +- half``.

    ``certain``: some detection lies in the box in every outcome of the attack. Where it comes from:
    ``kind`` ``"detection"`` (clean detection ``index`` of the frame), ``"candidate"`` (candidate
    ``index`` as a direct detection) or ``"lp"`` (a peak of N_lp window ``index`` near candidate
    ``member``).
    """

    centre: np.ndarray
    half: np.ndarray
    certain: bool
    kind: str
    index: int
    member: int = -1

    @property
    def label(self) -> str:
        if self.kind == "lp":
            return f"N_lp window {self.index} near candidate {self.member}"
        return f"{self.kind} {self.index}"


@dataclass(frozen=True)
class Choice:
    """What a path of the enumeration takes at one frame: ``kind`` ``"coast"`` or the kind of the
    :class:`PossibleDetection` taken (its ``index``, ``member``), and where (``xy``: the location the
    update used, the centre of the part of the detection's box the gate accepts; None when coasting)."""

    frame: int
    kind: str
    index: int = -1
    member: int = -1
    xy: tuple[float, float] | None = None

    def __str__(self) -> str:
        if self.kind == "coast":
            return f"frame {self.frame}: coast"
        d = PossibleDetection(np.zeros(2), np.zeros(2), False, self.kind, self.index, self.member)
        return f"frame {self.frame}: {d.label}"


def clean_possibilities(detections: FrameDetections) -> list[PossibleDetection]:
    """A frame's clean detections: certain, exact."""
    zero = np.zeros(2)
    return [PossibleDetection(np.array([d.x, d.y], np.float64), zero, True, "detection", i)
            for i, d in enumerate(detections.detections)]


@dataclass(frozen=True)
class LiftResult:
    """The worst the attacker can do to a run, as far as the enumeration got.

    Attributes
    ----------
    certified : bool
        Every path stays at or below the threshold.
    bound : float
        The largest distance bound over the paths enumerated (a bound on every path when certified).
    paths : int
        Paths enumerated.
    reason : str
        Why not certified (``""`` when certified).
    choices : tuple of Choice
        The choices along the worst path enumerated (the first above E when not certified), one per
        attacked or branching step.
    """

    certified: bool
    bound: float
    paths: int
    reason: str
    choices: tuple[Choice, ...] = ()

    @property
    def worst(self) -> tuple[str, ...]:
        """The worst path's choices as words."""
        return tuple(str(c) for c in self.choices)


def distance_bound(original: np.ndarray, nominal: np.ndarray, deviation: np.ndarray, *, distance: str,
                   same_location_px: float) -> float:
    """An upper bound on the track distance between ``original`` (n, 2), cut at its halt already, and
    every attacked track within ``deviation`` (m,) px of ``nominal`` (m, 2) at each step; a shorter
    attacked track stays at its last location (the rule of :mod:`wamival.validate.distance`)."""
    n = len(original)
    idx = np.minimum(np.arange(n), len(nominal) - 1)
    per_step = np.hypot(*(nominal[idx] - original).T) + deviation[idx]
    if distance == "sum":
        return float(per_step.sum())
    if distance == "mean":
        return float(per_step.mean())
    if distance == "max":
        return float(per_step.max())
    return float(np.count_nonzero(per_step > same_location_px))


def _dev(g: np.ndarray) -> float:
    """A bound on the position part of the zonotope ``G xi``, |xi| <= 1: the norm of its box."""
    if g.shape[1] == 0:
        return 0.0
    return float(np.hypot(*np.abs(g[:2]).sum(axis=1)))


def _carry(mean: np.ndarray, cov: np.ndarray, g: np.ndarray, h: np.ndarray | None, *, carry_velocity: bool
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nominal carry and the deviation's image: its Jacobian part plus a remainder box."""
    if h is None:
        return mean, cov, g
    new_mean, new_cov = carry_state(mean, cov, h, carry_velocity=carry_velocity)
    h = np.asarray(h, np.float64)
    p0, v0 = mean[:2], mean[2:]
    c = h[2, :2]
    w0 = float(c @ p0 + h[2, 2])
    h0 = (h[:2, :2] @ p0 + h[:2, 2]) / w0
    j0 = (h[:2, :2] - np.outer(h0, c)) / w0
    lin = np.zeros((4, 4))
    lin[:2, :2] = j0
    lin[2:, 2:] = j0 if carry_velocity else np.eye(2)
    new_g = lin @ g
    r = np.abs(g).sum(axis=1) if g.shape[1] else np.zeros(4)
    gamma = float(np.abs(c) @ r[:2])
    if gamma >= abs(w0):
        raise ValueError("the deviation reaches the homography's horizon; no bound")
    jr = np.abs(j0) @ r[:2]
    rem_p = jr * gamma / (abs(w0) - gamma)
    rem = np.zeros(4)
    rem[:2] = rem_p
    if carry_velocity:
        inv_w = gamma / (abs(w0) * (abs(w0) - gamma))        # |1/w - 1/w0|
        dh = jr + rem_p                                     # |h(p) - h0|
        d_j = (np.abs(h[:2, :2]) * inv_w
               + np.outer(dh / (abs(w0) - gamma) + np.abs(h0) * inv_w, np.abs(c)))
        rem[2:] = d_j @ (np.abs(v0) + r[2:])
    keep = rem > 0
    if keep.any():
        new_g = np.hstack([new_g, np.diag(rem)[:, keep]])
    return new_mean, new_cov, new_g


_SLACK = np.diag([FLOAT_SLACK_PX, FLOAT_SLACK_PX, 0.0, 0.0])[:, :2]


@dataclass
class _Branch:
    mean: np.ndarray
    cov: np.ndarray
    g: np.ndarray
    xy: list[np.ndarray]
    dev: list[float]
    choices: tuple[Choice, ...]


def worst_distance(
    clean: Track,
    *,
    first_step: int,
    frames: Sequence[int],
    possibilities: Callable[[int, np.ndarray, float], list[PossibleDetection]],
    config: TrackConfig,
    threshold: float,
    distance: str,
    same_location_px: float,
    homographies: Callable[[int], np.ndarray | None],
    max_branches: int = 20000,
) -> LiftResult:
    """Enumerate every path of the tracker from ``first_step`` on (see the module notes).

    Parameters
    ----------
    clean : Track
        The clean track (its steps before ``first_step`` are kept).
    first_step : int
        The first attacked step, 1-based.
    frames : sequence of int
        The frames of the steps from ``first_step`` to the end of the track.
    possibilities : callable
        ``(frame, predicted position (2,), gate reach px) -> list of PossibleDetection``: the possible
        detections of a frame near the prediction (attacked frames: from the bounds; others: clean).
    config : TrackConfig
    threshold, distance, same_location_px
        The verdict: the run is certified when every path's distance bound is ``<= threshold``.
    homographies : callable
        ``frame -> cur_from_prev`` (None: identity).
    max_branches : int
        Paths enumerated at most.
    """
    f_mat, q_mat = constant_velocity_model(1.0, config.sigma_q)
    h_mat, r_mat = measurement_model(config.sigma_r)
    halt = clean.halted_at
    original = clean.xy[: (halt + 1) if halt is not None else len(clean.steps)]
    if first_step - 1 >= len(original) or first_step < 2:
        # the clean track ends before the attack (or the start step is attacked and unused): unchanged
        return LiftResult(True, 0.0, 1, "") if first_step >= 2 else LiftResult(
            False, np.inf, 0, "attacking the start step is not certified")
    start = clean.steps[first_step - 2]
    prefix_xy = [s.mean[:2] for s in clean.steps[: first_step - 1]]
    stack = [(_Branch(start.mean, start.covariance, np.zeros((4, 0)), prefix_xy, [0.0] * len(prefix_xy),
                      ()), 0)]
    worst, worst_choices, paths = 0.0, (), 0
    last_step = min(len(frames), config.max_steps - (first_step - 1))
    while stack:
        branch, i = stack.pop()
        if i >= last_step or (i > 0 and np.trace(branch.cov) > config.trace_limit):
            paths += 1
            bound = distance_bound(original, np.array(branch.xy), np.array(branch.dev), distance=distance,
                                   same_location_px=same_location_px)
            if bound > worst:
                worst, worst_choices = bound, branch.choices
            if bound > threshold:
                words = " | ".join(str(c) for c in branch.choices)
                return LiftResult(False, bound, paths, f"a path exceeds E: {words}", branch.choices)
            if paths >= max_branches:
                return LiftResult(False, worst, paths, f"more than {max_branches} paths", worst_choices)
            continue
        frame = frames[i]
        try:
            mean, cov, g = _carry(branch.mean, branch.cov, branch.g, homographies(frame),
                                  carry_velocity=config.carry_velocity)
        except ValueError as exc:
            return LiftResult(False, np.inf, paths, str(exc))
        mean, cov, g = f_mat @ mean, f_mat @ cov @ f_mat.T + q_mat, np.hstack([f_mat @ g, _SLACK])
        cov = (cov + cov.T) / 2
        s = h_mat @ cov @ h_mat.T + r_mat
        s_inv = np.linalg.inv(s)
        eig = np.linalg.eigvalsh(s)
        kappa = 1.0 / np.sqrt(eig[0])
        dev = _dev(g)
        reach = config.gate * np.sqrt(eig[-1]) + dev
        pred = h_mat @ mean
        dets = possibilities(frame, pred, reach)
        lows, highs = [], []
        for d in dets:
            y = d.centre - pred
            m = float(np.sqrt(y @ s_inv @ y))
            spread = kappa * (dev + float(np.hypot(*d.half)) + FLOAT_SLACK_PX)
            lows.append(m - spread)
            highs.append(m + spread)
        certain_high = [hi for d, hi in zip(dets, highs, strict=True) if d.certain]
        nearest_certain = min(certain_high, default=np.inf)
        children = []
        if nearest_certain > config.gate:
            children.append(_Branch(mean, cov, g, branch.xy + [mean[:2]], branch.dev + [dev],
                                    branch.choices + ((Choice(frame, "coast"),) if dets else ())))
        gain = cov @ h_mat.T @ s_inv
        a = np.eye(4) - gain @ h_mat
        new_cov = a @ cov @ a.T + gain @ r_mat @ gain.T
        new_cov = (new_cov + new_cov.T) / 2
        for d, lo in zip(dets, lows, strict=True):
            if lo > config.gate or lo > nearest_certain:
                continue
            box_lo = np.maximum(d.centre - d.half, pred - reach)
            box_hi = np.minimum(d.centre + d.half, pred + reach)
            if np.any(box_lo > box_hi):
                continue
            z, half = (box_lo + box_hi) / 2, (box_hi - box_lo) / 2
            new_mean = mean + gain @ (z - pred)
            new_g = a @ g
            if np.any(half > 0):
                new_g = np.hstack([new_g, (gain * half)[:, half > 0]])
            children.append(_Branch(new_mean, new_cov, new_g, branch.xy + [new_mean[:2]],
                                    branch.dev + [_dev(new_g)],
                                    branch.choices + ((Choice(frame, d.kind, d.index, d.member,
                                                              (float(z[0]), float(z[1]))),)
                                                       if len(dets) > 1 or not d.certain else ())))
        stack.extend((child, i + 1) for child in children)
    return LiftResult(True, worst, paths, "", worst_choices)
