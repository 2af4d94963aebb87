"""Image-space Test(s, k): perturb the pixels of k frames, through the whole detector, and measure.

The search (the goals of each round come from :mod:`wamival.imagespace.goals`: the image model's own
``miss``, the target's detections disappear, or any window-model strategy carried into image space):

1. **Warm start.** A detector is started on the clean frames F - L .. F - 1 (F the first attacked
   frame, L = ``background.n_frames``): its frame buffer and registrations are then those of a run from
   frame 1, because the background of frame F only holds frames F - L .. F - 1 and their registrations
   to each other. Frame F - 1's detections are compared with the replay cache's, so a cache built by
   other models, another scene or another configuration is refused.
2. **Rounds.** With the windows fixed by the current candidates (round 0: the clean run's), the windows
   of every attacked frame near the tracker's prediction are linear functions of the attacked frames'
   pixels (:mod:`wamival.imagespace.warpmap`: the current channel directly, the previous-frame channels
   through the warps). The pixels are optimised through that map and both CNNs by projected gradient
   steps (PyTorch autograd) within the budget and region, pushing each goal's N_dr vehicle logit to its
   side of ``refine.dr_threshold`` and its N_lp heat-map cells to their side of ``refine.lp_threshold``
   (``miss``: every candidate and cell near the prediction below).
   The perturbation is rounded to uint8 frames and the **detector itself** (registration, background,
   threshold, morphology, components, both CNNs, blob rules) runs again on the perturbed frames; the
   tracker follows. This repeats (``image.rounds``) while the goals or the tracker's associations
   change and some round of the last ``image.patience`` gained on the best one (more attacked frames
   missed, or the track moved 1 px farther), and stops when the tracker leaves the target's clean
   detection on every attacked frame.
3. **Measure.** The round with the most attacked frames missed (then the largest track distance) is
   kept. The detector continues on the clean frames after the attack for L more frames, since an
   attacked frame stays in the background median and in the previous-frame channels of the frames after
   it; from then on the detector's state holds clean frames only and the cached clean detections are
   exact. What the attack did to those later frames is measured and stored (``extra["later_frames"]``).

So the attacked track is, by construction, the plain detector's and tracker's output on the written
frames; :func:`wamival.imagespace.realise.write_attack_scene` writes them as a scene directory that
``wamival detect`` and ``wamival track`` reproduce bit for bit.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wamival.config import Config
from wamival.detect.models import DetectorModels
from wamival.detect.pipeline import Detector
from wamival.imagespace.goals import FrameGoals as _FrameGoals
from wamival.imagespace.goals import miss_goals, strategy_goals
from wamival.imagespace.threat import ImageThreat, check_image_budget, check_patch_fits
from wamival.imagespace.warpmap import Box, window_operators
from wamival.track.multi import MultiTrackResult
from wamival.types import FrameDetections, FrameRecord, Track, TrackStep
from wamival.validate.adversary import Strategy, make_strategy
from wamival.validate.records import RunKey, RunRecord
from wamival.validate.replay import ReplayCache, resume_target
from wamival.vocab import STRATEGIES, one_of

__all__ = ["ImageAttack", "WarmStart", "image_attack", "run_image_test", "stalled_rounds", "warm_start"]


#: A round gains on the best one so far when it misses more attacked frames or moves the attacked track
#: this many pixels farther from the clean one (``image.patience`` counts the rounds that do not).
_GAIN_PX = 1.0


def stalled_rounds(history: Sequence[tuple[int, float]]) -> int:
    """How many rounds at the end of ``history`` ((frames missed, track distance in px) per round, round
    0 first) gained nothing on the best round before each: no more frames missed and the distance not
    more than ``_GAIN_PX`` above the best's (the best is the largest (missed, distance) so far).

    >>> stalled_rounds([(0, 0.0), (0, 0.5), (0, 0.9)]), stalled_rounds([(0, 0.0), (1, 5.0), (1, 5.5)])
    (2, 1)
    """
    stalled, best = 0, None
    for score in history:
        if best is not None:
            gained = score[0] > best[0] or score[1] > best[1] + _GAIN_PX
            stalled = 0 if gained else stalled + 1
        best = score if best is None or tuple(score) > tuple(best) else best
    return stalled


def _logit(p: float) -> float:
    p = min(max(p, 1e-7), 1 - 1e-7)
    return math.log(p / (1 - p))


@dataclass
class WarmStart:
    """A detector's state after frame ``frame - 1`` of a scene (see the module notes, step 1).

    Attributes
    ----------
    frame : int
        The first frame the state is ready for.
    front : FrontEnd
        The detector's front end after frame ``frame - 1`` (deep-copied before each use).
    cur_from_prev : dict of int to ndarray or None
        The registrations of the warm-up frames.
    """

    frame: int
    front: Any
    cur_from_prev: dict[int, np.ndarray | None] = field(default_factory=dict)


def _same_detections(a: FrameDetections, b: FrameDetections) -> bool:
    xa = np.array([[d.x, d.y] for d in a.detections]).reshape(-1, 2)
    xb = np.array([[d.x, d.y] for d in b.detections]).reshape(-1, 2)
    return xa.shape == xb.shape and bool(np.array_equal(xa, xb))


def warm_start(
    scene: Any, frame: int, *, config: Config, models: DetectorModels, cache: ReplayCache | None = None
) -> WarmStart:
    """The detector's state after frame ``frame - 1`` from the clean frames before it.

    Raises
    ------
    ValueError
        When ``cache`` holds frame ``frame - 1`` and its detections differ from the detector's: the
        cache was built by other models, from another scene or under another configuration.
    """
    detector = Detector(config, models)
    first = max(1, frame - 1 - config.background.n_frames)
    h: dict[int, np.ndarray | None] = {}
    for f in range(first, frame - 1):
        h[f] = detector.front.step(scene.frame(f).image, f).cur_from_prev
    if frame - 1 >= 1:
        record = detector.step(scene.frame(frame - 1).image, frame - 1)
        h[frame - 1] = record.detections.cur_from_prev
        if cache is not None and frame - 1 in cache.detections:
            if not _same_detections(record.detections, cache.detections[frame - 1]):
                raise ValueError(
                    f'threat = "image": the replay cache {cache.directory} was not built by these models on '
                    f"this scene under this configuration (frame {frame - 1}'s detections differ from the "
                    "detector's); delete the cache directory and rerun the campaign"
                )
    return WarmStart(frame, detector.front, h)


def _zone(step: TrackStep, config: Config) -> tuple[np.ndarray, float]:
    """Centre (x, y) and radius (px) of where the tracker looks on its step: the gate, one sigma wider."""
    p = np.asarray(step.predicted_covariance)[:2, :2] + config.track.sigma_r**2 * np.eye(2)
    radius = (config.track.gate + 1.0) * math.sqrt(float(np.linalg.eigvalsh(p).max()))
    return np.asarray(step.predicted_mean[:2], np.float64), radius


def _region_box(threat: ImageThreat, shape: tuple[int, int], centre: np.ndarray) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) of the pixels the attacker may write in a frame of ``shape``."""
    h, w = shape
    if threat.region == "frame":
        return 0, 0, w, h
    side = threat.patch_px
    x0 = int(np.clip(round(centre[0]) - side // 2, 0, w - side))
    y0 = int(np.clip(round(centre[1]) - side // 2, 0, h - side))
    return x0, y0, side, side


def _road_mask(threat: ImageThreat, box: tuple[int, int, int, int], truth: Any) -> np.ndarray:
    """The cells of the box (``road_cell_px``) holding a ground-truth vehicle, dilated by one cell."""
    x0, y0, w, h = box
    c = threat.road_cell_px
    cells = np.zeros(((h + c - 1) // c, (w + c - 1) // c), bool)
    if truth is not None and len(truth.ids):
        cx = np.floor((truth.xy[:, 0] - x0) / c).astype(int)
        cy = np.floor((truth.xy[:, 1] - y0) / c).astype(int)
        ok = (cx >= 0) & (cx < cells.shape[1]) & (cy >= 0) & (cy < cells.shape[0])
        cells[cy[ok], cx[ok]] = True
    padded = np.pad(cells, 1)
    grown = np.zeros_like(cells)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            grown |= padded[dy:dy + cells.shape[0], dx:dx + cells.shape[1]]
    return np.kron(grown, np.ones((c, c), bool))[:h, :w]


@dataclass
class _FrameVar:
    """One attacked frame's perturbation variable, its box, mask and clean pixels."""

    frame: int
    box: tuple[int, int, int, int]
    mask: torch.Tensor
    clean: torch.Tensor
    delta: torch.Tensor
    support: torch.Tensor | None = None


def _project(var: _FrameVar, norm: str, budget: float) -> None:
    with torch.no_grad():
        d = var.delta * var.mask
        if norm == "linf":
            d = d.clamp(-budget, budget)
        elif norm == "l2":
            n = float(d.norm())
            if n > budget:
                d = d * (budget / n)
        else:
            d = d * (var.support if var.support is not None else 0.0)
        var.delta.copy_(torch.maximum(torch.minimum(d, 255.0 - var.clean), -var.clean))


def _quantise(var: _FrameVar, norm: str, budget: float) -> np.ndarray:
    """The integer change of the frame's box (levels), inside the budget and the uint8 range."""
    d = var.delta.detach().double().numpy() * var.mask.numpy()
    q = np.rint(d)
    if norm == "linf":
        levels = math.floor(budget + 1e-9)
        q = np.clip(q, -levels, levels)
    elif norm == "l2" and float(np.linalg.norm(q)) > budget:
        q = np.trunc(d)
    clean = var.clean.double().numpy()
    return np.clip(clean + q, 0, 255) - clean


def _erase_blobs(
    var: _FrameVar,
    record: FrameRecord,
    candidates: Sequence[int],
    background: np.ndarray,
    norm: str,
    budget: float,
) -> None:
    """Start from painting the candidate blobs near the target (their boxes, 2 px wider) with the clean
    background of the frame, within the budget: the threshold stage then sees less of them, which no
    perturbation of the CNN windows alone can do."""
    x0, y0, w, h = var.box
    with torch.no_grad():
        for i in candidates:
            bx, by, bw, bh = (int(v) for v in record.candidates.bbox[i])
            xa, ya = max(bx - 2, x0), max(by - 2, y0)
            xb, yb = min(bx + bw + 2, x0 + w), min(by + bh + 2, y0 + h)
            if xa >= xb or ya >= yb:
                continue
            sl = (slice(ya - y0, yb - y0), slice(xa - x0, xb - x0))
            var.delta[sl] = torch.from_numpy(background[sl].astype(np.float32)) - var.clean[sl]
        if norm == "l0" and var.support is None:
            flat = (var.delta.abs() * var.mask).reshape(-1)
            var.support = torch.zeros_like(flat)
            var.support[torch.topk(flat, min(int(budget), int((flat > 0).sum()) or 1)).indices] = 1.0
            var.support = var.support.reshape(var.delta.shape)
    _project(var, norm, budget)


def _blob_mask(var: _FrameVar, record: FrameRecord, candidates: Sequence[int], grow: int = 3) -> torch.Tensor:
    """Where the gradient steps may write: the candidate blobs near the target, grown by ``grow`` px (a
    perturbation spread over the whole region would itself cross the threshold and make new blobs)."""
    x0, y0, w, h = var.box
    mask = torch.zeros(h, w)
    for i in candidates:
        bx, by, bw, bh = (int(v) for v in record.candidates.bbox[i])
        xa, ya = max(bx - grow, x0), max(by - grow, y0)
        xb, yb = min(bx + bw + grow, x0 + w), min(by + bh + grow, y0 + h)
        if xa < xb and ya < yb:
            mask[ya - y0 : yb - y0, xa - x0 : xb - x0] = 1.0
    return mask * var.mask


def _select_l0(var: _FrameVar, grad: torch.Tensor, count: int) -> None:
    """L_0: the ``count`` pixels of the box where the gradient, times the room to move, is largest."""
    room = torch.where(grad < 0, 255.0 - var.clean, var.clean)
    score = (grad.abs() * room * var.mask).reshape(-1)
    support = torch.zeros_like(score)
    top = torch.topk(score, min(count, int((score > 0).sum()) or 1)).indices
    support[top] = 1.0
    var.support = support.reshape(var.delta.shape)


@dataclass
class _Block:
    """The windows of one network near the target, as anchor windows plus a linear map of the pixels."""

    base: torch.Tensor
    ops: dict[int, torch.Tensor]

    @classmethod
    def stack(
        cls, parts: Sequence[tuple[np.ndarray, dict[int, torch.Tensor]]], boxes: Mapping[int, Box]
    ) -> _Block | None:
        if not parts:
            return None
        base = torch.from_numpy(np.concatenate([p[0] for p in parts]).astype(np.float32))
        ops = {}
        for f, (_, _, w, h) in boxes.items():
            pieces = [
                p[1].get(
                    f,
                    torch.sparse_coo_tensor(
                        torch.zeros((2, 0), dtype=torch.long),
                        torch.zeros(0),
                        (p[0].size, w * h),
                        check_invariants=True,
                    ),
                )
                for p in parts
            ]
            if any(f in p[1] for p in parts):
                ops[f] = torch.cat(pieces).coalesce()
        return cls(base, ops)

    def windows(self, moved: Mapping[int, torch.Tensor]) -> torch.Tensor:
        """The windows (B, C, S, S) for the pixel changes ``moved`` (frame -> (h * w, 1)) since the anchor."""
        flat = self.base.reshape(-1)
        for f, op in self.ops.items():
            flat = flat + torch.sparse.mm(op, moved[f]).reshape(-1)
        return flat.reshape(self.base.shape).clamp(0, 255)


@dataclass
class ImageAttack:
    """The outcome of an image-space attack on k frames.

    Attributes
    ----------
    frames : dict of int to ndarray of shape (H, W), uint8
        The attacked frames (only those the kept round changed).
    changes : dict of int to ndarray of shape (h, w), float64
        Each attacked frame's integer change on its box, and ``boxes`` those boxes (x0, y0, w, h).
    detections : dict of int to FrameDetections
        Every frame's detections under the attack (the plain detector's on the perturbed frames).
    track : Track
        The attacked track.
    rounds : list of dict
        Per round: frames missed, candidates near the target, whether they changed.
    later : list of dict
        Per frame after the attacked ones that the attack still reaches: candidates and detections
        compared with the clean run's.
    multi_run : MultiTrackResult or None
        With the multi-target tracker, its whole run on the attacked detections (None: the paper's).
    """

    frames: dict[int, np.ndarray]
    changes: dict[int, np.ndarray]
    boxes: dict[int, tuple[int, int, int, int]]
    detections: dict[int, FrameDetections]
    track: Track
    rounds: list[dict[str, Any]]
    later: list[dict[str, Any]]
    multi_run: MultiTrackResult | None = None


def _missed(track: Track, clean: Track, frames: Sequence[int], same_location_px: float) -> int:
    """Attacked frames where the tracker did not take the target's clean detection: it coasted, halted,
    or took a detection farther than ``same_location_px`` from the clean track's."""
    steps = {st.frame: st for st in track.steps}
    clean_at = {st.frame: st for st in clean.steps}
    out = 0
    for f in frames:
        st = steps.get(f)
        if st is None or st.coasted or f not in clean_at:
            out += 1
        elif np.hypot(*(st.mean[:2] - clean_at[f].mean[:2])) > same_location_px:
            out += 1
    return out


def _clean_backgrounds(
    warm: WarmStart,
    images: Mapping[int, np.ndarray],
    frames: Sequence[int],
    cache: ReplayCache,
    boxes: Mapping[int, Box],
) -> dict[int, np.ndarray]:
    """The clean background of each attacked frame's box (the detector's own median, on the clean
    ``frames`` in order; ``boxes`` names the attacked ones)."""
    model = copy.deepcopy(warm.front.background)
    out = {}
    for f in frames:
        result = model.update(images[f], cache.detections[f].cur_from_prev)
        if f not in boxes:
            continue
        x0, y0, w, h = boxes[f]
        crop = images[f] if result is None else result.background
        out[f] = crop[y0 : y0 + h, x0 : x0 + w]
    return out


def _run(
    warm: WarmStart,
    images: Mapping[int, np.ndarray],
    frames: Sequence[int],
    *,
    config: Config,
    models: DetectorModels,
    front: Any = None,
) -> tuple[dict[int, FrameRecord], Any]:
    """The detector on ``frames`` (in order) from ``front`` (default: the warm start), with ``images``."""
    detector = Detector(config, models)
    detector.front = copy.deepcopy(warm.front if front is None else front)
    records = {f: detector.step(images[f], f) for f in frames}
    return records, detector.front


def image_attack(
    cache: ReplayCache,
    scene: Any,
    target: int,
    frames: Sequence[int],
    *,
    models: DetectorModels,
    config: Config,
    threat: ImageThreat,
    norm: str,
    budget: float,
    warm: WarmStart | None = None,
    strategy: str | Strategy | Mapping[int, str | Strategy] = "miss",
) -> ImageAttack:
    """Attack the pixels of ``frames`` towards ``strategy``'s goal on each of them.

    See the module notes for the search. ``frames`` are distinct frames in increasing order, not
    necessarily consecutive (the detector runs on the clean frames between them). ``strategy`` is the
    name ``miss`` (the image model's own rule, :func:`~wamival.imagespace.goals.miss_goals`), any other
    strategy name or :class:`~wamival.validate.adversary.Strategy` (its choice carried into image space,
    :func:`~wamival.imagespace.goals.strategy_goals`), or a mapping frame -> either, one per attacked
    frame. ``warm`` (a :func:`warm_start` at ``frames[0]``) may be shared between attacks starting on
    the same frame.
    """
    check_image_budget(norm, budget)
    shape = scene.shape
    check_patch_fits(threat, shape)
    frames = sorted(int(f) for f in frames)
    if not frames or len(set(frames)) != len(frames):
        raise ValueError(f"image_attack: frames must be distinct frame numbers, got {frames}")
    plans = _strategies(strategy, frames)
    first, n_prev = frames[0], config.cnn.n_previous
    span = list(range(first, frames[-1] + 1))
    warm = warm or warm_start(scene, first, config=config, models=models, cache=cache)
    if warm.frame != first:
        raise ValueError(f"the warm start is for frame {warm.frame}, the attack starts on frame {first}")
    clean_images = {f: scene.frame(f).image for f in span}
    clean_track = cache.track(target)
    clean_at = {st.frame: st for st in clean_track.steps}
    h_known: dict[int, np.ndarray | None] = dict(warm.cur_from_prev)
    h_known.update({f: d.cur_from_prev for f, d in cache.detections.items()})
    variables: dict[int, _FrameVar] = {}
    for f in frames:
        centre = clean_at[f].mean[:2] if f in clean_at else np.array([shape[1] / 2, shape[0] / 2])
        box = _region_box(threat, shape, centre)
        x0, y0, w, h = box
        mask = np.ones((h, w), bool)
        if threat.region == "road":
            mask = _road_mask(threat, box, scene.frame(f).truth)
        clean = torch.from_numpy(clean_images[f][y0 : y0 + h, x0 : x0 + w].astype(np.float32))
        variables[f] = _FrameVar(f, box, torch.from_numpy(mask.astype(np.float32)), clean, torch.zeros(h, w))
    dr_net, lp_net = models.dr.eval(), models.lp.eval()
    delta_bc = float(config.candidates.threshold)
    dr_c, lp_c = _logit(config.refine.dr_threshold), _logit(config.refine.lp_threshold)
    g = config.cnn.lp_output
    clean_records = {f: cache.record(f) for f in span}
    records = dict(clean_records)
    backgrounds = _clean_backgrounds(
        warm, clean_images, span, cache, {f: v.box for f, v in variables.items()}
    )
    images = dict(clean_images)
    end_front = None
    best: tuple[tuple[int, float], dict[str, Any]] | None = None
    rounds: list[dict[str, Any]] = []
    last_signature = None
    step_size = {
        "linf": 2.5 * budget / threat.steps,
        "l2": 2.5 * budget / threat.steps,
        "l0": 2.5 * 255.0 / threat.steps,
    }[norm]
    t_round = time.perf_counter()
    for round_no in range(threat.rounds + 1):
        dets = dict(cache.detections)
        dets.update({f: r.detections for f, r in records.items()})
        track, _ = resume_target(cache, target, dets, from_frame=first, config=config)
        steps = {st.frame: st for st in track.steps}
        missed = _missed(track, clean_track, frames, config.validate.same_location_px)
        dist = (
            float(np.max(np.hypot(*(track.xy[: len(clean_track.xy)] - clean_track.xy[: len(track.xy)]).T)))
            if len(track.xy) and len(clean_track.xy)
            else 0.0
        )
        goals = _round_goals(plans, cache, target, clean_records, records, steps, first=first, config=config)
        signature = (
            tuple((f, gl.signature()) for f, gl in sorted(goals.items())),
            tuple((f, steps[f].detection_key) for f in frames if f in steps),
        )
        rounds.append(
            {
                "round": round_no,
                "missed": missed,
                "distance_px": dist,
                "near_candidates": sum(len(gl.touched) for gl in goals.values()),
                "changed": signature != last_signature,
                "wall_s": time.perf_counter() - t_round,
            }
        )
        t_round = time.perf_counter()
        score = (missed, dist)
        stalled = stalled_rounds([(r["missed"], r["distance_px"]) for r in rounds])
        if best is None or score > best[0]:
            best = (
                score,
                {
                    "images": dict(images),
                    "records": dict(records),
                    "track": track,
                    "front": end_front,
                    "changes": {f: v for f, v in _changes(variables, images, clean_images).items()},
                },
            )
        if (
            missed == len(frames)
            or round_no == threat.rounds
            or signature == last_signature
            or stalled >= threat.patience
        ):
            break
        last_signature = signature
        # the windows fixed by the current candidates: anchors are the detector's own uint8 windows
        boxes = {f: v.box for f, v in variables.items()}
        dr_parts, dr_sides, lp_parts, lp_down, lp_up = [], [], [], [], []
        for f, gl in goals.items():
            rec = records[f]
            if gl.dr:
                dr_idx = np.array([i for i, _ in gl.dr], np.int64)
                dr_sides.append(np.array([side for _, side in gl.dr], np.float32))
                dr_parts.append(
                    (
                        rec.dr_windows[dr_idx],
                        window_operators(
                            boxes, f, rec.dr_origins[dr_idx], config.cnn.dr_window, n_prev + 1, h_known
                        ),
                    )
                )
            for w, down, up in gl.lp:
                offset = len(lp_parts) * g * g
                lp_down.extend(offset + c for c in down)
                lp_up.extend(offset + c for c in up)
                lp_parts.append(
                    (
                        rec.lp_windows[w : w + 1],
                        window_operators(
                            boxes, f, rec.lp.origins[w : w + 1], config.cnn.lp_window, n_prev + 1, h_known
                        ),
                    )
                )
        dr_block = _Block.stack(dr_parts, boxes)
        lp_block = _Block.stack(lp_parts, boxes)
        dr_side = torch.from_numpy(np.concatenate(dr_sides)) if dr_sides else None
        down_index = torch.tensor(lp_down, dtype=torch.long)
        up_index = torch.tensor(lp_up, dtype=torch.long)
        for f, gl in goals.items():
            if gl.erase:
                _erase_blobs(variables[f], records[f], gl.erase, backgrounds[f], norm, budget)
        empty = _FrameGoals((), (), (), ())
        active = {f: _blob_mask(v, records[f], goals.get(f, empty).touched) for f, v in variables.items()}
        erased = {f: _blob_mask(v, records[f], goals.get(f, empty).erase) for f, v in variables.items()}
        bg_t = {f: torch.from_numpy(b.astype(np.float32)) for f, b in backgrounds.items()}
        anchors = {f: v.delta.detach().clone() for f, v in variables.items()}
        for v in variables.values():
            v.delta.requires_grad_(True)
        for it in range(threat.steps):
            moved = {f: (v.delta - anchors[f]).reshape(-1, 1) for f, v in variables.items()}
            loss = torch.zeros(())
            if dr_block is not None:
                logits = dr_net(dr_block.windows(moved) / 255.0)
                loss = loss + torch.relu(dr_side * (logits[:, 1] - logits[:, 0] - dr_c) + threat.margin).sum()
            if lp_block is not None:
                heat = lp_net(lp_block.windows(moved) / 255.0).reshape(-1)
                loss = loss + torch.relu(heat[down_index] - lp_c + threat.margin).sum()
                loss = loss + torch.relu(lp_c + threat.margin - heat[up_index]).sum()
            for f, v in variables.items():
                if f in goals and goals[f].erase:
                    # the threshold stage, relaxed: erased blob pixels that still differ from the
                    # background by more than delta_bc keep (or make) a candidate
                    excess = torch.relu((v.clean + v.delta - bg_t[f]).abs() - (delta_bc - 1.0)) * erased[f]
                    loss = loss + threat.blob_weight * excess.sum()
            if not loss.requires_grad or float(loss.detach()) == 0.0:
                break
            grads = torch.autograd.grad(loss, [v.delta for v in variables.values()], allow_unused=True)
            with torch.no_grad():
                for v, grad in zip(variables.values(), grads, strict=True):
                    if grad is None:
                        continue
                    grad = grad * active[v.frame]
                    if norm == "l0" and it == 0 and v.support is None:
                        _select_l0(v, grad, int(budget))
                    if norm == "l2":
                        v.delta -= step_size * grad / max(float(grad.norm()), 1e-12)
                    else:
                        v.delta -= step_size * torch.sign(grad)
            for v in variables.values():
                _project(v, norm, budget)
        for v in variables.values():
            v.delta.requires_grad_(False)
        images = dict(clean_images)
        for f, v in variables.items():
            q = _quantise(v, norm, budget)
            x0, y0, w, h = v.box
            if np.any(q):
                img = clean_images[f].copy()
                img[y0 : y0 + h, x0 : x0 + w] = (clean_images[f][y0 : y0 + h, x0 : x0 + w] + q).astype(
                    np.uint8
                )
                images[f] = img
        records, end_front = _run(warm, images, span, config=config, models=models)
    assert best is not None
    kept = best[1]
    detections = dict(cache.detections)
    detections.update({f: r.detections for f, r in kept["records"].items()})
    later: list[dict[str, Any]] = []
    if kept["front"] is not None:
        after = range(span[-1] + 1, span[-1] + 1 + config.background.n_frames)
        tail = [f for f in after if f <= cache.last_frame]
        tail_images = {f: scene.frame(f).image for f in tail}
        tail_records, _ = _run(warm, tail_images, tail, config=config, models=models, front=kept["front"])
        for f, rec in tail_records.items():
            clean = cache.detections[f]
            later.append(
                {
                    "frame": f,
                    "candidates": len(rec.candidates),
                    "clean_candidates": len(cache.record(f).candidates),
                    "detections": len(rec.detections.detections),
                    "clean_detections": len(clean.detections),
                    "detections_changed": not _same_detections(rec.detections, clean),
                }
            )
            detections[f] = rec.detections
    track, multi_run = resume_target(cache, target, detections, from_frame=first, config=config)
    changed = {f: img for f, img in kept["images"].items() if not np.array_equal(img, clean_images[f])}
    return ImageAttack(
        changed,
        kept["changes"],
        {f: v.box for f, v in variables.items()},
        detections,
        track,
        rounds,
        later,
        multi_run,
    )


def _strategies(
    strategy: str | Strategy | Mapping[int, str | Strategy], frames: Sequence[int]
) -> dict[int, str | Strategy]:
    """Frame -> ``"miss"`` (the image model's own rule) or the window-model strategy to carry over."""
    per_frame = strategy if isinstance(strategy, Mapping) else {f: strategy for f in frames}
    missing = sorted(set(frames) - set(per_frame))
    if missing:
        raise ValueError(f"image_attack: no strategy for attacked frame(s) {missing}")
    out: dict[int, str | Strategy] = {}
    for f in frames:
        s = per_frame[f]
        if isinstance(s, str):
            if s not in STRATEGIES:
                raise ValueError(
                    f"unknown strategy {s!r} for the image model; choose {one_of(STRATEGIES)} (hijack: "
                    "pass the Strategy built with its neighbour's path)"
                )
            s = s if s == "miss" else make_strategy(s)
        out[f] = s
    return out


def _round_goals(
    plans: Mapping[int, str | Strategy],
    cache: ReplayCache,
    target: int,
    clean_records: Mapping[int, FrameRecord],
    records: Mapping[int, FrameRecord],
    steps: Mapping[int, TrackStep],
    *,
    first: int,
    config: Config,
) -> dict[int, _FrameGoals]:
    """Each attacked frame's goals for the round (frames the tracker no longer reaches have none).

    A window-model strategy chooses on the frame's clean record and the tracker's step there with the
    frames before it attacked (the current records) and the frame itself clean, as under the window
    model; the image model's ``miss`` on the current track's zone."""
    out: dict[int, _FrameGoals] = {}
    for f, plan in plans.items():
        if plan == "miss":
            if f in steps:
                centre, radius = _zone(steps[f], config)
                out[f] = miss_goals(records[f], centre, radius, config=config)
            continue
        dets = dict(cache.detections)
        dets.update({g: r.detections for g, r in records.items() if g < f})
        before, _ = resume_target(cache, target, dets, from_frame=first, config=config)
        at = [st for st in before.steps if st.frame == f]
        if at:
            assert not isinstance(plan, str)
            out[f] = strategy_goals(plan, clean_records[f], at[0], records[f], config=config)
    return out


def _changes(
    variables: Mapping[int, _FrameVar], images: Mapping[int, np.ndarray], clean: Mapping[int, np.ndarray]
) -> dict[int, np.ndarray]:
    out = {}
    for f, v in variables.items():
        x0, y0, w, h = v.box
        out[f] = images[f][y0 : y0 + h, x0 : x0 + w].astype(np.float64) - clean[f][y0 : y0 + h, x0 : x0 + w]
    return out


def pixel_norms(changes: Mapping[int, np.ndarray], region_pixels: int) -> dict[str, float]:
    """Largest per-frame L_inf and L_2 (grey levels) and L_0 (pixels) of the frames' changes."""
    linf = max((float(np.abs(c).max()) if c.size else 0.0 for c in changes.values()), default=0.0)
    l2 = max((float(np.linalg.norm(c)) for c in changes.values()), default=0.0)
    l0 = max((int(np.count_nonzero(c)) for c in changes.values()), default=0)
    return {"linf_levels": linf, "l2_levels": l2, "l0_pixels": l0, "region_pixels": region_pixels}


def _with_threads(config: Config, threads: int) -> Config:
    """``config`` with ``cnn.threads``: the CNNs' last bits depend on it, so the reproduction uses it."""
    import dataclasses

    return dataclasses.replace(config, cnn=dataclasses.replace(config.cnn, threads=int(threads)))


def run_image_test(
    cache: ReplayCache,
    scene: Any,
    target: int,
    s: int,
    k: int,
    *,
    models: DetectorModels,
    config: Config,
    threat: ImageThreat,
    norm: str,
    budget: float,
    thresholds: Sequence[float],
    distance: str,
    same_location_px: float | None = None,
    strategy: str | Strategy = "miss",
    attacks_dir: str | Path | None = None,
    warm: WarmStart | None = None,
    name_with_setting: bool = False,
) -> RunRecord:
    """Image-space Test(s, k) on ``target``'s clean track (the record of :func:`wamival.validate.test.
    run_test`, with the pixel norms and the rounds in ``extra``), writing the attack's scene directory
    ``attacks_dir/<target>_s<s>_k<k>`` when ``attacks_dir`` is given (``name_with_setting``: the name
    ends with the strategy, norm and budget, :func:`~wamival.imagespace.realise.attack_dirname`).

    Raises
    ------
    ValueError
        An unknown strategy, a bad budget or patch, Test(s, k) outside the track, or a cache of other
        models (see :func:`warm_start`).
    """
    t0 = time.perf_counter()
    name = strategy if isinstance(strategy, str) else strategy.name
    if s + k - 1 > cache.steps:
        raise ValueError(
            f"Test(s={s}, k={k}) attacks steps {s}..{s + k - 1} but the tracks have "
            f"{cache.steps} steps; lower s or k"
        )
    key = RunKey(int(target), int(s), int(k), name, norm, float(budget))
    same = config.validate.same_location_px if same_location_px is None else same_location_px
    frames = [cache.frame_of_step(step) for step in range(s, s + k)]
    attack = image_attack(
        cache,
        scene,
        target,
        frames,
        models=models,
        config=config,
        threat=threat,
        norm=norm,
        budget=budget,
        warm=warm,
        strategy=strategy,
    )
    clean = cache.track(target)
    region = next(iter(attack.boxes.values()))
    norms = pixel_norms(attack.changes, region[2] * region[3])
    n_frames = len(attack.frames)
    extra: dict[str, Any] = {
        "start_frame": cache.start_frame,
        "threat": "image",
        "region": threat.region,
        "patch_px": threat.patch_px if threat.region != "frame" else None,
        "pixels": norms,
        "attacked_frames": sorted(attack.frames),
        "missed_frames": _missed(attack.track, clean, frames, same),
        "rounds": attack.rounds,
        "later_frames": attack.later,
    }
    if attack.multi_run is not None:
        from wamival.validate.test import multi_damage

        extra["multi"] = multi_damage(
            cache, attack.multi_run, target, from_frame=frames[0], same_location_px=same
        )
    if attacks_dir is not None:
        from wamival.imagespace.realise import attack_dirname, write_attack_scene

        directory = Path(attacks_dir) / attack_dirname(
            target, s, k, (name, norm, budget) if name_with_setting else None
        )
        write_attack_scene(
            scene,
            directory,
            attack.frames,
            attack.track,
            config=_with_threads(config, torch.get_num_threads()),
            last_frame=cache.last_frame,
            start_frame=cache.start_frame,
            target=target,
            info={"key": key.label(), "norm": norm, "budget": budget, "region": threat.region},
        )
        extra["attack_dir"] = str(directory)
    return RunRecord.from_tracks(
        key,
        clean.xy,
        attack.track.xy,
        same_location_px=same,
        thresholds=tuple(float(t) for t in thresholds),
        distance=distance,
        original_halt_step=None if clean.halted_at is None else clean.halted_at + 1,
        attacked_halt_step=None if attack.track.halted_at is None else attack.track.halted_at + 1,
        linf=norms["linf_levels"] / 255.0 if n_frames else None,
        l2=norms["l2_levels"] / 255.0 if n_frames else None,
        l0=norms["l0_pixels"] / norms["region_pixels"] if n_frames else None,
        n_perturbed=n_frames,
        coverage=None,
        wall_s=time.perf_counter() - t0,
        extra=extra,
    )
