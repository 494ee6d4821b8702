"""Moving traffic around a driven route: vehicles on the lane graph and pedestrians on the sidewalks.

``simulate_traffic(town, ego, params, seed_seq, times)`` -> one :class:`~bevbench.towns.actors.ActorFrame`
per requested time. Everything is simulated at ``params.tick_s`` in world time from ``-warmup_s`` (the ego
waits at its start) and vectorised over actors per tick; a frame between two ticks interpolates them.

Vehicles (this module) drive the lane polylines of :func:`~bevbench.towns.lane_graph.driving_graph` in both
directions, each at its own desired speed (``speed_mps`` range) under the Intelligent Driver Model
(acceleration ``a (1 - (v/v0)^4 - (s*/gap)^2)``, ``s* = s0 + v T + v dv / (2 sqrt(a b))``), the gap being the
nearest of: the vehicle ahead on the same edge (or the rearmost one on the next two planned edges), the stop
line of a junction not yet granted, and obstacles on its path ahead (the ego's pose, occupied pedestrian
crossings). The step is also clamped so a bumper never passes the gap. A vehicle near a junction asks to
enter; it is granted (in id order, one at a time) when no vehicle occupies or holds a conflicting connector,
the exit lane has room and the ego is neither in the junction's area nor due there within
``junction_clear_s`` (unless the ego follows this vehicle in its lane). Successors are drawn at random
(seeded) among edges inside the corridor (``corridor_m`` around the route); a vehicle leaving it is replaced by
one spawned at least ``respawn_min_m`` from the ego. Parked vehicles are passed with a sideways shift of the
lane (:func:`~bevbench.towns.lane_graph.parked_offsets`); the ones that cannot be passed are hidden. The ego
does not react to traffic (its drive is fixed), so as a last resort an actor whose footprint would touch
the ego's is removed (counted in ``stats["removed_near_ego"]``).

Pedestrians: :mod:`bevbench.towns.walkers`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bevbench.towns.actors import VEHICLE, ActorFrame
from bevbench.towns.ego_track import EGO_LENGTH, EGO_WIDTH, EgoLanes, EgoTrack, box_corners, boxes_overlap
from bevbench.towns.lane_graph import DrivingGraph, corridor_mask, driving_graph, parked_offsets

__all__ = ["EGO_LENGTH", "EGO_WIDTH", "EgoLanes", "EgoTrack", "TrafficParams", "Vehicles", "box_corners", "boxes_overlap",
           "interpolate", "parked_footprints", "simulate_traffic", "traffic_graph"]
ESCORT_S = 25.0  # a vehicle is an escort when the ego passes its place within this many seconds

#: body colours of moving vehicles (RGB): whites, greys, black, and a few paints
CAR_COLOURS = np.array([(235, 235, 232), (200, 202, 205), (150, 152, 156), (90, 92, 96), (28, 29, 32), (150, 20, 24),
                        (25, 50, 120), (30, 95, 60), (200, 160, 40), (110, 70, 40), (60, 130, 170), (180, 90, 30)], np.uint8)


@dataclass(frozen=True)
class TrafficParams:
    """Traffic density and behaviour (``from_config`` reads ``generate.vehicles_per_km``,
    ``generate.pedestrians_per_km`` and ``generate.tick_s``)."""

    vehicles_per_km: float = 0.0  # per km of driving lane (junction connectors excluded) in the corridor
    pedestrians_per_km: float = 0.0  # per km of sidewalk in the corridor
    tick_s: float = 0.1
    speed_mps: tuple[float, float] = (6.0, 9.0)  # desired speeds, uniform per vehicle
    lat_accel_mps2: float = 1.8  # desired speed at most sqrt(lat_accel / curvature) on the lane within 12 m ahead
    accel_mps2: float = 1.5  # IDM a
    brake_mps2: float = 2.5  # IDM comfortable braking b
    max_brake_mps2: float = 8.0
    min_gap_m: float = 2.0  # IDM s0, bumper to bumper
    headway_s: float = 1.2  # IDM T
    length_m: tuple[float, float] = (3.7, 5.2)
    width_m: tuple[float, float] = (1.7, 2.1)
    height_m: tuple[float, float] = (1.4, 1.9)
    walk_speed_mps: tuple[float, float] = (1.0, 1.6)
    walker_height_m: tuple[float, float] = (1.5, 1.9)
    walker_size_m: float = 0.5
    cross_prob: float = 0.35  # chance a pedestrian reaching a crossing takes it (when it is clear)
    corridor_m: float = 150.0
    warmup_s: float = 20.0
    junction_clear_s: float = 7.0
    spawn_clear_m: float = 12.0  # no actor spawned this close to the ego's pose or its next 3 s of path
    respawn_min_m: float = 60.0

    @classmethod
    def from_config(cls, gen) -> "TrafficParams":
        """From a :class:`bevbench.config.GenerateConfig`."""
        return cls(vehicles_per_km=float(gen.vehicles_per_km), pedestrians_per_km=float(gen.pedestrians_per_km), tick_s=float(gen.tick_s))

    @property
    def enabled(self) -> bool:
        return self.vehicles_per_km > 0 or self.pedestrians_per_km > 0


def curve_speed(lines, lat_accel: float, preview_m: float) -> np.ndarray:
    """[P] speed limit at each polyline sample: ``sqrt(lat_accel / curvature)`` for the sharpest curvature
    within ``preview_m`` ahead on the same polyline (curvature from the tangents' turn per metre)."""
    out = np.full(len(lines.xy), np.inf)
    k = max(1, int(round(preview_m / 0.5)))
    for e in range(len(lines)):
        a, b = lines.start[e], lines.start[e] + lines.count[e]
        t = lines.tangent[a:b]
        turn = np.abs(np.arctan2(t[1:, 0] * t[:-1, 1] - t[1:, 1] * t[:-1, 0], (t[1:] * t[:-1]).sum(1))) / 0.5  # [S-1] 1/m
        kap = np.append(turn, turn[-1:] if len(turn) else [0.0])
        ahead = np.array([kap[i : i + k + 1].max() for i in range(len(kap))])
        out[a:b] = np.sqrt(lat_accel / np.maximum(ahead, 1e-6))
    return out


# ----------------------------------------------------------------------------------------------- vehicles
class Vehicles:
    """Vehicle state (arrays over vehicles) and the per-tick update (module docstring)."""

    FIELDS = ("id", "edge", "nxt", "nxt2", "prev", "s", "v", "v0", "length", "width", "height", "granted")

    def __init__(self, graph: DrivingGraph, params: TrafficParams, rng: np.random.Generator, ego: EgoTrack, t0: float,
                 route_xy: np.ndarray, next_id: int = 0):
        self.g, self.p, self.rng, self.ego = graph, params, rng, ego
        self.lines = graph.lines
        self.next_id = next_id
        self.removed_near_ego = 0
        self._poses = None
        self._escort = None
        self._escort_rows = np.zeros(0)
        self.st = {k: np.zeros(0, np.float64) for k in self.FIELDS}
        self.color = np.zeros((0, 3), np.uint8)
        self.ego_lanes = EgoLanes(self.lines, ego)
        self.vlim = curve_speed(self.lines, params.lat_accel_mps2, 12.0)  # [P] m/s
        road = graph.active & ~graph.connector & (self.lines.length > 16.0)
        self.spawn_edges = np.flatnonzero(road)
        km = self.lane_km = float(self.lines.length[graph.active & ~graph.connector].sum()) / 1000.0
        self.target = int(round(params.vehicles_per_km * km))
        self._spawn(self.target, t0, min_ego_m=params.spawn_clear_m, tries=40)

    # ---------------------------------------------------------------------------- spawn / despawn
    def _choose(self, e: int) -> int:
        if e < 0:
            return -1
        nxt = [int(x) for x in self.g.succ[e] if self.g.active[x]]
        return int(nxt[int(self.rng.integers(len(nxt)))]) if nxt else -1

    def _spawn(self, n: int, t: float, *, min_ego_m: float, tries: int) -> None:
        if n <= 0 or not len(self.spawn_edges):
            return
        w = self.lines.length[self.spawn_edges]
        w = w / w.sum()
        ego_xy = np.stack(self.ego.pose(t + np.linspace(0.0, 3.0, 7))[:2], -1)  # [7,2] the ego's next 3 s
        st = self.st
        for _ in range(n * tries):
            if n <= 0:
                break
            e = int(self.spawn_edges[self.rng.choice(len(w), p=w)])
            L = float(self.lines.length[e])
            s = float(self.rng.uniform(6.0, L - 6.0))
            xy, _ = self.lines.at(np.array([e]), np.array([s]))
            if np.hypot(*(ego_xy - xy).T).min() < min_ego_m:
                continue
            same = st["edge"] == e
            if np.any(np.abs(st["s"][same] - s) < 12.0):
                continue
            nxt = self._choose(e)
            if nxt < 0:
                continue
            p = self.p
            row = {"id": self.next_id, "edge": e, "nxt": nxt, "nxt2": self._choose(nxt), "prev": -1, "s": s, "v": 0.0,
                   "v0": self.rng.uniform(*p.speed_mps), "length": self.rng.uniform(*p.length_m), "width": self.rng.uniform(*p.width_m),
                   "height": self.rng.uniform(*p.height_m), "granted": 0.0}
            row["v"] = 0.5 * row["v0"]
            for k in self.FIELDS:
                st[k] = np.append(st[k], row[k])
            self.color = np.vstack([self.color, CAR_COLOURS[int(self.rng.integers(len(CAR_COLOURS)))]])
            self.next_id += 1
            n -= 1
        self._poses = None

    def _drop(self, keep: np.ndarray) -> None:
        for k in self.FIELDS:
            self.st[k] = self.st[k][keep]
        self.color = self.color[keep]

    # ---------------------------------------------------------------------------- geometry
    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres [N,2] and yaw [N] degrees (cached until the state changes)."""
        if self._poses is None or len(self._poses[0]) != len(self.st["id"]):
            xy, t = self.lines.at(self.st["edge"].astype(np.int64), self.st["s"])
            self._poses = (xy, np.degrees(np.arctan2(t[:, 1], t[:, 0])))
        return self._poses

    def _path_points(self, idx: np.ndarray, K: int) -> np.ndarray:
        """Points [n,K,2] on the planned path of vehicles ``idx`` every 1 m ahead of their centre."""
        st = self.st
        e0, e1, e2 = (st[k][idx].astype(np.int64) for k in ("edge", "nxt", "nxt2"))
        L = self.lines.length
        L0 = L[e0][:, None]
        L1 = np.where(e1 >= 0, L[np.maximum(e1, 0)], 0.0)[:, None]
        d = st["s"][idx][:, None] + np.arange(K, dtype=np.float64)[None, :]  # [n,K]
        on0, on1 = d <= L0, (d > L0) & (d <= L0 + L1)
        ek = np.where(on0, e0[:, None], np.where(on1, e1[:, None], e2[:, None]))
        sk = np.where(on0, d, np.where(on1, d - L0, d - L0 - L1))
        bad = ek < 0  # the path ends (leaving the corridor): hold the last point
        ek = np.where(bad, e0[:, None], ek)
        sk = np.where(bad, L0, sk)
        xy, _ = self.lines.at(ek.ravel(), sk.ravel())
        return xy.reshape(len(idx), K, 2)

    # ---------------------------------------------------------------------------- tick
    def step(self, t: float, dt: float, obstacles: np.ndarray) -> None:
        """Advance from ``t`` to ``t + dt``; ``obstacles`` [M,3] (x, y, radius) besides the ego (e.g. crossing
        pedestrians)."""
        st, p, g = self.st, self.p, self.g
        N = len(st["id"])
        if N < self.target:
            self._spawn(self.target - N, t, min_ego_m=p.respawn_min_m, tries=3)
            N = len(st["id"])
        if N == 0:
            return
        L = self.lines.length
        edge, s, v, ln = st["edge"].astype(np.int64), st["s"], st["v"], st["length"]
        nxt, nxt2, prev = st["nxt"].astype(np.int64), st["nxt2"].astype(np.int64), st["prev"].astype(np.int64)
        # entries on edges: each vehicle, plus its rear on the previous edge while it still sticks out there
        ghost = np.flatnonzero((prev >= 0) & (s < ln / 2))
        ent_e = np.concatenate([edge, prev[ghost]])
        ent_s = np.concatenate([s, L[prev[ghost]] + s[ghost]])  # centre position measured on that edge
        ent_v = np.concatenate([np.arange(N), ghost])
        order = np.lexsort((ent_s, ent_e))
        oe, os_, ov = ent_e[order], ent_s[order], ent_v[order]
        gap = np.full(N, np.inf)
        vlead = np.zeros(N)
        # the next entry on the same edge leads (only for real entries)
        same = np.flatnonzero(oe[1:] == oe[:-1])
        real = same[order[same] < N]
        i_f, i_l = ov[real], ov[real + 1]
        gp = os_[real + 1] - os_[real] - (ln[i_f] + ln[i_l]) / 2
        np.minimum.at(gap, i_f, gp)
        vlead[i_f] = v[i_l]
        E = len(L)
        first_v = np.full(E, -1)
        first_s = np.full(E, np.inf)
        first_v[oe[::-1]] = ov[::-1]
        first_s[oe[::-1]] = os_[::-1]
        has_lead = np.zeros(N, bool)
        has_lead[i_f] = True
        to_end = L[edge] - s
        for e_next, base in ((nxt, to_end), (nxt2, to_end + np.where(nxt >= 0, L[np.maximum(nxt, 0)], np.inf))):
            m = (~has_lead) & (e_next >= 0)
            idx = np.flatnonzero(m)
            fv = first_v[e_next[idx]]
            ok = fv >= 0
            idx, fv = idx[ok], fv[ok]
            gp = base[idx] + first_s[e_next[idx]] - (ln[idx] + ln[fv]) / 2
            better = gp < gap[idx]
            gap[idx[better]] = gp[better]
            vlead[idx[better]] = v[fv[better]]
            has_lead[idx] = True
        # obstacles on the path ahead: the ego and what the caller adds
        ego_c, ego_r = self.ego.circles(t)
        obs = np.concatenate([np.column_stack([ego_c, np.full(3, ego_r)]), np.asarray(obstacles, np.float64).reshape(-1, 3)])
        xy, _ = self.poses()
        K = 30
        near = np.flatnonzero(np.hypot(xy[:, None, 0] - obs[None, :, 0], xy[:, None, 1] - obs[None, :, 1]).min(1) < K + 6.0)
        if len(near):
            pts = self._path_points(near, K)  # [n,K,2]
            d = np.hypot(pts[:, :, None, 0] - obs[None, None, :, 0], pts[:, :, None, 1] - obs[None, None, :, 1])  # [n,K,M]
            hit = d < (st["width"][near][:, None, None] / 2 + obs[None, None, :, 2] + 0.3)
            kk = np.where(hit.any(1), hit.argmax(1), K + 100)  # [n,M] first metre on the path touching the obstacle
            go = (kk - ln[near][:, None] / 2 - obs[None, :, 2]).min(1)  # [n]
            better = go < gap[near]
            gap[near[better]] = go[better]
            vlead[near[better]] = 0.0
        # junctions: stop lines unless granted; grants in id order
        into = (~g.connector[edge]) & (nxt >= 0) & g.connector[np.maximum(nxt, 0)]
        stop_gap = to_end - ln / 2 - 0.5
        even = int(round(t / dt)) % 2 == 0  # requests are decided every other tick
        req = np.flatnonzero(into & (st["granted"] == 0) & (~has_lead | (gap > stop_gap)) &
                             (stop_gap < v**2 / (2 * p.brake_mps2) + 6.0)) if even else np.zeros(0, np.int64)
        escort = self._escorts(t, xy)
        if len(req):
            self._grant(req[np.argsort(st["id"][req])], t, edge, s, ln, nxt, nxt2, prev, first_s, first_v, escort, into)
        wait = into & (st["granted"] == 0)
        better = wait & (stop_gap < gap)
        gap[better] = stop_gap[better]
        vlead[better] = 0.0
        # IDM
        v0 = np.minimum(st["v0"], self.vlim[self.lines.start[edge] + np.minimum((s / 0.5).astype(np.int64), self.lines.count[edge] - 1)])
        soon = np.flatnonzero((to_end < 12.0) & (nxt >= 0))
        v0[soon] = np.minimum(v0[soon], self.vlim[self.lines.start[nxt[soon]]])
        # ahead of the ego on its path: brisker (the ego closes in at its own speed and never brakes)
        a_max = np.where(escort, 2.0 * p.accel_mps2, p.accel_mps2)
        s0 = np.where(escort, 0.5 * p.min_gap_m, p.min_gap_m)
        hw = np.where(escort, 0.5 * p.headway_s, p.headway_s)
        sstar = s0 + np.maximum(0.0, v * hw + v * (v - vlead) / (2 * np.sqrt(a_max * p.brake_mps2)))
        acc = a_max * (1 - (v / v0) ** 4 - (sstar / np.maximum(gap, 0.05)) ** 2)
        acc = np.clip(acc, -p.max_brake_mps2, a_max)
        vn = np.maximum(v + acc * dt, 0.0)
        ds = 0.5 * (v + vn) * dt
        room = np.maximum(gap - 0.3, 0.0)
        clamp = ds > room
        ds = np.where(clamp, room, ds)
        vn = np.where(clamp, np.minimum(vn, room / dt), vn)
        st["v"] = vn
        st["s"] = s + ds
        self._poses = None
        self._advance(t + dt)

    def _escorts(self, t: float, xy: np.ndarray) -> np.ndarray:
        """[N] bool: vehicles ahead of the ego on its own path (the ego passes their place within
        :data:`ESCORT_S` seconds). The ego does not brake, so they get priority at junctions."""
        n = len(self.st["id"])
        key = int(round(t / (5 * self.p.tick_s)))  # refreshed every 5 ticks (ids kept: rows move on spawns / drops)
        if self._escort is None or self._escort[0] != key:
            tp = self.ego_lanes.pass_time(self.st["edge"].astype(np.int64), self.st["s"], t)
            self._escort = (key, self.st["id"][(tp > t) & (tp < t + ESCORT_S)], None)
        key_, ids, mask = self._escort
        if mask is None or len(mask) != n or not np.array_equal(self._escort_rows, self.st["id"]):
            mask = np.isin(self.st["id"], ids) if n else np.zeros(0, bool)
            self._escort, self._escort_rows = (key_, ids, mask), self.st["id"].copy()
        return mask

    def _grant(self, req, t, edge, s, ln, nxt, nxt2, prev, first_s, first_v, escort, into) -> None:
        st, g, p = self.st, self.g, self.p
        conn = g.connector
        occ = np.concatenate([edge[conn[edge]], prev[(prev >= 0) & (s < ln / 2 + 0.5)], nxt[st["granted"] > 0]])
        occ = occ[(occ >= 0) & conn[np.maximum(occ, 0)]]
        fut_t = t + np.linspace(0.0, p.junction_clear_s, 15)
        ex, ey, _ = self.ego.pose(fut_t)  # [15]
        box = g.junction_box[g.junction[nxt[req]]] + np.array([-4.0, -4.0, 4.0, 4.0])  # [R,4]
        ego_in = ((ex[None] >= box[:, :1]) & (ex[None] <= box[:, 2:3]) & (ey[None] >= box[:, 1:2]) & (ey[None] <= box[:, 3:])).any(1)  # [R]
        for r, i in enumerate(req):
            c = int(nxt[i])
            if len(occ) and g.conflict[c, occ].any():
                continue
            e2 = int(nxt2[i])
            f = first_v[e2] if e2 >= 0 else -1
            if f >= 0 and first_s[e2] - ln[f] / 2 < ln[i] + 3.0 and st["v"][f] < 3.0:
                continue  # no room on the exit lane (a queue there)
            if not escort[i]:
                if ego_in[r]:
                    continue
                # yield to a vehicle the ego follows that is coming to this junction on a conflicting path
                rival = np.flatnonzero(escort & into & (g.junction[np.maximum(nxt, 0)] == g.junction[c]))
                if len(rival) and g.conflict[c, nxt[rival]].any():
                    continue
            st["granted"][i] = 1.0
            occ = np.append(occ, c)

    def _advance(self, t: float) -> None:
        st, g, L = self.st, self.g, self.lines.length
        keep = np.ones(len(st["id"]), bool)
        for i in np.flatnonzero(st["s"] > L[st["edge"].astype(np.int64)]):
            while st["s"][i] > L[int(st["edge"][i])]:
                e, n1 = int(st["edge"][i]), int(st["nxt"][i])
                if n1 < 0:
                    keep[i] = False
                    break
                st["s"][i] -= L[e]
                st["prev"][i], st["edge"][i], st["nxt"][i] = e, n1, st["nxt2"][i]
                st["nxt2"][i] = self._choose(int(st["nxt"][i]))
                if g.connector[n1]:
                    st["granted"][i] = 0.0
        # last resort: nothing may touch the ego (it does not brake for traffic)
        xy, yaw = self.poses()
        ex, ey, _ = self.ego.pose(t)
        reach = np.hypot(st["length"], st["width"]) / 2 + math.hypot(EGO_LENGTH, EGO_WIDTH) / 2 + 0.5  # [N] metres
        close = np.flatnonzero(np.hypot(xy[:, 0] - ex, xy[:, 1] - ey) < reach)
        if len(close):
            ego_q = np.broadcast_to(self.ego.corners(t, pad=0.3), (len(close), 4, 2))
            box = box_corners(xy[close], yaw[close], st["length"][close], st["width"][close])
            hit = close[boxes_overlap(box, ego_q)]
            keep[hit] = False
            self.removed_near_ego += int(len(hit))
        if not keep.all():
            self._drop(keep)
            self._poses = None

    def frame(self) -> ActorFrame:
        st = self.st
        xy, yaw = self.poses()
        n = len(st["id"])
        return ActorFrame(ids=st["id"].astype(np.int32), kind=np.full(n, VEHICLE, np.int8), xy=xy, yaw=yaw, length=st["length"].copy(),
                          width=st["width"].copy(), height=st["height"].copy(), color=self.color.copy(), speed=st["v"].copy(),
                          phase=np.zeros(n))


# ----------------------------------------------------------------------------------------------- simulation
def interpolate(a: ActorFrame, b: ActorFrame, w: float) -> ActorFrame:
    """Actors between two ticks: ``a`` at weight 0, ``b`` at 1, matched by id (actors in one tick only: as there)."""
    if w <= 0.0 or not len(b):
        return a
    if w >= 1.0 or not len(a):
        return b
    _, ia, ib = np.intersect1d(a.ids, b.ids, assume_unique=True, return_indices=True)
    out = b.select(ib)
    out.xy = a.xy[ia] * (1 - w) + b.xy[ib] * w
    dy = (b.yaw[ib] - a.yaw[ia] + 180.0) % 360.0 - 180.0
    out.yaw = a.yaw[ia] + w * dy
    out.speed = a.speed[ia] * (1 - w) + b.speed[ib] * w
    dph = (b.phase[ib] - a.phase[ia] + math.pi) % (2 * math.pi) - math.pi
    out.phase = (a.phase[ia] + w * dph) % (2 * math.pi)
    return out


def parked_footprints(scene, hidden: np.ndarray | None = None) -> list[np.ndarray]:
    """Footprints [4,2] of the scene's parked vehicles that are drawn (kind ``vehicle``, not ``hidden``)."""
    return [np.asarray(o.footprint, np.float64).reshape(-1, 2) for i, o in enumerate(scene)
            if o.kind == "vehicle" and (hidden is None or not hidden[i])]


def traffic_graph(town, route_xy: np.ndarray, params: TrafficParams, parked: list[np.ndarray] | None = None) -> tuple[DrivingGraph, np.ndarray]:
    """The driving graph of ``town`` restricted to the corridor around ``route_xy`` [N,2] with lanes shifted
    past the ``parked`` footprints; and the bool [len(parked)] of parked vehicles traffic cannot pass (to hide)."""
    from dataclasses import replace

    g = driving_graph(town)
    g = replace(g, active=corridor_mask(g.lines, route_xy, params.corridor_m))
    hide = np.zeros(0, bool)
    if parked:
        offsets, hide = parked_offsets(g, parked)
        g = replace(g, lines=g.lines.shifted(offsets))
    return g, hide


def simulate_traffic(town, ego, params: TrafficParams, seed_seq, times, *, parked: list[np.ndarray] | None = None,
                     route_xy: np.ndarray | None = None, graph: DrivingGraph | None = None, stats: dict | None = None) -> list[ActorFrame]:
    """Vehicles and pedestrians at each of ``times`` [F] (seconds of the ego's drive, any order), module
    docstring. ``ego``: a Drive or [T,4] (t, x, y, yaw); ``parked``: footprints of the parked vehicles that are
    drawn (see :func:`traffic_graph` for the ones to hide); ``route_xy``: the corridor's centre line (default:
    the ego's path); ``graph``: :func:`traffic_graph`'s graph, built once by the caller (``parked`` is then
    ignored). ``stats`` (a dict) receives counts. Deterministic in ``seed_seq``."""
    from bevbench.towns.walkers import Walkers

    times = np.asarray(times, np.float64)
    if not params.enabled or not len(times):
        return [ActorFrame.empty() for _ in times]
    track = EgoTrack(ego)
    path = track.path() if route_xy is None else np.asarray(route_xy, np.float64)
    rng = np.random.default_rng(seed_seq)
    rv, rw = (np.random.default_rng(s) for s in rng.integers(1 << 62, size=2))
    dt = float(params.tick_s)
    t0 = -float(params.warmup_s)
    cars = None
    if params.vehicles_per_km > 0:
        g = graph if graph is not None else traffic_graph(town, path, params, parked)[0]
        cars = Vehicles(g, params, rv, track, t0, path)
    walkers = Walkers.build(town, path, params, rw, track, t0, first_id=1 << 24) if params.pedestrians_per_km > 0 else None
    order = np.argsort(times, kind="stable")
    out: list[ActorFrame | None] = [None] * len(times)

    def snapshot() -> ActorFrame:
        return ActorFrame.concat([x.frame() for x in (cars, walkers) if x is not None])

    t = t0
    cur: ActorFrame | None = None  # the actors at tick t, taken only when a frame time needs them
    k = 0
    while k < len(order):
        nxt_t = t + dt
        while k < len(order) and times[order[k]] < t + 1e-9:
            cur = cur if cur is not None else snapshot()
            out[order[k]] = cur  # a time at (or before) this tick
            k += 1
        if k >= len(order):
            break
        needed = times[order[k]] < nxt_t + 1e-9
        if needed and cur is None:
            cur = snapshot()
        car_xy = cars.poses()[0] if cars is not None else np.zeros((0, 2))
        obstacles = np.zeros((0, 3))
        if walkers is not None:
            walkers.step(t, dt, car_xy)
            obstacles = walkers.crossing_obstacles()
        if cars is not None:
            cars.step(t, dt, obstacles)
        new = snapshot() if needed else None
        while k < len(order) and times[order[k]] < nxt_t + 1e-9:
            out[order[k]] = interpolate(cur, new, (times[order[k]] - t) / dt)
            k += 1
        cur, t = new, nxt_t
    if stats is not None:
        stats.update({"vehicles_target": cars.target if cars else 0, "pedestrians": len(walkers.st["id"]) if walkers else 0,
                      "vehicle_lane_km": cars.lane_km if cars else 0.0, "sidewalk_km": walkers.sidewalk_km if walkers else 0.0,
                      "crossings": walkers.crossings_started if walkers else 0,
                      "removed_near_ego": (cars.removed_near_ego if cars else 0) + (walkers.removed_near_ego if walkers else 0)})
    return [f if f is not None else ActorFrame.empty() for f in out]
