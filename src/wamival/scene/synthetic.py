"""The built-in synthetic WAMI scene: a moving camera over a procedural town with traffic.

How a frame is made (see :mod:`wamival.scene.world`, :mod:`wamival.scene.camera`,
:mod:`wamival.scene.traffic`): the static ground (fields, roads, parking, shadows) is rendered once
per scene in world coordinates and warped into each frame by that frame's ground-plane homography;
vehicles are drawn anti-aliased at their projected sub-pixel positions; buildings (walls and roofs)
and tree crowns are drawn where the platform sees them, displaced by their height (parallax); then a
slow global gain change, vignetting, optical blur and signal-dependent sensor noise are applied.

Ground truth: a vehicle's (x, y) is its footprint centre projected into the frame, exactly where it
is drawn; vehicles hidden by a building or a tree crown at their centre, or whose centre is outside
the frame, are not listed. ``vx, vy`` is the vehicle's motion over the ground in pixels of the current
frame (``x_t - cur_from_prev(x_{t-1})``, camera motion removed); ``moving`` is a displacement of at
least ``moving_threshold_m`` (0.8 m = 1.6 px at the 0.5 m ground sampling distance) since the
previous frame. ``length`` and ``width`` are the drawn footprint in pixels.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np

from wamival import __version__
from wamival.check import check_array
from wamival.config import RealismConfig, SceneConfig
from wamival.geometry import apply_homography
from wamival.scene.base import Scene
from wamival.scene.camera import lift, platform_nadirs, recorded_camera, synthetic_camera, translation
from wamival.scene.homographies import Homographies, read_homographies
from wamival.scene.params import PRESETS, SceneParams
from wamival.scene.params import preset as preset_params
from wamival.scene.traffic import VehicleStates, simulate
from wamival.scene.world import World, build_world, shadow_offset
from wamival.types import Frame, GroundTruth

__all__ = ["PRESETS", "SceneParams", "SyntheticScene", "make_scene"]

_VEHICLE_HEIGHT_M = 1.5


class SyntheticScene(Scene):
    """A synthetic WAMI sequence; frames are rendered on demand, so a sequence of any length streams.

    Build with :func:`make_scene` or :meth:`from_config`. The world (one uint8 ground raster a little
    larger than the area the camera sees, e.g. about 130 MB for the wpafb preset), the camera path and
    the traffic are made on first use (``prepare()``); then each frame is rendered independently (random
    access costs the same as iteration). The same parameters and seed give byte-identical frames.

    Parameters
    ----------
    params : SceneParams
        Every realism parameter, the frame size included.
    frames : int
        Number of frames (>= 1).
    seed : int
        Seed of everything random.
    camera : {"synthetic", "wpafb"}
        Camera motion: AR(1) jitter, or the recorded motion in ``homographies`` scaled to the frame.
    homographies : Homographies, optional
        Recorded frame-to-frame motion at WPAFB scale (12000 px wide); required for ``camera="wpafb"``.
    homographies_source, preset_name : str, optional
        Where they came from, and the preset's name, for :meth:`metadata`.
    """

    def __init__(self, params: SceneParams, *, frames: int, seed: int = 0, camera: str = "synthetic",
                 homographies: Homographies | None = None, homographies_source: str | None = None,
                 preset_name: str | None = None) -> None:
        if not isinstance(frames, int) or isinstance(frames, bool) or frames < 1:
            raise ValueError(f"frames must be an integer >= 1, got {frames!r}")
        if camera not in ("synthetic", "wpafb"):
            raise ValueError(f"camera must be 'synthetic' or 'wpafb', got {camera!r}")
        if camera == "wpafb" and homographies is None:
            raise ValueError(
                "camera='wpafb' needs the recorded homographies: pass homographies= (a Homographies or "
                "the path of a CSV/MAT file, e.g. wpafb2009_train_homographies.csv; CLI: --homographies CSV)"
            )
        self.params = params
        self.n_frames = frames
        self.seed = int(seed)
        self.camera = camera
        self.recorded = homographies
        self.homographies_source = homographies_source
        self.preset_name = preset_name
        self._prepared = False
        if camera == "wpafb":
            # fail now, not on first frame, when the file is too short
            recorded_camera(params, frames, homographies, homographies_source or "the homographies")

    @classmethod
    def from_config(cls, config: SceneConfig, realism: RealismConfig | None = None) -> SyntheticScene:
        """The scene described by a :class:`wamival.config.SceneConfig` and the realism section."""
        params = preset_params(config.preset, realism=realism, frame_rate_hz=config.frame_rate_hz)
        return make_scene(config.preset, seed=config.seed, frames=config.frames, camera=config.camera,
                          homographies=config.homographies, params=params)

    # ---------------------------------------------------------------------------------------- Scene API
    @property
    def shape(self) -> tuple[int, int]:
        return self.params.shape

    def __len__(self) -> int:
        return self.n_frames

    @property
    def frame_rate_hz(self) -> float:
        return self.params.frame_rate_hz

    @property
    def homographies(self) -> Homographies:
        self.prepare()
        return self._homographies

    @property
    def img_from_world(self) -> np.ndarray:
        """(n, 3, 3) world-to-frame homographies (frame t is row t - 1)."""
        self.prepare()
        return self._img_from_world.copy()

    @property
    def world(self) -> World:
        """The static world (ground raster, roads, buildings, trees, parked vehicles)."""
        self.prepare()
        return self._world

    def project(self, index: int, points: np.ndarray, heights: np.ndarray | None = None) -> np.ndarray:
        """Where world points (K, 2) at heights (K,) (world px, default 0) appear in frame ``index``."""
        self._check_index(index)
        pts = check_array(points, "points", shape=(None, 2), finite=True).astype(np.float64)
        self.prepare()
        if heights is not None:
            h = check_array(np.broadcast_to(heights, (len(pts),)), "heights", finite=True, low=0.0,
                            high=0.5 * self._altitude)
            pts = lift(pts, h, self._nadirs[index - 1], self._altitude)
        return apply_homography(self._img_from_world[index - 1], pts)

    def vehicles(self, index: int) -> VehicleStates:
        """All vehicles of frame ``index`` in world coordinates (visible or not)."""
        self._check_index(index)
        self.prepare()
        return self._states[index - 1]

    def metadata(self) -> dict[str, Any]:
        return {
            "source": "synthetic",
            "wamival_version": __version__,
            "preset": self.preset_name,
            "frames": self.n_frames,
            "seed": self.seed,
            "camera": self.camera,
            "homographies_source": self.homographies_source,
            "shape": list(self.shape),
            "frame_rate_hz": self.frame_rate_hz,
            "params": self.params.to_dict(),
        }

    def frame(self, index: int) -> Frame:
        self._check_index(index)
        self.prepare()
        image, truth = self._render(index, draw_vehicles=True)
        cur_from_prev = None if index == 1 else self._homographies.cur_from_prev(index)
        return Frame(index=index, image=image, truth=truth, cur_from_prev=cur_from_prev)

    def __iter__(self) -> Iterator[Frame]:
        for index in range(1, self.n_frames + 1):
            yield self.frame(index)

    def background(self, index: int) -> np.ndarray:
        """Frame ``index`` rendered without its vehicles (same light and noise): (H, W) uint8.

        The difference from ``frame(index).image`` is the vehicles alone, e.g. for tests and for
        training windows without a vehicle.
        """
        self._check_index(index)
        self.prepare()
        return self._render(index, draw_vehicles=False)[0]

    # ---------------------------------------------------------------------------------------- building
    def prepare(self) -> None:
        """Build the world, the camera path and the traffic (done once; later calls return at once)."""
        if self._prepared:
            return
        p, n = self.params, self.n_frames
        cam_rng = np.random.default_rng(np.random.SeedSequence([self.seed, 4]))
        if self.camera == "wpafb":
            raw = recorded_camera(p, n, self.recorded, self.homographies_source or "the homographies")
        else:
            raw = synthetic_camera(p, n, cam_rng)
        corners = np.array([[0, 0], [p.width - 1, 0], [p.width - 1, p.height - 1], [0, p.height - 1]], float)
        seen = np.concatenate([apply_homography(np.linalg.inv(h), corners) for h in raw])
        altitude = p.altitude_m / p.gsd_m
        h_max = max(p.large_height_m[1], p.tree_height_m[1]) / p.gsd_m
        reach = np.hypot(p.width, p.height) / 2 + p.orbit_radius_m / p.gsd_m
        margin = h_max / (altitude - h_max) * reach + 48.0
        lo = seen.min(0) - margin
        hi = seen.max(0) + margin
        offset = -np.floor(lo)
        shape = (int(np.ceil(hi[1] - lo[1])) + 1, int(np.ceil(hi[0] - lo[0])) + 1)
        self._img_from_world = np.array([h @ translation(-offset[0], -offset[1]) for h in raw])
        self._img_from_world /= self._img_from_world[:, 2:3, 2:3]
        centre = offset.copy()
        self._world = build_world(p, shape, self.seed, centre)
        self._nadirs = platform_nadirs(p, n, centre, cam_rng)
        self._altitude = altitude
        self._states = simulate(p, self._world, n, self.seed)
        mats = [self._img_from_world[t] @ np.linalg.inv(self._img_from_world[t - 1]) for t in range(1, n)]
        mats_arr = np.array(mats).reshape(-1, 3, 3)
        mats_arr /= mats_arr[:, 2:3, 2:3]
        self._homographies = Homographies(np.arange(1, n, dtype=np.int64), mats_arr)
        gain_rng = np.random.default_rng(np.random.SeedSequence([self.seed, 6]))
        phase = gain_rng.uniform(0, 2 * np.pi)
        walk = np.cumsum(gain_rng.normal(0.0, p.gain_walk_std, n))
        t = np.arange(n)
        self._gain = 1.0 + p.gain_amplitude * np.sin(2 * np.pi * t / p.gain_period_frames + phase) + walk
        yv = (np.arange(p.height, dtype=np.float32) - (p.height - 1) / 2) / (p.height / 2)
        xv = (np.arange(p.width, dtype=np.float32) - (p.width - 1) / 2) / (p.width / 2)
        self._vig_rows = (1.0 - p.vignetting / 2 * yv**2)[:, None]
        self._vig_cols = (1.0 - p.vignetting / 2 * xv**2)[None, :]
        self._prepared = True

    # ---------------------------------------------------------------------------------------- rendering
    def _render(self, index: int, *, draw_vehicles: bool) -> tuple[np.ndarray, GroundTruth]:
        p = self.params
        h_img = self._img_from_world[index - 1]
        rows, cols = p.height, p.width
        img = cv2.warpPerspective(self._world.ground, h_img, (cols, rows), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
        states = self._states[index - 1]
        centres = apply_homography(h_img, states.xy)
        ahead = states.xy + np.stack([np.cos(states.heading), np.sin(states.heading)], axis=1)
        fwd = apply_homography(h_img, ahead) - centres
        scale = np.hypot(fwd[:, 0], fwd[:, 1])
        heading = np.arctan2(fwd[:, 1], fwd[:, 0])
        length, width = states.length * scale, states.width * scale
        inside = (centres[:, 0] >= 0) & (centres[:, 0] <= cols - 1) & (centres[:, 1] >= 0) & (
            centres[:, 1] <= rows - 1)
        near = (centres[:, 0] > -16) & (centres[:, 0] < cols + 16) & (centres[:, 1] > -16) & (
            centres[:, 1] < rows + 16)
        sun = shadow_offset(p) * (_VEHICLE_HEIGHT_M / p.gsd_m)
        sun_img = apply_homography(h_img, states.xy + sun) - centres
        drawn = np.flatnonzero(near) if draw_vehicles else np.zeros(0, np.int64)
        _draw_vehicles(img, centres[drawn], heading[drawn], length[drawn], width[drawn],
                       states.tone[drawn], sun_img[drawn], p.shadow_factor)
        ix = np.clip(np.rint(centres[:, 0]).astype(np.int64), 0, cols - 1)
        iy = np.clip(np.rint(centres[:, 1]).astype(np.int64), 0, rows - 1)
        before = img[iy, ix].copy()
        self._draw_tall(img, index)
        visible = inside & (img[iy, ix] == before)
        gain = np.float32(self._gain[index - 1])
        img *= gain
        img *= self._vig_rows
        img *= self._vig_cols
        if p.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), p.blur_sigma_px)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 5, index]))
        sigma = np.maximum(img, 0.0)
        sigma *= np.float32(p.shot_noise)
        sigma += np.float32(p.read_noise**2)
        np.sqrt(sigma, out=sigma)
        sigma *= rng.standard_normal((rows, cols), dtype=np.float32)
        img += sigma
        del sigma
        img += 0.5
        np.clip(img, 0, 255, out=img)
        image = img.astype(np.uint8)
        prev = apply_homography(h_img, states.prev_xy)
        moved = np.hypot(*(states.xy - states.prev_xy).T) * p.gsd_m
        sel = np.flatnonzero(visible)
        truth = GroundTruth(
            frame=index, ids=states.ids[sel], xy=centres[sel], velocity=(centres - prev)[sel],
            moving=moved[sel] >= p.moving_threshold_m - 1e-9, length=length[sel], width=width[sel],
        )
        return image, truth

    def _draw_tall(self, img: np.ndarray, index: int) -> None:
        """Walls, roofs and tree crowns where the platform sees them (parallax), onto ``img``."""
        p, w = self.params, self._world
        h_img = self._img_from_world[index - 1]
        nadir = self._nadirs[index - 1]
        rows, cols = img.shape
        shift = 4
        mult = float(1 << shift)
        if len(w.buildings):
            n_b = len(w.buildings)
            foot = w.buildings.reshape(-1, 2)
            heights = np.repeat(w.building_height, 4)
            roof = lift(foot, heights, nadir, self._altitude)
            foot_i = apply_homography(h_img, foot).reshape(n_b, 4, 2)
            roof_i = apply_homography(h_img, roof).reshape(n_b, 4, 2)
            both = np.concatenate([foot_i, roof_i], axis=1)
            lo, hi = both.min(1), both.max(1)
            vis = np.flatnonzero((hi[:, 0] > -2) & (lo[:, 0] < cols + 2) & (hi[:, 1] > -2)
                                 & (lo[:, 1] < rows + 2))
            for b in vis:
                tones = w.building_tone[b]
                hull = cv2.convexHull(np.round(both[b] * mult).astype(np.int32))
                cv2.fillConvexPoly(img, hull, float(tones[2]), cv2.LINE_8, shift)
                r = roof_i[b]
                if w.building_gabled[b]:
                    for half, tone in zip(_gable_halves(r), (tones[0], tones[1]), strict=False):
                        _fill(img, half, float(tone))
                else:
                    _fill(img, r, float(tones[0]))
                    unit = r.mean(0) + (r - r.mean(0)) * 0.3 + (r[1] - r[0]) * 0.15
                    _fill(img, unit, float(tones[1]))
        if len(w.trees):
            crowns = lift(w.trees[:, :2], w.trees[:, 3] * 0.85, nadir, self._altitude)
            ci = apply_homography(h_img, crowns)
            factor = self._altitude / (self._altitude - w.trees[:, 3])
            rad = w.trees[:, 2] * factor
            vis = np.flatnonzero((ci[:, 0] > -rad) & (ci[:, 0] < cols + rad) & (ci[:, 1] > -rad)
                                & (ci[:, 1] < rows + rad))
            sun = -shadow_offset(p)
            sun = sun / max(np.hypot(*sun), 1e-9)
            for t in vis:
                c = np.round(ci[t] * mult).astype(np.int64)
                tone = float(w.tree_tone[t])
                cv2.circle(img, (int(c[0]), int(c[1])), int(rad[t] * mult), tone, -1, cv2.LINE_8, shift)
                hl = np.round((ci[t] + sun * rad[t] * 0.35) * mult).astype(np.int64)
                cv2.circle(img, (int(hl[0]), int(hl[1])), int(rad[t] * 0.55 * mult), tone * 1.3, -1,
                           cv2.LINE_8, shift)


def _fill(img: np.ndarray, polygon: np.ndarray, tone: float) -> None:
    """Fill a convex polygon (K, 2) of sub-pixel (x, y) vertices with ``tone``."""
    cv2.fillConvexPoly(img, np.round(polygon * 16.0).astype(np.int32), tone, cv2.LINE_8, 4)


def _gable_halves(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two halves of a gabled roof (4, 2) split along its ridge (the longer axis)."""
    if np.hypot(*(r[1] - r[0])) >= np.hypot(*(r[2] - r[1])):
        m03, m12 = (r[0] + r[3]) / 2, (r[1] + r[2]) / 2
        return np.array([r[0], r[1], m12, m03]), np.array([m03, m12, r[2], r[3]])
    m01, m32 = (r[0] + r[1]) / 2, (r[3] + r[2]) / 2
    return np.array([r[0], m01, m32, r[3]]), np.array([m01, r[1], r[2], m32])


def _draw_vehicles(img: np.ndarray, centres: np.ndarray, heading: np.ndarray, length: np.ndarray,
                   width: np.ndarray, tone: np.ndarray, sun: np.ndarray, shadow_factor: float) -> None:
    """Composite vehicles (and their small shadows) onto ``img`` (H, W) float32, anti-aliased.

    Coverage of a pixel by a rotated rectangle is the product of its clamped distances to the two pairs
    of sides (exact for axis-aligned rectangles, close otherwise); the cabin glass is a darker band.
    Vehicles are drawn in their order (later ones over earlier ones), cars and longer ones in separate
    batches so that each batch's window fits its vehicles.
    """
    long = length > 11.0
    for group in (np.flatnonzero(~long), np.flatnonzero(long)):
        if len(group):
            _draw_vehicle_batch(img, centres[group], heading[group], length[group], width[group], tone[group],
                                sun[group], shadow_factor)


def _draw_vehicle_batch(img: np.ndarray, centres: np.ndarray, heading: np.ndarray, length: np.ndarray,
                        width: np.ndarray, tone: np.ndarray, sun: np.ndarray, shadow_factor: float) -> None:
    rows, cols = img.shape
    half = int(np.ceil(max(float(length.max()), 8.0) / 2)) + 3
    d = np.arange(-half, half + 1, dtype=np.float64)
    cx0, cy0 = np.rint(centres[:, 0]).astype(np.int64), np.rint(centres[:, 1]).astype(np.int64)
    gx = (cx0[:, None] + d[None, :]) - centres[:, 0:1]
    gy = (cy0[:, None] + d[None, :]) - centres[:, 1:2]
    c, s = np.cos(heading)[:, None, None], np.sin(heading)[:, None, None]

    def coverage(ox: np.ndarray, oy: np.ndarray, grow: float) -> tuple[np.ndarray, np.ndarray]:
        x = gx[:, None, :] - ox[:, None, None]
        y = gy[:, :, None] - oy[:, None, None]
        u = x * c + y * s
        v = -x * s + y * c
        a = np.clip((length[:, None, None] + grow) / 2 + 0.5 - np.abs(u), 0, 1)
        a *= np.clip((width[:, None, None] + grow) / 2 + 0.5 - np.abs(v), 0, 1)
        return a, u

    shade, _ = coverage(sun[:, 0], sun[:, 1], 0.5)
    body, u = coverage(np.zeros(len(centres)), np.zeros(len(centres)), 0.0)
    rel = u / length[:, None, None]
    glass = np.clip(1.0 - np.abs(rel - 0.18) * length[:, None, None] / 1.2, 0, 1) * 0.45
    paint = tone[:, None, None] * (1.0 - glass)
    n = 2 * half + 1
    for k in range(len(centres)):
        x0, y0 = cx0[k] - half, cy0[k] - half
        xa, ya = max(0, x0), max(0, y0)
        xb, yb = min(cols, x0 + n), min(rows, y0 + n)
        if xa >= xb or ya >= yb:
            continue
        win = img[ya:yb, xa:xb]
        sl = (slice(ya - y0, yb - y0), slice(xa - x0, xb - x0))
        win *= (1.0 - (1.0 - shadow_factor) * shade[k][sl]).astype(np.float32)
        a = body[k][sl]
        win *= (1.0 - a).astype(np.float32)
        win += (a * paint[k][sl]).astype(np.float32)


def make_scene(preset: str = "small", *, seed: int = 0, frames: int | None = None,
               camera: str = "synthetic", homographies: Homographies | str | os.PathLike[str] | None = None,
               params: SceneParams | None = None) -> SyntheticScene:
    """A synthetic scene of a preset.

    Parameters
    ----------
    preset : {"small", "default", "wpafb"}
        Frame size: small 1024x1024 (tests), default 2048x2048 (the demo), wpafb 10000x12000 (H x W,
        the size of a WPAFB 2009 frame; streams frame by frame).
    seed : int
        Everything random derives from it; the same seed gives byte-identical frames.
    frames : int, optional
        Number of frames (default: 20 for small, 40 otherwise).
    camera : {"synthetic", "wpafb"}
        ``synthetic``: AR(1) jitter; ``wpafb``: the recorded motion in ``homographies`` scaled to the
        frame size (``H' = S H S^-1``, ``S = diag(W / 12000, W / 12000, 1)``).
    homographies : Homographies or path, optional
        Required for ``camera="wpafb"`` (e.g. ``wpafb2009_train_homographies.csv``).
    params : SceneParams, optional
        Overrides the preset's parameters entirely (its size included).
    """
    if camera == "synthetic" and homographies is not None:
        raise ValueError("homographies were given with camera='synthetic', which does not use them; "
                         "pass camera='wpafb' (CLI: --camera wpafb) to drive the camera with them")
    base = params if params is not None else preset_params(preset)
    n = frames if frames is not None else (20 if preset == "small" else 40)
    source: str | None = None
    if homographies is not None and not isinstance(homographies, Homographies):
        source = str(homographies)
        homographies = read_homographies(homographies)
    elif homographies is not None:
        source = "in-memory Homographies"
    return SyntheticScene(base, frames=n, seed=seed, camera=camera, homographies=homographies,
                          homographies_source=source, preset_name=preset)
