"""The static world of the synthetic scene: ground texture, roads, buildings, trees and parking.

Convention: world coordinates are pixels of the ground plane (x = column, y = row) at the scene's
ground sampling distance, origin at the top-left of the world raster. Heights are in world pixels.
Everything here is a pure function of the parameters and a seed; the ground raster is generated in
row strips from position hashes, so any strip is identical however the world is cut.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from wamival.scene.params import SceneParams

__all__ = [
    "build_objects",
    "build_roads",
    "build_world",
    "cell_of",
    "hash_uniform",
    "render_ground",
    "Road",
    "shadow_offset",
    "value_noise",
    "vehicle_tones",
    "World",
]

_STRIP_ROWS = 512
_PAD = 8

# land-use cell types
CROP, GRASS, SOIL, FOREST, URBAN = 0, 1, 2, 3, 4


def _mix(h: np.ndarray) -> np.ndarray:
    h = np.atleast_1d(h)
    h = h ^ (h >> np.uint64(33))
    h = h * np.full(1, 0xFF51AFD7ED558CCD, dtype=np.uint64)
    h = h ^ (h >> np.uint64(33))
    h = h * np.full(1, 0xC4CEB9FE1A85EC53, dtype=np.uint64)
    return h ^ (h >> np.uint64(33))


def hash_uniform(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """Uniform [0, 1) float64 from integer lattice coordinates: a position hash, the same on every call."""
    shape = np.shape(ix)
    ux = (np.atleast_1d(np.asarray(ix, dtype=np.int64)) + (1 << 40)).astype(np.uint64)
    uy = (np.atleast_1d(np.asarray(iy, dtype=np.int64)) + (1 << 40)).astype(np.uint64)
    salted = np.full(1, salt & 0xFFFFFFFFFFFF, dtype=np.uint64)
    h = _mix(ux * np.full(1, 0x9E3779B97F4A7C15, dtype=np.uint64) ^ _mix(uy + salted))
    return ((h >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))).reshape(shape)


def value_noise(y0: int, rows: int, cols: int, period: float, salt: int) -> np.ndarray:
    """Smooth value noise in [-1, 1] of the world rows y0..y0+rows, lattice spacing ``period`` px.

    Returns float32 of shape (rows, cols); bicubic between lattice values from :func:`hash_uniform`
    (bilinear for periods up to 4 px, where the difference is below the sensor noise).
    """
    iy0 = int(np.floor(y0 / period)) - 2
    iy1 = int(np.ceil((y0 + rows) / period)) + 3
    ix1 = int(np.ceil(cols / period)) + 3
    gy, gx = np.mgrid[iy0:iy1, -2:ix1]
    grid = (hash_uniform(gx, gy, salt) * 2.0 - 1.0).astype(np.float32)
    m = np.array([[1.0 / period, 0.0, 2.0], [0.0, 1.0 / period, y0 / period - iy0]])
    interp = cv2.INTER_LINEAR if period <= 4 else cv2.INTER_CUBIC
    return cv2.warpAffine(grid, m, (cols, rows), flags=interp | cv2.WARP_INVERSE_MAP)


@dataclass(frozen=True, eq=False)
class Road:
    """A road centreline sampled every pixel of arc length.

    Attributes
    ----------
    points : ndarray of shape (N, 2), float64
        Centreline (x, y) in world pixels at arc lengths 0, 1, ..., N-1.
    tangents : ndarray of shape (N, 2), float64
        Unit direction of increasing arc length.
    width : float
        Paved width in pixels (one lane each way).
    vertical : bool
        Whether the road runs top-bottom (its traffic lights are green in the other phase).
    node_s : ndarray of shape (M,), float64
        Sorted arc lengths of the intersections on this road.
    node_id : ndarray of shape (M,), int64
        Intersection ids.
    node_road : ndarray of shape (M,), int64
        The crossing road at each intersection.
    node_other_s : ndarray of shape (M,), float64
        Arc length of the intersection on the crossing road.
    minor : bool
        A residential street inside one block: it ends at T-junctions on the roads around the block
        (its first and last nodes), where its traffic must turn.
    """

    points: np.ndarray
    tangents: np.ndarray
    width: float
    vertical: bool
    node_s: np.ndarray
    node_id: np.ndarray
    node_road: np.ndarray
    node_other_s: np.ndarray
    minor: bool = False

    @property
    def length(self) -> float:
        return float(len(self.points) - 1)

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre (K, 2) and unit tangent (K, 2) at arc lengths ``s`` (K,), linearly interpolated."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        i = np.minimum(s.astype(np.int64), len(self.points) - 2)
        f = (s - i)[:, None]
        p = self.points[i] * (1 - f) + self.points[i + 1] * f
        t = self.tangents[i] * (1 - f) + self.tangents[i + 1] * f
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        return p, t


@dataclass(frozen=True, eq=False)
class World:
    """The static scene in world coordinates.

    Attributes
    ----------
    shape : (int, int)
        (rows, cols) of the world raster.
    ground : ndarray of shape (rows, cols), uint8
        Ground-plane radiance (fields, roads, shadows, parking lots), before light and sensor.
    roads : list of Road
    buildings : ndarray of shape (B, 4, 2), float64
        Footprint corners (x, y) in world pixels, convex, in order.
    building_height : ndarray of shape (B,), float64
        Height in world pixels.
    building_tone : ndarray of shape (B, 3), float32
        Roof tone, second roof tone (the other half of a gabled roof, or a roof unit), wall tone.
    building_gabled : ndarray of shape (B,), bool
    trees : ndarray of shape (T, 4), float64
        Crown centre x, y, radius (px), height (px).
    tree_tone : ndarray of shape (T,), float32
    parked : ndarray of shape (P, 5), float64
        Parked vehicles: centre x, y, heading (rad, world), length, width (px).
    parked_tone : ndarray of shape (P,), float32
    """

    shape: tuple[int, int]
    ground: np.ndarray
    roads: list[Road]
    buildings: np.ndarray
    building_height: np.ndarray
    building_tone: np.ndarray
    building_gabled: np.ndarray
    trees: np.ndarray
    tree_tone: np.ndarray
    parked: np.ndarray
    parked_tone: np.ndarray


# ----------------------------------------------------------------------------------------------- land use

def _cell_seeds(ix: np.ndarray, iy: np.ndarray, salt: int, cell: float) -> tuple[np.ndarray, np.ndarray]:
    sx = (ix + 0.1 + 0.8 * hash_uniform(ix, iy, salt + 1)) * cell
    sy = (iy + 0.1 + 0.8 * hash_uniform(ix, iy, salt + 2)) * cell
    return sx, sy


def _urbanness(x: np.ndarray, y: np.ndarray, p: SceneParams, salt: int, centre: np.ndarray) -> np.ndarray:
    """A smooth field in about [-1, 1]: above 0 is urban. Denser towards the scene centre."""
    cx, cy = centre
    r = np.hypot((x - cx) / (p.width * 0.9), (y - cy) / (p.height * 0.9))
    gx, gy = x / p.urban_scale_px, y / p.urban_scale_px
    ix, iy = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
    fx, fy = gx - ix, gy - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    v = [[hash_uniform(ix + a, iy + b, salt) for a in (0, 1)] for b in (0, 1)]
    n = (v[0][0] * (1 - fx) + v[0][1] * fx) * (1 - fy) + (v[1][0] * (1 - fx) + v[1][1] * fx) * fy
    bias = (p.urban_fraction - 0.5) * 2.0
    return (n * 2 - 1) * 0.8 + bias + 0.5 - r


def cell_of(x: np.ndarray, y: np.ndarray, p: SceneParams, salt: int,
            centre: np.ndarray) -> tuple[np.ndarray, ...]:
    """Nearest land-use cell of world points: (cell ix, cell iy, type), each an array like ``x``."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    cell = p.field_cell_px
    bx, by = np.floor(x / cell).astype(np.int64), np.floor(y / cell).astype(np.int64)
    if bx.size == 0:
        return bx, by, bx.copy()
    ox, oy = int(bx.min()) - 1, int(by.min()) - 1
    gy, gx = np.mgrid[oy:int(by.max()) + 2, ox:int(bx.max()) + 2]
    seed_x, seed_y = _cell_seeds(gx, gy, salt, cell)
    urban = _urbanness(seed_x, seed_y, p, salt + 7, centre) > 0
    u = hash_uniform(gx, gy, salt + 3)
    rural = np.select([u < 0.45, u < 0.72, u < 0.82], [CROP, GRASS, SOIL], FOREST)
    kinds = np.where(urban, URBAN, rural)
    best = np.full(x.shape, np.inf)
    jx, jy = bx - ox, by - oy
    cjx, cjy = jx.copy(), jy.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            d = (seed_x[jy + dy, jx + dx] - x) ** 2 + (seed_y[jy + dy, jx + dx] - y) ** 2
            closer = d < best
            best = np.where(closer, d, best)
            cjx = np.where(closer, jx + dx, cjx)
            cjy = np.where(closer, jy + dy, cjy)
    return cjx + ox, cjy + oy, kinds[cjy, cjx]


# ----------------------------------------------------------------------------------------------- roads

def _road_line(p: SceneParams, rng: np.random.Generator, base: float, extent: float,
               vertical: bool) -> np.ndarray:
    straight = rng.random() < 0.3
    amp = 0.0 if straight else rng.uniform(0.2, 1.0) * p.road_curve_amplitude_px
    lam = rng.uniform(*p.road_curve_wavelength_px)
    phase = rng.uniform(0, 2 * np.pi)
    tilt = rng.normal(0.0, 0.04)
    u = np.arange(-40.0, extent + 40.0, 0.5)
    v = base + tilt * (u - extent / 2) + amp * np.sin(2 * np.pi * u / lam + phase)
    pts = np.stack([v, u], axis=1) if vertical else np.stack([u, v], axis=1)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, arc[-1], 1.0)
    return np.stack([np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])], axis=1)


def _tangents(points: np.ndarray) -> np.ndarray:
    t = np.gradient(points, axis=0)
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def _crossing(a: np.ndarray, b: np.ndarray) -> tuple[float, float] | None:
    """Arc lengths (on a, on b) where polylines a (vertical) and b (horizontal) cross, if they do."""
    # a is monotonic in y, b in x: a fixed-point iteration converges for gentle curves
    x, y = np.median(a[:, 0]), np.median(b[:, 1])
    order_a, order_b = np.argsort(a[:, 1]), np.argsort(b[:, 0])
    for _ in range(30):
        x = np.interp(y, a[order_a, 1], a[order_a, 0])
        y = np.interp(x, b[order_b, 0], b[order_b, 1])
    sa = np.interp(y, a[order_a, 1], order_a.astype(np.float64))
    sb = np.interp(x, b[order_b, 0], order_b.astype(np.float64))
    if not (0 < sa < len(a) - 1 and 0 < sb < len(b) - 1):
        return None
    return float(sa), float(sb)


def _across(line: np.ndarray, vertical: bool, at: float | np.ndarray) -> np.ndarray:
    """The x of a vertical road (or y of a horizontal one) where its other coordinate is ``at``."""
    along, across = (1, 0) if vertical else (0, 1)
    order = np.argsort(line[:, along])
    return np.interp(at, line[order, along], line[order, across])


def _minor_street(side_a: np.ndarray, side_b: np.ndarray, end_a: np.ndarray, end_b: np.ndarray,
                  vertical: bool, rng: np.random.Generator, clearance: float) -> np.ndarray | None:
    """A straight street midway between two parallel roads (side_a, side_b), from road end_a to end_b.

    Returns its points (N, 2) at 1 px arc spacing, or None when it would come within ``clearance`` of
    the side roads (curved roads can bend into the block) or be too short.
    """
    along_axis = 1 if vertical else 0
    mid_along = (np.median(end_a[:, along_axis]) + np.median(end_b[:, along_axis])) / 2
    xa, xb = _across(side_a, vertical, mid_along), _across(side_b, vertical, mid_along)
    pos = float((xa + xb) / 2 + rng.uniform(-0.1, 0.1) * abs(xb - xa))
    start, stop = float(_across(end_a, not vertical, pos)), float(_across(end_b, not vertical, pos))
    along = np.arange(start, stop, 1.0 if stop > start else -1.0)
    if len(along) < 4 * clearance:
        return None
    along = np.append(along, stop)
    for side in (side_a, side_b):
        gap = np.abs(_across(side, vertical, along[::16]) - pos)
        if gap.min() < clearance:
            return None
    across = np.full(len(along), pos)
    return np.stack([across, along], axis=1) if vertical else np.stack([along, across], axis=1)


def build_roads(p: SceneParams, shape: tuple[int, int], rng: np.random.Generator, salt: int,
                centre: np.ndarray) -> list[Road]:
    """A curved grid of roads covering the world, with residential streets in urban blocks.

    Every crossing is an intersection; a residential street ends at T-junctions on the block's roads.
    """
    rows, cols = shape
    lines: list[tuple[np.ndarray, bool, float, bool]] = []
    for vertical, extent_across, extent_along in ((True, cols, rows), (False, rows, cols)):
        pos = rng.uniform(0.2, 0.8) * p.road_spacing_px
        while pos < extent_across:
            width = float(rng.choice(p.road_widths_px))
            lines.append((_road_line(p, rng, pos, extent_along, vertical), vertical, width, False))
            pos += p.road_spacing_px * (1 + rng.uniform(-p.road_spacing_jitter, p.road_spacing_jitter))
    nodes: list[list[tuple[float, int, int, float]]] = [[] for _ in lines]
    nid = 0
    for i, (a, va, _, _) in enumerate(lines):
        if not va:
            continue
        for j, (b, vb, _, _) in enumerate(lines):
            if vb:
                continue
            hit = _crossing(a, b)
            if hit is None:
                continue
            nodes[i].append((hit[0], nid, j, hit[1]))
            nodes[j].append((hit[1], nid, i, hit[0]))
            nid += 1
    # residential streets: in urban blocks, one each way between the block's roads
    vert = sorted((k for k, ln in enumerate(lines) if ln[1]), key=lambda k: np.median(lines[k][0][:, 0]))
    horz = sorted((k for k, ln in enumerate(lines) if not ln[1]), key=lambda k: np.median(lines[k][0][:, 1]))
    clearance = max(p.road_widths_px) + 2 * p.minor_width_px
    for va, vb in zip(vert, vert[1:], strict=False):
        for ha, hb in zip(horz, horz[1:], strict=False):
            cx = (np.median(lines[va][0][:, 0]) + np.median(lines[vb][0][:, 0])) / 2
            cy = (np.median(lines[ha][0][:, 1]) + np.median(lines[hb][0][:, 1])) / 2
            if not (0 < cx < cols and 0 < cy < rows):
                continue
            if cell_of(np.array([cx]), np.array([cy]), p, salt, centre)[2][0] != URBAN:
                continue
            new = []
            for vertical, sides, ends in ((True, (va, vb), (ha, hb)), (False, (ha, hb), (va, vb))):
                if rng.random() >= p.minor_street_probability:
                    continue
                pts = _minor_street(lines[sides[0]][0], lines[sides[1]][0], lines[ends[0]][0],
                                    lines[ends[1]][0], vertical, rng, clearance)
                if pts is None:
                    continue
                k = len(lines)
                lines.append((pts, vertical, p.minor_width_px, True))
                nodes.append([])
                length = float(len(pts) - 1)
                for end, s_minor in ((ends[0], 0.0), (ends[1], length)):
                    tip = pts[0] if s_minor == 0.0 else pts[-1]
                    s_major = float(np.argmin(np.hypot(*(lines[end][0] - tip).T)))
                    nodes[k].append((s_minor, nid, end, s_major))
                    nodes[end].append((s_major, nid, k, s_minor))
                    nid += 1
                new.append(k)
            if len(new) == 2:
                hit = _crossing(lines[new[0]][0], lines[new[1]][0])
                if hit is not None:
                    nodes[new[0]].append((hit[0], nid, new[1], hit[1]))
                    nodes[new[1]].append((hit[1], nid, new[0], hit[0]))
                    nid += 1
    roads = []
    for (pts, vertical, width, minor), nd in zip(lines, nodes, strict=True):
        nd.sort()
        arr = np.array(nd, dtype=np.float64).reshape(-1, 4)
        roads.append(Road(pts, _tangents(pts), width, vertical, arr[:, 0], arr[:, 1].astype(np.int64),
                          arr[:, 2].astype(np.int64), arr[:, 3], minor))
    return roads


# ----------------------------------------------------------------------------------------------- objects

def _rect(cx: float, cy: float, length: float, width: float, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    u = np.array([c, s]) * length / 2
    v = np.array([-s, c]) * width / 2
    ctr = np.array([cx, cy])
    return np.array([ctr - u - v, ctr + u - v, ctr + u + v, ctr - u + v])


def _road_mask(roads: list[Road], shape: tuple[int, int], factor: int, extra: float) -> np.ndarray:
    """Low-resolution (1/factor) mask of road surfaces widened by ``extra`` px on each side."""
    rows, cols = shape
    mask = np.zeros((rows // factor + 1, cols // factor + 1), np.uint8)
    for r in roads:
        pts = np.round(r.points[::8] / factor * 16).astype(np.int32)
        thick = max(1, int(np.ceil((r.width + 2 * extra) / factor)))
        cv2.polylines(mask, [pts], False, 1, thickness=thick, lineType=cv2.LINE_8, shift=4)
    return mask


def _sample_in_urban(p: SceneParams, shape: tuple[int, int], rng: np.random.Generator, n: int, salt: int,
                     centre: np.ndarray, kinds: tuple[int, ...]) -> np.ndarray:
    rows, cols = shape
    xy = rng.random((n, 2)) * [cols, rows]
    _, _, kind = cell_of(xy[:, 0], xy[:, 1], p, salt, centre)
    return xy[np.isin(kind, kinds)]


def build_objects(p: SceneParams, shape: tuple[int, int], roads: list[Road], rng: np.random.Generator,
                  salt: int, centre: np.ndarray) -> dict[str, np.ndarray]:
    """Buildings, trees, parking lots and parked vehicles, placed clear of roads and of each other."""
    rows, cols = shape
    mpx = rows * cols / 1e6
    gsd = p.gsd_m
    factor = 4
    occupied = _road_mask(roads, shape, factor, p.road_setback_px)
    # parking lots: paved rectangles beside roads with rows of parked cars
    lots = []
    parked = []
    n_lot = rng.poisson(p.parking_lots_per_urban_mpx * mpx * 1.6)
    for xy in _sample_in_urban(p, shape, rng, n_lot, salt, centre, (URBAN,)):
        w, h = rng.uniform(*p.parking_lot_width_px), rng.uniform(*p.parking_lot_height_px)
        x0, y0 = xy[0] - w / 2, xy[1] - h / 2
        fx0, fy0 = int(x0 // factor), int(y0 // factor)
        fx1, fy1 = int((x0 + w) // factor) + 1, int((y0 + h) // factor) + 1
        if fx0 < 0 or fy0 < 0 or fx1 >= occupied.shape[1] or fy1 >= occupied.shape[0]:
            continue
        if occupied[fy0:fy1, fx0:fx1].any():
            continue
        occupied[fy0:fy1, fx0:fx1] = 1
        lots.append((x0, y0, w, h))
        stall = p.parking_stall_m / gsd
        row_h = p.parking_row_m / gsd
        for ry in np.arange(y0 + row_h / 2 + 1, y0 + h - row_h / 2, row_h):
            for sx in np.arange(x0 + stall / 2 + 1, x0 + w - stall / 2, stall):
                if rng.random() < p.parking_occupancy:
                    length = rng.uniform(*p.car_length_m) / gsd
                    width = rng.uniform(*p.car_width_m) / gsd
                    heading = np.pi / 2 + (np.pi if rng.random() < 0.5 else 0.0) + rng.normal(0, 0.05)
                    parked.append((sx + rng.normal(0, 0.3), ry + rng.normal(0, 0.4), heading, length, width))
    # kerbside parking on urban roads: dense rows, so that blobs merge
    for r in roads:
        starts = rng.uniform(0, r.length, int(r.length / 60))
        ctr, _ = r.at(starts)
        kinds = cell_of(ctr[:, 0], ctr[:, 1], p, salt, centre)[2]
        for s0, kind in zip(starts, kinds, strict=True):
            if kind != URBAN or rng.random() > p.parked_per_km_curb * 60 * gsd / 1000 / 3:
                continue
            side = 1.0 if rng.random() < 0.5 else -1.0
            s = s0
            for _ in range(rng.integers(1, p.kerb_run_max_cars + 1)):
                c, t = r.at(np.array([s]))
                normal = np.array([-t[0, 1], t[0, 0]])
                length = rng.uniform(*p.car_length_m) / gsd
                width = rng.uniform(*p.car_width_m) / gsd
                pos = c[0] + normal * side * (r.width / 2 + width / 2 + 0.8)
                heading = np.arctan2(t[0, 1], t[0, 0]) + (np.pi if side < 0 else 0.0)
                parked.append((pos[0], pos[1], heading, length, width))
                s += length + rng.uniform(0.8, 3.0)
    # buildings: houses in rows facing the urban roads, then larger buildings (and houses) anywhere
    buildings, heights, tones, gabled = [], [], [], []

    def place(poly: np.ndarray, large: bool) -> bool:
        lo = np.floor(poly.min(0) / factor).astype(int) - 1
        hi = np.ceil(poly.max(0) / factor).astype(int) + 1
        if lo.min() < 0 or hi[0] >= occupied.shape[1] or hi[1] >= occupied.shape[0]:
            return False
        if occupied[lo[1]:hi[1], lo[0]:hi[0]].any():
            return False
        occupied[lo[1]:hi[1], lo[0]:hi[0]] = 1
        h = rng.uniform(*(p.large_height_m if large else p.house_height_m)) / gsd
        roof = rng.uniform(95, 225) if large else rng.uniform(70, 190)
        second = roof * rng.uniform(0.7, 0.88) if not large else rng.uniform(60, 240)
        wall = roof * rng.uniform(0.45, 0.7)
        buildings.append(poly)
        heights.append(h)
        tones.append((roof, second, wall))
        gabled.append(not large)
        return True

    yards, yard_shade, driveways = [], [], []

    lo_side, hi_side = p.house_side_m[0] / gsd, p.house_side_m[1] / gsd
    for r in roads:
        for side in (1.0, -1.0):
            n = int(r.length / (lo_side + 9)) + 2
            along, depth = rng.uniform(lo_side, hi_side, n), rng.uniform(lo_side, hi_side, n)
            s = rng.uniform(0, 30) + np.concatenate([[0.0], np.cumsum(along + rng.uniform(9, 20, n))[:-1]])
            keep = s + along < r.length
            s, along, depth = s[keep], along[keep], depth[keep]
            c, t = r.at(s + along / 2)
            normal = np.stack([-t[:, 1], t[:, 0]], axis=1) * side
            offset = r.width / 2 + p.road_setback_px + 10 + depth / 2 + rng.uniform(0, 6, len(s))
            ctr = c + normal * offset[:, None]
            urban = cell_of(ctr[:, 0], ctr[:, 1], p, salt, centre)[2] == URBAN
            take = urban & (rng.random(len(s)) < p.frontage_fraction)
            angle = np.arctan2(t[:, 1], t[:, 0]) + rng.normal(0, 0.03, len(s))
            for k in np.flatnonzero(take):
                if not place(_rect(ctr[k, 0], ctr[k, 1], along[k], depth[k], angle[k]), False):
                    continue
                # the plot (a lawn a little lighter or darker than its surroundings) and a driveway
                yards.append(_rect(ctr[k, 0], ctr[k, 1], along[k] + 8, depth[k] + 14, angle[k]))
                yard_shade.append(rng.uniform(0.8, 1.15))
                side_step = np.array([t[k, 0], t[k, 1]]) * (along[k] / 2 - 2.5) * rng.choice([-1.0, 1.0])
                front = ctr[k] - normal[k] * depth[k] / 2 + side_step
                kerb = c[k] + normal[k] * (r.width / 2 - 1) + side_step
                driveways.append((front, kerb))
    n_b = rng.poisson(p.buildings_per_urban_mpx * mpx * 1.6)
    for xy in _sample_in_urban(p, shape, rng, n_b, salt, centre, (URBAN,)):
        large = rng.random() < p.large_fraction
        a, b = rng.uniform(*(p.large_side_m if large else p.house_side_m), 2) / gsd
        angle = rng.normal(0.0, 0.05) + (np.pi / 2 if rng.random() < 0.5 else 0.0)
        place(_rect(xy[0], xy[1], a, b, angle), large)
    # trees: forest cells densely, urban cells sparsely, never on roads
    trees, tree_tone = [], []
    for density, kinds in ((p.trees_per_forest_mpx, (FOREST,)), (p.trees_per_urban_mpx, (URBAN,))):
        n_t = rng.poisson(density * mpx)
        pts = rng.random((n_t, 2)) * [cols, rows]
        _, _, kind = cell_of(pts[:, 0], pts[:, 1], p, salt, centre)
        pts = pts[np.isin(kind, kinds)]
        fx = np.clip((pts[:, 0] // factor).astype(int), 0, occupied.shape[1] - 1)
        fy = np.clip((pts[:, 1] // factor).astype(int), 0, occupied.shape[0] - 1)
        pts = pts[occupied[fy, fx] == 0]
        radius = rng.uniform(*p.tree_radius_m, len(pts)) / gsd
        height = rng.uniform(*p.tree_height_m, len(pts)) / gsd
        trees.append(np.column_stack([pts, radius, height]))
        tree_tone.append(rng.uniform(45, 85, len(pts)))
    return {
        "lots": np.array(lots, dtype=np.float64).reshape(-1, 4),
        "yards": np.array(yards, dtype=np.float64).reshape(-1, 4, 2),
        "yard_shade": np.array(yard_shade, dtype=np.float64),
        "driveways": np.array(driveways, dtype=np.float64).reshape(-1, 2, 2),
        "parked": np.array(parked, dtype=np.float64).reshape(-1, 5),
        "buildings": np.array(buildings, dtype=np.float64).reshape(-1, 4, 2),
        "building_height": np.array(heights, dtype=np.float64),
        "building_tone": np.array(tones, dtype=np.float32).reshape(-1, 3),
        "building_gabled": np.array(gabled, dtype=bool),
        "trees": np.concatenate(trees).reshape(-1, 4),
        "tree_tone": np.concatenate(tree_tone).astype(np.float32),
    }


# ----------------------------------------------------------------------------------------------- ground

def shadow_offset(p: SceneParams) -> np.ndarray:
    """Ground displacement (x, y) of the shadow of a point one world pixel high."""
    az = np.deg2rad(p.sun_azimuth_deg)
    length = 1.0 / np.tan(np.deg2rad(p.sun_elevation_deg))
    # azimuth clockwise from north (up = -y); shadows fall away from the sun
    return -length * np.array([np.sin(az), -np.cos(az)])


def _cell_labels(p: SceneParams, y0: int, rows: int, cols: int, salt: int,
                 centre: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Voronoi cell of every pixel of the rows y0..y0+rows, block by block of the cell lattice.

    Returns (label (rows, cols) int64 indexing the lattice arrays, lattice dict of flat arrays: kind,
    u1, u2, u3). Within a lattice block the 9 candidate seeds are fixed, and a squared distance is a
    row vector plus a column vector, so no per-pixel gather is needed.
    """
    cell = p.field_cell_px
    by0, by1 = int(np.floor(y0 / cell)) - 1, int(np.floor((y0 + rows - 1) / cell)) + 2
    bx0, bx1 = -1, int(np.floor((cols - 1) / cell)) + 2
    gy, gx = np.mgrid[by0:by1, bx0:bx1]
    seed_x, seed_y = _cell_seeds(gx, gy, salt, cell)
    urban = _urbanness(seed_x, seed_y, p, salt + 7, centre) > 0
    u = hash_uniform(gx, gy, salt + 3)
    rural = np.select([u < 0.45, u < 0.72, u < 0.82], [CROP, GRASS, SOIL], FOREST)
    lattice = {
        "kind": np.where(urban, URBAN, rural).reshape(-1),
        "u1": hash_uniform(gx, gy, salt + 11).astype(np.float32).reshape(-1),
        "u2": hash_uniform(gx, gy, salt + 12).astype(np.float32).reshape(-1),
        "u3": hash_uniform(gx, gy, salt + 13).astype(np.float32).reshape(-1),
    }
    n_x = bx1 - bx0
    label = np.empty((rows, cols), np.int64)
    for by in range(by0 + 1, by1 - 1):
        ya, yb = max(y0, int(np.ceil(by * cell - 0.5))), min(y0 + rows, int(np.ceil((by + 1) * cell - 0.5)))
        if ya >= yb:
            continue
        yv = np.arange(ya, yb) + 0.5
        for bx in range(bx0 + 1, bx1 - 1):
            xa, xb = max(0, int(np.ceil(bx * cell - 0.5))), min(cols, int(np.ceil((bx + 1) * cell - 0.5)))
            if xa >= xb:
                continue
            xv = np.arange(xa, xb) + 0.5
            best = None
            best_label = None
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    j, i = by + dy - by0, bx + dx - bx0
                    d = (yv[:, None] - seed_y[j, i]) ** 2 + (xv[None, :] - seed_x[j, i]) ** 2
                    if best is None:
                        best, best_label = d, np.full(d.shape, j * n_x + i, np.int64)
                    else:
                        closer = d < best
                        best = np.where(closer, d, best)
                        best_label[closer] = j * n_x + i
            label[ya - y0:yb - y0, xa:xb] = best_label
    return label, lattice


def _ground_rows(p: SceneParams, y0: int, rows: int, cols: int, salt: int, centre: np.ndarray,
                 roads: list[Road], objects: dict[str, np.ndarray]) -> np.ndarray:
    label, lattice = _cell_labels(p, y0, rows, cols, salt, centre)
    kind = lattice["kind"][label]
    u1, u2, u3 = (lattice[k][label] for k in ("u1", "u2", "u3"))
    tone_lo = np.array([95, 80, 125, 55, 105], np.float32)[kind]
    tone_hi = np.array([165, 125, 175, 75, 150], np.float32)[kind]
    img = tone_lo + (tone_hi - tone_lo) * u1
    # crop rows: a stripe pattern of random orientation and period per field
    theta = lattice["u2"] * np.pi
    period = 5.0 + 7.0 * lattice["u3"]
    kx = (2 * np.pi * np.cos(theta) / period).astype(np.float32)[label]
    ky = (2 * np.pi * np.sin(theta) / period).astype(np.float32)[label]
    xv = np.arange(cols, dtype=np.float32) + 0.5
    yv = (np.arange(y0, y0 + rows, dtype=np.float32) + 0.5)[:, None]
    phase = kx * xv
    phase += ky * yv
    np.sin(phase, out=phase)
    img += np.where(kind == CROP, 9.0 + 8.0 * u3, 0.0).astype(np.float32) * phase
    del phase, kx, ky, u1, u2
    # texture: multi-octave value noise, stronger on grass, soil and urban lots
    amp = np.array([6, 12, 10, 10, 12], np.float32)[kind]
    tex = np.zeros((rows, cols), np.float32)
    for k, (period_px, w) in enumerate(((2.0, 0.35), (4.0, 0.5), (9.0, 0.6), (23.0, 0.6), (70.0, 0.8),
                                        (260.0, 1.0))):
        tex += w * value_noise(y0, rows, cols, period_px, salt + 100 + k)
    img += amp * tex
    # per-pixel grain; only the rows of a fixed strip layout are kept, so a strip's own seed is enough
    grain_rng = np.random.default_rng(np.random.SeedSequence([salt, 200, y0]))
    img += grain_rng.uniform(-3.0, 3.0, (rows, cols)).astype(np.float32)
    # field edges: a thin darker hedge or track where the nearest cell changes
    edge = np.zeros((rows, cols), bool)
    edge[:, 1:] |= label[:, 1:] != label[:, :-1]
    edge[1:, :] |= label[1:, :] != label[:-1, :]
    img[edge & (kind != URBAN)] *= 0.8
    # paved surfaces
    shift, mult = 4, 16.0
    off = np.array([0.0, y0])

    def pts(a: np.ndarray) -> np.ndarray:
        return np.round((a - off) * mult).astype(np.int32)

    if len(objects["yards"]):
        lawn = np.ones((rows, cols), np.float32)
        for yard, factor in zip(objects["yards"], objects["yard_shade"], strict=True):
            cv2.fillConvexPoly(lawn, pts(yard), float(factor), cv2.LINE_8, shift)
        img *= lawn
        del lawn
    if len(objects["driveways"]):
        cv2.polylines(img, [pts(d) for d in objects["driveways"]], False, 168.0, 4, cv2.LINE_8, shift)

    for x0, ly0, w, h in objects["lots"]:
        if ly0 + h < y0 - 4 or ly0 > y0 + rows + 4:
            continue
        corners = np.array([[x0, ly0], [x0 + w, ly0], [x0 + w, ly0 + h], [x0, ly0 + h]])
        cv2.fillConvexPoly(img, pts(corners), 98.0, cv2.LINE_8, shift)
        for sx in np.arange(x0 + 1, x0 + w, 2.7 / p.gsd_m):
            for ry in np.arange(ly0 + 1, ly0 + h, 5.5 / p.gsd_m):
                seg = np.array([[sx, ry], [sx, ry + 3.5]])
                cv2.polylines(img, [pts(seg)], False, 170.0, 1, cv2.LINE_8, shift)
    road_tex = value_noise(y0, rows, cols, 6.0, salt + 300) * 4.0
    # kerbs first, then every road surface, so that no kerb crosses a junction
    for layer in ("kerb", "asphalt"):
        for k, r in enumerate(roads):
            inside = (r.points[:, 1] > y0 - 40) & (r.points[:, 1] < y0 + rows + 40)
            if not inside.any():
                continue
            idx = np.flatnonzero(inside)
            seg = [pts(r.points[idx[0]:idx[-1] + 1:2])]
            if layer == "kerb":
                cv2.polylines(img, seg, False, 128.0, int(round(r.width + 3)), cv2.LINE_8, shift)
            else:
                asphalt = 78.0 + 18.0 * float(hash_uniform(np.array(k), np.array(0), salt + 400))
                cv2.polylines(img, seg, False, asphalt, int(round(r.width)), cv2.LINE_8, shift)
    for r in roads:
        if r.width < 16:
            continue
        s = np.arange(0.0, r.length - 8, 18.0)
        s = s[(r.points[s.astype(int), 1] > y0 - 20) & (r.points[s.astype(int), 1] < y0 + rows + 20)]
        near_node = np.min(np.abs(s[:, None] - r.node_s[None, :]), axis=1, initial=1e9) < 14
        s = s[~near_node]
        a, _ = r.at(s)
        b, _ = r.at(s + 7.0)
        dashes = [pts(np.stack([u, v])) for u, v in zip(a, b, strict=False)]
        if dashes:
            cv2.polylines(img, dashes, False, 185.0, 1, cv2.LINE_8, shift)
    img += road_tex * 0.5
    # shadows of buildings and trees, soft-edged
    shade = np.ones((rows, cols), np.float32)
    sun = shadow_offset(p)
    for poly, h in zip(objects["buildings"], objects["building_height"], strict=False):
        tip = poly + sun * h
        allp = np.concatenate([poly, tip])
        if allp[:, 1].max() < y0 - 4 or allp[:, 1].min() > y0 + rows + 4:
            continue
        hull = cv2.convexHull(pts(allp).reshape(-1, 1, 2))
        cv2.fillConvexPoly(shade, hull, p.shadow_factor, cv2.LINE_8, shift)
    trees = objects["trees"]
    sel = (trees[:, 1] + trees[:, 3] * sun[1] + trees[:, 2] > y0 - 30) & (
        trees[:, 1] + trees[:, 3] * sun[1] - trees[:, 2] < y0 + rows + 30)
    for x, y, rad, h in trees[sel]:
        c = pts(np.array([x, y]) + sun * h * 0.8)
        radius = int(rad * 1.05 * mult)
        cv2.circle(shade, (int(c[0]), int(c[1])), radius, p.shadow_factor, -1, cv2.LINE_8, shift)
    shade = cv2.GaussianBlur(shade, (0, 0), 0.8)
    img *= shade
    return img


def render_ground(p: SceneParams, shape: tuple[int, int], salt: int, centre: np.ndarray, roads: list[Road],
                  objects: dict[str, np.ndarray]) -> np.ndarray:
    """The ground raster (rows, cols) uint8, built strip by strip (strip-invariant)."""
    rows, cols = shape
    out = np.empty((rows, cols), np.uint8)
    sun = shadow_offset(p)
    b = objects["buildings"]
    tips = b + sun * objects["building_height"][:, None, None]
    b_lo = np.minimum(b[:, :, 1].min(1, initial=np.inf), tips[:, :, 1].min(1, initial=np.inf))
    b_hi = np.maximum(b[:, :, 1].max(1, initial=-np.inf), tips[:, :, 1].max(1, initial=-np.inf))
    lots = objects["lots"]
    yards, drives = objects["yards"], objects["driveways"]
    y_lo, y_hi = yards[:, :, 1].min(1, initial=np.inf), yards[:, :, 1].max(1, initial=-np.inf)
    d_lo, d_hi = drives[:, :, 1].min(1, initial=np.inf), drives[:, :, 1].max(1, initial=-np.inf)
    for y0 in range(0, rows, _STRIP_ROWS):
        n = min(_STRIP_ROWS, rows - y0)
        top = max(0, y0 - _PAD)
        bottom = min(rows, y0 + n + _PAD)
        sel_b = (b_hi > top - 8) & (b_lo < bottom + 8)
        sel_l = (lots[:, 1] + lots[:, 3] > top - 8) & (lots[:, 1] < bottom + 8)
        sel_y = (y_hi > top - 8) & (y_lo < bottom + 8)
        sel_d = (d_hi > top - 8) & (d_lo < bottom + 8)
        subset = dict(objects, buildings=b[sel_b], building_height=objects["building_height"][sel_b],
                      lots=lots[sel_l], yards=yards[sel_y], yard_shade=objects["yard_shade"][sel_y],
                      driveways=drives[sel_d])
        strip = _ground_rows(p, top, bottom - top, cols, salt, centre, roads, subset)
        out[y0:y0 + n] = np.clip(np.rint(strip[y0 - top:y0 - top + n]), 0, 255).astype(np.uint8)
    return out


def build_world(p: SceneParams, shape: tuple[int, int], seed: int, centre: np.ndarray) -> World:
    """The whole static world of a scene of parameters ``p`` on a raster of ``shape`` (rows, cols)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    salt = int(np.random.SeedSequence([seed, 2]).generate_state(1)[0])
    roads = build_roads(p, shape, rng, salt, centre)
    objects = build_objects(p, shape, roads, rng, salt, centre)
    ground = render_ground(p, shape, salt, centre, roads, objects)
    return World(
        shape=shape, ground=ground, roads=roads, buildings=objects["buildings"],
        building_height=objects["building_height"], building_tone=objects["building_tone"],
        building_gabled=objects["building_gabled"], trees=objects["trees"], tree_tone=objects["tree_tone"],
        parked=objects["parked"], parked_tone=_parked_tones(p, len(objects["parked"]), rng),
    )


def vehicle_tones(p: SceneParams, n: int, rng: np.random.Generator) -> np.ndarray:
    """Body grey levels of ``n`` vehicles: dark, bright or mid-grey (the hard, low-contrast ones)."""
    u = rng.random(n)
    dark = rng.uniform(18, 55, n)
    bright = rng.uniform(165, 245, n)
    mid = rng.uniform(110, 150, n)
    return np.where(u < p.dark_fraction, dark, np.where(u < p.dark_fraction + p.bright_fraction, bright, mid))


def _parked_tones(p: SceneParams, n: int, rng: np.random.Generator) -> np.ndarray:
    return vehicle_tones(p, n, rng).astype(np.float32)
