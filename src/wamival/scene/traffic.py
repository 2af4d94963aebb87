"""Traffic on the road network: car following, traffic lights, turns, random stops, parked vehicles.

Every moving vehicle drives in the right-hand lane of one road, at arc length ``s`` in direction
``dir`` (+1 = increasing arc length). Per frame (dt = 1 frame) it accelerates towards its desired speed,
keeps a time headway to its leader, brakes for red lights (every intersection has a two-phase signal)
and slows for turns; a vehicle that turns at an intersection continues on the crossing road. A vehicle
leaving the world is replaced by a new one (a new id) entering at the end of a through road. A
residential street ends at T-junctions: its traffic turns there, and traffic turning into it goes
into it. Speeds are px/frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wamival.scene.params import SceneParams
from wamival.scene.world import World, vehicle_tones

__all__ = ["simulate", "Traffic", "VehicleStates"]


@dataclass(frozen=True, eq=False)
class VehicleStates:
    """The vehicles of one frame in world coordinates.

    Attributes
    ----------
    ids : ndarray of shape (K,), int64
    xy : ndarray of shape (K, 2), float64
        Centre (x, y) in world pixels.
    prev_xy : ndarray of shape (K, 2), float64
        Centre one frame earlier (the same as ``xy`` for parked vehicles).
    heading : ndarray of shape (K,), float64
        Direction of the vehicle's front in world coordinates, radians (atan2(dy, dx)).
    length, width : ndarray of shape (K,), float64
        Footprint in world pixels.
    tone : ndarray of shape (K,), float32
        Body grey level.
    """

    ids: np.ndarray
    xy: np.ndarray
    prev_xy: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    width: np.ndarray
    tone: np.ndarray


class Traffic:
    """The moving vehicles of a scene, advanced one frame per :meth:`step` (state lives here)."""

    def __init__(self, p: SceneParams, world: World, rng: np.random.Generator, first_id: int) -> None:
        self.p = p
        self.world = world
        self.rng = rng
        self.roads = world.roads
        self.lengths = np.array([r.length for r in self.roads])
        self.through = np.array([k for k, r in enumerate(self.roads) if not r.minor], dtype=np.int64)
        self.t = 0
        self.next_id = first_id
        n_nodes = 1 + max((int(r.node_id.max()) for r in self.roads if len(r.node_id)), default=0)
        self.cycle = rng.integers(p.signal_cycle_frames[0], p.signal_cycle_frames[1] + 1, n_nodes)
        self.offset = rng.integers(0, 1 << 20, n_nodes)
        lane_px = 1000.0 / p.gsd_m
        road, s, direction = [], [], []
        for k, r in enumerate(self.roads):
            for d in (1, -1):
                density = p.moving_per_km_lane * (p.minor_traffic_factor if r.minor else 1.0)
                n = rng.poisson(density * r.length / lane_px)
                pos = np.sort(rng.uniform(0, r.length, n))
                keep = np.concatenate([[True], np.diff(pos) > 14.0]) if n else np.zeros(0, bool)
                pos = pos[keep]
                road += [k] * len(pos)
                s += list(pos)
                direction += [d] * len(pos)
        n = len(road)
        self.road = np.array(road, dtype=np.int64)
        self.s = np.array(s, dtype=np.float64)
        self.dir = np.array(direction, dtype=np.float64)
        self.ids = np.arange(first_id, first_id + n, dtype=np.int64)
        self.next_id = first_id + n
        self.v_des, self.length, self.width, self.tone = self._new_vehicles(n)
        self.v = self.v_des * rng.uniform(0.3, 1.0, n)
        self.turn_next = rng.random(n) < p.turn_probability
        self.pause = np.zeros(n, dtype=np.int64)
        self.xy = self._positions()

    def _new_vehicles(self, n: int) -> tuple[np.ndarray, ...]:
        p, rng = self.p, self.rng
        slow = rng.random(n) < p.slow_fraction
        v_des = np.where(slow, rng.uniform(*p.slow_speed_px, n), rng.uniform(*p.desired_speed_px, n))
        truck = rng.random(n) < p.truck_fraction
        length = np.where(truck, rng.uniform(*p.truck_length_m, n), rng.uniform(*p.car_length_m, n)) / p.gsd_m
        width = np.where(truck, rng.uniform(*p.truck_width_m, n), rng.uniform(*p.car_width_m, n)) / p.gsd_m
        tone = vehicle_tones(p, n, rng)
        return v_des, length, width, tone.astype(np.float32)

    def _positions(self) -> np.ndarray:
        xy = np.empty((len(self.s), 2))
        self.heading = np.empty(len(self.s))
        for k, r in enumerate(self.roads):
            on = np.flatnonzero(self.road == k)
            if on.size == 0:
                continue
            c, t = r.at(self.s[on])
            h = t * self.dir[on, None]
            lane = r.width / 4.0
            xy[on] = c + lane * np.stack([-h[:, 1], h[:, 0]], axis=1)
            self.heading[on] = np.arctan2(h[:, 1], h[:, 0])
        return xy

    def _green_vertical(self, node: np.ndarray) -> np.ndarray:
        phase = (self.t + self.offset[node]) % self.cycle[node]
        return phase < self.cycle[node] // 2

    def step(self) -> None:
        """Advance every vehicle by one frame."""
        p, rng = self.p, self.rng
        n = len(self.s)
        dist_node = np.full(n, np.inf)
        node_id = np.zeros(n, np.int64)
        cross_road = np.zeros(n, np.int64)
        cross_s = np.zeros(n)
        cross_width = np.zeros(n)
        dead_end = np.zeros(n, bool)
        vertical = np.zeros(n, bool)
        for k, r in enumerate(self.roads):
            on = np.flatnonzero(self.road == k)
            vertical[on] = r.vertical
            m = len(r.node_s)
            if on.size == 0 or m == 0:
                continue
            s, d = self.s[on], self.dir[on]
            ahead = np.searchsorted(r.node_s, s, side="right")
            behind = np.searchsorted(r.node_s, s, side="left") - 1
            idx = np.where(d > 0, ahead, behind)
            ok = (idx >= 0) & (idx < m)
            idx_c = np.clip(idx, 0, m - 1)
            dist = np.where(ok, (r.node_s[idx_c] - s) * d, np.inf)
            dist_node[on] = dist
            if r.minor:
                dead_end[on] = ok & (((d > 0) & (idx_c == m - 1)) | ((d < 0) & (idx_c == 0)))
            node_id[on] = r.node_id[idx_c]
            cross_road[on] = r.node_road[idx_c]
            cross_s[on] = r.node_other_s[idx_c]
            cross_width[on] = [self.roads[j].width for j in r.node_road[idx_c]]
        has_node = np.isfinite(dist_node)
        red = has_node & (self._green_vertical(node_id) != vertical)
        stop_dist = dist_node - cross_width / 2 - 3.0
        obey = red & (stop_dist >= 0) & (stop_dist + 2.0 >= self.v ** 2 / (2 * p.brake_px))
        # leaders in the same lane
        lane = self.road * 2 + (self.dir > 0)
        prog = self.s * self.dir
        order = np.lexsort((prog, lane))
        gap = np.full(n, np.inf)
        same = lane[order[1:]] == lane[order[:-1]]
        fol, lead = order[:-1][same], order[1:][same]
        gap[fol] = prog[lead] - prog[fol] - (self.length[lead] + self.length[fol]) / 2
        target = self.v_des.copy()
        target = np.minimum(target, np.maximum(0.0, gap - p.min_gap_px) / p.headway_frames)
        stop_gap = np.where(obey, stop_dist, np.inf)
        target = np.minimum(target, 0.8 * np.sqrt(2 * p.brake_px * np.maximum(stop_gap, 0.0)))
        self.turn_next |= dead_end
        turning_soon = self.turn_next & (dist_node < 60.0)
        target = np.where(turning_soon, np.minimum(target, p.turn_speed_px), target)
        start_pause = (self.pause == 0) & (rng.random(n) < p.random_stop_probability)
        self.pause[start_pause] = rng.integers(*p.random_stop_frames, start_pause.sum())
        target = np.where(self.pause > 0, 0.0, target)
        self.pause = np.maximum(self.pause - 1, 0)
        v = np.clip(target, self.v - p.brake_px, self.v + p.accel_px)
        v = np.minimum(v, np.maximum(0.0, gap - p.min_gap_px))
        v = np.minimum(v, np.maximum(0.0, stop_gap))
        v = np.clip(v, 0.0, p.max_speed_px)
        self.v = v
        passed = has_node & (v > dist_node)
        turn = passed & self.turn_next
        go_on = passed & ~self.turn_next
        self.s = self.s + self.dir * v
        if turn.any():
            over = v[turn] - dist_node[turn]
            new_dir = np.where(rng.random(turn.sum()) < 0.5, 1.0, -1.0)
            entered = cross_road[turn]
            into_start = cross_s[turn] < 0.5
            into_end = cross_s[turn] > self.lengths[entered] - 0.5
            new_dir = np.where(into_start, 1.0, np.where(into_end, -1.0, new_dir))
            self.road[turn] = cross_road[turn]
            self.dir[turn] = new_dir
            self.s[turn] = cross_s[turn] + new_dir * over
        redraw = turn | go_on
        self.turn_next[redraw] = rng.random(redraw.sum()) < p.turn_probability
        length = self.lengths[self.road]
        out = (self.s < 0) | (self.s > length)
        if out.any():
            self._respawn(np.flatnonzero(out))
        prev = self.xy
        self.xy = self._positions()
        self.prev_xy = prev
        if out.any():
            back = np.stack([np.cos(self.heading[out]), np.sin(self.heading[out])], axis=1)
            self.prev_xy[out] = self.xy[out] - back * self.v[out, None]
        self.t += 1

    def _respawn(self, which: np.ndarray) -> None:
        rng = self.rng
        k = len(which)
        self.road[which] = rng.choice(self.through, k)
        self.dir[which] = np.where(rng.random(k) < 0.5, 1.0, -1.0)
        ends = self.lengths[self.road[which]]
        self.s[which] = np.where(self.dir[which] > 0, 0.0, ends)
        self.ids[which] = np.arange(self.next_id, self.next_id + k)
        self.next_id += k
        v_des, length, width, tone = self._new_vehicles(k)
        self.v_des[which], self.length[which] = v_des, length
        self.width[which], self.tone[which] = width, tone
        self.v[which] = v_des * 0.7
        self.pause[which] = 0

    def states(self) -> VehicleStates:
        """The current moving vehicles (copies)."""
        return VehicleStates(self.ids.copy(), self.xy.copy(), self.prev_xy.copy(), self.heading.copy(),
                             self.length.copy(), self.width.copy(), self.tone.copy())


def simulate(p: SceneParams, world: World, n_frames: int, seed: int) -> list[VehicleStates]:
    """The vehicles of frames 1..n (moving ones, then the parked ones of ``world``), after a warm-up."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
    parked = world.parked
    n_parked = len(parked)
    traffic = Traffic(p, world, rng, first_id=1 + n_parked)
    for _ in range(p.warmup_frames):
        traffic.step()
    parked_ids = np.arange(1, 1 + n_parked, dtype=np.int64)
    out = []
    for _ in range(n_frames):
        traffic.step()
        moving = traffic.states()
        out.append(VehicleStates(
            ids=np.concatenate([parked_ids, moving.ids]),
            xy=np.concatenate([parked[:, :2], moving.xy]),
            prev_xy=np.concatenate([parked[:, :2], moving.prev_xy]),
            heading=np.concatenate([parked[:, 2], moving.heading]),
            length=np.concatenate([parked[:, 3], moving.length]),
            width=np.concatenate([parked[:, 4], moving.width]),
            tone=np.concatenate([world.parked_tone, moving.tone]).astype(np.float32),
        ))
    return out
