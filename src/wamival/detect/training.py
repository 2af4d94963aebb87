"""Training the two CNNs from scenes with ground truth.

Training windows come from running the detector's own front end (estimated registration, background,
candidates) over the training scenes, so the CNNs see exactly the inputs they get at inference:

- **N_dr** (21x21, 2 classes). Positives: candidate blobs with a MOVING ground-truth vehicle inside
  their bounding box grown by ``positive_margin_px`` or within ``positive_radius_px`` of the centroid,
  plus windows centred on moving vehicles with a random jitter of up to ``jitter_px`` (vehicles the
  threshold barely found). Negatives: every other candidate, i.e. the real false alarms of the
  background stage (parallax of buildings and trees, noise, light changes, stopped and parked
  vehicles, background ghosts of slow vehicles).
- **N_lp** (45x45 -> 15x15 heat map). Windows placed by the detector's own rule over the blobs that
  truly hold vehicles (the routing an ideal N_dr would give), plus windows centred near moving vehicles
  with a jitter of up to ``lp_jitter_px``, plus a share of windows on pure false alarms. Target: a
  Gaussian of ``heat_sigma_cells`` cells at every moving vehicle in the window (max over vehicles).

Inputs are normalised the same way as at inference (:func:`wamival.detect.cnn.normalise_windows`:
uint8 / 255). Augmentation: the 8 flips/rotations of the square, applied to all channels (and the
heat-map target) alike. A seeded split keeps ``validation_fraction`` of the frames of each scene (all
their windows) for validation, or of the windows when the scenes have too few frames for that; the
model card records the data, parameters and validation accuracy/precision/recall.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from wamival import __version__
from wamival.config import Config, TrainingConfig
from wamival.detect.cnn import DetectionRefinementNet, LocationPredictionNet, normalise_windows
from wamival.detect.models import DetectorModels, build_user_pair
from wamival.detect.models import architecture as architecture_of
from wamival.detect.pipeline import FrontEnd
from wamival.detect.refine import place_lp_windows, route_blobs
from wamival.detect.windows import extract_windows, window_origins
from wamival.progress import progress, progress_bar
from wamival.types import Frame

__all__ = ["collect_training_data", "heat_target", "train_models", "TrainingData"]


@dataclass
class TrainingData:
    """Windows and targets gathered from scenes.

    Attributes
    ----------
    dr_windows : ndarray of shape (A, N + 1, 21, 21), uint8
    dr_labels : ndarray of shape (A,), int64 (1 = moving vehicle)
    dr_split : ndarray of shape (A,), bool (True = validation)
    lp_windows : ndarray of shape (B, N + 1, 45, 45), uint8
    lp_targets : ndarray of shape (B, 15, 15), float32 in [0, 1]
    lp_split : ndarray of shape (B,), bool
    summary : dict
    """

    dr_windows: np.ndarray
    dr_labels: np.ndarray
    dr_split: np.ndarray
    lp_windows: np.ndarray
    lp_targets: np.ndarray
    lp_split: np.ndarray
    summary: dict[str, Any]


def heat_target(origin: np.ndarray, vehicles: np.ndarray, *, window: int, output: int,
                sigma: float) -> np.ndarray:
    """The 15x15 heat-map target of one N_lp window.

    Parameters
    ----------
    origin : ndarray of shape (2,)
        Window top-left (x0, y0) in pixels.
    vehicles : ndarray of shape (V, 2)
        Moving vehicle centres (x, y) in pixels of the frame.
    window, output : int
        Window side and heat-map side (cell = window / output px).
    sigma : float
        Gaussian standard deviation in cells.

    Returns
    -------
    ndarray of shape (output, output), float32
        max over vehicles of exp(-d^2 / (2 sigma^2)), d the distance in cells from the cell centre.
    """
    cell = window / output
    target = np.zeros((output, output), np.float32)
    if len(vehicles) == 0:
        return target
    uv = (np.asarray(vehicles, np.float64) - np.asarray(origin, np.float64) - (cell - 1) / 2) / cell
    inside = np.all((uv > -1.5) & (uv < output + 0.5), axis=1)
    grid = np.arange(output, dtype=np.float64)
    for u, v in uv[inside]:
        g = np.exp(-((grid[None, :] - u) ** 2 + (grid[:, None] - v) ** 2) / (2 * sigma * sigma))
        target = np.maximum(target, g.astype(np.float32))
    return target


def _label_candidates(candidates_xy: np.ndarray, bbox: np.ndarray, moving: np.ndarray,
                      opts: TrainingConfig) -> np.ndarray:
    """(K,) bool: a moving vehicle inside the grown box or within positive_radius_px of the centroid."""
    if len(candidates_xy) == 0 or len(moving) == 0:
        return np.zeros(len(candidates_xy), dtype=bool)
    m = opts.positive_margin_px
    x, y = moving[:, 0][None, :], moving[:, 1][None, :]
    in_box = ((x >= bbox[:, :1] - m) & (x <= bbox[:, :1] + bbox[:, 2:3] - 1 + m)
              & (y >= bbox[:, 1:2] - m) & (y <= bbox[:, 1:2] + bbox[:, 3:4] - 1 + m))
    d = np.hypot(candidates_xy[:, :1] - x, candidates_xy[:, 1:2] - y)
    return np.any(in_box | (d <= opts.positive_radius_px), axis=1)


def _moving_xy(frame: Frame) -> np.ndarray:
    if frame.truth is None:
        raise ValueError(f"frame {frame.index} has no ground truth; training needs scenes with ground truth")
    return frame.truth.xy[frame.truth.moving]


def collect_training_data(scenes: Sequence[Iterable[Frame]], *, config: Config,
                          options: TrainingConfig | None = None, names: Sequence[str] | None = None,
                          show_progress: bool | None = None) -> TrainingData:
    """Run the front end over each scene and cut labelled windows (see the module notes).

    Parameters
    ----------
    scenes : sequence of iterables of Frame
        Scenes with ground truth (e.g. :class:`wamival.scene.base.Scene` objects).
    config : Config
    options : TrainingConfig, optional
        Default: ``config.training``.
    names : sequence of str, optional
        Scene names for the summary.
    """
    options = config.training if options is None else options
    rng = np.random.default_rng(options.seed)
    cnn = config.cnn
    dr_w, dr_y, dr_s, lp_w, lp_t, lp_s = [], [], [], [], [], []
    per_scene = []
    for si, scene in enumerate(scenes):
        front = FrontEnd(config)
        n_frames = 0
        counts = {"frames": 0, "candidates": 0, "positive": 0, "negative": 0, "lp_windows": 0}
        total = len(scene) if hasattr(scene, "__len__") else None  # type: ignore[arg-type]
        desc = f"windows {names[si] if names else si + 1}"
        for frame in progress(scene, total=total, desc=desc, unit="frame", enabled=show_progress):
            if options.max_frames_per_scene and n_frames >= options.max_frames_per_scene:
                break
            n_frames += 1
            fe = front.step(frame.image, frame.index)
            if fe.flags:
                continue
            moving = _moving_xy(frame)
            cand = fe.candidates
            # one split decision per frame keeps neighbouring windows of one frame on one side
            val = bool(rng.random() < options.validation_fraction)
            labels = _label_candidates(cand.xy, cand.bbox, moving, options)
            pos_idx, neg_idx = np.flatnonzero(labels), np.flatnonzero(~labels)
            max_neg = int(options.max_negative_ratio * max(len(pos_idx) + len(moving), 1))
            if len(neg_idx) > max_neg:
                neg_idx = rng.choice(neg_idx, max_neg, replace=False)
            idx = np.concatenate([pos_idx, neg_idx])
            centres = cand.xy[idx]
            y = labels[idx].astype(np.int64)
            n_jit = int(round(options.jittered_per_vehicle * len(moving)))
            if n_jit and len(moving):
                pick = moving[rng.integers(0, len(moving), n_jit)]
                jit = pick + rng.integers(-options.jitter_px, options.jitter_px + 1, (n_jit, 2))
                centres = np.concatenate([centres, jit])
                y = np.concatenate([y, np.ones(n_jit, np.int64)])
            win = extract_windows(fe.channels, window_origins(centres, cnn.dr_window), cnn.dr_window)
            dr_w.append(win)
            dr_y.append(y)
            dr_s.append(np.full(len(y), val))
            # N_lp: the routing an ideal N_dr gives, jittered vehicle windows, pure false alarms
            to_lp = route_blobs(cand, labels, config=config.refine)
            placement = place_lp_windows(cand, to_lp, config=config.refine, cnn=cnn)
            origins = [placement.origins]
            if len(moving):
                pick = moving[rng.integers(0, len(moving), options.lp_random_per_frame)]
                jit = pick + rng.integers(-options.lp_jitter_px, options.lp_jitter_px + 1, (len(pick), 2))
                origins.append(window_origins(jit, cnn.lp_window))
            if len(neg_idx):
                pick = cand.xy[rng.choice(neg_idx, min(len(neg_idx), options.lp_negative_per_frame),
                                          replace=False)]
                origins.append(window_origins(pick, cnn.lp_window))
            lp_origins = np.concatenate(origins).reshape(-1, 2)
            lp_w.append(extract_windows(fe.channels, lp_origins, cnn.lp_window))
            lp_t.append(np.stack([heat_target(o, moving, window=cnn.lp_window, output=cnn.lp_output,
                                              sigma=options.heat_sigma_cells) for o in lp_origins])
                        if len(lp_origins) else np.zeros((0, cnn.lp_output, cnn.lp_output), np.float32))
            lp_s.append(np.full(len(lp_origins), val))
            counts["frames"] += 1
            counts["candidates"] += len(cand)
            counts["positive"] += int(y.sum())
            counts["negative"] += int((y == 0).sum())
            counts["lp_windows"] += len(lp_origins)
        per_scene.append({"name": names[si] if names else str(si + 1), **counts})
    if not dr_w:
        raise ValueError("the scenes gave no training windows: each needs more than "
                         "background.n_frames frames")
    c = cnn.n_previous + 1
    data = TrainingData(
        np.concatenate(dr_w).reshape(-1, c, cnn.dr_window, cnn.dr_window), np.concatenate(dr_y),
        np.concatenate(dr_s), np.concatenate(lp_w).reshape(-1, c, cnn.lp_window, cnn.lp_window),
        np.concatenate(lp_t).reshape(-1, cnn.lp_output, cnn.lp_output), np.concatenate(lp_s),
        {"scenes": per_scene},
    )
    for split in (data.dr_split, data.lp_split):
        if len(split) > 1 and (split.all() or not split.any()):
            # too few frames for a per-frame split (a tiny scene): split the windows themselves
            split[:] = rng.random(len(split)) < options.validation_fraction
            split[0], split[-1] = True, False
    if data.dr_labels.min() == data.dr_labels.max():
        raise ValueError("the training windows hold only one class; the scenes need moving vehicles and "
                         "false alarms (use more or longer scenes)")
    return data


def _augment(x: torch.Tensor, k: int, flip: bool) -> torch.Tensor:
    x = torch.rot90(x, k, dims=(-2, -1))
    return torch.flip(x, dims=(-1,)) if flip else x


def _train_loop(net: nn.Module, x: np.ndarray, y: np.ndarray, *, loss_fn: Callable, epochs: int,
                opts: TrainingConfig, desc: str, show_progress: bool | None, heat: bool) -> list[float]:
    gen = torch.Generator().manual_seed(opts.seed)
    opt = torch.optim.AdamW(net.parameters(), lr=opts.learning_rate, weight_decay=opts.weight_decay)
    steps = epochs * int(np.ceil(len(x) / opts.batch_size))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=opts.learning_rate, total_steps=max(steps, 1))
    losses = []
    rng = np.random.default_rng(opts.seed)
    with progress_bar(total=steps, desc=desc, unit="batch", enabled=show_progress) as bar:
        for _ in range(epochs):
            net.train()
            order = torch.randperm(len(x), generator=gen).numpy()
            total, n = 0.0, 0
            for i in range(0, len(x), opts.batch_size):
                b = order[i:i + opts.batch_size]
                if len(b) < 2:
                    continue
                xb = normalise_windows(x[b])
                yb = torch.from_numpy(y[b])
                k, flip = int(rng.integers(0, 4)), bool(rng.integers(0, 2))
                xb = _augment(xb, k, flip)
                if heat:
                    yb = _augment(yb, k, flip)
                loss = loss_fn(net(xb), yb)
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                total += loss.item() * len(b)
                n += len(b)
                bar.update(1)
            losses.append(total / max(n, 1))
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
    net.eval()
    return losses


def _heat_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    t = target.reshape(len(target), -1)
    # vehicles are a few cells of 225: weight the cells near a vehicle so they are not drowned out
    weight = 1.0 + 9.0 * (t > 0.3).float()
    return nn.functional.binary_cross_entropy_with_logits(logits, t, weight=weight)


def _dr_metrics(net: DetectionRefinementNet, x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    from wamival.detect.pipeline import run_dr

    models = DetectorModels(net, LocationPredictionNet(net.n_previous), {})
    pred = run_dr(models, x) >= 0.5
    truth = y == 1
    tp, fp, fn = int((pred & truth).sum()), int((pred & ~truth).sum()), int((~pred & truth).sum())
    return {"windows": len(y), "accuracy": float((pred == truth).mean()) if len(y) else float("nan"),
            "precision": tp / max(tp + fp, 1), "recall": tp / max(tp + fn, 1)}


def _lp_metrics(net: LocationPredictionNet, x: np.ndarray, t: np.ndarray, config: Config) -> dict[str, float]:
    """Peak precision/recall on validation windows: a target peak (a cell with target >= 0.99 of a local
    maximum above 0.5) is found when a predicted peak lies within 1.5 cells."""
    from wamival.detect.pipeline import run_lp
    from wamival.detect.refine import heatmap_peaks

    models = DetectorModels(DetectionRefinementNet(net.n_previous), net, {})
    heat = run_lp(models, x)
    g = net.output
    tp = fp = fn = 0
    for h, tt in zip(heat, t, strict=True):
        pf, po = heatmap_peaks(h, config.refine.lp_threshold)
        tf, to = heatmap_peaks(tt, 0.5)
        p = np.stack([pf % g + po[:, 0], pf // g + po[:, 1]], axis=1) if len(pf) else np.zeros((0, 2))
        q = np.stack([tf % g + to[:, 0], tf // g + to[:, 1]], axis=1) if len(tf) else np.zeros((0, 2))
        used = np.zeros(len(p), bool)
        for qq in q:
            d = np.hypot(*(p - qq).T) if len(p) else np.zeros(0)
            d[used] = np.inf
            if len(d) and d.min() <= 1.5:
                used[int(np.argmin(d))] = True
                tp += 1
            else:
                fn += 1
        fp += int((~used).sum())
    return {"windows": len(x), "peak_precision": tp / max(tp + fp, 1), "peak_recall": tp / max(tp + fn, 1)}


def train_models(data: TrainingData, *, config: Config, options: TrainingConfig | None = None,
                 show_progress: bool | None = None, architecture: str | None = None) -> DetectorModels:
    """Train N_dr and N_lp on ``data``; returns the models with a model card (without scene names).

    ``options`` default to ``config.training``. ``architecture`` (``module:function``) trains a user's
    pair instead of the package's networks: the function returns the untrained (dr, lp), whose contract
    is checked against ``config.cnn`` (see :mod:`wamival.detect.models`); the card's
    ``architecture.source`` names it.

    The card holds the architecture, the training options, the data summary, the validation figures of
    both networks, training losses, wall time and the package version.
    """
    options = config.training if options is None else options
    torch.manual_seed(options.seed)
    cnn = config.cnn
    t0 = time.perf_counter()
    source: dict[str, str] = {}
    if architecture is not None:
        dr, lp, arch = build_user_pair(architecture, cnn, option="--architecture")
        source = {"source": arch["source"]}
    else:
        dr = DetectionRefinementNet(cnn.n_previous, cnn.dr_window)
        lp = LocationPredictionNet(cnn.n_previous, cnn.lp_window, cnn.lp_output)
    tr, va = ~data.dr_split, data.dr_split
    dr_losses = _train_loop(dr, data.dr_windows[tr], data.dr_labels[tr], loss_fn=nn.functional.cross_entropy,
                            epochs=options.epochs_dr, opts=options, desc="train N_dr",
                            show_progress=show_progress, heat=False)
    ltr, lva = ~data.lp_split, data.lp_split
    lp_losses = _train_loop(lp, data.lp_windows[ltr], data.lp_targets[ltr], loss_fn=_heat_loss,
                            epochs=options.epochs_lp, opts=options, desc="train N_lp",
                            show_progress=show_progress, heat=True)
    card = {
        "package": "wamival",
        "version": __version__,
        "architecture": {**architecture_of(dr, lp), **source},
        "normalisation": "uint8 grey levels / 255 -> [0, 1]; channel 0 current frame, 1..N previous aligned",
        "training": asdict(options),
        "data": {**data.summary, "dr_windows_train": int(tr.sum()), "dr_windows_validation": int(va.sum()),
                 "dr_positive_fraction": float(data.dr_labels.mean()),
                 "lp_windows_train": int(ltr.sum()), "lp_windows_validation": int(lva.sum())},
        "validation": {"dr": _dr_metrics(dr, data.dr_windows[va], data.dr_labels[va]),
                       "lp": _lp_metrics(lp, data.lp_windows[lva], data.lp_targets[lva], config)},
        "losses": {"dr": dr_losses, "lp": lp_losses},
        "train_seconds": time.perf_counter() - t0,
        "config": {k: config.to_dict()[k]
                   for k in ("registration", "background", "candidates", "cnn", "refine")},
    }
    return DetectorModels(dr, lp, card)
