"""Background model: per-pixel median of the L previous frames aligned to the current one.

Data layout (chosen for speed, measured in ``bench/detect_throughput.py``):

- The model keeps the L previous frames **raw** (as they came from the sensor) with, for each, the
  homography into the most recent one (``prev_from_older``). Per frame, one registration carries them
  all into the current frame (``cur_from_older = cur_from_prev @ prev_from_older``) and each is warped
  **once**, straight from its raw pixels, with bilinear uint8 ``cv2.warpPerspective``. Keeping frames
  pre-warped into the previous frame's coordinates would cost the same L warps per frame and blur each
  frame a little more at every step; warping from raw pixels is exact up to one interpolation.
- The median is taken on uint8 with a min/max selection network (L = 3, 4, 5; ``np.partition`` for
  other L), not as a float median over a stacked copy: many times faster than ``np.median`` of the
  float stack (BENCHMARKS.md, "Detector", measures both). For even L the median is the mean of the
  two middle values rounded down, as uint8.
- The L aligned frames are returned so that the CNN windows (current + N previous aligned frames,
  N <= L) reuse the same warps.
- Pixels covered by every aligned frame come from intersecting the L warped frame outlines (convex
  quadrilaterals, shrunk by one pixel for the bilinear footprint), not from warping L masks.
- Border strips (issue 9 item 6): a moving camera leaves strips along the frame edges that only some
  of the L previous frames saw. There the background is the median of the frames that did see the
  pixel (the same uint8 rule: the middle value, or the two middle values averaged and rounded down),
  when at least ``background.min_frames`` of them did; those pixels are valid too. Only the pixels
  outside the all-frames region are visited, in chunks of ``BORDER_CHUNK``, and coverage there is
  exact per pixel (the pixel mapped back into each older frame lies inside it, one pixel in), found
  per row as one run of columns (:func:`seen_columns`). The median there uses the same selection
  network as the full frame, on stacks whose unseen entries are set to 0 or 255. In those strips
  each aligned frame is filled with the background where it saw nothing, so the CNN windows there
  show a still scene in the previous channels rather than black.
- Light changes: after the median, the background's local mean is matched to the current frame's on
  a coarse grid of ``background.illumination_cell`` px cells (masked to valid pixels), upsampled
  bilinearly. This removes slow global and regional brightness changes and leaves small vehicles,
  which barely move a cell's mean, intact.

After each frame the oldest of the L frames is replaced by the current one. A failed registration
resets the buffer: without a homography the old frames cannot be aligned, so the next L frames are
warm-up frames again.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from wamival.check import check_image
from wamival.config import BackgroundConfig
from wamival.geometry import check_homography, normalise_homography

__all__ = [
    "BORDER_CHUNK",
    "BackgroundModel",
    "BackgroundResult",
    "border_median",
    "footprint_mask",
    "match_illumination",
    "MEDIAN_BLOCK_PIXELS",
    "median_uint8",
    "seen_columns",
]


@dataclass(frozen=True, eq=False)
class BackgroundResult:
    """The background of one frame.

    Attributes
    ----------
    background : ndarray of shape (H, W), uint8
        Per-pixel median of the L aligned previous frames, illumination-matched to the current frame.
    valid : ndarray of shape (H, W), bool
        True where every aligned frame covers the pixel, or at least ``background.min_frames`` do.
    aligned : ndarray of shape (L, H, W), uint8
        The L previous frames warped into the current frame, most recent first (``aligned[0]`` is
        frame t-1); outside a frame's footprint, the background where it is valid, else 0.
    cur_from_older : ndarray of shape (L, 3, 3), float64
        ``cur_from_older[k]`` maps frame t-1-k into the current frame t.
    """

    background: np.ndarray
    valid: np.ndarray
    aligned: np.ndarray
    cur_from_older: np.ndarray


MEDIAN_BLOCK_PIXELS = 1 << 18


def median_uint8(stack: np.ndarray) -> np.ndarray:
    """Per-pixel median over axis 0 of a uint8 stack, computed in uint8.

    The selection network runs on blocks of rows of at most ``MEDIAN_BLOCK_PIXELS`` pixels, so that
    its temporaries stay in the core's cache instead of streaming full frames through memory (4.7x
    faster on a 60 Mpx stack of five, 7x on 4 Mpx; BENCHMARKS.md "Throughput, session 4").

    Parameters
    ----------
    stack : ndarray of shape (L, H, W), uint8

    Returns
    -------
    ndarray of shape (H, W), uint8
        The median; for even L the mean of the two middle values rounded down.
    """
    n, h, w = stack.shape
    rows = max(1, MEDIAN_BLOCK_PIXELS // max(1, w))
    if h <= rows:
        return _median_block(stack)
    out = np.empty((h, w), np.uint8)
    for y0 in range(0, h, rows):
        out[y0:y0 + rows] = _median_block(stack[:, y0:y0 + rows])
    return out


def _median_block(stack: np.ndarray) -> np.ndarray:
    n = stack.shape[0]
    if n == 1:
        return stack[0].copy()
    if n == 2:
        return ((stack[0].astype(np.uint16) + stack[1]) >> 1).astype(np.uint8)
    if n == 3:
        return _median3(stack[0], stack[1], stack[2])
    if n in (4, 5):
        a, b, c, d = stack[0], stack[1], stack[2], stack[3]
        lo = np.maximum(np.minimum(a, b), np.minimum(c, d))
        hi = np.minimum(np.maximum(a, b), np.maximum(c, d))
        if n == 5:
            # with the smallest and largest of a..d removed, the median of five is med3(lo, hi, e)
            return _median3(lo, hi, stack[4])
        return ((lo.astype(np.uint16) + hi) >> 1).astype(np.uint8)
    part = np.partition(stack, (n - 1) // 2, axis=0)
    if n % 2:
        return part[n // 2].copy()
    upper = np.partition(stack, n // 2, axis=0)[n // 2]
    return ((part[(n - 1) // 2].astype(np.uint16) + upper) >> 1).astype(np.uint8)


BORDER_CHUNK = 1 << 20


def _seen(older_from_cur: np.ndarray, x: np.ndarray, y: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Whether pixels (x, y) of the current frame map one pixel or more inside the older frame."""
    h, w = shape
    g = older_from_cur
    q0 = g[0, 0] * x + g[0, 1] * y + g[0, 2]
    q1 = g[1, 0] * x + g[1, 1] * y + g[1, 2]
    q2 = g[2, 0] * x + g[2, 1] * y + g[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        sx, sy = q0 / q2, q1 / q2
    return (q2 > 0) & (sx >= 1) & (sx <= w - 2) & (sy >= 1) & (sy <= h - 2)


def seen_columns(older_from_cur: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per row of the current frame, the run of columns whose pixels an older frame saw.

    A pixel was seen when it maps back one pixel or more inside the older frame (x' in [1, W - 2],
    y' in [1, H - 2], in front of the camera). Where the homography's denominator is positive each of
    those bounds is linear in x for a fixed row, so a row's seen pixels are one run of columns. Its
    ends come in closed form; each is then checked by the per-pixel test (the end seen, the column
    beyond it not), and a row whose check fails, or that the closed form leaves empty by less than
    two columns, is decided by the per-pixel test over the whole row (rounding can put a closed-form
    end that falls on a whole column one column off).

    Parameters
    ----------
    older_from_cur : ndarray of shape (3, 3)
        Maps the current frame into the older one.
    shape : (H, W)

    Returns
    -------
    first, last : ndarray of shape (H,), int64
        Row y's run is columns ``first[y] .. last[y]``; ``first[y] > last[y]`` where it is empty.
    """
    h, w = shape
    g = np.asarray(older_from_cur, np.float64)
    ys = np.arange(h, dtype=np.float64)
    lo, hi = np.full(h, -np.inf), np.full(h, np.inf)
    never = np.zeros(h, bool)
    for a, b0, b1 in (g[2], g[0] - g[2], (w - 2) * g[2] - g[0], g[1] - g[2], (h - 2) * g[2] - g[1]):
        b = b0 * ys + b1  # the bound is a * x + b >= 0
        if a > 0:
            lo = np.maximum(lo, -b / a)
        elif a < 0:
            hi = np.minimum(hi, -b / a)
        else:
            never |= b < 0
    lo, hi = np.ceil(lo), np.floor(hi)
    empty = never | (lo > hi + 2) | (lo > w + 1) | (hi < -2)
    first = np.clip(lo, 0, w - 1).astype(np.int64)
    last = np.clip(hi, 0, w - 1).astype(np.int64)
    rows = np.flatnonzero(~empty)
    f, e, y = first[rows], last[rows], ys[rows]
    ok = ((f <= e) & _seen(g, f.astype(np.float64), y, shape) & _seen(g, e.astype(np.float64), y, shape)
          & ~((f > 0) & _seen(g, f - 1.0, y, shape)) & ~((e < w - 1) & _seen(g, e + 1.0, y, shape)))
    doubt = np.zeros(h, bool)
    doubt[rows[~ok]] = True
    first[empty], last[empty] = w, -1
    for r in np.flatnonzero(doubt):
        cols = np.flatnonzero(_seen(g, np.arange(w, dtype=np.float64), np.float64(r), shape))
        first[r], last[r] = (cols[0], cols[-1]) if cols.size else (w, -1)
    return first, last


def border_median(aligned: np.ndarray, background: np.ndarray, valid: np.ndarray, cur_from_olders: np.ndarray,
                  min_frames: int) -> None:
    """Extend the background into the strips that only some aligned frames saw (in place).

    Only the pixels outside the all-frames region are visited, in chunks of at most ``BORDER_CHUNK``
    (so the extra memory is bounded on any frame size). A pixel counts as seen by an older frame when
    it maps back one pixel or more inside it (:func:`seen_columns`, one run of columns per row). The
    median of the frames that saw a pixel is taken with the uint8 selection network of
    :func:`median_uint8` on a full stack: of the frames that did not see it, enough are set to 0 and
    the others to 255 that the middle of the stack is the lower (then the upper) middle of the seen
    values; the two are averaged, rounded down, as in :func:`median_uint8`.

    Parameters
    ----------
    aligned : ndarray of shape (L, H, W), uint8, C-contiguous
        The warped previous frames (0 outside each footprint); filled with the background where a
        frame saw nothing and the pixel becomes valid.
    background : ndarray of shape (H, W), uint8, C-contiguous
        The all-frames median; set to the median of the covering frames on the new valid pixels.
    valid : ndarray of shape (H, W), bool, C-contiguous
        The all-frames region (:func:`footprint_mask`); pixels seen by ``min_frames`` or more frames
        are added.
    cur_from_olders : ndarray of shape (L, 3, 3)
        Maps each older frame into the current one.
    min_frames : int
        Frames that must have seen a pixel for it to get a background.
    """
    n, h, w = aligned.shape
    if min_frames >= n:
        return
    for name, a in (("aligned", aligned), ("background", background), ("valid", valid)):
        if not a.flags.c_contiguous:
            raise ValueError(f"border_median writes {name} in place through a flat view; "
                             "pass a C-contiguous array")
    runs = [seen_columns(np.linalg.inv(hom), (h, w)) for hom in cur_from_olders]
    first = np.stack([f for f, _ in runs])
    last = np.stack([e for _, e in runs])
    # the pixels outside, found a block of rows at a time: a full-frame temporary (120 MB on a WPAFB
    # frame) cost fresh pages on every frame
    block = max(1, BORDER_CHUNK // max(1, w))
    outside = np.concatenate([np.flatnonzero(~valid[y0:y0 + block].reshape(-1)) + y0 * w
                              for y0 in range(0, h, block)])
    stack_rows = n | 1  # an odd stack (one more row for even L), so its middle is one value
    flat_aligned = aligned.reshape(n, -1)
    flat_background, flat_valid = background.reshape(-1), valid.reshape(-1)
    for start in range(0, outside.size, BORDER_CHUNK):
        pixels = outside[start:start + BORDER_CHUNK]
        rows, cols = np.divmod(pixels, w)
        seen = np.zeros((stack_rows, pixels.size), bool)  # the extra row of an even L sees nothing
        for k in range(n):
            np.greater_equal(cols, np.take(first[k], rows), out=seen[k])
            seen[k] &= cols <= np.take(last[k], rows)
        count = np.zeros(pixels.size, np.uint8)
        for k in range(n):
            count += seen[k]
        keep = np.flatnonzero(count >= min_frames)
        if keep.size == 0:
            continue
        pixels, seen, count = pixels[keep], seen[:, keep], count[keep]
        values = np.zeros((stack_rows, pixels.size), np.uint8)
        for k in range(n):
            np.take(flat_aligned[k], pixels, out=values[k])
        middle = stack_rows // 2
        halves = []
        for zeros in (middle - (count - 1) // 2, middle - count // 2):  # lower middle, then upper middle
            filled = np.empty_like(values)
            unseen_so_far = np.zeros(pixels.size, np.uint8)
            for k in range(stack_rows):
                unseen_so_far += ~seen[k]
                sentinel = np.where(unseen_so_far <= zeros, np.uint8(0), np.uint8(255))
                filled[k] = np.where(seen[k], values[k], sentinel)
            halves.append(median_uint8(filled.reshape(stack_rows, 1, -1))[0].astype(np.uint16))
        med = ((halves[0] + halves[1]) >> 1).astype(np.uint8)
        flat_background[pixels] = med
        flat_valid[pixels] = True
        for k in range(n):
            flat_aligned[k][pixels] = np.where(seen[k], values[k], med)


def _median3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))


def footprint_mask(shape: tuple[int, int], cur_from_olders: np.ndarray) -> np.ndarray:
    """Pixels of the current frame covered by every older frame mapped into it.

    Parameters
    ----------
    shape : (H, W)
        Shape of every frame.
    cur_from_olders : ndarray of shape (L, 3, 3)
        Homographies from each older frame into the current one.

    Returns
    -------
    ndarray of shape (H, W), bool
        True inside the intersection of the warped frame outlines, shrunk by one pixel so that
        bilinear samples never touch the border fill.
    """
    h, w = shape
    rect = np.array([[1, 1], [w - 2, 1], [w - 2, h - 2], [1, h - 2]], dtype=np.float32)
    region = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float32)
    for hom in cur_from_olders:
        quad = cv2.perspectiveTransform(rect.reshape(-1, 1, 2), hom).reshape(-1, 2).astype(np.float32)
        area, inter = cv2.intersectConvexConvex(region, quad)
        if area <= 0 or inter is None:
            return np.zeros(shape, dtype=bool)
        region = inter.reshape(-1, 2).astype(np.float32)
    mask = np.zeros(shape, dtype=np.uint8)
    # fill with 1/16 px fixed point; then erode one pixel so that edge pixels (half covered) drop out
    cv2.fillConvexPoly(mask, np.round(region * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    mask = cv2.erode(mask, np.ones((3, 3), np.uint8))
    return mask.view(bool)  # 0 / 1 bytes: a bool view, no copy


def match_illumination(background: np.ndarray, image: np.ndarray, valid: np.ndarray, cell: int) -> np.ndarray:
    """Shift ``background``'s local mean onto ``image``'s over cells of ``cell`` px (valid pixels only).

    All full-resolution work is in uint8 (masking, area decimation by 8, the final saturating add of
    the upsampled offset, split into its positive and negative parts); only the decimated images are
    float. The offset is applied in whole grey levels.

    Parameters
    ----------
    background, image : ndarray of shape (H, W), uint8
    valid : ndarray of shape (H, W), bool
    cell : int
        Cell size in pixels; 0 returns ``background`` unchanged.

    Returns
    -------
    ndarray of shape (H, W), uint8
    """
    if cell <= 0:
        return background
    h, w = background.shape
    v255 = valid.view(np.uint8) * np.uint8(255)
    step = min(8, max(1, cell // 2), h, w)
    mid = (max(1, w // step), max(1, h // step))
    small = (max(1, w // cell), max(1, h // cell))

    def cell_mean(x: np.ndarray) -> np.ndarray:
        coarse = cv2.resize(x, mid, interpolation=cv2.INTER_AREA).astype(np.float32)
        return cv2.resize(coarse, small, interpolation=cv2.INTER_AREA)

    frac = cell_mean(v255)
    diff = cell_mean(cv2.bitwise_and(image, v255)) - cell_mean(cv2.bitwise_and(background, v255))
    offset = np.where(frac > 0.05 * 255, diff / np.maximum(frac, 1e-3) * 255.0, 0.0)
    offset = np.rint(offset)
    up = (w, h)
    pos = cv2.resize(np.clip(offset, 0, 255).astype(np.uint8), up, interpolation=cv2.INTER_LINEAR)
    neg = cv2.resize(np.clip(-offset, 0, 255).astype(np.uint8), up, interpolation=cv2.INTER_LINEAR)
    return cv2.subtract(cv2.add(background, pos), neg)


class BackgroundModel:
    """Frame buffer of the L previous frames and the median background built from them.

    Parameters
    ----------
    config : BackgroundConfig
        ``n_frames`` (L), ``illumination_cell`` and ``min_frames``.

    Notes
    -----
    Use :meth:`update` once per frame, in order: it returns the background of the given frame from
    the frames before it (None while fewer than L previous frames exist), then stores the frame.
    """

    def __init__(self, config: BackgroundConfig | None = None) -> None:
        self.config = config or BackgroundConfig()
        self._frames: deque[np.ndarray] = deque(maxlen=self.config.n_frames)
        self._prev_from_older: deque[np.ndarray] = deque(maxlen=self.config.n_frames)

    @property
    def ready(self) -> bool:
        """Whether L previous frames are stored, so the next frame gets a background."""
        return len(self._frames) == self.config.n_frames

    def reset(self) -> None:
        """Forget the stored frames (e.g. after a failed registration)."""
        self._frames.clear()
        self._prev_from_older.clear()

    def update(self, image: np.ndarray, cur_from_prev: np.ndarray | None) -> BackgroundResult | None:
        """The background of ``image`` from the stored frames; then store ``image``.

        Parameters
        ----------
        image : ndarray of shape (H, W), uint8
            The current frame.
        cur_from_prev : ndarray of shape (3, 3) or None
            Maps the last stored frame into ``image``. None when it is unknown (registration failed,
            or the first frame): the buffer restarts from ``image``.

        Returns
        -------
        BackgroundResult or None
            None while the buffer held fewer than L frames (warm-up) or was reset.

        Raises
        ------
        ValueError
            When ``image`` is not (H, W) uint8 or differs in shape from the stored frames.
        """
        image = check_image(image, "image")
        if self._frames and self._frames[-1].shape != image.shape:
            raise ValueError(f"frame of shape {image.shape} differs from the previous frames "
                             f"{self._frames[-1].shape}; every frame of a sequence must have one size")
        if cur_from_prev is None:
            self.reset()
            self._push(image, None)
            return None
        cur_from_prev = check_homography(cur_from_prev, "cur_from_prev")
        result = None
        if self.ready:
            cur_from_older = np.stack([normalise_homography(cur_from_prev @ h)
                                       for h in reversed(self._prev_from_older)])
            h, w = image.shape
            aligned = np.empty((len(cur_from_older), h, w), dtype=np.uint8)
            for k, (frame, hom) in enumerate(zip(reversed(self._frames), cur_from_older, strict=False)):
                cv2.warpPerspective(frame, hom, (w, h), dst=aligned[k], flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            valid = footprint_mask(image.shape, cur_from_older)
            background = median_uint8(aligned)
            border_median(aligned, background, valid, cur_from_older, self.config.min_frames)
            background = match_illumination(background, image, valid, self.config.illumination_cell)
            result = BackgroundResult(background, valid, aligned, cur_from_older)
        self._push(image, cur_from_prev)
        return result

    def _push(self, image: np.ndarray, cur_from_prev: np.ndarray | None) -> None:
        if cur_from_prev is not None:
            for k in range(len(self._prev_from_older)):
                self._prev_from_older[k] = normalise_homography(cur_from_prev @ self._prev_from_older[k])
        self._frames.append(image)
        self._prev_from_older.append(np.eye(3))
