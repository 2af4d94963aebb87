"""The multi-target tracker: every detection of every frame, global association, track management.

The filter, the camera-motion carry, the gate and the Joseph-form update are the paper tracker's
(:mod:`wamival.track.kalman`, here in their batched forms over all tracks at once). Per frame t:

1. **Carry and predict** every live track: its state of frame t-1 is carried into frame t through
   ``cur_from_prev`` (identity when the frame has none) and predicted one frame (F, Q).
2. **Global nearest neighbour, confirmed tracks first.** The cost of pairing track i with detection j
   is the Mahalanobis distance ``d_ij`` under the innovation covariance ``S_i = H P_i H^T + R``; a pair
   is allowed when ``d_ij < track.multi_gate``, and leaving a track unassigned costs the gate. The
   assignment minimising the total cost is found exactly, as one sparse minimum-weight matching over the
   gated pairs only (:func:`assign`), so that a neighbour is claimed by its own track. With
   ``track.multi_cost = "likelihood"`` a gated pair costs ``d_ij^2 + ln|S_i|`` plus a constant of
   ``track.prob_detect`` and the density of clutter and new targets ``track.clutter_per_mpx``, and a miss
   ``-2 ln(1 - P_D P_G)`` (:func:`likelihood_costs`): the most likely assignment, in which a track whose
   prediction is uncertain (coasting, manoeuvring) takes a far detection only when it is likelier its
   own than clutter. The filter's noise is ``track.multi_sigma_q`` / ``track.multi_sigma_r``, the
   multi-target tracker's own (the paper tracker keeps ``sigma_q`` / ``sigma_r``).
   Candidates come from a k-d tree over the detections, queried with the radius
   ``gate * sqrt(lambda_max(S_i))`` that bounds each track's gate ellipse.
   With ``track.multi_motion = "imm"`` each track is an IMM of two near-constant-velocity modes
   (:mod:`wamival.track.imm`): a quiet one (``multi_sigma_q``) and a manoeuvre one (``imm_sigma_q``: the
   scene's vehicles turn and brake within a frame), switching with ``imm_enter`` / ``imm_leave`` per
   frame. Its gate is the one of the widest mode, the reported state and ``d_ij`` are those of the
   moment-matched prediction, and the likelihood cost uses the mixture ``sum_m c_m N(z; H x_m, S_m)``.
   ``track.multi_association = "joint"`` puts confirmed and tentative tracks into one assignment
   (below: confirmed tracks first).
   **Look-ahead** (``track.multi_lookahead`` = L frames, default 2; 0 = one frame at a time): each
   choice of a track (a miss, or one of its gated detections) is priced with its own cost plus the least
   cost of its best continuation over the next L frames: every path of a miss or one gated detection
   per frame, filtered on from that choice (the same carry, prediction, gate, update and costs), the
   ``track.multi_lookahead_branches`` cheapest detections kept per path and frame. The frame-t
   assignment over these costs is then solved as above, and only frame t is committed. A clutter point
   or a neighbour that fits frame t but leads nowhere loses to a coast that picks its vehicle up
   again, and a coast through a gap is priced by the detections after it. Each hypothesis continues
   alone (a future detection may serve several), so this is not a full multi-frame assignment; by
   default only confirmed tracks look ahead (``track.multi_lookahead_tracks``): a young track's
   velocity is so uncertain that any continuation fits it, and priced that way it takes detections
   from established tracks (tuning seeds 3-7: 83.7 % tracked and 38.6 % kept with every track looking
   ahead, 87.1 % and 42.3 % with confirmed tracks only; BENCHMARKS.md). A frame's tracks are known L
   frames after it; :func:`run_multi_tracker` gives each frame its next L frames, and
   :func:`resume_multi_tracker` reruns from L frames before a change.
3. **Tentative tracks** are then associated the same way with the detections the confirmed tracks
   left; a detection nobody took **starts a tentative track** at its position, velocity zero with
   standard deviation ``track.init_velocity_std`` (px/frame) and position covariance R, so that its
   velocity comes from the detections that follow (Kalman updates from a wide prior: after two
   detections about their difference).
4. **Updates:** an assigned track takes the Joseph-form update (every mode of an IMM, whose mode
   probabilities then follow the modes' likelihoods), an unassigned one coasts (keeps the prediction).
5. **Management.** A tentative track is *confirmed* once it holds ``confirm_hits`` (M) detections, its
   first included; it is *deleted* when it has missed more than N - M of its frames (N =
   ``confirm_window``), i.e. when it can no longer show M detections in its first N frames. A confirmed
   track is deleted after ``delete_misses`` consecutive frames without a detection, or when
   ``trace(P) > track.trace_limit`` (the paper's halt). A deleted track's last state is the frame it was
   deleted in.

The order (confirmed tracks, then tentative ones, then births; deletion of confirmed tracks before the
new confirmations) is the one of Stone Soup's ``MultiTargetTracker`` with a ``MultiMeasurementInitiator``;
tests/unit/track/test_multi_stonesoup.py builds that tracker from Stone Soup components and checks the
same tracks to 1e-6 px (``multi_motion = "cv"``, ``multi_association = "confirmed_first"``,
``multi_lookahead = 0``: Stone Soup 1.9 has neither an IMM nor a joint assignment of confirmed and
tentative tracks nor a multi-frame assignment; the look-ahead is checked against a brute-force
enumeration of its paths in tests/unit/track/test_multi_lookahead.py; the IMM is checked
against filterpy's ``IMMEstimator`` in tests/unit/track/test_imm.py, the joint assignment by known
answers in tests/unit/track/test_multi_association.py). The gate is strict, as Stone Soup's
``DistanceHypothesiser`` (a pair at exactly
the gate would cost what leaving the track unassigned costs; the paper's single-target gate is inclusive,
``d <= g``). The one difference left: between assignments of exactly equal total cost (a tie, of measure
zero with real-valued detections) the two may choose differently; both are optimal
(tests/unit/track/test_multi.py::test_an_exact_tie_gets_an_optimal_assignment).

Track ids are 1, 2, ... in order of birth (within a frame, in detection order). The tracker is a class
because its state lives across frames; :meth:`MultiTargetTracker.snapshot` and ``restore`` let a
replay rerun only the frames after a perturbation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import min_weight_full_bipartite_matching
from scipy.spatial import cKDTree

from wamival.config import TrackConfig
from wamival.track.imm import (
    combine,
    mix,
    mixture_log_likelihoods,
    mode_log_likelihoods,
    mode_probabilities,
    transition_matrix,
)
from wamival.track.kalman import (
    carry_states,
    constant_velocity_model,
    innovation_covariances,
    inverse_2x2,
    measurement_model,
    predict_states,
    update_states,
)
from wamival.types import FrameDetections, Track, TrackStep

__all__ = [
    "assign",
    "FrameTracks",
    "gate_pairs",
    "likelihood_costs",
    "MultiTargetTracker",
    "MultiTrackResult",
    "resume_multi_tracker",
    "run_multi_tracker",
]


@dataclass(frozen=True, eq=False)
class FrameTracks:
    """The tracks alive in one frame after its update: K rows, one per track.

    Attributes
    ----------
    frame : int
    ids : ndarray of shape (K,), int64
    mean, predicted_mean : ndarray of shape (K, 4), float64
        Posterior and predicted (carried + predicted) state ``[x, y, vx, vy]`` in pixels of ``frame``;
        a track born on this frame has its initial state in both.
    covariance, predicted_covariance : ndarray of shape (K, 4, 4), float64
    detection_index : ndarray of shape (K,), int64
        Index of the assigned detection in ``FrameDetections.detections``; -1 when coasted.
    distance : ndarray of shape (K,), float64
        Mahalanobis distance of the assigned detection; ``inf`` when coasted, 0 on the birth frame.
    confirmed : ndarray of shape (K,), bool
        Status after this frame.
    deleted : ndarray of shape (K,), bool
        The track was deleted on this frame: this is its last state.
    born : ndarray of shape (K,), bool
        The track was started on this frame.
    homography_missing : bool
        The frame had no homography; the tracks were carried by the identity.
    """

    frame: int
    ids: np.ndarray
    mean: np.ndarray
    covariance: np.ndarray
    predicted_mean: np.ndarray
    predicted_covariance: np.ndarray
    detection_index: np.ndarray
    distance: np.ndarray
    confirmed: np.ndarray
    deleted: np.ndarray
    born: np.ndarray
    homography_missing: bool = False

    def __len__(self) -> int:
        return len(self.ids)


@dataclass
class _State:
    """The tracker's state between frames (live tracks only): K tracks of M motion modes (M = 1 for
    ``multi_motion = "cv"``)."""

    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    mean: np.ndarray = field(default_factory=lambda: np.zeros((0, 1, 4)))
    cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 1, 4, 4)))
    mode_prob: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))
    confirmed: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    hits: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    misses: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    run_misses: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    next_id: int = 1
    frame: int | None = None

    def copy(self) -> _State:
        return _State(
            self.ids.copy(), self.mean.copy(), self.cov.copy(), self.mode_prob.copy(), self.confirmed.copy(),
            self.hits.copy(), self.misses.copy(), self.run_misses.copy(), self.next_id, self.frame,
        )


def gate_pairs(
    pred_mean: np.ndarray, pred_cov: np.ndarray, detections_xy: np.ndarray, *, R: np.ndarray, gate: float,
    tree: cKDTree | None = None, sort: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (track, detection) pair within the gate, with its Mahalanobis distance.

    Parameters
    ----------
    pred_mean : ndarray of shape (K, 4)
    pred_cov : ndarray of shape (K, 4, 4)
    detections_xy : ndarray of shape (D, 2)
        Positions (x = column, y = row) in pixels.
    R : ndarray of shape (2, 2)
    gate : float
        Keep the pairs with ``d < gate`` (strict, as Stone Soup's ``DistanceHypothesiser``).
    tree : cKDTree, optional
        A k-d tree over ``detections_xy`` (built when not given).
    sort : bool
        Sort the pairs (false: in the order the tree search found them, for a caller that needs no order).

    Returns
    -------
    rows, cols : ndarray of shape (P,), int64
        Track and detection index of each pair, sorted by track then detection (with ``sort``).
    distance : ndarray of shape (P,), float64
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if len(pred_mean) == 0 or len(detections_xy) == 0:
        return empty
    s = innovation_covariances(pred_cov, R=R)
    half_trace = 0.5 * (s[:, 0, 0] + s[:, 1, 1])
    spread = np.sqrt(0.25 * (s[:, 0, 0] - s[:, 1, 1]) ** 2 + s[:, 0, 1] ** 2)
    radius = gate * np.sqrt(half_trace + spread) * (1 + 1e-9) + 1e-9
    tree = tree if tree is not None else cKDTree(detections_xy)
    # tracks grouped by gate radius (factors of 1.5), each group one tree-against-tree search
    group = np.floor(np.log(radius / radius.min()) / np.log(1.5)).astype(np.int64)
    found_rows, found_cols = [], []
    for g in np.unique(group):
        members = np.flatnonzero(group == g)
        pairs = cKDTree(pred_mean[members, :2]).sparse_distance_matrix(
            tree, float(radius[members].max()), output_type="ndarray"
        )
        found_rows.append(members[pairs["i"]])
        found_cols.append(pairs["j"].astype(np.int64))
    rows, cols = np.concatenate(found_rows), np.concatenate(found_cols)
    if not len(rows):
        return empty
    if sort:
        order = np.lexsort((cols, rows))
        rows, cols = rows[order], cols[order]
    y = detections_xy[cols] - pred_mean[rows, :2]
    s_inv = inverse_2x2(s)[rows]
    d = np.sqrt(np.einsum("pi,pij,pj->p", y, s_inv, y))
    keep = d < gate
    return rows[keep], cols[keep], d[keep]


def assign(
    rows: np.ndarray, cols: np.ndarray, distance: np.ndarray, *, n_tracks: int, n_detections: int,
    gate: float | np.ndarray,
) -> np.ndarray:
    """Global nearest neighbour: the assignment of least total cost over the gated pairs.

    A pair costs ``distance`` (any real cost), an unassigned track costs ``gate`` (one value, or one per
    track): as Stone Soup's ``GNNWith2DAssignment`` over a ``DistanceHypothesiser`` with
    ``missed_distance = gate``, or, with the costs of :func:`likelihood_costs`, over a ``PDAHypothesiser``.

    Solved exactly as one sparse minimum-weight perfect matching
    (:func:`scipy.sparse.csgraph.min_weight_full_bipartite_matching`) of the usual augmented graph:
    rows are the tracks and one stand-in per detection, columns the detections and one stand-in per
    track; track i - detection j costs ``d_ij``, track i - its stand-in the gate, a detection's
    stand-in - the detection 0, and the stand-ins of j and i pair at 0 wherever (i, j) is gated, so
    that every real pair can be completed. Its cost is the total above; it only ever touches the gated
    pairs, so the work follows the connected components of the gate graph.

    Returns
    -------
    ndarray of shape (n_tracks,), int64
        The detection assigned to each track, -1 for none.
    """
    out = np.full(n_tracks, -1, np.int64)
    if len(rows) == 0:
        return out
    t, d = n_tracks, n_detections
    miss = np.broadcast_to(np.asarray(gate, np.float64), (t,))
    # every track row holds one edge of a perfect matching: shifting all its edges by one constant keeps
    # the optimum, so make them >= 1 (a sparse graph drops explicit zeros; the stand-ins' edges are 1)
    shift = 1.0 - min(float(distance.min()), float(miss.min()), 0.0)
    edge_rows = np.concatenate([rows, np.arange(t), t + np.arange(d), t + cols])
    edge_cols = np.concatenate([cols, d + np.arange(t), np.arange(d), d + rows])
    weight = np.concatenate([distance + shift, miss + shift, np.ones(d), np.ones(len(rows))])
    graph = csr_matrix((weight, (edge_rows, edge_cols)), shape=(t + d, t + d))
    row_of, col_of = min_weight_full_bipartite_matching(graph)
    match = np.empty(t + d, np.int64)
    match[row_of] = col_of
    match = match[:t]
    real = match < d
    out[real] = match[real]
    return out


def likelihood_costs(
    rows: np.ndarray, distance: np.ndarray, pred_cov: np.ndarray, *, R: np.ndarray, gate: float,
    prob_detect: float, clutter_density: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The costs -2 ln(likelihood) of the gated pairs and of a miss per track (``multi_cost="likelihood"``).

    Pair (i, j): ``d_ij^2 + ln|S_i| + 2 ln(2 pi) - 2 ln(P_D / lambda)``, i.e. -2 ln of
    ``P_D N(z_j; H x_i, S_i) / lambda``, the likelihood ratio of j being track i's detection against its
    being clutter or a new target (density ``lambda`` per px^2). A miss: ``-2 ln(1 - P_D P_G)`` with
    ``P_G = 1 - exp(-gate^2 / 2)`` the probability that a detection of the track falls in its gate. The
    assignment of least total cost is the one of greatest likelihood; a track whose prediction is
    uncertain (large ``|S|``, e.g. coasting) takes only a detection nearer in Mahalanobis terms. These are
    the probabilities of Stone Soup's ``PDAHypothesiser`` (``prob_gate = P_G``) as ``GNNWith2DAssignment``
    weighs them.

    Returns
    -------
    pair_cost : ndarray of shape (P,)
    miss_cost : ndarray of shape (K,)
        K = ``len(pred_cov)``.
    """
    s = innovation_covariances(pred_cov, R=R)
    log_det = np.log(s[:, 0, 0] * s[:, 1, 1] - s[:, 0, 1] * s[:, 1, 0])
    pair = distance**2 + log_det[rows] + 2 * np.log(2 * np.pi) - 2 * np.log(prob_detect / clutter_density)
    return pair, np.full(len(pred_cov), _miss_cost(gate, prob_detect))


def _miss_cost(gate: float, prob_detect: float) -> float:
    """-2 ln(1 - P_D P_G), P_G = 1 - exp(-gate^2 / 2): the likelihood cost of a miss (one per track)."""
    return float(-2 * np.log1p(-prob_detect * -np.expm1(-0.5 * gate**2)))


def _pair_log_likelihoods(modal_s: np.ndarray, rows: np.ndarray, modal_xy: np.ndarray, z: np.ndarray
                          ) -> np.ndarray:
    """:func:`~wamival.track.imm.mode_log_likelihoods` of P pairs, from the K tracks' modal innovation
    covariances ``modal_s`` (K, M, 2, 2) (inverted once per track, not once per pair), each pair's track
    ``rows`` (P,), its track's predicted modal positions ``modal_xy`` (P, M, 2) and detection ``z`` (P, 2):
    the same operations on the same numbers, so the same values."""
    n_tracks, n_modes = modal_s.shape[:2]
    flat = modal_s.reshape(-1, 2, 2)
    s_inv = inverse_2x2(flat).reshape(n_tracks, n_modes, 2, 2)[rows].reshape(-1, 2, 2)
    log_det = np.log(flat[:, 0, 0] * flat[:, 1, 1] - flat[:, 0, 1] * flat[:, 1, 0]).reshape(n_tracks, n_modes)
    y = (z[:, None, :] - modal_xy).reshape(-1, 2)
    d2 = np.einsum("pi,pij,pj->p", y, s_inv, y)
    return (-0.5 * (d2 + log_det[rows].reshape(-1)) - np.log(2 * np.pi)).reshape(len(rows), n_modes)


class MultiTargetTracker:
    """The multi-target tracker; :meth:`step` takes one frame's detections after another.

    Parameters
    ----------
    config : TrackConfig, optional
        ``carry_velocity``, ``trace_limit`` as the paper tracker; the ``multi_sigma_q``,
        ``multi_sigma_r`` (its own process and measurement noise), ``multi_gate``, ``multi_cost``,
        ``prob_detect``, ``clutter_per_mpx``, ``init_velocity_std``, ``confirm_hits``,
        ``confirm_window``, ``delete_misses``, ``multi_motion``, ``imm_*``, ``multi_association`` and
        ``multi_lookahead*`` keys of the multi-target tracker (module docstring).
    """

    def __init__(self, config: TrackConfig | None = None) -> None:
        self.config = config or TrackConfig()
        cfg = self.config
        self.F, q_quiet = constant_velocity_model(1.0, cfg.multi_sigma_q)
        _, self.R = measurement_model(cfg.multi_sigma_r)
        if cfg.multi_motion == "imm":
            _, q_manoeuvre = constant_velocity_model(1.0, cfg.imm_sigma_q)
            self.Q = np.stack([q_quiet, q_manoeuvre])
            self.transition = transition_matrix(cfg.imm_enter, cfg.imm_leave)
            # a new track starts in the modes' stationary distribution
            stay = cfg.imm_enter / (cfg.imm_enter + cfg.imm_leave)
            self.initial_mode_prob = np.array([1.0 - stay, stay])
        else:
            self.Q = q_quiet[None]
            self.transition = np.ones((1, 1))
            self.initial_mode_prob = np.ones(1)
        self._state = _State(mean=np.zeros((0, len(self.Q), 4)), cov=np.zeros((0, len(self.Q), 4, 4)),
                             mode_prob=np.zeros((0, len(self.Q))))
        self._frames: dict[int, tuple[FrameDetections, np.ndarray, cKDTree | None]] = {}

    def _modal_gate_pairs(
        self, idx: np.ndarray, modal_mean: np.ndarray, modal_cov: np.ndarray, pred_mean: np.ndarray,
        pred_cov: np.ndarray, xy: np.ndarray, tree: cKDTree, sort: bool = True,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
        """The pairs of tracks ``idx`` inside the gate of each track's widest mode (largest ``|S|``; the
        manoeuvre mode but for a track just born), sorted by track then detection, with the
        Mahalanobis distance under each track's combined prediction (None without it), and the modes'
        innovation covariances (len(idx), M, 2, 2)."""
        s = innovation_covariances(modal_cov[idx].reshape(-1, 4, 4), R=self.R).reshape(len(idx), -1, 2, 2)
        widest = np.argmax(s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0], axis=1)
        rows, cols, _ = gate_pairs(modal_mean[idx, widest], modal_cov[idx, widest], xy, R=self.R,
                                   gate=self.config.multi_gate, tree=tree, sort=sort)
        if pred_mean is None:
            return rows, cols, None, s
        y = xy[cols] - pred_mean[idx[rows], :2]
        s_inv = inverse_2x2(innovation_covariances(pred_cov[idx], R=self.R))[rows]
        return rows, cols, np.sqrt(np.einsum("pi,pij,pj->p", y, s_inv, y)), s

    def snapshot(self) -> _State:
        """A copy of the state after the last frame (for :meth:`restore`)."""
        return self._state.copy()

    def restore(self, state: _State) -> None:
        """Continue from a state taken by :meth:`snapshot`."""
        self._state = state.copy()

    @property
    def frame(self) -> int | None:
        """The last frame stepped, None before the first."""
        return self._state.frame

    def _predict(self, mean: np.ndarray, cov: np.ndarray, mode_prob: np.ndarray, fd: FrameDetections,
                 moments: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Carry K tracks' modal states (K, M, 4) / (K, M, 4, 4) into ``fd``'s frame, mix and predict.

        Returns the predicted modal means and covariances, the predicted mode probabilities (K, M), and
        the moment-matched prediction (K, 4) / (K, 4, 4) (None, None for an IMM with ``moments``
        false)."""
        n_tracks, n_modes = mean.shape[:2]
        if n_tracks and fd.cur_from_prev is not None:
            try:
                flat_mean, flat_cov = carry_states(
                    mean.reshape(-1, 4), cov.reshape(-1, 4, 4), fd.cur_from_prev,
                    carry_velocity=self.config.carry_velocity,
                )
            except ValueError as exc:
                raise ValueError(
                    f"frame {fd.frame}: {exc}; fix the registration of this frame or drop its homography"
                ) from None
            mean, cov = flat_mean.reshape(mean.shape), flat_cov.reshape(cov.shape)
        if n_modes > 1:
            mean, cov, mode_prior = mix(mean, cov, mode_prob, transition=self.transition)
        else:
            mode_prior = mode_prob
        modal_mean, modal_cov = np.empty_like(mean), np.empty_like(cov)
        for m in range(n_modes):
            modal_mean[:, m], modal_cov[:, m] = predict_states(mean[:, m], cov[:, m], F=self.F, Q=self.Q[m])
        if n_modes > 1:
            pred_mean, pred_cov = combine(modal_mean, modal_cov, mode_prior) if moments else (None, None)
        else:
            pred_mean, pred_cov = modal_mean[:, 0], modal_cov[:, 0]
        return modal_mean, modal_cov, mode_prior, pred_mean, pred_cov

    def _costs(self, idx: np.ndarray, modal_mean: np.ndarray, modal_cov: np.ndarray, mode_prior: np.ndarray,
               pred_mean: np.ndarray, pred_cov: np.ndarray, xy: np.ndarray, tree: cKDTree | None,
               sort: bool = True,
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """The gated pairs of tracks ``idx`` (rows index ``idx``) with detections ``xy``, their
        Mahalanobis distances and costs, each track's cost of a miss (``multi_cost``), and with the
        IMM's likelihood costs each pair's modal log-likelihoods (P, M) (None otherwise). ``sort``: the
        pairs sorted by track then detection (false: in no order)."""
        cfg = self.config
        modal_s = None
        if tree is None:
            rows, cols, d = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        elif modal_mean.shape[1] > 1:
            rows, cols, d, modal_s = self._modal_gate_pairs(idx, modal_mean, modal_cov, pred_mean, pred_cov,
                                                            xy, tree, sort)
        else:
            rows, cols, d = gate_pairs(pred_mean[idx], pred_cov[idx], xy, R=self.R, gate=cfg.multi_gate,
                                       tree=tree, sort=sort)
        if cfg.multi_cost == "distance":
            return rows, cols, d, d, np.full(len(idx), cfg.multi_gate), None
        if pred_cov is None:  # an IMM's likelihood costs need only its modes (the continuation)
            cost, miss = np.zeros(len(rows)), np.full(len(idx), _miss_cost(cfg.multi_gate, cfg.prob_detect))
        else:
            cost, miss = likelihood_costs(rows, d, pred_cov[idx], R=self.R, gate=cfg.multi_gate,
                                          prob_detect=cfg.prob_detect,
                                          clutter_density=cfg.clutter_per_mpx * 1e-6)
        modal_log_l = None
        if modal_mean.shape[1] > 1 and len(rows):
            tracks = idx[rows]
            modal_log_l = _pair_log_likelihoods(modal_s, rows, modal_mean[tracks, :, :2], xy[cols])
            log_l = mixture_log_likelihoods(mode_prior[tracks], modal_log_l)
            cost = -2 * (log_l + np.log(cfg.prob_detect / (cfg.clutter_per_mpx * 1e-6)))
        return rows, cols, d, cost, miss, modal_log_l

    def _update(self, modal_mean: np.ndarray, modal_cov: np.ndarray, mode_prior: np.ndarray, z: np.ndarray,
                modal_log_l: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every mode of K predicted tracks updated with one detection each (z: (K, 2)), and the mode
        probabilities after it (from ``modal_log_l`` (K, M), the modes' log-likelihoods of z, when
        given)."""
        post_mean, post_cov = np.empty_like(modal_mean), np.empty_like(modal_cov)
        for m in range(modal_mean.shape[1]):
            post_mean[:, m], post_cov[:, m] = update_states(modal_mean[:, m], modal_cov[:, m], z, R=self.R)
        prob = mode_prior
        if modal_mean.shape[1] > 1:
            if modal_log_l is None:
                modal_log_l = mode_log_likelihoods(modal_mean, modal_cov, z, R=self.R)
            prob = mode_probabilities(mode_prior, modal_log_l)
        return post_mean, post_cov, prob

    def _positions(self, fd: FrameDetections) -> tuple[np.ndarray, cKDTree | None]:
        """A frame's detection positions (D, 2) and their k-d tree (None without detections), built
        once per frame object: a frame is the current one once and a future one L times."""
        cached = self._frames.get(fd.frame)
        if cached is None or cached[0] is not fd:
            xy = fd.xy.reshape(-1, 2).astype(np.float64)
            cached = self._frames[fd.frame] = (fd, xy, cKDTree(xy) if len(xy) else None)
        return cached[1], cached[2]

    def _continuation(self, modal_mean: np.ndarray, modal_cov: np.ndarray, mode_prob: np.ndarray,
                      future: Sequence[FrameDetections]) -> np.ndarray:
        """The least cost of each of H hypotheses (modal states after this frame) over the frames
        ``future``: every path of a miss or one gated detection per frame, each hypothesis alone (a
        future detection may serve several), the ``multi_lookahead_branches`` cheapest detections of
        each path kept per frame. Zeros without future frames."""
        n = len(modal_mean)
        root = np.arange(n)
        acc = np.zeros(n)
        best = np.zeros(n) if not future else np.full(n, np.inf)
        branches = self.config.multi_lookahead_branches
        # an IMM's likelihood costs need no moment-matched prediction (its distances are not used here)
        moments = modal_mean.shape[1] == 1 or self.config.multi_cost != "likelihood"
        for k, fd in enumerate(future):
            xy, tree = self._positions(fd)
            mm, mc, prior, pm, pc = self._predict(modal_mean, modal_cov, mode_prob, fd, moments)
            last = k == len(future) - 1  # the last frame takes the least cost: no order needed
            rows, cols, _, cost, miss, modal_log_l = self._costs(np.arange(len(mm)), mm, mc, prior, pm, pc,
                                                                 xy, tree, sort=not last)
            if last:
                # the least cost over every pair of a hypothesis is the least of its cheapest branches
                parent = np.concatenate([np.arange(len(mm)), rows])
                np.minimum.at(best, root[parent], acc[parent] + np.concatenate([miss, cost]))
                break
            if len(rows):
                order = np.lexsort((cost, rows))
                first = np.searchsorted(rows[order], rows[order])
                order = order[np.arange(len(rows)) - first < branches]
                rows, cols, cost = rows[order], cols[order], cost[order]
                modal_log_l = None if modal_log_l is None else modal_log_l[order]
            parent = np.concatenate([np.arange(len(mm)), rows])
            total = acc[parent] + np.concatenate([miss, cost])
            post_mean, post_cov, post_prob = self._update(mm[rows], mc[rows], prior[rows], xy[cols],
                                                          modal_log_l)
            modal_mean = np.concatenate([mm, post_mean])
            modal_cov = np.concatenate([mc, post_cov])
            mode_prob = np.concatenate([prior, post_prob])
            root, acc = root[parent], total
        return best

    def step(self, frame_detections: FrameDetections, future: Sequence[FrameDetections] = ()) -> FrameTracks:
        """Track one frame: carry, predict, associate, update, manage, start new tracks.

        ``future``: the detections of the frames after this one (the first ``track.multi_lookahead`` are
        used; fewer at the end of a sequence): with them each track's choice on this frame is priced with
        the least cost of its continuation over those frames (module notes).

        Raises
        ------
        ValueError
            When the frame does not follow the last one, or its homography is singular or maps a
            track to infinity.
        """
        cfg, st = self.config, self._state
        fd = frame_detections
        if st.frame is not None and fd.frame != st.frame + 1:
            raise ValueError(
                f"frames out of order: frame {fd.frame} after frame {st.frame}; give the detections "
                "of consecutive frames in order"
            )
        future = list(future)[: cfg.multi_lookahead]
        for k, later in enumerate(future):
            if later.frame != fd.frame + 1 + k:
                raise ValueError(
                    f"frames out of order: frame {later.frame} after frame {fd.frame + k}; give the "
                    "detections of consecutive frames in order"
                )
        # keep the positions of this frame and the ones after it only
        self._frames = {f: c for f, c in self._frames.items() if fd.frame <= f <= fd.frame + len(future)}
        xy, tree = self._positions(fd)
        n_det = len(xy)
        missing = fd.cur_from_prev is None
        n_tracks, n_modes = st.mean.shape[:2]
        modal_mean, modal_cov, mode_prior, pred_mean, pred_cov = self._predict(st.mean, st.cov, st.mode_prob,
                                                                               fd)
        assigned = np.full(n_tracks, -1, np.int64)
        distance = np.full(n_tracks, np.inf)
        free = np.ones(n_det, bool)
        groups = (st.confirmed, ~st.confirmed) if cfg.multi_association == "confirmed_first" else (
            np.ones_like(st.confirmed),)
        for group in groups:
            idx = np.flatnonzero(group)
            if not len(idx) or not free.any():
                continue
            rows, cols, d, cost, miss, modal_log_l = self._costs(idx, modal_mean, modal_cov, mode_prior,
                                                                 pred_mean, pred_cov, xy, tree)
            ok = free[cols]
            rows, cols, d, cost = rows[ok], cols[ok], d[ok], cost[ok]
            modal_log_l = None if modal_log_l is None else modal_log_l[ok]
            looking = (st.confirmed[idx[rows]] if cfg.multi_lookahead_tracks == "confirmed"
                       else np.ones(len(rows), bool))
            if future and looking.any():
                # each choice priced with its best continuation: the pairs' updated states and the
                # misses' coasted ones of the tracks with a choice to make
                choosing = np.unique(rows[looking])
                tracks = idx[rows[looking]]
                post_mean, post_cov, post_prob = self._update(
                    modal_mean[tracks], modal_cov[tracks], mode_prior[tracks], xy[cols[looking]],
                    None if modal_log_l is None else modal_log_l[looking])
                later = self._continuation(
                    np.concatenate([post_mean, modal_mean[idx[choosing]]]),
                    np.concatenate([post_cov, modal_cov[idx[choosing]]]),
                    np.concatenate([post_prob, mode_prior[idx[choosing]]]), future)
                cost = cost.copy()
                cost[looking] += later[: len(tracks)]
                miss = miss.copy()
                miss[choosing] += later[len(tracks):]
            got = assign(rows, cols, cost, n_tracks=len(idx), n_detections=n_det, gate=miss)
            hit = got >= 0
            assigned[idx[hit]] = got[hit]
            free[got[hit]] = False
            if hit.any():
                pair = rows * n_det + cols
                wanted = np.flatnonzero(hit) * n_det + got[hit]
                distance[idx[hit]] = d[np.searchsorted(pair, wanted)]

        post_modal_mean, post_modal_cov = modal_mean.copy(), modal_cov.copy()
        mode_prob = mode_prior.copy()
        hit = assigned >= 0
        if hit.any():
            post_modal_mean[hit], post_modal_cov[hit], mode_prob[hit] = self._update(
                modal_mean[hit], modal_cov[hit], mode_prior[hit], xy[assigned[hit]])
        if n_modes > 1:
            post_mean, post_cov = combine(post_modal_mean, post_modal_cov, mode_prob)
        else:
            post_mean, post_cov = post_modal_mean[:, 0], post_modal_cov[:, 0]
        hits = st.hits + hit
        misses = st.misses + ~hit
        run_misses = np.where(hit, 0, st.run_misses + 1)
        trace = np.trace(post_cov, axis1=1, axis2=2)
        was_confirmed = st.confirmed
        deleted = np.where(
            was_confirmed,
            (run_misses >= cfg.delete_misses) | (trace > cfg.trace_limit),
            (hits < cfg.confirm_hits) & (misses > cfg.confirm_window - cfg.confirm_hits),
        )
        confirmed = was_confirmed | (hits >= cfg.confirm_hits)

        new = np.flatnonzero(free)
        n_new = len(new)
        new_mean = np.zeros((n_new, 4))
        new_mean[:, :2] = xy[new]
        new_cov = np.zeros((n_new, 4, 4))
        new_cov[:, :2, :2] = self.R
        new_cov[:, 2, 2] = new_cov[:, 3, 3] = cfg.init_velocity_std**2
        new_ids = np.arange(st.next_id, st.next_id + n_new, dtype=np.int64)

        def cat(old: np.ndarray, add: np.ndarray) -> np.ndarray:
            return np.concatenate([old, add])

        record = FrameTracks(
            frame=fd.frame,
            ids=cat(st.ids, new_ids),
            mean=cat(post_mean, new_mean),
            covariance=cat(post_cov, new_cov),
            predicted_mean=cat(pred_mean, new_mean),
            predicted_covariance=cat(pred_cov, new_cov),
            detection_index=cat(assigned, new),
            distance=cat(distance, np.zeros(n_new)),
            confirmed=cat(confirmed, np.zeros(n_new, bool)),
            deleted=cat(deleted, np.zeros(n_new, bool)),
            born=cat(np.zeros(len(assigned), bool), np.ones(n_new, bool)),
            homography_missing=missing,
        )
        keep = ~record.deleted
        self._state = _State(
            ids=record.ids[keep],
            mean=cat(post_modal_mean, np.repeat(new_mean[:, None], n_modes, axis=1))[keep],
            cov=cat(post_modal_cov, np.repeat(new_cov[:, None], n_modes, axis=1))[keep],
            mode_prob=cat(mode_prob, np.tile(self.initial_mode_prob, (n_new, 1)))[keep],
            confirmed=record.confirmed[keep],
            hits=cat(hits, np.ones(n_new, np.int64))[keep],
            misses=cat(misses, np.zeros(n_new, np.int64))[keep],
            run_misses=cat(run_misses, np.zeros(n_new, np.int64))[keep],
            next_id=st.next_id + n_new,
            frame=fd.frame,
        )
        return record


@dataclass(frozen=True, eq=False)
class MultiTrackResult:
    """What the multi-target tracker produced over consecutive frames.

    Attributes
    ----------
    frames : tuple of FrameTracks
        One per frame, in order.
    detections : tuple of FrameDetections
        The input, for the provenance of each step.
    """

    frames: tuple[FrameTracks, ...]
    detections: tuple[FrameDetections, ...]
    states: tuple[_State, ...] | None = None

    def birth(self, track_id: int) -> tuple[int, str]:
        """The frame a track was born on and the key of the detection it was born from."""
        for ft in self.frames:
            where = np.flatnonzero((ft.ids == track_id) & ft.born)
            if where.size:
                index = int(ft.detection_index[where[0]])
                return ft.frame, self.detections[ft.frame - self.frames[0].frame].detections[index].key
        span = f"{self.frames[0].frame}..{self.frames[-1].frame}"
        raise ValueError(f"track {track_id} is not born in frames {span}")

    def born_from(self, frame: int, key: str) -> int | None:
        """The id of the track born on ``frame`` from the detection with ``key``; None when none was."""
        ft = self.frame(frame)
        dets = self.detections[frame - self.frames[0].frame].detections
        for k in np.flatnonzero(ft.born):
            if dets[int(ft.detection_index[k])].key == key:
                return int(ft.ids[k])
        return None

    def frame(self, number: int) -> FrameTracks:
        first = self.frames[0].frame
        if not first <= number < first + len(self.frames):
            raise ValueError(
                f"frame {number} was not tracked (frames {first}..{first + len(self.frames) - 1})"
            )
        return self.frames[number - first]

    def confirmed_ids(self) -> np.ndarray:
        """Ids of every track confirmed at some frame, sorted."""
        ids = [ft.ids[ft.confirmed] for ft in self.frames]
        return np.unique(np.concatenate(ids)) if ids else np.zeros(0, np.int64)

    def holder(self, xy: np.ndarray, frame: int, *, max_distance: float) -> int | None:
        """The id of the track nearest ``xy`` (2,) on ``frame`` within ``max_distance`` px, confirmed
        tracks before tentative ones; None when no track is that near."""
        ft = self.frame(frame)
        if not len(ft):
            return None
        d = np.hypot(*(ft.mean[:, :2] - np.asarray(xy, np.float64)).T)
        for group in (ft.confirmed, ~ft.confirmed):
            near = np.flatnonzero(group & (d <= max_distance))
            if near.size:
                return int(ft.ids[near[np.argmin(d[near])]])
        return None

    def track(self, track_id: int, *, from_frame: int | None = None, max_steps: int | None = None,
              target_id: int | None = None) -> Track:
        """One track as a :class:`~wamival.types.Track` (the paper tracker's record).

        Steps run from ``from_frame`` (default: its birth) while the track lives, at most
        ``max_steps``; ``halted`` marks the frame it was deleted on.
        """
        steps: list[TrackStep] = []
        first = self.frames[0].frame
        start = first if from_frame is None else from_frame
        for ft in self.frames[start - first:]:
            where = np.flatnonzero(ft.ids == track_id)
            if not where.size:
                if steps:
                    break
                continue
            k = int(where[0])
            index = int(ft.detection_index[k])
            dets = self.detections[ft.frame - first].detections
            steps.append(TrackStep(
                frame=ft.frame, mean=ft.mean[k].copy(), covariance=ft.covariance[k].copy(),
                predicted_mean=ft.predicted_mean[k].copy(),
                predicted_covariance=ft.predicted_covariance[k].copy(),
                detection_key=dets[index].key if index >= 0 else None,
                detection_index=index if index >= 0 else None,
                distance=float(ft.distance[k]), coasted=index < 0, halted=bool(ft.deleted[k]),
                homography_missing=ft.homography_missing,
            ))
            if ft.deleted[k] or (max_steps is not None and len(steps) >= max_steps):
                break
        if not steps:
            raise ValueError(f"track {track_id} does not exist from frame {start} on")
        return Track(tuple(steps), steps[0].frame, steps[0].mean[:2].copy(), target_id)


def run_multi_tracker(
    detections: Sequence[FrameDetections], *, config: TrackConfig | None = None,
    first_frame: int | None = None, last_frame: int | None = None, keep_states: bool = False,
) -> MultiTrackResult:
    """Run the multi-target tracker over consecutive frames of detections.

    Parameters
    ----------
    detections : sequence of FrameDetections
        Consecutive frames, in order.
    first_frame, last_frame : int, optional
        Track only these frames (default: all given).
    keep_states : bool
        Keep the tracker's state after every frame, so that :func:`resume_multi_tracker` can rerun
        from any frame.

    Raises
    ------
    ValueError
        When the frames are not consecutive and in order, or none lie in the range.
    """
    lo = -np.inf if first_frame is None else first_frame
    hi = np.inf if last_frame is None else last_frame
    chosen = [fd for fd in detections if lo <= fd.frame <= hi]
    if not chosen:
        raise ValueError(
            f"no detections in frames {first_frame or 'first'}..{last_frame or 'last'}; pick frames in range"
        )
    tracker = MultiTargetTracker(config)
    lag = tracker.config.multi_lookahead
    frames, states = [], []
    for n, fd in enumerate(chosen):
        frames.append(tracker.step(fd, chosen[n + 1 : n + 1 + lag]))
        if keep_states:
            states.append(tracker.snapshot())
    return MultiTrackResult(tuple(frames), tuple(chosen), tuple(states) if keep_states else None)


def resume_multi_tracker(
    result: MultiTrackResult, detections: Sequence[FrameDetections], *, from_frame: int,
    config: TrackConfig | None = None,
) -> MultiTrackResult:
    """Keep ``result``'s frames before ``from_frame`` and rerun the tracker from there on ``detections``.

    Equal to :func:`run_multi_tracker` over the same frames with ``detections`` from ``from_frame`` on,
    at the cost of those frames only. ``result`` must have been run with ``keep_states=True`` (and the
    same ``config``); ``detections`` must cover ``from_frame`` .. the result's last frame.
    """
    if result.states is None:
        raise ValueError("the multi-target result keeps no states; run it with keep_states=True")
    first = result.frames[0].frame
    last = result.frames[-1].frame
    if not first <= from_frame <= last:
        raise ValueError(f"cannot resume at frame {from_frame}: the result covers frames {first}..{last}")
    by_frame = {fd.frame: fd for fd in detections}
    missing = [f for f in range(from_frame, last + 1) if f not in by_frame]
    if missing:
        raise ValueError(f"no detections for frame {missing[0]}; give every frame {from_frame}..{last}")
    tracker = MultiTargetTracker(config)
    # with a look-ahead of L frames, the choices of the L frames before from_frame saw its detections
    n_kept = max(from_frame - tracker.config.multi_lookahead, first) - first
    if n_kept:
        tracker.restore(result.states[n_kept - 1])
    frames, states = list(result.frames[:n_kept]), list(result.states[:n_kept])
    chosen = list(result.detections[:n_kept])
    sequence = [*result.detections[: from_frame - first], *(by_frame[f] for f in range(from_frame, last + 1))]
    lag = tracker.config.multi_lookahead
    for n in range(n_kept, len(sequence)):
        frames.append(tracker.step(sequence[n], sequence[n + 1 : n + 1 + lag]))
        states.append(tracker.snapshot())
        chosen.append(sequence[n])
    return MultiTrackResult(tuple(frames), tuple(chosen), tuple(states))
