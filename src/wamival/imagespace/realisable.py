"""Can a window-model attack be realised by an image? The nearest image, then the plain detector.

The window model perturbs each CNN input window on its own. A set of perturbed windows comes from
frame pixels only if one image gives them all: channel 0 of a window of frame t is frame t's pixels,
channel j is frame t-j warped into frame t. :func:`realise_window_attack`

1. reruns the window-model Test(s, k) (:func:`wamival.validate.test.run_test`, deterministic) and
   records the windows its adversary returned;
2. solves, per frame that a perturbed window reads, the least-squares change of that frame's pixels
   whose windows best equal the perturbed ones (channel 0: the pixels themselves, averaged where
   windows overlap; channels j >= 1: through the bilinear warp, :mod:`wamival.imagespace.warpmap`,
   by LSQR), rounds it to grey levels and clips it to the same budget (L_inf: ``floor(255 epsilon_0)``
   levels) and to uint8;
3. runs the plain detector on the resulting frames (from a warm start before the first changed frame,
   on until the changed frames have left the background buffer) and the tracker.

The attack is *realised* when the tracker's attacked track is the window model's bit for bit, and
*realised in verdict* when it violates the same thresholds. Frames before the first attacked one may
change (a previous-frame channel reads them), and with them that frame's own detections: the
image pays for what the window model gets for free.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from wamival.config import Config
from wamival.imagespace.warpmap import chain_to, window_operators

__all__ = ["nearest_image_changes", "realise_window_attack"]


class _Recording:
    """An adversary that remembers the windows it returned (everything else is the adversary's)."""

    def __init__(self, adversary: Any) -> None:
        self._adversary = adversary
        self.results: list[tuple[Any, np.ndarray | None]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._adversary, name)

    def perturb(self, attack: Any, clean: np.ndarray) -> tuple[np.ndarray | None, str]:
        window, reason = self._adversary.perturb(attack, clean)
        self.results.append((attack, window))
        return window, reason


def _footprint_box(
    shape: tuple[int, int],
    frame: int,
    source: int,
    origin: np.ndarray,
    size: int,
    cur_from_prev: Mapping[int, np.ndarray | None],
) -> tuple[int, int, int, int] | None:
    h, w = shape
    if source == frame:
        x0, y0 = int(origin[0]), int(origin[1])
        return max(x0, 0), max(y0, 0), min(size, w - max(x0, 0)), min(size, h - max(y0, 0))
    cur_from_older = chain_to(frame, source, cur_from_prev)
    if cur_from_older is None:
        return None
    corners = np.array([[0, 0], [size, 0], [0, size], [size, size]], np.float64) + origin
    homog = np.c_[corners, np.ones(4)] @ np.linalg.inv(cur_from_older).T
    pts = homog[:, :2] / homog[:, 2:3]
    xa, ya = np.floor(pts.min(axis=0)).astype(int) - 1
    xb, yb = np.ceil(pts.max(axis=0)).astype(int) + 2
    xa, ya, xb, yb = max(xa, 0), max(ya, 0), min(xb, w), min(yb, h)
    return None if xa >= xb or ya >= yb else (int(xa), int(ya), int(xb - xa), int(yb - ya))


def nearest_image_changes(
    windows: Mapping[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]],
    *,
    shape: tuple[int, int],
    cur_from_prev: Mapping[int, np.ndarray | None],
    levels: float,
) -> dict[int, tuple[tuple[int, int, int, int], np.ndarray]]:
    """The least-squares integer change of each frame whose windows best equal the perturbed ones.

    Parameters
    ----------
    windows : mapping of int to list of (origin (2,), clean (C, S, S) uint8, perturbed (C, S, S) uint8)
        Frame -> its perturbed windows.
    shape : (H, W)
    cur_from_prev : mapping of int to (3, 3) ndarray or None
        The detector's registrations.
    levels : float
        The largest change of a pixel in grey levels (the budget); the uint8 range clips too (by the
        caller, who holds the frames).

    Returns
    -------
    dict of int to (box (x0, y0, w, h), change (h, w) float64 of integers)
    """
    from scipy.sparse import coo_matrix, vstack
    from scipy.sparse.linalg import lsqr

    rows: dict[int, list[Any]] = {}
    targets: dict[int, list[np.ndarray]] = {}
    boxes: dict[int, tuple[int, int, int, int]] = {}
    for frame, items in windows.items():
        for origin, clean, _ in items:
            channels, size = clean.shape[0], clean.shape[1]
            for j in range(channels):
                box = _footprint_box(shape, frame, frame - j, origin, size, cur_from_prev)
                if box is not None:
                    old = boxes.get(frame - j)
                    if old is not None:
                        xa, ya = min(old[0], box[0]), min(old[1], box[1])
                        xb = max(old[0] + old[2], box[0] + box[2])
                        yb = max(old[1] + old[3], box[1] + box[3])
                        box = (xa, ya, xb - xa, yb - ya)
                    boxes[frame - j] = box
    for frame, items in windows.items():
        for origin, clean, perturbed in items:
            channels, size = clean.shape[0], clean.shape[1]
            ops = window_operators(
                boxes, frame, np.asarray(origin).reshape(1, 2), size, channels, cur_from_prev
            )
            change = (perturbed.astype(np.float64) - clean.astype(np.float64)).reshape(-1)
            plane = size * size
            for source, op in ops.items():
                j = frame - source
                idx = op.indices().numpy()
                keep = (idx[0] // plane) % channels == j
                sub = coo_matrix(
                    (op.values().numpy()[keep].astype(np.float64), (idx[0][keep] - j * plane, idx[1][keep])),
                    shape=(plane, op.shape[1]),
                )
                rows.setdefault(source, []).append(sub.tocsr())
                targets.setdefault(source, []).append(change[j * plane : (j + 1) * plane])
    out = {}
    for source, mats in rows.items():
        a = vstack(mats).tocsr()
        b = np.concatenate(targets[source])
        solution = lsqr(a, b, atol=1e-8, btol=1e-8, iter_lim=500)[0]
        x0, y0, w, h = boxes[source]
        change = np.clip(np.rint(solution), -math.floor(levels + 1e-9), math.floor(levels + 1e-9))
        out[source] = (boxes[source], change.reshape(h, w))
    return out


def realise_window_attack(
    cache: Any,
    scene: Any,
    target: int,
    s: int,
    k: int,
    *,
    adversary: Any,
    config: Config,
    thresholds: tuple[float, ...] = (50.0,),
    distance: str = "max",
) -> dict[str, Any]:
    """Rerun a window-model ``miss`` Test(s, k), realise it as frames and judge it with the plain detector.

    Returns a dict: ``window`` (the window model's RunRecord), ``perturbed_windows``, ``changed_frames``,
    ``linf_levels`` of the image, ``realised`` (the plain detector's attacked track equals the window
    model's, bit for bit), ``same_verdict`` and the realised run's ``max_px``. Only L_inf budgets.
    """
    from wamival.imagespace.attack import _run, warm_start
    from wamival.validate.adversary import make_strategy
    from wamival.validate.distance import track_distances
    from wamival.validate.replay import resume_target
    from wamival.validate.test import run_test

    if adversary.norm != "linf":
        raise ValueError(f"realising window attacks is implemented for linf budgets, got {adversary.norm}")
    recording = _Recording(adversary)
    record = run_test(
        cache,
        target,
        s,
        k,
        strategy=make_strategy("miss"),
        adversary=recording,
        thresholds=thresholds,
        distance=distance,
    )
    calls = iter(recording.results)
    windows: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for info in record.extra["frames"]:
        frame = int(info["frame"])
        clean_record = None
        for _ in info["attacks"]:
            attack, window = next(calls)
            if window is None:
                continue
            clean_record = clean_record or cache.record(frame)
            origin = (clean_record.dr_origins if attack.net == "dr" else clean_record.lp.origins)[
                attack.index
            ]
            clean = (clean_record.dr_windows if attack.net == "dr" else clean_record.lp_windows)[attack.index]
            windows.setdefault(frame, []).append((np.asarray(origin), clean, window))
    result: dict[str, Any] = {"window": record, "perturbed_windows": sum(len(v) for v in windows.values())}
    if not windows:
        result.update(
            changed_frames=[],
            linf_levels=0.0,
            realised=True,
            same_verdict=True,
            max_px=record.distances.max if record.distances else 0.0,
        )
        return result
    h_known = {f: d.cur_from_prev for f, d in cache.detections.items()}
    changes = nearest_image_changes(
        windows, shape=tuple(scene.shape), cur_from_prev=h_known, levels=255.0 * adversary.attack_budget
    )
    images = {}
    for f, ((x0, y0, w, h), change) in changes.items():
        image = scene.frame(f).image.copy()
        crop = image[y0 : y0 + h, x0 : x0 + w].astype(np.float64)
        image[y0 : y0 + h, x0 : x0 + w] = np.clip(crop + change, 0, 255).astype(np.uint8)
        images[f] = image
    changed = sorted(f for f in images if not np.array_equal(images[f], scene.frame(f).image))
    first = min(changed) if changed else min(windows)
    last = min(cache.last_frame, max(windows) + config.background.n_frames)
    frames = list(range(first, last + 1))
    for f in frames:
        images.setdefault(f, scene.frame(f).image)
    warm = warm_start(scene, first, config=config, models=adversary.models, cache=cache)
    records, _ = _run(warm, images, frames, config=config, models=adversary.models)
    detections = dict(cache.detections)
    detections.update({f: r.detections for f, r in records.items() if f in detections})
    track, _ = resume_target(
        cache, target, detections, from_frame=max(first, cache.start_frame), config=config
    )
    clean = cache.track(target)
    d = track_distances(
        clean.xy,
        track.xy,
        same_location_px=config.validate.same_location_px,
        original_halt_step=None if clean.halted_at is None else clean.halted_at + 1,
        attacked_halt_step=None if track.halted_at is None else track.halted_at + 1,
    )
    verdict = tuple(d.violates(t, distance=distance) for t in thresholds)
    levels = max((float(np.abs(c).max()) for _, c in changes.values()), default=0.0)
    result.update(
        changed_frames=changed,
        linf_levels=levels,
        realised=bool(track.xy.shape == record.attacked.shape and np.array_equal(track.xy, record.attacked)),
        same_verdict=verdict == tuple(record.violated),
        max_px=d.max,
    )
    return result
