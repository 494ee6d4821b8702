"""The lane graph as the traffic simulation uses it: lane-centre polylines resampled every :data:`STEP_M`,
their successors, junctions and conflicting junction connectors, and the sidewalk network.

* :class:`Polylines` -- many polylines in one array (``xy`` [P,2], unit tangents, per-polyline start / count /
  length); :meth:`Polylines.at` gives positions and headings at arc lengths, vectorised over (polyline, s).
* :func:`driving_graph` -- one polyline per ``carla.Map.get_topology()`` segment, taken from the route
  planner's :class:`~bevbench.towns.routes.LaneGraph` (cached in ``town.meta``, so it survives
  ``town.carla_map = None`` in the generator's workers). Successors share an end node. Connectors (segments
  inside a junction) are grouped into junctions by shared nodes and overlapping bounding boxes; two connectors of one junction *conflict*
  when their lane centres come within :data:`CONFLICT_M` of each other (crossing, merging or diverging).
* :func:`sidewalk_graph` -- one polyline per sidewalk lane (``town.lanes`` rows of lane type ``Sidewalk``,
  ordered along the road's s, oriented like their lane), with successor / predecessor links where one ends
  within :data:`LINK_M` of another's start (the procedural towns' sidewalks run around every block).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STEP_M = 0.5  # resampling step of every polyline, metres
CONFLICT_M = 2.8  # junction connectors closer than this (lane centre to lane centre) conflict, metres
LINK_M = 1.0  # sidewalk end -> start link distance, metres


@dataclass
class Polylines:
    """Polylines resampled every :data:`STEP_M` (the last step shorter), concatenated."""

    xy: np.ndarray  # [P,2] world metres
    tangent: np.ndarray  # [P,2] unit tangents
    start: np.ndarray  # [E] first sample of each polyline
    count: np.ndarray  # [E] samples per polyline (>= 2)
    length: np.ndarray  # [E] metres

    @classmethod
    def build(cls, lines: list[np.ndarray]) -> "Polylines":
        xs, ts, starts, counts, lengths = [], [], [], [], []
        n = 0
        for p in lines:
            p = np.asarray(p, np.float64)
            cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])  # [Q]
            L = float(cum[-1])
            s = np.append(np.arange(0.0, L, STEP_M), L) if L > 0 else np.array([0.0, 0.0])
            if len(s) > 2 and s[-1] - s[-2] < 1e-6:
                s = s[:-1]
            q = np.stack([np.interp(s, cum, p[:, 0]), np.interp(s, cum, p[:, 1])], -1)  # [S,2]
            d = np.gradient(q, axis=0) if len(q) > 1 else np.zeros_like(q)
            t = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)  # [S,2]
            xs.append(q)
            ts.append(t)
            starts.append(n)
            counts.append(len(q))
            lengths.append(L)
            n += len(q)
        return cls(np.concatenate(xs), np.concatenate(ts), np.asarray(starts), np.asarray(counts), np.asarray(lengths, np.float64))

    def __len__(self) -> int:
        return int(len(self.start))

    def at(self, e: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions [N,2] and tangents [N,2] (interpolated, not renormalised: unit within 1e-2 on these
        0.5 m samples) on polylines ``e`` [N] at arc lengths ``s`` [N] (clipped to each polyline)."""
        e = np.asarray(e, np.int64)
        s = np.minimum(np.maximum(np.asarray(s, np.float64), 0.0), self.length[e])  # [N]
        i0 = np.minimum((s * (1.0 / STEP_M)).astype(np.int64), self.count[e] - 2)  # [N] segment index
        a = self.start[e] + i0
        w = np.minimum((s - i0 * STEP_M) * self.inv_seg[a], 1.0)[:, None]  # [N,1]
        xy = self.xy[a] + (self.xy[a + 1] - self.xy[a]) * w  # [N,2]
        t = self.tangent[a] + (self.tangent[a + 1] - self.tangent[a]) * w
        return xy, t

    @property
    def inv_seg(self) -> np.ndarray:
        """[P] 1 / length of the step from each sample to the next (0 past a polyline's last sample)."""
        if getattr(self, "_inv_seg", None) is None:
            seg = np.full(len(self.xy), STEP_M)
            last = self.start + self.count - 1
            seg[last - 1] = self.length - (self.count - 2) * STEP_M
            seg[last] = np.inf
            self._inv_seg = 1.0 / np.maximum(seg, 1e-9)
        return self._inv_seg

    def points(self, e: int) -> np.ndarray:
        """Samples [S,2] of polyline ``e``."""
        return self.xy[self.start[e] : self.start[e] + self.count[e]]

    def shifted(self, offsets: list[np.ndarray]) -> "Polylines":
        """The same polylines moved sideways by ``offsets[e]`` [count[e]] metres (positive: to the left of the
        travel direction, CARLA's left-handed frame), tangents recomputed."""
        xy = self.xy.copy()
        tangent = self.tangent.copy()
        for e in range(len(self)):
            a, b = self.start[e], self.start[e] + self.count[e]
            t = self.tangent[a:b]
            q = self.xy[a:b] + np.stack([t[:, 1], -t[:, 0]], -1) * offsets[e][:, None]  # [S,2] left of the tangent
            d = np.gradient(q, axis=0)
            xy[a:b], tangent[a:b] = q, d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        # arc lengths stay the lane's (the sideways shift is small and smooth)
        return Polylines(xy, tangent, self.start, self.count, self.length)


@dataclass
class DrivingGraph:
    """Driving lanes (module docstring)."""

    lines: Polylines
    width: np.ndarray  # [E] lane width, metres
    connector: np.ndarray  # [E] bool: inside a junction
    junction: np.ndarray  # [E] junction index of a connector, -1 elsewhere
    succ: list[np.ndarray]  # per edge: successor edge ids
    conflict: np.ndarray  # [E,E] bool: connectors of one junction whose paths cross / merge / diverge
    junction_box: np.ndarray  # [J,4] x0, y0, x1, y1 of each junction's connectors, metres
    active: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # [E] inside the simulated corridor


def driving_graph(town) -> DrivingGraph:
    """The driving lane graph of ``town`` (module docstring)."""
    from bevbench.towns.routes import _lane_graph

    g = _lane_graph(town)
    edges, seen = [], set()
    for e in g.edges:  # get_topology() may list a lane segment more than once: keep one per (entry, exit) node pair
        if (e.u, e.v) not in seen:
            seen.add((e.u, e.v))
            edges.append(e)
    E = len(edges)
    u = np.array([e.u for e in edges])
    v = np.array([e.v for e in edges])
    # one point per node: the ends of the segments meeting there (merged within NODE_MERGE_M) moved onto their
    # mean, so a car passing from a lane to its successor does not jump
    ends: dict[int, list[np.ndarray]] = {}
    for e in edges:
        ends.setdefault(e.u, []).append(e.xy[0])
        ends.setdefault(e.v, []).append(e.xy[-1])
    node = {n: np.mean(p, axis=0) for n, p in ends.items()}
    pts = []
    for e in edges:
        q = np.array(e.xy, np.float64)
        q[0], q[-1] = node[e.u], node[e.v]
        pts.append(q)
    lines = Polylines.build(pts)
    width = np.array([float(np.median(e.width)) for e in edges])
    # a connector: most of its samples inside a junction (road edges may touch a junction at one end sample)
    connector = np.array([float(np.mean(e.junction)) > 0.5 for e in edges])
    succ = [np.flatnonzero(u == v[i]) for i in range(E)]
    # junctions: connectors joined by shared nodes (union-find)
    parent = list(range(E))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    conn = np.flatnonzero(connector)
    bb = np.array([[*lines.points(int(i)).min(0), *lines.points(int(i)).max(0)] for i in conn]).reshape(-1, 4)  # [C,4]
    for a, i in enumerate(conn):
        for b, j in enumerate(conn):
            overlap = bb[a, 0] <= bb[b, 2] and bb[b, 0] <= bb[a, 2] and bb[a, 1] <= bb[b, 3] and bb[b, 1] <= bb[a, 3]
            if j > i and (overlap or u[i] == u[j] or v[i] == v[j] or u[i] == v[j] or v[i] == u[j]):
                parent[find(int(i))] = find(int(j))
    roots = sorted({find(int(i)) for i in conn})
    junction = np.full(E, -1)
    for i in conn:
        junction[i] = roots.index(find(int(i)))
    boxes = []
    conflict = np.zeros((E, E), bool)
    for j in range(len(roots)):
        members = np.flatnonzero(junction == j)
        pts = [lines.points(int(m)) for m in members]
        allp = np.concatenate(pts)
        boxes.append([allp[:, 0].min(), allp[:, 1].min(), allp[:, 0].max(), allp[:, 1].max()])
        for a, pa in zip(members, pts):
            for b, pb in zip(members, pts):
                if b <= a:
                    continue
                d = np.sqrt(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1)).min()
                if d < CONFLICT_M:
                    conflict[a, b] = conflict[b, a] = True
    return DrivingGraph(lines, width, connector, junction, succ, conflict, np.asarray(boxes, np.float64).reshape(-1, 4), np.ones(E, bool))


@dataclass
class SidewalkGraph:
    """Sidewalk lanes (module docstring)."""

    lines: Polylines
    width: np.ndarray  # [E] metres
    junction: np.ndarray  # [E] bool: a corner piece inside a junction
    succ: np.ndarray  # [E] next polyline at the end (-1: none)
    pred: np.ndarray  # [E] previous polyline at the start (-1: none)


def sidewalk_graph(town) -> SidewalkGraph | None:
    """The sidewalk network of ``town`` (module docstring); None when the town has no sidewalk."""
    L = town.lanes
    sw = np.flatnonzero(L.lane_type == "Sidewalk")
    if not len(sw):
        return None
    road_s = np.asarray(town.meta.get("road_s", np.zeros(len(L.xy))))
    keys = np.stack([L.road_id[sw], L.section_id[sw], L.lane_id[sw]], -1)  # [M,3]
    order = np.lexsort((road_s[sw], keys[:, 2], keys[:, 1], keys[:, 0]))
    sw, keys = sw[order], keys[order]
    cut = np.flatnonzero(np.any(np.diff(keys, axis=0) != 0, axis=1)) + 1
    lines, widths, junc = [], [], []
    for grp in np.split(sw, cut):
        if len(grp) < 3:
            continue
        p = L.xy[grp]
        yaw = np.radians(L.yaw[grp])
        d = np.diff(p, axis=0)
        if np.sum(d[:, 0] * np.cos(yaw[:-1]) + d[:, 1] * np.sin(yaw[:-1])) < 0:
            p = p[::-1]  # orient along the lane's travel direction
        lines.append(p)
        widths.append(float(np.median(L.width[grp])))
        junc.append(bool(np.mean(L.is_junction[grp]) > 0.5))
    first = np.array([p[0] for p in lines])  # [E,2]
    last = np.array([p[-1] for p in lines])
    d = np.linalg.norm(last[:, None, :] - first[None, :, :], axis=-1)  # [E,E] end of a -> start of b
    np.fill_diagonal(d, np.inf)
    succ = np.where(d.min(1) < LINK_M, d.argmin(1), -1)
    pred = np.where(d.min(0) < LINK_M, d.argmin(0), -1)
    # close the small gaps between linked pieces (sampling stops short of a lane's end): end at the next start
    lines = [np.vstack([p, first[q]]) if q >= 0 and np.hypot(*(p[-1] - first[q])) > 1e-6 else p for p, q in zip(lines, succ)]
    pl = Polylines.build(lines)
    for a, b in enumerate(succ):  # one tangent at each join, so offsets to the side do not jump there
        if b >= 0:
            ia, ib = pl.start[a] + pl.count[a] - 1, pl.start[b]
            t = pl.tangent[ia] + pl.tangent[ib]
            pl.tangent[ia] = pl.tangent[ib] = t / max(float(np.hypot(t[0], t[1])), 1e-9)
    return SidewalkGraph(pl, np.asarray(widths), np.asarray(junc), succ, pred)


def corridor_mask(lines: Polylines, path_xy: np.ndarray, radius_m: float) -> np.ndarray:
    """[E] bool: polylines with a sample within ``radius_m`` of the path ``path_xy`` [N,2] (e.g. a route),
    tested on the path every ~4 m and every 4th sample (``radius_m`` is generous; exact to a few metres)."""
    p = np.asarray(path_xy, np.float64).reshape(-1, 2)
    if len(p) > 1:
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
        q = np.arange(0.0, cum[-1] + 4.0, 4.0)
        p = np.stack([np.interp(q, cum, p[:, 0]), np.interp(q, cum, p[:, 1])], -1)  # [M,2]
    owner = np.repeat(np.arange(len(lines)), lines.count)[::4]  # [P/4]
    pts = lines.xy[::4]
    lo, hi = p.min(0) - radius_m, p.max(0) + radius_m
    cand = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
    out = np.zeros(len(lines), bool)
    for c in range(0, len(cand), 2048):
        k = cand[c : c + 2048]
        d2 = (pts[k, None, 0] - p[None, :, 0]) ** 2 + (pts[k, None, 1] - p[None, :, 1]) ** 2  # [k,M]
        out[owner[k[(d2 < radius_m**2).any(1)]]] = True
    return out


def box_of(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Oriented box of a rectangle's corners [4,2] (or any convex footprint) along its longest edge: centre [2],
    unit long axis [2], half length, half width (metres)."""
    fp = np.asarray(corners, np.float64).reshape(-1, 2)
    edges = np.roll(fp, -1, axis=0) - fp
    ax = edges[int(np.argmax(np.hypot(edges[:, 0], edges[:, 1])))]
    ax = ax / max(float(np.hypot(ax[0], ax[1])), 1e-9)
    nrm = np.array([-ax[1], ax[0]])
    lx, ly = fp @ ax, fp @ nrm
    c = 0.5 * (lx.max() + lx.min()) * ax + 0.5 * (ly.max() + ly.min()) * nrm
    return c, ax, 0.5 * float(lx.max() - lx.min()), 0.5 * float(ly.max() - ly.min())


def parked_offsets(graph: DrivingGraph, footprints: list[np.ndarray], *, half_width_m: float = 1.05, clearance_m: float = 0.3,
                   max_shift_m: float = 1.5, ramp_m: float = 7.0, opposite_m: float = 24.0) -> tuple[list[np.ndarray], np.ndarray]:
    """How moving traffic passes parked vehicles: per driving edge a sideways shift [count[e]] (metres to the
    left) so that a vehicle of half width ``half_width_m`` clears every kept parked vehicle by ``clearance_m``
    (full shift beside the car, ramped over ``ramp_m`` before and after), and a bool [K] of parked vehicles to
    hide instead: those standing so far into a lane that the shift would exceed ``max_shift_m``, those too near a
    lane's end for the ramps (the next lane is not shifted), and the later of
    two within ``opposite_m`` of each other on opposite sides of a road (both lanes would shift towards the
    centre line). ``footprints``: the parked vehicles' corners, [4,2] world metres each."""
    lines = graph.lines
    offsets = [np.zeros(int(c)) for c in lines.count]
    hide = np.zeros(len(footprints), bool)
    boxes = [box_of(f) for f in footprints]
    kept: list[int] = []
    roads = np.flatnonzero(~graph.connector)
    for k, (c, ax, hl, hw) in enumerate(boxes):
        if any(np.hypot(*(boxes[j][0] - c)) < opposite_m and abs(float(np.dot(boxes[j][0] - c, [-ax[1], ax[0]]))) > 4.0 for j in kept):
            hide[k] = True
            continue
        shifts: list[tuple[int, np.ndarray]] = []
        for e in roads:
            q = lines.points(int(e))  # [S,2]
            d = np.hypot(q[:, 0] - c[0], q[:, 1] - c[1])
            i = int(np.argmin(d))
            if d[i] > hl + graph.width[e]:
                continue
            t = lines.tangent[lines.start[e] + i]
            lat = float(np.dot(c - q[i], [-t[1], t[0]]))  # metres to the right of the lane centre
            need = half_width_m + clearance_m - (abs(lat) - hw)  # shift so the near side clears a passing car
            if need <= 0:
                continue
            if lat < 0 or need > max_shift_m:  # on the left half of this lane, or standing in the middle of it
                hide[k] = True
                break
            a = np.abs(np.arange(len(q)) - i) * STEP_M  # [S] metres along the lane from beside the car
            prof = need * np.clip((hl + 1.5 + ramp_m - a) / ramp_m, 0.0, 1.0)
            if prof[0] > 0 or prof[-1] > 0:  # the ramp would not fit on this lane: too near its junction
                hide[k] = True
                break
            shifts.append((int(e), prof))
        if hide[k]:
            continue
        kept.append(k)
        for e, prof in shifts:
            offsets[e] = np.maximum(offsets[e], prof)
    # check: every kept car clears every shifted lane centre (junction mouths, connectors) by a half car + clearance
    moved = lines.shifted(offsets)
    for k in kept:
        c, ax, hl, hw = boxes[k]
        rel = moved.xy - c  # [P,2]
        near = np.flatnonzero(np.abs(rel).max(1) < hl + 4.0)
        lx = np.abs(rel[near] @ ax) - hl
        ly = np.abs(rel[near] @ np.array([-ax[1], ax[0]])) - hw
        if len(near) and np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0)).min() < half_width_m + clearance_m - 0.05:
            hide[k] = True
    return offsets, hide
