"""World-frame semantic raster of a town (:class:`~bevbench.towns.town.WorldRaster`, :data:`RASTER_LAYERS`).

Pixel (row, col) has its centre at world ``x = x0 + col * res``, ``y = y0 + row * res`` (CARLA world metres,
an unmirrored top view: x right, y down). Default ``res`` = 0.1 m/px (``TownConfig.raster_resolution``).

* **road / sidewalk / shoulder**: each lane (one road, section and lane id) is a strip polygon through its
  centre samples offset by +-width/2 along the lane normal, extended by half a sample step at both ends so that
  consecutive lanes meet without seams, filled with ``cv2.fillPoly`` at 1/8 px sub-pixel precision (a pixel
  is set when its centre is inside). ``road`` = driving lanes, junction connectors included; ``sidewalk`` =
  sidewalk lanes; ``shoulder`` = shoulder, border, curb, parking, biking, median and restricted lanes.
* **lane** (markings as painted): the driving lanes' left and right lane markings from the waypoints. Only
  painted types are drawn: ``Solid``, ``Broken``, the double types (two lines ``width`` apart) and
  ``BottsDots`` (0.3 m dots every 1.2 m); ``NONE``, ``Other``, ``Grass`` and ``Curb`` are not paint. Each line
  has the marking's own width (``LaneMarking.width``; 0.15 m when the file gives none, CARLA's usual). Broken
  lines follow CARLA's pattern: 3 m of paint then a 6 m gap, phased by the road's s coordinate so the two
  lanes sharing a centre line paint the same dashes. ``lane_yellow`` is the yellow subset. The centre line of
  every painted piece is kept (``WorldRaster.markings``) so :func:`marking_layer` can redraw the markings at
  another width (the study's 0.4 m lane labels, :mod:`bevbench.towns.bev`).
"""
from __future__ import annotations

import cv2
import numpy as np

from bevbench.towns.town import RASTER_LAYERS, LaneSamples, WorldRaster

SHIFT = 3  # cv2 sub-pixel bits (1/8 px)
DASH_M, GAP_M = 3.0, 6.0  # broken line: paint, gap (metres)
DOTS_M, DOTS_GAP_M = 0.3, 0.9  # BottsDots
DEFAULT_LINE_WIDTH_M = 0.15
MARGIN_M = 20.0  # raster margin around the lanes (room for the 3D scene)
SHOULDER_TYPES = ("Shoulder", "Border", "Curb", "Parking", "Biking", "Median", "Restricted")
#: painted marking types -> list of (line offset in line widths across the edge, pattern)
PAINT = {
    "Solid": [(0.0, "solid")],
    "Broken": [(0.0, "broken")],
    "SolidSolid": [(-1.0, "solid"), (1.0, "solid")],
    "SolidBroken": [(-1.0, "solid"), (1.0, "broken")],
    "BrokenSolid": [(-1.0, "broken"), (1.0, "solid")],
    "BrokenBroken": [(-1.0, "broken"), (1.0, "broken")],
    "BottsDots": [(0.0, "dots")],
}


def _runs(keys: np.ndarray) -> list[np.ndarray]:
    """Split index order ``keys``-sorted rows into runs of equal key (keys: [N,K] int)."""
    if len(keys) == 0:
        return []
    change = np.any(np.diff(keys, axis=0) != 0, axis=1)
    return np.split(np.arange(len(keys)), np.flatnonzero(change) + 1)


def _normals(yaw_deg: np.ndarray) -> np.ndarray:
    """Unit right-normals [N,2] of headings (CARLA: right of yaw is (-sin, cos))."""
    r = np.radians(yaw_deg)
    return np.stack([-np.sin(r), np.cos(r)], -1)


def _strip(centre: np.ndarray, normal: np.ndarray, half_left: np.ndarray, half_right: np.ndarray, extend: float) -> np.ndarray | None:
    """Polygon [2N+...,2] of a strip along ``centre`` [N,2]: offsets -half_left / +half_right along ``normal``."""
    if len(centre) == 0:
        return None
    c = centre.copy()
    n = normal
    if len(c) >= 2 and extend > 0:
        t0 = c[0] - c[1]
        t1 = c[-1] - c[-2]
        n0, n1 = np.linalg.norm(t0), np.linalg.norm(t1)
        if n0 > 1e-9 and n1 > 1e-9:
            c = np.vstack([c[0] + t0 / n0 * extend, c, c[-1] + t1 / n1 * extend])
            n = np.vstack([n[:1], n, n[-1:]])
            half_left = np.concatenate([half_left[:1], half_left, half_left[-1:]])
            half_right = np.concatenate([half_right[:1], half_right, half_right[-1:]])
    elif len(c) == 1:
        return None
    left = c - n * half_left[:, None]
    right = c + n * half_right[:, None]
    return np.vstack([left, right[::-1]])


def _fill(img: np.ndarray, polys: list[np.ndarray], origin, res: float) -> None:
    """Fill world-metre polygons into ``img`` (each polygon on its own: cv2 uses even-odd within one call)."""
    scale = float(1 << SHIFT) / res
    for poly in polys:
        pts = np.round((poly - origin) * scale).astype(np.int32)
        cv2.fillPoly(img, [pts], 1, lineType=cv2.LINE_8, shift=SHIFT)


def raster_geometry(lanes: LaneSamples, resolution: float, margin_m: float = MARGIN_M) -> tuple[tuple[float, float], tuple[int, int]]:
    """Raster origin (world x0, y0 of pixel centre (0,0), metres, a multiple of ``resolution``) and (H, W)."""
    half = lanes.width[:, None] / 2.0 + 0.5
    lo = (lanes.xy - half).min(0) - margin_m
    hi = (lanes.xy + half).max(0) + margin_m
    origin = (float(np.floor(lo[0] / resolution) * resolution), float(np.floor(lo[1] / resolution) * resolution))
    w = int(np.ceil((hi[0] - origin[0]) / resolution)) + 1
    h = int(np.ceil((hi[1] - origin[1]) / resolution)) + 1
    return origin, (h, w)


def rasterise(lanes: LaneSamples, road_s: np.ndarray, marking_widths: tuple[np.ndarray, np.ndarray], resolution: float = 0.1, step_m: float = 0.25) -> WorldRaster:
    """Rasterise lane samples into a :class:`WorldRaster` (uint8 {0,1} [L,H,W], module docstring for rules).

    ``road_s`` [N] is each sample's road s coordinate (metres, dash phase); ``marking_widths`` the left/right
    marking widths [N] in metres; ``step_m`` the sample spacing (seams are closed by half of it).
    """
    origin, (h, w) = raster_geometry(lanes, resolution)
    layers = np.zeros((len(RASTER_LAYERS), h, w), np.uint8)
    o = np.asarray(origin)
    order = np.lexsort((road_s, lanes.lane_id, lanes.section_id, lanes.road_id))
    keys = np.stack([lanes.road_id[order], lanes.section_id[order], lanes.lane_id[order]], -1)
    normals_all = _normals(lanes.yaw)
    polys: dict[str, list[np.ndarray]] = {"road": [], "sidewalk": [], "shoulder": []}
    paint: dict[str, list[np.ndarray]] = {"lane": [], "lane_yellow": []}
    markings: list[tuple[np.ndarray, np.ndarray]] = []
    lw, rw = marking_widths
    for run in _runs(keys):
        idx = order[run]
        kind = str(lanes.lane_type[idx[0]])
        layer = "road" if kind == "Driving" else "sidewalk" if kind == "Sidewalk" else "shoulder" if kind in SHOULDER_TYPES else None
        if layer is None:
            continue
        # split at gaps (a lane that disappears and comes back inside one section)
        gaps = np.flatnonzero(np.linalg.norm(np.diff(lanes.xy[idx], axis=0), axis=1) > 3 * step_m) + 1
        for piece in np.split(idx, gaps):
            half = lanes.width[piece] / 2.0
            poly = _strip(lanes.xy[piece], normals_all[piece], half, half, step_m / 2 + 0.02)
            if poly is not None:
                polys[layer].append(poly)
            if layer != "road":
                continue
            for side, sign in (("left", -1.0), ("right", 1.0)):
                types = (lanes.left_marking if side == "left" else lanes.right_marking)[piece]
                colors = (lanes.left_marking_color if side == "left" else lanes.right_marking_color)[piece]
                widths = (lw if side == "left" else rw)[piece]
                edge = lanes.xy[piece] + normals_all[piece] * (sign * half)[:, None]
                tkeys = np.stack([np.unique(types, return_inverse=True)[1], np.unique(colors, return_inverse=True)[1]], -1)
                for sub in _runs(tkeys):
                    mtype = str(types[sub[0]])
                    if mtype not in PAINT:
                        continue
                    yellow = str(colors[sub[0]]) == "Yellow"
                    width = float(widths[sub[0]]) if widths[sub[0]] > 0 else DEFAULT_LINE_WIDTH_M
                    s = road_s[piece][sub]
                    for offset, pattern in PAINT[mtype]:
                        if pattern == "solid":
                            on = np.ones(len(sub), bool)
                        elif pattern == "broken":
                            on = np.mod(s, DASH_M + GAP_M) < DASH_M
                        else:
                            on = np.mod(s, DOTS_M + DOTS_GAP_M) < DOTS_M + step_m / 2
                        line = edge[sub] + normals_all[piece][sub] * (offset * width)
                        nrm = normals_all[piece][sub]
                        breaks = np.flatnonzero(np.diff(on.astype(np.int8)) != 0) + 1
                        for seg in np.split(np.arange(len(sub)), breaks):
                            if not on[seg[0]]:
                                continue
                            hw = np.full(len(seg), width / 2.0)
                            if len(seg) == 1:  # a dot or a dash cut to one sample: a short square
                                t = np.array([nrm[seg[0], 1], -nrm[seg[0], 0]]) * (step_m / 2)
                                c = line[seg[0]]
                                seg_pts, seg_n, hw = np.stack([c - t, c + t]), np.stack([nrm[seg[0]]] * 2), np.full(2, width / 2.0)
                            else:
                                seg_pts, seg_n = line[seg], nrm[seg]
                            poly = _strip(seg_pts, seg_n, hw, hw, 0.0)
                            markings.append((seg_pts, seg_n))
                            if poly is not None:
                                paint["lane"].append(poly)
                                if yellow:
                                    paint["lane_yellow"].append(poly)
    for name, plist in {**polys, **paint}.items():
        _fill(layers[RASTER_LAYERS.index(name)], plist, o, resolution)
    return WorldRaster(layers=layers, origin=origin, resolution=float(resolution), markings=markings)


def marking_layer(raster: WorldRaster, width_m: float) -> np.ndarray:
    """uint8 {0,1} [H,W] on the raster's grid: every painted line piece redrawn ``width_m`` wide about its
    centre line (the study's lane-label convention: Roach draws markings 2 px wide at 5 px/m, i.e. 0.4 m, at
    whatever width they are painted)."""
    img = np.zeros(raster.shape, np.uint8)
    # cv2.fillPoly also fills the pixels its outline passes through, which widens a band by about one pixel:
    # draw one raster pixel narrower so the filled area is width_m per metre of line
    half = max(float(width_m) - raster.resolution, raster.resolution) / 2.0
    polys = []
    for pts, nrm in raster.markings:
        hw = np.full(len(pts), half)
        # extend each piece by the width's half at both ends, like a line drawn with a square pen
        poly = _strip(pts, nrm, hw, hw, half)
        if poly is not None:
            polys.append(poly)
    _fill(img, polys, np.asarray(raster.origin), raster.resolution)
    return img
