"""Parked vehicles: moved to the curb once per town, hidden on the routes they would block.

:func:`park_at_curb` shifts each scene object of kind ``"vehicle"`` sideways so that its outer side stands
:data:`CURB_GAP_M` from the nearest edge of the paved surface in the world raster; :func:`path_clearance_mask`
gives the ones whose footprint comes within :data:`ROUTE_CLEARANCE_M` of a route's dense path (the renderer's
``route_hidden``; the generator does not draw those on that route). Both work on oriented footprint boxes.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from bevbench.towns.town import SceneObject

CURB_GAP_M = 0.15  # parked vehicles: gap between the outer side and the road edge, metres
ROUTE_CLEARANCE_M = 1.5  # parked vehicles closer than this to a route's dense path are hidden on that route, metres


def oriented_box(fp: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Oriented bounding box of a footprint [N,2] (metres) along its longest edge: centre [2], unit long axis
    [2], half length and half width (metres). Exact for the rectangles of parked vehicles."""
    edges = np.roll(fp, -1, axis=0) - fp
    e = edges[int(np.argmax(np.hypot(edges[:, 0], edges[:, 1])))]
    ax = e / max(float(np.hypot(e[0], e[1])), 1e-9)
    nrm = np.array([-ax[1], ax[0]])
    lx, ly = fp @ ax, fp @ nrm
    cx, cy = 0.5 * (lx.max() + lx.min()), 0.5 * (ly.max() + ly.min())
    return cx * ax + cy * nrm, ax, 0.5 * float(lx.max() - lx.min()), 0.5 * float(ly.max() - ly.min())


def park_at_curb(scene: list[SceneObject], raster, *, gap_m: float = CURB_GAP_M, reach_m: float = 3.0) -> list[SceneObject]:
    """Move each parked vehicle (kind ``"vehicle"``) sideways so that its outer long side stands ``gap_m``
    metres from the curb: the nearer edge of the paved surface (raster ``road`` or ``shoulder``, not
    ``sidewalk``), looked for up to ``reach_m`` metres beyond the vehicle's side, at its centre and both
    ends. Vehicles off the road, or without an edge within reach, stay where they are. Returns a new list
    (the other objects are the same objects)."""
    road = (np.asarray(raster.layer("road")) | np.asarray(raster.layer("shoulder"))) & (np.asarray(raster.layer("sidewalk")) == 0)
    ids = [i for i, o in enumerate(scene) if o.kind == "vehicle"]
    if not ids:
        return list(scene)
    boxes = [oriented_box(np.asarray(scene[i].footprint, np.float64).reshape(-1, 2)) for i in ids]
    centre = np.array([b[0] for b in boxes])  # [V,2]
    ax = np.array([b[1] for b in boxes])  # [V,2] long axis
    nrm = np.stack([-ax[:, 1], ax[:, 0]], -1)  # [V,2] lateral
    hl = np.array([b[2] for b in boxes])
    hw = np.array([b[3] for b in boxes])
    step = 0.5 * float(raster.resolution)
    t = np.arange(0.0, reach_m + hw.max() + step, step)  # [T] metres from the centre line of the vehicle
    along = np.stack([-0.8 * hl, np.zeros_like(hl), 0.8 * hl], -1)  # [V,3] stations along the vehicle
    edge = np.full((len(ids), 2), np.inf)  # [V, side] metres from the centre line to the road edge
    for si, sgn in enumerate((1.0, -1.0)):
        p = centre[:, None, None, :] + along[:, :, None, None] * ax[:, None, None, :] + sgn * t[None, None, :, None] * nrm[:, None, None, :]
        cr = raster.world_to_pixel(p.reshape(-1, 2)).round().astype(np.int64)  # [V*3*T, 2] (col, row)
        inside = (cr[:, 0] >= 0) & (cr[:, 0] < road.shape[1]) & (cr[:, 1] >= 0) & (cr[:, 1] < road.shape[0])
        on = np.zeros(len(cr), bool)
        on[inside] = road[cr[inside, 1], cr[inside, 0]] > 0
        on = on.reshape(len(ids), 3, len(t))
        off = ~on
        first = np.where(off.any(-1), np.argmax(off, axis=-1), len(t))  # [V,3] first sample off the road
        d = np.where(first < len(t), t[np.minimum(first, len(t) - 1)] - 0.5 * step, np.inf)
        d[~on[:, :, 0]] = np.inf  # a station that is itself off the road tells nothing
        edge[:, si] = d.min(-1)
    side = np.argmin(edge, axis=1)  # 0: towards +nrm, 1: towards -nrm
    dist = edge[np.arange(len(ids)), side]
    ok = np.isfinite(dist) & (dist <= reach_m + hw)
    shift = np.where(ok, dist - hw - gap_m, 0.0) * np.where(side == 0, 1.0, -1.0)  # [V] metres along nrm
    out = list(scene)
    for k, i in enumerate(ids):
        if shift[k] != 0.0:
            o = scene[i]
            out[i] = replace(o, footprint=np.asarray(o.footprint, np.float64).reshape(-1, 2) + shift[k] * nrm[k])
    return out


def path_clearance_mask(scene: list[SceneObject], path_xy: np.ndarray, clearance_m: float = ROUTE_CLEARANCE_M,
                        kinds: tuple[str, ...] = ("vehicle",)) -> np.ndarray:
    """Which objects [len(scene)] bool of ``kinds`` come within ``clearance_m`` metres of the polyline
    ``path_xy`` [N,2] (world metres, e.g. a route's dense path): distance from the path (resampled every
    0.2 m) to each object's oriented footprint box. One vectorised pass per call."""
    out = np.zeros(len(scene), bool)
    ids = [i for i, o in enumerate(scene) if o.kind in kinds]
    p = np.asarray(path_xy, np.float64).reshape(-1, 2)
    if not ids or len(p) == 0:
        return out
    if len(p) > 1:
        seg = np.hypot(*np.diff(p, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        q = np.arange(0.0, s[-1] + 0.2, 0.2)
        p = np.stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])], -1)  # [M,2]
    boxes = [oriented_box(np.asarray(scene[i].footprint, np.float64).reshape(-1, 2)) for i in ids]
    centre = np.array([b[0] for b in boxes])  # [V,2]
    ax = np.array([b[1] for b in boxes])
    half = np.array([[b[2], b[3]] for b in boxes])  # [V,2] half length, half width
    hit = np.zeros(len(ids), bool)
    lo, hi = p.min(0) - clearance_m, p.max(0) + clearance_m
    reach = np.hypot(half[:, 0], half[:, 1])
    cand = np.flatnonzero(np.all((centre + reach[:, None] >= lo) & (centre - reach[:, None] <= hi), axis=1))
    for c0 in range(0, len(cand), 64):  # [64, M] blocks keep memory small on long routes
        v = cand[c0 : c0 + 64]
        d = p[None, :, :] - centre[v, None, :]  # [v,M,2]
        lx = np.abs(d[..., 0] * ax[v, None, 0] + d[..., 1] * ax[v, None, 1]) - half[v, None, 0]
        ly = np.abs(-d[..., 0] * ax[v, None, 1] + d[..., 1] * ax[v, None, 0]) - half[v, None, 1]
        dist = np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))  # [v,M] metres to the box (0 inside)
        hit[v] = dist.min(axis=1) < clearance_m
    out[np.asarray(ids)[hit]] = True
    return out
