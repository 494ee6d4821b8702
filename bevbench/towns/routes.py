"""Routes: the lane graph, densification of sparse keypoints, segment labels, leaderboard XML, ego poses.

Lane graph (like CARLA's ``GlobalRoutePlanner``): one directed edge per ``Map.get_topology()`` segment (a lane
from its entry to its exit waypoint, junction connectors included), with the lane centre sampled every
:data:`EDGE_STEP_M` by ``Waypoint.next_until_lane_end``. Nodes are segment end points, merged when closer than
:data:`NODE_MERGE_M` (an exit and the following entry coincide). Edge weights are lane-centre lengths; search
is A* with the straight-line heuristic (``networkx.astar_path_length``). Lane changes are not edges (CARLA's
towns used here have one lane per direction).

Densification: each keypoint is localised on the lane graph: every edge point within :data:`SNAP_M` of it whose
heading is within 90 degrees of the keypoint's yaw is a candidate (at most one per edge; at least the nearest
driving-lane waypoint from ``Map.get_waypoint``). A Viterbi pass picks one candidate per keypoint minimising the
total driven length; the chosen lane-centre pieces are concatenated and resampled at exactly 1 m of arc
length. A keypoint far from any lane, or a pair with no connecting path, is a :class:`BevbenchError` naming the
route id and waypoint index.

Segment labels (per dense point, ``SEGMENTS``): the heading change over a centred window of
:data:`CURV_WINDOW_M` metres gives a mean curvature; ``turn`` where it is at least :data:`TURN_CURVATURE`
(1/40 m^-1: radius below 40 m; turns inside junctions are turns), else ``junction`` inside a junction (a
straight crossing), else ``straight``.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bevbench.errors import BevbenchError
from bevbench.towns.town import Route, Town

EDGE_STEP_M = 0.5
NODE_MERGE_M = 0.5
SNAP_M = 3.0
DENSE_STEP_M = 1.0
CURV_WINDOW_M = 10.0
TURN_CURVATURE = 1.0 / 40.0
WEATHER_KEYS = (
    "cloudiness", "precipitation", "precipitation_deposits", "wind_intensity", "sun_azimuth_angle",
    "sun_altitude_angle", "fog_density", "fog_distance", "wetness",
)


@dataclass
class _Edge:
    u: int
    v: int
    xy: np.ndarray  # [P,2]
    z: np.ndarray  # [P]
    width: np.ndarray  # [P]
    junction: np.ndarray  # [P] bool
    cum: np.ndarray  # [P] metres along the edge
    heading: np.ndarray  # [P] unit vectors [P,2]

    @property
    def length(self) -> float:
        return float(self.cum[-1])


class LaneGraph:
    """Directed lane graph of a ``carla.Map`` (module docstring)."""

    def __init__(self, cmap):
        import networkx as nx

        self.graph = nx.DiGraph()
        self.edges: list[_Edge] = []
        self.node_xy: list[np.ndarray] = []
        for entry, exit_ in cmap.get_topology():
            wps = [entry] + list(entry.next_until_lane_end(EDGE_STEP_M))
            xy = np.array([[w.transform.location.x, w.transform.location.y] for w in wps])
            if len(xy) < 2:
                continue
            end = exit_.transform.location
            if np.hypot(xy[-1, 0] - end.x, xy[-1, 1] - end.y) > 1e-3:
                xy = np.vstack([xy, [end.x, end.y]])
                wps.append(wps[-1])
            z = np.array([w.transform.location.z for w in wps])
            width = np.array([w.lane_width for w in wps])
            junc = np.array([w.is_junction for w in wps])
            steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
            keep = np.concatenate([[True], steps > 1e-6])
            xy, z, width, junc = xy[keep], z[keep], width[keep], junc[keep]
            if len(xy) < 2:
                continue
            cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
            d = np.gradient(xy, axis=0)
            heading = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
            u, v = self._node(xy[0]), self._node(xy[-1])
            e = _Edge(u, v, xy, z, width, junc, cum, heading)
            idx = len(self.edges)
            self.edges.append(e)
            if self.graph.has_edge(u, v) and self.graph[u][v]["weight"] <= e.length:
                continue
            self.graph.add_edge(u, v, weight=e.length, edge=idx)
        self._all_xy = np.vstack([e.xy for e in self.edges])
        self._all_edge = np.concatenate([np.full(len(e.xy), i) for i, e in enumerate(self.edges)])
        self._all_idx = np.concatenate([np.arange(len(e.xy)) for e in self.edges])
        self._all_heading = np.vstack([e.heading for e in self.edges])
        self._cache: dict[int, dict[int, float]] = {}

    def _node(self, xy: np.ndarray) -> int:
        for i, p in enumerate(self.node_xy):
            if abs(p[0] - xy[0]) < NODE_MERGE_M and abs(p[1] - xy[1]) < NODE_MERGE_M:
                return i
        self.node_xy.append(np.asarray(xy, float))
        self.graph.add_node(len(self.node_xy) - 1)
        return len(self.node_xy) - 1

    def distances_from(self, node: int) -> dict[int, float]:
        """Shortest driving distances (metres) from ``node`` to every reachable node (Dijkstra, cached)."""
        import networkx as nx

        if node not in self._cache:
            self._cache[node] = nx.single_source_dijkstra_path_length(self.graph, node, weight="weight")
        return self._cache[node]

    def path(self, u: int, v: int) -> list[int]:
        """Edge indices of the shortest path from node ``u`` to node ``v`` (A*, straight-line heuristic)."""
        import networkx as nx

        nodes = nx.astar_path(self.graph, u, v, heuristic=lambda a, b: float(np.linalg.norm(self.node_xy[a] - self.node_xy[b])), weight="weight")
        return [self.graph[a][b]["edge"] for a, b in zip(nodes[:-1], nodes[1:])]

    def candidates(self, xy: np.ndarray, yaw_deg: float | None, cmap=None) -> list[tuple[int, int, float]]:
        """(edge, point index, distance m) lane positions for a keypoint: nearest point per edge within SNAP_M
        whose heading is within 90 degrees of ``yaw_deg`` (when given), nearest first."""
        d = np.linalg.norm(self._all_xy - xy, axis=1)
        ok = d <= SNAP_M
        if yaw_deg is not None:
            h = np.array([math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))])
            ok &= self._all_heading @ h > 0.0
        best: dict[int, tuple[int, float]] = {}
        for j in np.flatnonzero(ok):
            e = int(self._all_edge[j])
            if e not in best or d[j] < best[e][1]:
                best[e] = (int(self._all_idx[j]), float(d[j]))
        out = sorted(((e, i, dist) for e, (i, dist) in best.items()), key=lambda t: t[2])
        return out[:6]


def _lane_graph(town: Town) -> LaneGraph:
    g = town.meta.get("_lane_graph")
    if g is None:
        g = LaneGraph(town.carla_map)
        town.meta["_lane_graph"] = g
    return g


def _transition(g: LaneGraph, a: tuple[int, int, float], b: tuple[int, int, float]) -> float:
    """Driving distance (metres) from lane position a to lane position b (inf if unreachable)."""
    ea, ia, _ = a
    eb, ib, _ = b
    Ea, Eb = g.edges[ea], g.edges[eb]
    if ea == eb and ib >= ia:
        return float(Eb.cum[ib] - Ea.cum[ia])
    dist = g.distances_from(Ea.v).get(Eb.u)
    if dist is None:
        return math.inf
    return float(Ea.length - Ea.cum[ia] + dist + Eb.cum[ib])


def _pieces(g: LaneGraph, a, b) -> list[tuple[int, int, int]]:
    """(edge, i0, i1) lane-centre pieces driven from position a to position b (inclusive indices)."""
    ea, ia, _ = a
    eb, ib, _ = b
    if ea == eb and ib >= ia:
        return [(ea, ia, ib)]
    Ea, Eb = g.edges[ea], g.edges[eb]
    out = [(ea, ia, len(Ea.xy) - 1)]
    if Ea.v != Eb.u:
        out += [(e, 0, len(g.edges[e].xy) - 1) for e in g.path(Ea.v, Eb.u)]
    out.append((eb, 0, ib))
    return out


def label_segments(xy: np.ndarray, in_junction: np.ndarray, step: float = DENSE_STEP_M) -> np.ndarray:
    """Segment labels [N] ("straight" | "turn" | "junction") of a dense path xy [N,2] (module docstring)."""
    n = len(xy)
    if n < 2:
        return np.array(["junction" if j else "straight" for j in in_junction], dtype="<U8")
    d = np.diff(xy, axis=0)
    hd = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    heading = np.concatenate([hd, hd[-1:]])  # [N] radians
    half = max(1, int(round(CURV_WINDOW_M / 2 / step)))
    lo = np.clip(np.arange(n) - half, 0, n - 1)
    hi = np.clip(np.arange(n) + half, 0, n - 1)
    span = np.maximum((hi - lo) * step, step)
    curvature = np.abs(heading[hi] - heading[lo]) / span  # [N] 1/m
    labels = np.where(curvature >= TURN_CURVATURE, "turn", np.where(in_junction, "junction", "straight"))
    return labels.astype("<U8")


def densify(town: Town, keypoints: np.ndarray, route_id: int, source: str | Path | None = None) -> dict[str, np.ndarray]:
    """Dense 1 m path through the lane graph for keypoints [K,6] (x, y, z, pitch, roll, yaw; CARLA world).

    Returns {"xy" [N,2], "z", "yaw" (deg, heading of travel), "s" (m), "lane_width" (m), "segment"}.
    """
    g = _lane_graph(town)
    where = f"route {route_id}"
    if len(keypoints) < 2:
        raise BevbenchError("a route needs at least 2 waypoints", path=source, field=where)
    cands = []
    for k, kp in enumerate(keypoints):
        c = g.candidates(kp[:2], float(kp[5]))
        if not c:
            c = g.candidates(kp[:2], None)
        if not c:
            raise BevbenchError(f"waypoint {k} at ({kp[0]:.1f}, {kp[1]:.1f}) is more than {SNAP_M} m from any driving lane", path=source, field=where)
        cands.append(c)
    # Viterbi over candidate lane positions
    cost = [np.array([c[2] * 1e-3 for c in cands[0]])]
    back: list[np.ndarray] = []
    for k in range(1, len(cands)):
        prev, cur = cands[k - 1], cands[k]
        T = np.array([[_transition(g, a, b) for b in cur] for a in prev])  # [P,C]
        tot = cost[-1][:, None] + T
        bi = np.argmin(tot, axis=0)
        best = tot[bi, np.arange(len(cur))]
        if not np.any(np.isfinite(best)):
            raise BevbenchError(f"waypoint {k} cannot be reached from waypoint {k - 1} along the lanes", path=source, field=where)
        cost.append(best + np.array([c[2] * 1e-3 for c in cur]))
        back.append(bi)
    choice = [int(np.argmin(cost[-1]))]
    for bi in reversed(back):
        choice.append(int(bi[choice[-1]]))
    choice.reverse()
    pos = [cands[k][c] for k, c in enumerate(choice)]
    xs, zs, ws, js = [], [], [], []
    for k in range(1, len(pos)):
        for e, i0, i1 in _pieces(g, pos[k - 1], pos[k]):
            E = g.edges[e]
            sl = slice(i0, i1 + 1)
            xs.append(E.xy[sl])
            zs.append(E.z[sl])
            ws.append(E.width[sl])
            js.append(E.junction[sl])
    xy = np.vstack(xs)
    z, w, j = np.concatenate(zs), np.concatenate(ws), np.concatenate(js)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], step > 1e-6])
    xy, z, w, j = xy[keep], z[keep], w[keep], j[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    total = float(cum[-1])
    if total < DENSE_STEP_M:
        raise BevbenchError("route is shorter than 1 m", path=source, field=where)
    s = np.arange(0.0, total, DENSE_STEP_M)
    if total - s[-1] > 1e-6:
        s = np.append(s, total)
    nearest = np.clip(np.searchsorted(cum, s), 0, len(cum) - 1)
    dxy = np.stack([np.interp(s, cum, xy[:, 0]), np.interp(s, cum, xy[:, 1])], -1)
    dz = np.interp(s, cum, z)
    dj = j[nearest]
    d = np.gradient(dxy, axis=0)
    yaw = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    return {"xy": dxy, "z": dz, "yaw": yaw, "s": s, "lane_width": w[nearest], "segment": label_segments(dxy, dj)}


# ----------------------------------------------------------------------------------------------- XML
def _num(el: ET.Element, key: str, path, where: str, default: float | None = None) -> float:
    raw = el.get(key)
    if raw is None:
        if default is not None:
            return default
        raise BevbenchError(f"missing attribute {key!r}", path=path, field=where)
    try:
        v = float(raw)
    except ValueError as exc:
        raise BevbenchError(f"attribute {key}={raw!r} is not a number", path=path, field=where) from exc
    if not math.isfinite(v):
        raise BevbenchError(f"attribute {key}={raw!r} is not finite", path=path, field=where)
    return v


def read_routes_xml(path: str | Path) -> list[dict]:
    """Parse a leaderboard 1.0 route file: [{"id", "town", "keypoints" [K,6] (x,y,z,pitch,roll,yaw), "weather"}]."""
    path = Path(path)
    if not path.is_file():
        raise BevbenchError("route file not found", path=path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise BevbenchError(f"malformed route XML ({exc})", path=path, field="routes") from exc
    if root.tag != "routes":
        raise BevbenchError(f"root element is <{root.tag}>, expected <routes>", path=path, field="routes")
    out = []
    for r_el in root.findall("route"):
        rid_raw = r_el.get("id")
        try:
            rid = int(rid_raw)
        except (TypeError, ValueError) as exc:
            raise BevbenchError(f"route id {rid_raw!r} is not an integer", path=path, field="route.id") from exc
        town = r_el.get("town")
        if not town:
            raise BevbenchError("missing attribute 'town'", path=path, field=f"route {rid}")
        kps = []
        for k, w_el in enumerate(r_el.findall("waypoint")):
            where = f"route {rid} waypoint {k}"
            kps.append([_num(w_el, "x", path, where), _num(w_el, "y", path, where), _num(w_el, "z", path, where, 0.0),
                        _num(w_el, "pitch", path, where, 0.0), _num(w_el, "roll", path, where, 0.0), _num(w_el, "yaw", path, where, 0.0)])
        weather = {}
        w_el = r_el.find("weather")
        if w_el is not None:
            for key, raw in w_el.attrib.items():
                weather[key] = _num(w_el, key, path, f"route {rid} weather")
        out.append({"id": rid, "town": town, "keypoints": np.asarray(kps, float).reshape(-1, 6), "weather": weather})
    return out


def write_routes_xml(routes: list[Route], path) -> None:
    """Write routes as a CARLA Leaderboard 1.0 route file (sparse keypoints + weather), atomically."""
    from bevbench.io import atomic_write_text

    root = ET.Element("routes")
    for r in routes:
        r_el = ET.SubElement(root, "route", {"id": str(int(r.route_id)), "town": r.town})
        if r.weather:
            ET.SubElement(r_el, "weather", {k: repr(float(v)) for k, v in r.weather.items()})
        for x, y, z, pitch, roll, yaw in np.asarray(r.keypoints, float):
            ET.SubElement(r_el, "waypoint", {"pitch": repr(float(pitch)), "roll": repr(float(roll)), "x": repr(float(x)),
                                             "y": repr(float(y)), "yaw": repr(float(yaw)), "z": repr(float(z))})
    ET.indent(root, space="   ")
    atomic_write_text(path, '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n")


def make_route(town: Town, route_id: int, keypoints: np.ndarray, weather: dict | None = None, source=None) -> Route:
    """Densify keypoints [K,6] into a :class:`Route` of ``town``."""
    d = densify(town, np.asarray(keypoints, float), route_id, source)
    return Route(town=town.name, route_id=int(route_id), keypoints=np.asarray(keypoints, float), xy=d["xy"], z=d["z"],
                 yaw=d["yaw"], s=d["s"], lane_width=d["lane_width"], segment=d["segment"], weather=dict(weather or {}))


# ----------------------------------------------------------------------------------------------- procedural routes
ROUTE_LENGTH_M = (500.0, 1100.0)


def _walk(g: LaneGraph, rng: np.random.Generator, target: float) -> list[int] | None:
    """A random walk over lane-graph edges (no immediate repeats of an edge) of about ``target`` metres."""
    starts = [i for i, e in enumerate(g.edges) if not e.junction.any() and e.length > 30.0]
    e = int(rng.choice(starts))
    path, total = [e], g.edges[e].length
    visits: dict[int, int] = {e: 1}
    while total < target:
        u = g.edges[path[-1]].v
        nxt = [g.graph[u][v]["edge"] for v in g.graph.successors(u)]
        if not nxt:
            return None
        # prefer edges driven least often (spreads the route over the town)
        least = min(visits.get(n, 0) for n in nxt)
        nxt = [n for n in nxt if visits.get(n, 0) == least]
        e = int(rng.choice(sorted(nxt)))
        path.append(e)
        visits[e] = visits.get(e, 0) + 1
        total += g.edges[e].length
    while g.edges[path[-1]].junction.any() or g.edges[path[-1]].length < 12:
        path.pop()
    return path


def procedural_routes(town: Town, n: int = 10, seed: int = 0) -> list[tuple[int, np.ndarray]]:
    """``n`` deterministic routes (id, keypoints [K,6]) of 500-1,100 m by random walks on the lane graph.

    Keypoints like the leaderboard's: the start, 5 m after each junction exit, and the end (the shortest path
    between consecutive keypoints is the walked one). Seeded by (seed, town name).
    """
    g = _lane_graph(town)
    rng = np.random.default_rng([seed, zlib.crc32(town.name.encode())])
    out = []
    rid = 0
    tries = 0
    while rid < n and tries < 50 * n:
        tries += 1
        target = float(rng.uniform(650.0, 950.0))
        path = _walk(g, rng, target)
        if not path:
            continue
        pts = []
        first = g.edges[path[0]]
        i0 = min(len(first.xy) - 1, int(np.searchsorted(first.cum, 5.0)))
        pts.append((path[0], i0))
        for a, b in zip(path[:-1], path[1:]):
            if g.edges[a].junction.any() and not g.edges[b].junction.any():
                i = min(len(g.edges[b].xy) - 1, int(np.searchsorted(g.edges[b].cum, 5.0)))
                pts.append((b, i))
        last = g.edges[path[-1]]
        pts.append((path[-1], int(np.searchsorted(last.cum, last.length - 5.0))))
        kps = []
        for e, i in pts:
            E = g.edges[e]
            yaw = math.degrees(math.atan2(E.heading[i, 1], E.heading[i, 0]))
            kps.append([E.xy[i, 0], E.xy[i, 1], float(E.z[i]), 0.0, 0.0, yaw])
        kps = np.asarray(kps)
        try:
            dense = densify(town, kps, rid)
        except BevbenchError:
            continue
        if not (ROUTE_LENGTH_M[0] <= dense["s"][-1] <= ROUTE_LENGTH_M[1]):
            continue
        out.append((rid, kps))
        rid += 1
    if rid < n:
        raise BevbenchError(f"could not generate {n} routes of {ROUTE_LENGTH_M[0]:.0f}-{ROUTE_LENGTH_M[1]:.0f} m", path=town.source, field="routes")
    return out


def procedural_weather(route_id: int, seed: int = 0) -> dict[str, float]:
    """A leaderboard-style weather block for a procedural route (deterministic)."""
    rng = np.random.default_rng([seed, 7919, route_id])
    return {
        "cloudiness": float(round(rng.uniform(0, 60), 1)), "precipitation": 0.0, "precipitation_deposits": 0.0,
        "wind_intensity": float(round(rng.uniform(0, 30), 1)), "sun_azimuth_angle": float(round(rng.uniform(0, 360), 1)),
        "sun_altitude_angle": float(round(rng.uniform(15, 75), 1)), "fog_density": 0.0, "fog_distance": 0.0,
        "wetness": float(round(rng.uniform(0, 20), 1)),
    }


def load_routes(town: Town, routes_file=None, route_ids: list[int] | None = None) -> list[Route]:
    """Routes of ``town``: its 10 embedded procedural routes (ids 0..9) when ``routes_file`` is None, else the
    leaderboard XMLs' routes whose ``town`` attribute equals ``town.name`` (``routes_file``: one path or a list,
    e.g. ``routes_training.xml`` and ``routes_testing.xml``; the same town and id in two files is an error);
    densified at 1 m (module docstring). ``route_ids`` selects some (an unknown id is a BevbenchError listing
    the available ones)."""
    if routes_file is None:
        specs = [{"id": rid, "keypoints": kps, "weather": procedural_weather(rid), "source": f"{town.name} (procedural routes)"}
                 for rid, kps in procedural_routes(town)]
        source = f"{town.name} (procedural routes)"
    else:
        files = [routes_file] if isinstance(routes_file, (str, Path)) else list(routes_file)
        specs, seen = [], {}
        for f in files:
            for r in read_routes_xml(f):
                if r["town"] != town.name:
                    continue
                if r["id"] in seen:
                    raise BevbenchError(f"{town.name} route {r['id']} is also in {seen[r['id']]}", path=f, field="route.id")
                seen[r["id"]] = str(f)
                specs.append(r | {"source": f})
        source = ", ".join(str(f) for f in files)
        if not specs:
            raise BevbenchError(f"no route with town={town.name!r}", path=source, field="route.town")
    if route_ids is not None:
        have = {r["id"]: r for r in specs}
        missing = [i for i in route_ids if i not in have]
        if missing:
            raise BevbenchError(f"route ids {missing} not found; available: {sorted(have)}", path=source, field="route.id")
        specs = [have[i] for i in route_ids]
    else:
        specs = sorted(specs, key=lambda r: r["id"])
    return [make_route(town, r["id"], r["keypoints"], r["weather"], r["source"]) for r in specs]


# ----------------------------------------------------------------------------------------------- poses
def _check_s(route: Route, s_m: float) -> float:
    s_m = float(s_m)
    if not (math.isfinite(s_m) and -1e-6 <= s_m <= route.length_m + 1e-6):
        raise BevbenchError(f"s={s_m} m outside the route (0..{route.length_m:.1f} m)", field=f"{route.town} route {route.route_id} s_m")
    return min(max(s_m, 0.0), route.length_m)


def frame_pose(route: Route, s_m: float) -> dict:
    """Ego pose {"x","y","z","pitch","yaw","roll"} (CARLA world; metres, degrees) at ``s_m`` metres along the
    dense route, linearly interpolated (yaw on the unwrapped heading, wrapped to (-180, 180]); pitch and roll
    are 0 (flat towns)."""
    s = _check_s(route, s_m)
    yaw_u = np.degrees(np.unwrap(np.radians(route.yaw)))
    yaw = float(np.interp(s, route.s, yaw_u))
    yaw = (yaw + 180.0) % 360.0 - 180.0
    if yaw == -180.0:
        yaw = 180.0
    return {"x": float(np.interp(s, route.s, route.xy[:, 0])), "y": float(np.interp(s, route.s, route.xy[:, 1])),
            "z": float(np.interp(s, route.s, route.z)), "pitch": 0.0, "yaw": yaw, "roll": 0.0}


def segment_at(route: Route, s_m: float) -> str:
    """Segment label ("straight" | "turn" | "junction") of the dense point nearest to ``s_m`` metres."""
    s = _check_s(route, s_m)
    i = int(np.clip(np.round(np.interp(s, route.s, np.arange(len(route.s)))), 0, len(route.s) - 1))
    return str(route.segment[i])
