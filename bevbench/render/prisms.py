"""Scene objects prepared for drawing: prisms with facade detail, and flat tables over all of them.

Every :class:`~bevbench.towns.town.SceneObject` (a footprint polygon extruded from ``z0`` to ``z1``) becomes a
:class:`Prism` once per town: its vertices, outward side normals and colours, and the facade detail quads
drawn on its sides -- window grids of the town style's facade materials (bands, frames, panes;
:func:`_facade_quads`) and the glass, wheels and lights of vehicles (:func:`_vehicle_quads`). Tree crowns
become an ellipsoid point cloud (``mode == "blob"``), thin objects (trunks, poles) one silhouette
(``"hull"``). :class:`PrismTable` lays all prisms out as flat arrays (vertices, side faces, quads, with
start / count indices per prism) so that :mod:`bevbench.render.objects` culls, lights and projects them
for all objects at once, and picks the candidates near the ego per frame (:meth:`PrismTable.near`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bevbench.render.materials import Facade, Style, stable_seed
from bevbench.towns.town import SceneObject


@dataclass
class Prism:
    """A SceneObject prepared for drawing: vertices, outward side normals, facade detail quads (world frame)."""

    kind: str
    verts: np.ndarray  # [2N,3] world: bottom ring (z0) then top ring (z1), counter-clockwise seen from above
    normals: np.ndarray  # [N,3] outward side normals (horizontal); side i spans vertices i, i+1
    centroid: np.ndarray  # [2]
    radius: float  # metres, centroid to the farthest footprint vertex
    z0: float
    z1: float
    colour: np.ndarray  # [3] float RGB of the walls
    roof: np.ndarray  # [3] float RGB of the top face
    quads: np.ndarray  # [Q,4,3] facade detail (window frames, bands, panes, wheels, lights), in drawing order
    quad_side: np.ndarray  # [Q] int: which side face each quad lies on
    quad_colour: np.ndarray  # [Q,3] float RGB before lighting
    quad_sky: np.ndarray  # [Q] float: sky reflectance (glass > 0; painted detail 0)
    mode: str = "faces"  # "faces": shaded sides + top; "hull": thin object, one silhouette; "blob": tree crown
    quad_group: np.ndarray = None  # [Q] int: quads of one (side, layer, colour) share a group (one fillPoly)
    quad_feature: np.ndarray = None  # [Q] metres: the frame width of window frames (drawn only where visible), else 0


MODES = {"faces": 0, "hull": 1, "blob": 2}


def make_prism(obj: SceneObject, idx: int, style: Style) -> Prism | None:
    """``obj`` prepared for drawing (None for a degenerate footprint or height); ``idx`` seeds its window
    colours."""
    fp = np.asarray(obj.footprint, dtype=np.float64).reshape(-1, 2)
    if len(fp) < 3 or not np.all(np.isfinite(fp)) or not (obj.z1 > obj.z0):
        return None
    area = 0.5 * np.sum(fp[:, 0] * np.roll(fp[:, 1], -1) - np.roll(fp[:, 0], -1) * fp[:, 1])
    if abs(area) < 1e-6:
        return None
    if area < 0:
        fp = fp[::-1].copy()
    centroid = fp.mean(0)
    nxt = np.roll(fp, -1, axis=0)
    edge = nxt - fp
    n = np.stack([edge[:, 1], -edge[:, 0]], -1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    flip = np.sum(n * (0.5 * (fp + nxt) - centroid), axis=1) < 0
    n[flip] *= -1
    normals = np.concatenate([n, np.zeros((len(n), 1))], 1)
    verts = np.concatenate([np.c_[fp, np.full(len(fp), obj.z0)], np.c_[fp, np.full(len(fp), obj.z1)]])
    base = np.asarray(obj.color, np.float64)
    rng = np.random.default_rng([stable_seed("object", style.name), idx])
    facade = style.facades.get(obj.material) if obj.kind == "building" else None
    if facade is not None:
        base = base * facade.tint
    if obj.kind == "tree_crown" or obj.material == "foliage":
        base = base * style.foliage_tint
    roof = base * 0.62 if obj.kind == "building" else base * 1.05
    if facade is not None:
        detail = _facade_quads(fp, nxt, obj.z0, obj.z1, facade, rng)
    elif obj.kind == "vehicle":
        detail = _vehicle_quads(fp, nxt, obj.z0, obj.z1)
    else:
        detail = []
    # by side, then layer (bands, frames, glass on top), then colour: each (side, layer, colour) run is one
    # fillPoly (quads of one run never overlap; sides of a convex prism facing the camera never overlap)
    detail.sort(key=lambda d: (d[0], d[4], tuple(np.round(d[2], 3))))
    if detail:
        quads = np.stack([d[1] for d in detail])
        side = np.array([d[0] for d in detail], np.int64)
        qcol = np.stack([np.asarray(d[2], np.float64) for d in detail])
        qsky = np.array([d[3] for d in detail], np.float64)
        qfeat = np.array([d[5] for d in detail], np.float64)
        keys = [(d[0], d[4], tuple(np.round(d[2], 3).tolist()), float(d[3])) for d in detail]
        group = np.cumsum([0] + [int(a != b) for a, b in zip(keys[1:], keys[:-1])]).astype(np.int64)
    else:
        quads, side, qcol, qsky, qfeat = np.zeros((0, 4, 3)), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0)
        group = np.zeros(0, np.int64)
    radius = float(np.max(np.linalg.norm(fp - centroid, axis=1)))
    mode = "faces"
    if obj.kind == "tree_crown" or (obj.material == "foliage" and obj.kind != "building"):
        mode = "blob"  # an ellipsoid point cloud whose projected convex hull is the crown's silhouette
        zc, hz = 0.5 * (obj.z0 + obj.z1), 0.5 * (obj.z1 - obj.z0)
        a = np.arange(10) * 2 * np.pi / 10
        rings = []
        for t in (-0.8, -0.35, 0.1, 0.55, 0.9):
            r = radius * math.sqrt(max(0.0, 1.0 - t * t)) * 1.05
            rings.append(np.c_[centroid[0] + r * np.cos(a + t), centroid[1] + r * np.sin(a + t), np.full(10, zc + t * hz)])
        verts = np.concatenate(rings + [np.array([[centroid[0], centroid[1], obj.z0], [centroid[0], centroid[1], obj.z1]])])
    elif radius < 0.4 and not len(quads):
        mode = "hull"  # trunks and poles: one silhouette polygon
    return Prism(obj.kind, verts, normals, centroid, radius, float(obj.z0), float(obj.z1), base, roof, quads, side, qcol, qsky, mode, group, qfeat)


def _wall_quad(p0: np.ndarray, p1: np.ndarray, a: float, b: float, z_lo: float, z_hi: float) -> np.ndarray:
    """Quad [4,3] on the wall p0 -> p1 spanning fractions a..b along it and heights z_lo..z_hi (metres)."""
    q0, q1 = p0 + (p1 - p0) * a, p0 + (p1 - p0) * b
    return np.array([[q0[0], q0[1], z_lo], [q1[0], q1[1], z_lo], [q1[0], q1[1], z_hi], [q0[0], q0[1], z_hi]])


def _facade_quads(fp, nxt, z0, z1, f: Facade, rng) -> list[tuple[int, np.ndarray, tuple, float, int, float]]:
    """Window grid of a building material: (side, quad [4,3], colour, sky reflectance, layer, feature size)
    per band (layer 0) / frame (1) / pane (2); the feature size (metres) is the frame width for frames (a
    frame is left out where it would be thinner than a fraction of a pixel), 0 otherwise."""
    out = []
    height = z1 - z0
    for i, (p0, p1) in enumerate(zip(fp, nxt)):
        length = float(np.linalg.norm(p1 - p0))
        if length < 1.0:
            continue
        if f.base_band is not None and height > 3.0:
            out.append((i, _wall_quad(p0, p1, 0.0, 1.0, z0, z0 + min(0.9, 0.3 * height)), f.base_band, 0.0, 0, 0.0))
        ncol = int((length - 0.8) // f.spacing)
        if ncol < 1 or height < f.sill + f.window_h + 0.4:
            continue
        margin = (length - ncol * f.spacing) / 2.0
        r = 0
        while True:
            zb = z0 + f.sill + r * f.floor_h
            zt = zb + f.window_h
            if zt > z1 - 0.3:
                break
            for k in range(ncol):
                cx = margin + (k + 0.5) * f.spacing
                if f.frame is not None:
                    fa, fb = (cx - f.window_w / 2 - f.frame_px) / length, (cx + f.window_w / 2 + f.frame_px) / length
                    out.append((i, _wall_quad(p0, p1, fa, fb, zb - f.frame_px, zt + f.frame_px), f.frame, 0.0, 1, f.frame_px))
                a, b = (cx - f.window_w / 2) / length, (cx + f.window_w / 2) / length
                gain = float(rng.choice([0.7, 0.85, 1.0, 1.0, 1.2]))  # curtains, lit rooms, reflections
                out.append((i, _wall_quad(p0, p1, a, b, zb, zt), tuple(np.asarray(f.window) * gain), f.glass_sky, 2, 0.0))
            r += 1
    return out


VEHICLE_SIDE_MIN_M = 0.5  # vehicle sides shorter than this get no detail
VEHICLE_LONG_SIDE_M = 2.5  # vehicle sides longer than this get wheels, shorter ones lights


def _vehicle_quads(fp, nxt, z0, z1) -> list[tuple[int, np.ndarray, tuple, float, int, float]]:
    """Windows on the upper body, wheels on the long sides, lights on the short sides."""
    out = []
    h = z1 - z0
    for i, (p0, p1) in enumerate(zip(fp, nxt)):
        length = float(np.linalg.norm(p1 - p0))
        if length < VEHICLE_SIDE_MIN_M:
            continue
        long_side = length > VEHICLE_LONG_SIDE_M
        a, b = (0.14, 0.86) if long_side else (0.1, 0.9)
        out.append((i, _wall_quad(p0, p1, a, b, z0 + 0.6 * h, z0 + 0.92 * h), (34, 40, 48), 0.45, 2, 0.0))
        if long_side:
            for a, b in ((0.12, 0.27), (0.73, 0.88)):
                out.append((i, _wall_quad(p0, p1, a, b, z0, z0 + 0.36 * h), (22, 22, 24), 0.0, 1, 0.0))
        else:
            for a, b in ((0.07, 0.24), (0.76, 0.93)):
                out.append((i, _wall_quad(p0, p1, a, b, z0 + 0.38 * h, z0 + 0.5 * h), (205, 200, 186), 0.0, 1, 0.0))
    return out


#: The flat arrays of a :class:`PrismTable` by what their rows are: one per prism, vertex, side face, facade
#: quad (tables are joined or extended row block by row block, e.g. :mod:`bevbench.render.actors`).
ROW_FIELDS: dict[str, tuple[str, ...]] = {
    "prism": ("scene_index", "vehicle_mask", "centroids", "radii", "nvert", "vstart", "mode", "nside", "z0", "z1",
              "wall", "roof", "fcount", "fstart", "qcount", "qstart"),
    "vert": ("verts",),
    "face": ("face_lv", "face_normal"),
    "quad": ("quads", "quad_face", "quad_colour", "quad_sky", "quad_group", "quad_feature"),
}


class PrismTable:
    """Flat arrays over the prisms of ``scene`` (drawable objects only) for vectorised culling and drawing.

    ``prisms`` [P] and ``scene_index`` [P] (each prism's index into ``scene``); per prism ``centroids``
    [P,2], ``radii``, ``mode`` (:data:`MODES`), ``z0`` / ``z1``, ``wall`` / ``roof`` colours, vertex rows
    ``vstart`` / ``nvert`` into ``verts`` [V,3] (world), side faces ``fstart`` / ``fcount`` into ``face_lv``
    [F,4] (local vertex indices) and ``face_normal`` [F,3], facade quads ``qstart`` / ``qcount`` into
    ``quads`` [Q,4,3] with ``quad_face``, ``quad_colour``, ``quad_sky``, ``quad_group``, ``quad_feature``."""

    def __init__(self, scene: list[SceneObject], style: Style):
        prisms, src = [], []
        for i, o in enumerate(scene):
            if (p := make_prism(o, i, style)) is not None:
                prisms.append(p)
                src.append(i)
        self.prisms = prisms
        self.scene_index = np.array(src, np.int64)  # [P] index into ``scene`` of each prism
        self._build_tables()
        self._hidden: tuple = (None, None)

    def __len__(self) -> int:
        return len(self.prisms)

    def _build_tables(self) -> None:
        """Flat arrays over all prisms (vertices, side faces, facade quads) for vectorised culling and drawing."""
        ps = self.prisms
        P = len(ps)
        self.vehicle_mask = np.array([p.kind == "vehicle" for p in ps], bool).reshape(P)
        self.centroids = np.array([p.centroid for p in ps], np.float64).reshape(-1, 2)  # [P,2]
        self.radii = np.array([p.radius for p in ps], np.float64).reshape(P)
        self.nvert = np.array([len(p.verts) for p in ps], np.int64).reshape(P)
        self.vstart = np.concatenate([[0], np.cumsum(self.nvert)[:-1]]).astype(np.int64)
        self.verts = np.concatenate([p.verts for p in ps]) if ps else np.zeros((0, 3))  # [V,3] world
        self.mode = np.array([MODES[p.mode] for p in ps], np.int64).reshape(P)
        self.nside = np.array([len(p.normals) for p in ps], np.int64).reshape(P)
        self.z0 = np.array([p.z0 for p in ps], np.float64).reshape(P)
        self.z1 = np.array([p.z1 for p in ps], np.float64).reshape(P)
        self.wall = np.array([p.colour for p in ps], np.float64).reshape(P, 3)
        self.roof = np.array([p.roof for p in ps], np.float64).reshape(P, 3)
        # side faces of "faces" prisms: local vertex indices (i, i+1, top i+1, top i), outward normals
        fcount = np.where(self.mode == 0, self.nside, 0)
        self.fcount = fcount
        self.fstart = np.concatenate([[0], np.cumsum(fcount)[:-1]]).astype(np.int64)
        face_lv, face_n = [], []
        for p, nf in zip(ps, fcount.tolist()):
            if nf:
                i = np.arange(nf)
                j = (i + 1) % nf
                face_lv.append(np.stack([i, j, nf + j, nf + i], -1))
                face_n.append(p.normals)
        self.face_lv = np.concatenate(face_lv).astype(np.int64) if face_lv else np.zeros((0, 4), np.int64)  # [F,4]
        self.face_normal = np.concatenate(face_n) if face_n else np.zeros((0, 3))  # [F,3]
        # facade detail quads, per prism in drawing order, with their global face and group ids
        qcount = np.array([len(p.quads) if p.mode == "faces" else 0 for p in ps], np.int64).reshape(P)
        self.qcount = qcount
        self.qstart = np.concatenate([[0], np.cumsum(qcount)[:-1]]).astype(np.int64)
        quads, qface, qcol, qsky, qgrp, qfeat = [], [], [], [], [], []
        g0 = 0
        for k, p in enumerate(ps):
            if qcount[k]:
                quads.append(p.quads)
                qface.append(self.fstart[k] + p.quad_side)
                qcol.append(p.quad_colour)
                qsky.append(p.quad_sky)
                qgrp.append(g0 + p.quad_group)
                qfeat.append(p.quad_feature)
                g0 += int(p.quad_group.max()) + 1
        self.quads = np.concatenate(quads) if quads else np.zeros((0, 4, 3))  # [Q,4,3] world
        self.quad_face = np.concatenate(qface).astype(np.int64) if qface else np.zeros(0, np.int64)  # [Q]
        self.quad_colour = np.concatenate(qcol) if qcol else np.zeros((0, 3))  # [Q,3]
        self.quad_sky = np.concatenate(qsky) if qsky else np.zeros(0)  # [Q]
        self.quad_group = np.concatenate(qgrp).astype(np.int64) if qgrp else np.zeros(0, np.int64)  # [Q] global
        self.quad_feature = np.concatenate(qfeat) if qfeat else np.zeros(0)  # [Q] metres

    def near(self, x: float, y: float, distance: float, *, vehicles: bool = True, hidden: np.ndarray | None = None) -> np.ndarray:
        """Indices [n] of the prisms whose footprint circle comes within ``distance`` metres of world (x, y),
        without the vehicles unless ``vehicles``, nor the scene objects ``hidden`` (bool [len(scene)])."""
        if not len(self.prisms):
            return np.zeros(0, np.int64)
        near = np.hypot(self.centroids[:, 0] - x, self.centroids[:, 1] - y) - self.radii < distance
        if not vehicles:
            near &= ~self.vehicle_mask
        if hidden is not None:
            if self._hidden[0] is not hidden:  # the same route mask frame after frame: map it to prisms once
                self._hidden = (hidden, np.asarray(hidden, bool)[self.scene_index])
            near &= ~self._hidden[1]
        return np.flatnonzero(near)
