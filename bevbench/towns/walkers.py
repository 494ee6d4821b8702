"""Pedestrians of the traffic simulation (:func:`bevbench.towns.traffic.simulate_traffic`).

Pedestrians walk the sidewalk polylines of :func:`~bevbench.towns.lane_graph.sidewalk_graph` at their own
speed (``walk_speed_mps``), keeping to the right: a pedestrian walking with the polyline keeps a lateral offset
of 0.4, 1.0 or 1.6 m to its right, one walking against it the same to its left, so opposite flows do not meet.
At a polyline's end a pedestrian continues on the linked piece (the procedural towns' sidewalks run around
every block) or, where none is linked or the next piece is outside the corridor, turns around (its offset
drifts to the other side while it walks). Where a sidewalk ends at a junction and another sidewalk lies
straight across the road, a pedestrian arriving there crosses with probability ``cross_prob``, straight
across, only when nobody else is on that crossing, no vehicle is within :data:`CROSS_CLEAR_M` of it and the
ego's poses over the time the crossing takes (plus :data:`CROSS_MARGIN_S`) stay clear of it; while someone
is on a crossing, its line is an obstacle for vehicles (:meth:`Walkers.crossing_obstacles`). Two pedestrians
never come closer than :data:`MIN_SEP_M` (centre to centre, so their 0.5 m squares never touch): a step that
would is undone, and a pedestrian blocked for 2 s turns around. ``phase`` advances by 2 pi per
:data:`STRIDE_M` walked.
"""
from __future__ import annotations

import math

import numpy as np

from bevbench.towns.actors import PEDESTRIAN, ActorFrame
from bevbench.towns.ego_track import box_corners, boxes_overlap
from bevbench.towns.lane_graph import STEP_M, SidewalkGraph, corridor_mask, sidewalk_graph

SUBLANES_M = (0.4, 1.0, 1.6)
MIN_SEP_M = 0.75
STRIDE_M = 1.4
CROSS_CLEAR_M = 28.0
CROSS_MARGIN_S = 3.0
LEAD = 0.92  # the walked point advances at this share of the pedestrian's speed (it catches up at full speed)
CLOTHES = np.array([(40, 40, 45), (200, 30, 30), (30, 60, 150), (230, 230, 225), (60, 110, 60), (120, 80, 50), (230, 180, 40),
                    (150, 60, 140), (90, 90, 95), (20, 120, 140), (240, 120, 150), (100, 30, 30)], np.uint8)


def too_close(x: np.ndarray, y: np.ndarray, sep: float) -> np.ndarray:
    """[N] bool: points with another point closer than ``sep``. Sorted by ``x + 0.618 y`` (pedestrians line up
    along x or y on the sidewalks, rarely along that skew), two points that close are within ``1.618 sep``
    in that key, so only a few neighbours in key order are compared."""
    n = len(x)
    out = np.zeros(n, bool)
    key = x + 0.618 * y
    order = np.argsort(key, kind="stable")
    ks, xs, ys = key[order], x[order], y[order]
    for k in range(1, n):
        near = ks[k:] - ks[:-k] < 1.618 * sep  # [n-k]
        if not near.any():
            break
        hit = near & (((xs[k:] - xs[:-k]) ** 2 + (ys[k:] - ys[:-k]) ** 2) < sep**2)
        out[order[k:][hit]] = True
        out[order[:-k][hit]] = True
    return out


def crossings(sw: SidewalkGraph) -> list[dict]:
    """Straight road crossings at the junction ends of sidewalk polylines: ``{"poly", "end"`` (+1: its end, -1:
    its start), ``"a"`` / ``"b"`` (start and far point [2]), ``"u"`` (unit direction), ``"d"`` (metres),
    ``"to"`` (the polyline reached), ``"pair"`` (shared by the two directions of one crossing)``}``."""
    pl = sw.lines
    out: list[dict] = []
    for p in range(len(pl)):
        if sw.junction[p]:
            continue
        for end, nb in ((1, sw.succ[p]), (-1, sw.pred[p])):
            if nb < 0 or not sw.junction[nb]:
                continue
            i = pl.start[p] + (pl.count[p] - 1 if end == 1 else 0)
            a, t = pl.xy[i], pl.tangent[i]
            u = np.array([t[1], -t[0]])  # left of the sidewalk's direction: towards the road
            rel = pl.xy - a  # [P,2]
            along, lat = rel @ u, rel @ np.array([-u[1], u[0]])
            owner = np.repeat(np.arange(len(pl)), pl.count)
            ok = (along > 5.0) & (along < 25.0) & (np.abs(lat) < 1.5) & ~sw.junction[owner] & (owner != p)
            if not ok.any():
                continue
            j = int(np.flatnonzero(ok)[np.argmin(along[ok])])
            out.append({"poly": p, "end": end, "a": a, "u": u, "d": float(along[j]), "b": a + u * along[j], "to": int(owner[j])})
    for i, c in enumerate(out):  # the two directions of one crossing share a pair id
        back = [k for k, o in enumerate(out) if o["poly"] == c["to"] and np.hypot(*(o["b"] - c["a"])) < 3.0]
        c["pair"] = min([i] + back)
    return out


class Walkers:
    """Pedestrian state (arrays over pedestrians) and the per-tick update (module docstring)."""

    FIELDS = ("id", "poly", "s", "dir", "v", "off", "off_t", "phase", "mode", "px", "py", "ux", "uy", "rem", "cross", "height",
              "stuck", "yaw", "moved")

    def __init__(self, sw: SidewalkGraph, active: np.ndarray, params, rng: np.random.Generator, ego, t0: float, first_id: int):
        self.sw, self.lines, self.active, self.p, self.rng, self.ego = sw, sw.lines, active, params, rng, ego
        self.cross = crossings(sw)
        self.cross_at = {(c["poly"], c["end"]): k for k, c in enumerate(self.cross)}
        self.busy = np.zeros(len(self.cross), np.int64)  # walkers on each crossing pair
        pts = [(k, c["a"] + s * c["u"]) for k, c in enumerate(self.cross) if c["pair"] == k for s in np.arange(0.0, c["d"] + 0.5, 1.0)]
        self._cross_pair = np.array([k for k, _ in pts], np.int64)  # [Q] crossing pair of each obstacle point
        self._cross_pts = np.array([q for _, q in pts]).reshape(-1, 2)  # [Q,2] every metre along each crossing
        self.removed_near_ego = 0
        self.crossings_started = 0
        self.next_id = first_id
        self.st = {k: np.zeros(0) for k in self.FIELDS}
        self.color = np.zeros((0, 3), np.uint8)
        km = self.sidewalk_km = float(self.lines.length[active].sum()) / 1000.0
        self._spawn(int(round(params.pedestrians_per_km * km)), t0)

    @classmethod
    def build(cls, town, path_xy, params, rng, ego, t0: float, first_id: int) -> "Walkers | None":
        sw = sidewalk_graph(town)
        if sw is None:
            return None
        return cls(sw, corridor_mask(sw.lines, path_xy, params.corridor_m), params, rng, ego, t0, first_id)

    def _spawn(self, n: int, t: float) -> None:
        polys = np.flatnonzero(self.active & (self.lines.length > 2.0))
        if n <= 0 or not len(polys):
            return
        w = self.lines.length[polys] / self.lines.length[polys].sum()
        ego_xy = np.stack(self.ego.pose(t + np.linspace(0.0, 3.0, 7))[:2], -1)
        for _ in range(n * 30):
            if n <= 0:
                break
            p = int(polys[self.rng.choice(len(w), p=w)])
            s = float(self.rng.uniform(0.5, self.lines.length[p] - 0.5))
            d = 1.0 if self.rng.random() < 0.5 else -1.0
            off = d * SUBLANES_M[int(self.rng.integers(len(SUBLANES_M)))]
            xy = self._walk_xy(np.array([p]), np.array([s]), np.array([off]))[0]
            if np.hypot(*(ego_xy - xy).T).min() < self.p.spawn_clear_m:
                continue
            if len(self.st["id"]) and np.hypot(self.st["px"] - xy[0], self.st["py"] - xy[1]).min() < 1.2:
                continue
            row = dict.fromkeys(self.FIELDS, 0.0)
            row.update(id=self.next_id, poly=p, s=s, dir=d, v=self.rng.uniform(*self.p.walk_speed_mps), off=off, off_t=off,
                       phase=self.rng.uniform(0, 2 * math.pi), px=xy[0], py=xy[1], cross=-1,
                       height=self.rng.uniform(*self.p.walker_height_m))
            for k in self.FIELDS:
                self.st[k] = np.append(self.st[k], row[k])
            self.color = np.vstack([self.color, CLOTHES[int(self.rng.integers(len(CLOTHES)))]])
            self.next_id += 1
            n -= 1
        self._yaw_walk(np.arange(len(self.st["id"])))

    def _walk_xy(self, poly, s, off, tangent: bool = False):
        """Walked points [N,2] (and the polyline tangents [N,2] with ``tangent``)."""
        xy, t = self.lines.at(poly.astype(np.int64), s)
        k = off / np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)  # [N] metres per tangent length
        out = xy + np.stack([-t[:, 1] * k, t[:, 0] * k], -1)
        return (out, t) if tangent else out  # [N,2] offset to the right of the polyline

    def _yaw_walk(self, idx) -> None:
        st = self.st
        walk = idx[st["mode"][idx] == 0]
        _, t = self.lines.at(st["poly"][walk].astype(np.int64), st["s"][walk])
        st["yaw"][walk] = np.degrees(np.arctan2(t[:, 1] * st["dir"][walk], t[:, 0] * st["dir"][walk]))

    # ---------------------------------------------------------------------------- tick
    def step(self, t: float, dt: float, vehicle_xy: np.ndarray) -> None:
        st = self.st
        N = len(st["id"])
        if N == 0:
            return
        old = {k: v.copy() for k, v in st.items()}
        old_busy = self.busy.copy()
        L = self.lines.length
        v = st["v"]
        walk = st["mode"] == 0
        # walking: the point (polyline, s, offset) advances at LEAD x v (the offset drifting to its target within
        # that budget); the pedestrian follows it at up to v, so corners (where an offset path is longer than
        # the polyline, or kinks at a join) never make a step longer than v dt
        doff = np.clip(st["off_t"] - st["off"], -0.35 * v * dt, 0.35 * v * dt)
        fwd = np.sqrt(np.maximum((LEAD * v * dt) ** 2 - doff**2, 0.0))
        st["off"] = np.where(walk, st["off"] + doff, st["off"])
        st["s"] = np.where(walk, np.clip(st["s"] + st["dir"] * fwd, 0.0, L[st["poly"].astype(np.int64)]), st["s"])
        # crossing: straight on
        cr = ~walk
        st["px"] = np.where(cr, st["px"] + st["ux"] * v * dt, st["px"])
        st["py"] = np.where(cr, st["py"] + st["uy"] * v * dt, st["py"])
        st["rem"] = np.where(cr, st["rem"] - v * dt, st["rem"])
        at_end = ((st["dir"] > 0) & (st["s"] >= L[st["poly"].astype(np.int64)] - 1e-9)) | ((st["dir"] < 0) & (st["s"] <= 1e-9))
        for i in np.flatnonzero(walk & at_end):
            self._end_of_polyline(int(i), t, vehicle_xy)
        for i in np.flatnonzero(cr & (st["rem"] <= 0)):
            self._arrive(int(i))
        walk = np.flatnonzero((st["mode"] == 0) & (old["mode"] == 0))
        target, tng = self._walk_xy(st["poly"][walk], st["s"][walk], st["off"][walk], tangent=True)  # [n,2] each
        dx, dy = target[:, 0] - st["px"][walk], target[:, 1] - st["py"][walk]
        dist = np.hypot(dx, dy)
        k = np.minimum(1.0, v[walk] * dt / np.maximum(dist, 1e-9))
        st["px"][walk] += dx * k
        st["py"][walk] += dy * k
        st["yaw"][walk] = np.degrees(np.arctan2(tng[:, 1] * st["dir"][walk], tng[:, 0] * st["dir"][walk]))
        self._separate(old, old_busy)
        moved = np.hypot(st["px"] - old["px"], st["py"] - old["py"])
        st["moved"] = moved
        st["phase"] = (st["phase"] + moved / STRIDE_M * 2 * math.pi) % (2 * math.pi)
        # blocked for 2 s on a sidewalk: turn around
        st["stuck"] = np.where(moved < 1e-6, st["stuck"] + 1, 0)
        turn = (st["stuck"] > round(2.0 / dt)) & (st["mode"] == 0)
        st["dir"][turn] *= -1
        st["off_t"][turn] *= -1
        st["stuck"][turn] = 0
        self._clear_ego(t + dt)

    def _end_of_polyline(self, i: int, t: float, vehicle_xy: np.ndarray) -> None:
        st, sw, L = self.st, self.sw, self.lines.length
        p, d = int(st["poly"][i]), int(st["dir"][i])
        k = self.cross_at.get((p, d))
        if k is not None and self.rng.random() < self.p.cross_prob and self._clear(k, t, float(st["v"][i]), vehicle_xy):
            c = self.cross[k]
            xy = np.array([st["px"][i], st["py"][i]])  # where the pedestrian is (a step behind the walked point)
            st["mode"][i], st["cross"][i] = 1, k
            st["px"][i], st["py"][i], st["ux"][i], st["uy"][i] = xy[0], xy[1], c["u"][0], c["u"][1]
            st["rem"][i] = float(np.dot(c["b"] - xy, c["u"]))
            st["yaw"][i] = math.degrees(math.atan2(c["u"][1], c["u"][0]))
            self.busy[c["pair"]] += 1
            self.crossings_started += 1
            return
        nb = int(sw.succ[p] if d > 0 else sw.pred[p])
        if nb >= 0 and self.active[nb]:
            st["poly"][i] = nb
            st["s"][i] = st["s"][i] - L[p] if d > 0 else L[nb] + st["s"][i]
            st["s"][i] = min(max(st["s"][i], 0.0), L[nb])
        else:
            st["s"][i] = min(max(st["s"][i], 0.0), L[p])
            st["dir"][i] = -d
            st["off_t"][i] = -st["off_t"][i]

    def _clear(self, k: int, t: float, v: float, vehicle_xy: np.ndarray) -> bool:
        c = self.cross[k]
        if self.busy[c["pair"]] > 0:
            return False
        mid = 0.5 * (c["a"] + c["b"])
        if len(vehicle_xy) and np.hypot(*(np.asarray(vehicle_xy) - mid).T).min() < CROSS_CLEAR_M:
            return False
        tt = t + np.arange(0.0, c["d"] / max(v, 0.1) + CROSS_MARGIN_S, 0.25)
        ex, ey, _ = self.ego.pose(tt)
        rel = np.stack([ex, ey], -1) - c["a"]  # [T,2]
        along = np.clip(rel @ c["u"], 0.0, c["d"])
        dist = np.hypot(*(rel - along[:, None] * c["u"]).T)
        return bool(dist.min() > 4.5)

    def _arrive(self, i: int) -> None:
        st = self.st
        c = self.cross[int(st["cross"][i])]
        q = int(c["to"])
        pts = self.lines.points(q)
        xy = np.array([st["px"][i], st["py"][i]])
        j = int(np.argmin(np.hypot(pts[:, 0] - xy[0], pts[:, 1] - xy[1])))
        tng = self.lines.tangent[self.lines.start[q] + j]
        off = float(np.dot(xy - pts[j], [-tng[1], tng[0]]))
        d = 1.0 if self.rng.random() < 0.5 else -1.0
        st["mode"][i], st["cross"][i], st["poly"][i], st["s"][i] = 0, -1, q, min(j * STEP_M, float(self.lines.length[q]))
        st["dir"][i], st["off"][i] = d, off
        st["off_t"][i] = d * SUBLANES_M[int(self.rng.integers(len(SUBLANES_M)))]
        self.busy[c["pair"]] -= 1

    def _separate(self, old: dict, old_busy: np.ndarray) -> None:
        """Undo the steps that bring two pedestrians closer than MIN_SEP_M (old positions are all clear)."""
        st = self.st
        for _ in range(len(st["id"]) + 1):
            x, y = st["px"], st["py"]
            bad = too_close(x, y, MIN_SEP_M)
            moved = (x != old["px"]) | (y != old["py"])
            undo = np.flatnonzero(bad & moved)
            if not len(undo):
                return
            for i in undo:  # crossings started or finished in this step are undone with it
                if st["cross"][i] != old["cross"][i]:
                    if st["cross"][i] >= 0:
                        self.busy[self.cross[int(st["cross"][i])]["pair"]] -= 1
                    if old["cross"][i] >= 0:
                        self.busy[self.cross[int(old["cross"][i])]["pair"]] += 1
            for k in self.FIELDS:
                st[k][undo] = old[k][undo]

    def _clear_ego(self, t: float) -> None:
        st = self.st
        ex, ey, _ = self.ego.pose(t)
        close = np.flatnonzero(np.hypot(st["px"] - ex, st["py"] - ey) < 3.6)  # ego half diagonal + walker + pad
        if not len(close):
            return
        sz = np.full(len(close), self.p.walker_size_m)
        box = box_corners(np.stack([st["px"][close], st["py"][close]], -1), st["yaw"][close], sz, sz)
        hit = close[boxes_overlap(box, np.broadcast_to(self.ego.corners(t, pad=0.3), (len(close), 4, 2)))]
        if len(hit):
            for i in hit:
                if st["mode"][i] == 1:
                    self.busy[self.cross[int(st["cross"][i])]["pair"]] -= 1
            keep = np.ones(len(st["id"]), bool)
            keep[hit] = False
            for k in self.FIELDS:
                st[k] = st[k][keep]
            self.color = self.color[keep]
            self.removed_near_ego += int(len(hit))

    def crossing_obstacles(self) -> np.ndarray:
        """[M,3] (x, y, radius): points every metre along each crossing someone is on (vehicles stop for them)."""
        on = self.busy[self._cross_pair] > 0 if len(self._cross_pair) else np.zeros(0, bool)
        q = self._cross_pts[on]
        return np.column_stack([q, np.full(len(q), 0.9)])

    def frame(self) -> ActorFrame:
        st = self.st
        n = len(st["id"])
        sz = np.full(n, float(self.p.walker_size_m))
        return ActorFrame(ids=st["id"].astype(np.int32), kind=np.full(n, PEDESTRIAN, np.int8), xy=np.stack([st["px"], st["py"]], -1),
                          yaw=st["yaw"].copy(), length=sz, width=sz.copy(), height=st["height"].copy(), color=self.color.copy(),
                          speed=st["moved"] / self.p.tick_s, phase=st["phase"].copy())
