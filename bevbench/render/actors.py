"""Moving actors in the cameras: the vehicles and pedestrians of an :class:`~bevbench.towns.actors.ActorFrame`
as prisms, drawn in the same far-to-near pass as the static scene so that occlusion is right both ways.

Per frame, every actor near the ego becomes one or more oriented box prisms, built for all actors at once
(:func:`actor_prisms`), and :class:`ActorScene` writes them into spare rows at the end of a copy of the
static :class:`~bevbench.render.prisms.PrismTable` (made once, grown when a frame has more actors than it has
room for): the renderer then hands :func:`bevbench.render.objects.draw_objects` that table with the static
near prisms and the actor prisms together, and the painter's ordering (far to near by footprint centre)
interleaves buildings, trees, parked cars and actors exactly as it does the static scene. The static rows
are never rewritten, so a frame without actors draws exactly what it did before.

* **Vehicles** are the parked cars' prism: the oriented box ``length`` x ``width`` x ``height`` in the body
  ``color``, with the same glass band, wheels and lights (:func:`bevbench.render.prisms.make_prism` of a
  ``"vehicle"`` :class:`~bevbench.towns.town.SceneObject`, run once per kind of box on a box at the origin
  (:class:`VehicleTemplates`) and moved to each actor in one vectorised step: fractions along the sides and
  of the height).
* **Pedestrians** are six boxes (:data:`PED_PARTS`): two legs, torso, two arms and head, scaled to the
  actor's ``height``, about 0.5 m across the shoulders at 1.75 m. Legs and arms swing with ``phase``
  (``sin(phase)``; left leg and right arm together): the bottom ring of a limb moves forward or back while
  its top stays at the hip or shoulder (a sheared prism), by up to 0.14 x height at the foot for a walker at
  ``speed`` >= :data:`WALK_SPEED` (less when slower, not at all when standing). Torso and arms wear the
  actor's ``color``; trousers and skin are picked from small palettes by that colour (:data:`TROUSERS`,
  :data:`SKIN`), so one actor keeps its look over a route. The record's ``length`` / ``width`` of a
  pedestrian (its BEV footprint) only bound the culling circle here.

Cost (``benchmarks/render_actors.py``): the prisms of 30 actors are built in about 1 ms per frame; drawing
costs about 0.1 ms per vehicle and 0.15 ms per pedestrian near the ego per frame of four 256 x 144 cameras.

Limits (the painter's algorithm of :mod:`bevbench.render.objects`): objects are ordered by the distance of
their footprint centres, so an actor right beside a very large footprint can be ordered wrongly in rare
views, as parked cars can; the side normals of a swung limb are those of its unsheared box.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from bevbench.render.materials import Style
from bevbench.render.prisms import ROW_FIELDS, VEHICLE_LONG_SIDE_M, VEHICLE_SIDE_MIN_M, PrismTable, make_prism
from bevbench.towns.actors import PEDESTRIAN, VEHICLE, ActorFrame
from bevbench.towns.town import SceneObject

#: Side faces of a box prism (verts: bottom ring FL, FR, RR, RL, then the top ring): local vertex indices
#: (i, i+1, top i+1, top i), as :class:`PrismTable` lays out every prism's sides.
BOX_FACES = np.array([[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]], np.int64)  # [4,4]
_SX = np.array([1.0, 1.0, -1.0, -1.0])  # [4] corners FL, FR, RR, RL along the heading ...
_SY = np.array([-1.0, 1.0, 1.0, -1.0])  # [4] ... and to the right (ActorFrame.corners' order, counter-clockwise)

#: Pedestrian parts, one row each: right offset, half depth, half width (metres at 1.75 m height, scaled
#: with the height), z0, z1 (fractions of the height), swing of the bottom ring along the heading (fraction
#: of the height, times ``sin(phase)``), and the colour: 0 clothing (the actor's colour), 1 trousers, 2 skin.
PED_PARTS = np.array([
    # right, half d, half w, z0,   z1,   swing, colour
    [-0.085, 0.075, 0.065, 0.00, 0.48, 0.14, 1],  # left leg
    [+0.085, 0.075, 0.065, 0.00, 0.48, -0.14, 1],  # right leg
    [0.000, 0.105, 0.170, 0.48, 0.82, 0.00, 0],  # torso
    [-0.215, 0.045, 0.042, 0.47, 0.81, -0.08, 0],  # left arm (swings against the left leg)
    [+0.215, 0.045, 0.042, 0.47, 0.81, 0.08, 0],  # right arm
    [0.000, 0.098, 0.082, 0.82, 1.00, 0.00, 2],  # head
])  # [6,7]
PED_HIDDEN_TOP = [0, 1]  # parts whose top face is always covered (legs: inside the torso's footprint)
PED_HIDDEN_BOTTOM = [5]  # parts whose bottom face is always covered (head: on the torso)
PED_REF_HEIGHT = 1.75  # metres: the height PED_PARTS' widths are given for
WALK_SPEED = 0.8  # m/s: pedestrians at least this fast swing their limbs fully (slower: in proportion)
SKIN = np.array([(232, 188, 152), (210, 156, 118), (176, 122, 88), (130, 88, 62), (92, 62, 46)], np.float64)  # [5,3]
TROUSERS = np.array([(44, 54, 82), (30, 30, 34), (86, 88, 94), (142, 124, 92), (70, 52, 40), (38, 62, 52)], np.float64)  # [6,3]
ARM_SHADE = 0.9  # sleeves a little darker than the torso: the arms read apart from it


@dataclass
class ActorPrisms:
    """A frame's actor prisms in flat arrays (all boxes: 8 vertices and 4 side faces each), with prism-local
    face indices and group ids (:meth:`ActorScene.join` offsets them into the joined table)."""

    centroids: np.ndarray  # [n,2] world metres
    radii: np.ndarray  # [n]
    z0: np.ndarray  # [n] metres; -inf: the bottom face is never drawn
    z1: np.ndarray  # [n] metres; +inf: the top face is never drawn
    wall: np.ndarray  # [n,3] float RGB
    roof: np.ndarray  # [n,3] float RGB
    verts: np.ndarray  # [8n,3] world
    face_normal: np.ndarray  # [4n,3] outward, horizontal
    qcount: np.ndarray  # [n] facade quads per prism
    quads: np.ndarray  # [Q,4,3] world, per prism in drawing order
    quad_face: np.ndarray  # [Q] face index into this frame's faces (4 * prism + side)
    quad_colour: np.ndarray  # [Q,3]
    quad_sky: np.ndarray  # [Q]
    quad_group: np.ndarray  # [Q] unique per (prism, run)
    quad_feature: np.ndarray  # [Q] metres

    def __len__(self) -> int:
        return int(len(self.radii))

    @staticmethod
    def concat(parts: list["ActorPrisms"]) -> "ActorPrisms":
        """One table of several (face indices and groups shifted past the earlier parts)."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return _boxes_only(np.zeros((0, 2)), np.zeros((0, 2)), *(np.zeros(0),) * 5, np.zeros((0, 3)))
        if len(parts) == 1:
            return parts[0]
        faces = np.cumsum([0] + [4 * len(p) for p in parts[:-1]])
        groups = np.cumsum([0] + [int(p.quad_group.max()) + 1 if len(p.quad_group) else 0 for p in parts[:-1]])
        out = {k: np.concatenate([getattr(p, k) for p in parts]) for k in ActorPrisms.__dataclass_fields__ if k not in ("quad_face", "quad_group")}
        out["quad_face"] = np.concatenate([p.quad_face + f for p, f in zip(parts, faces)])
        out["quad_group"] = np.concatenate([p.quad_group + g for p, g in zip(parts, groups)])
        return ActorPrisms(**out)


def box_geometry(centre: np.ndarray, fwd: np.ndarray, hl: np.ndarray, hw: np.ndarray, z0: np.ndarray, z1: np.ndarray,
                 shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Oriented boxes: vertices [n,8,3] (bottom ring FL, FR, RR, RL, then the top ring) and outward side
    normals [n,4,3] for centres [n,2], unit headings ``fwd`` [n,2], half length / width, z0, z1 [n]; the
    bottom ring is moved ``shift`` [n] metres along the heading (a swung limb)."""
    right = np.stack([-fwd[:, 1], fwd[:, 0]], -1)  # [n,2] (CARLA: y right of x)
    ring = centre[:, None, :] + (_SX[None, :, None] * hl[:, None, None]) * fwd[:, None, :] \
        + (_SY[None, :, None] * hw[:, None, None]) * right[:, None, :]  # [n,4,2]
    bottom = ring + (shift[:, None] * fwd)[:, None, :]  # [n,4,2]
    n = len(centre)
    verts = np.concatenate([np.concatenate([bottom, np.broadcast_to(z0[:, None, None], (n, 4, 1))], -1),
                            np.concatenate([ring, np.broadcast_to(z1[:, None, None], (n, 4, 1))], -1)], 1)  # [n,8,3]
    nrm = np.stack([fwd, right, -fwd, -right], 1)  # [n,4,2]: front, right, rear, left sides
    normals = np.concatenate([nrm, np.zeros((n, 4, 1))], -1)  # [n,4,3]
    return verts, normals


def _boxes_only(centre, fwd, hl, hw, z0, z1, shift, colour) -> ActorPrisms:
    """Box prisms without facade quads (pedestrian parts)."""
    verts, normals = box_geometry(centre, fwd, hl, hw, z0, z1, shift)
    n = len(centre)
    return ActorPrisms(centre + 0.5 * shift[:, None] * fwd, np.hypot(hl, hw) + 0.5 * np.abs(shift), z0, z1, colour, colour * 1.05,
                       verts.reshape(-1, 3), normals.reshape(-1, 3), np.zeros(n, np.int64), np.zeros((0, 4, 3)),
                       np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0))


def _headings(yaw_deg: np.ndarray) -> np.ndarray:
    r = np.radians(yaw_deg)
    return np.stack([np.cos(r), np.sin(r)], -1)  # [n,2]


class VehicleTemplates:
    """The parked cars' facade detail (glass, wheels, lights) as fractions along a box's sides and of its
    height: :func:`make_prism` of a ``"vehicle"`` SceneObject at the origin, once per *kind* of box -- which
    sides are long enough for wheels, which too short for any detail (:data:`VEHICLE_LONG_SIDE_M`,
    :data:`VEHICLE_SIDE_MIN_M`); within a kind the fractions do not depend on the size."""

    def __init__(self, style: Style):
        self.style = style
        self._cache: dict[int, tuple] = {}

    @staticmethod
    def kinds(length: np.ndarray, width: np.ndarray) -> np.ndarray:
        """Box kind [n] int of boxes ``length`` x ``width`` [n]: per side (front, right, rear, left) 0 without
        detail, 1 short (lights), 2 long (wheels), as base-3 digits."""
        side = np.stack([width, length, width, length], -1)  # [n,4] metres
        cls = np.where(side < VEHICLE_SIDE_MIN_M, 0, np.where(side > VEHICLE_LONG_SIDE_M, 2, 1))
        return cls @ np.array([27, 9, 3, 1])

    def get(self, kind: int, length: float, width: float) -> tuple:
        """(side [T], a [T], b [T], z_lo [T], z_hi [T] fractions, colour [T,3], sky [T], group [T], feature [T])
        of box ``kind``; ``length`` x ``width`` (metres) is a box of that kind, used when it is not cached."""
        hit = self._cache.get(int(kind))
        if hit is None:
            one = ActorFrame(ids=np.zeros(1, np.int32), kind=np.zeros(1, np.int8), xy=np.zeros((1, 2)), yaw=np.zeros(1),
                             length=np.array([float(length)]), width=np.array([float(width)]), height=np.ones(1),
                             color=np.zeros((1, 3), np.uint8), speed=np.zeros(1), phase=np.zeros(1))
            fp = one.corners()[0]  # [4,2] FL, FR, RR, RL
            p = make_prism(SceneObject("vehicle", fp, 0.0, 1.0, "paint", (128, 128, 128)), 0, self.style)
            if p is None:  # a degenerate box (callers pass valid ones: see ActorScene.near): no detail, not cached
                return (np.zeros(0, np.int64), *(np.zeros(0),) * 4, np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0))
            side = np.asarray(p.quad_side, np.int64)  # [T]
            p0, e = fp[side], fp[(side + 1) % 4] - fp[side]  # [T,2]
            e2 = np.maximum(np.sum(e * e, -1), 1e-12)
            a = np.sum((p.quads[:, 0, :2] - p0) * e, -1) / e2
            b = np.sum((p.quads[:, 1, :2] - p0) * e, -1) / e2
            hit = (side, a, b, p.quads[:, 0, 2].copy(), p.quads[:, 2, 2].copy(), p.quad_colour, p.quad_sky, p.quad_group, p.quad_feature)
            self._cache[int(kind)] = hit
        return hit


def _vehicle_prisms(v: ActorFrame, templates: VehicleTemplates) -> ActorPrisms:
    """One prism per vehicle: the box with the parked cars' detail quads, one box kind at a time."""
    parts = []
    kinds = templates.kinds(np.asarray(v.length, np.float64), np.asarray(v.width, np.float64))  # [n]
    for kind in np.unique(kinds).tolist():
        sel = np.flatnonzero(kinds == kind)
        n = len(sel)
        fwd = _headings(v.yaw[sel])
        hl, hw = 0.5 * v.length[sel], 0.5 * v.width[sel]
        h = np.asarray(v.height[sel], np.float64)
        colour = np.asarray(v.color[sel], np.float64)  # [n,3]
        box = _boxes_only(np.asarray(v.xy[sel], np.float64), fwd, hl, hw, np.zeros(n), h, np.zeros(n), colour)
        side, a, b, zlo, zhi, qcol, qsky, qgrp, qfeat = templates.get(kind, v.length[sel[0]], v.width[sel[0]])
        T = len(side)
        if T:
            ring = box.verts.reshape(n, 8, 3)[:, 4:, :2]  # [n,4,2] top ring = footprint
            p0, p1 = ring[:, side], ring[:, (side + 1) % 4]  # [n,T,2]
            q0 = p0 + (p1 - p0) * a[None, :, None]
            q1 = p0 + (p1 - p0) * b[None, :, None]
            zl, zh = zlo[None, :] * h[:, None], zhi[None, :] * h[:, None]  # [n,T]
            quads = np.stack([np.concatenate([q0, zl[..., None]], -1), np.concatenate([q1, zl[..., None]], -1),
                              np.concatenate([q1, zh[..., None]], -1), np.concatenate([q0, zh[..., None]], -1)], 2)  # [n,T,4,3]
            g = int(qgrp.max()) + 1
            box.qcount = np.full(n, T, np.int64)
            box.quads = quads.reshape(-1, 4, 3)
            box.quad_face = (4 * np.arange(n)[:, None] + side[None, :]).reshape(-1)
            box.quad_colour = np.tile(qcol, (n, 1))
            box.quad_sky = np.tile(qsky, n)
            box.quad_group = (g * np.arange(n)[:, None] + qgrp[None, :]).reshape(-1)
            box.quad_feature = np.tile(qfeat, n)
        parts.append(box)
    return ActorPrisms.concat(parts)


def _palette_pick(colour: np.ndarray, palette: np.ndarray, mult: tuple[int, int, int]) -> np.ndarray:
    """A palette row [n,3] per colour [n,3] uint8, by a fixed hash of the colour."""
    c = np.asarray(colour, np.int64)
    return palette[(c[:, 0] * mult[0] + c[:, 1] * mult[1] + c[:, 2] * mult[2]) % len(palette)]


def _pedestrian_prisms(p: ActorFrame) -> ActorPrisms:
    """Six box parts per pedestrian (:data:`PED_PARTS`), all pedestrians at once: parts [m,6] flattened."""
    m, k = len(p), len(PED_PARTS)
    H = np.asarray(p.height, np.float64)[:, None]  # [m,1]
    s = H / PED_REF_HEIGHT
    fwd = _headings(p.yaw)  # [m,2]
    right = np.stack([-fwd[:, 1], fwd[:, 0]], -1)
    P = PED_PARTS
    centre = p.xy[:, None, :] + (P[None, :, 0, None] * s[..., None]) * right[:, None, :]  # [m,6,2]
    amp = np.clip(np.asarray(p.speed, np.float64) / WALK_SPEED, 0.0, 1.0) * np.sin(np.asarray(p.phase, np.float64))  # [m]
    shift = P[None, :, 5] * H * amp[:, None]  # [m,6] metres
    cloth = np.asarray(p.color, np.float64)  # [m,3]
    colours = np.stack([cloth, _palette_pick(p.color, TROUSERS, (3, 5, 7)), _palette_pick(p.color, SKIN, (7, 3, 11))], 1)  # [m,3,3]
    colour = colours[:, P[:, 6].astype(np.int64)]  # [m,6,3]
    colour[:, 3:5] *= ARM_SHADE
    out = _boxes_only(centre.reshape(-1, 2), np.repeat(fwd, k, 0), (P[None, :, 1] * s).reshape(-1), (P[None, :, 2] * s).reshape(-1),
                      (P[None, :, 3] * H).reshape(-1), (P[None, :, 4] * H).reshape(-1), shift.reshape(-1), colour.reshape(-1, 3))
    # the legs' tops lie under the torso, the head's bottom on it: never seen, so never drawn (draw_objects
    # draws a top face when the camera is above z1, a bottom face when it is below z0; vertices keep the heights)
    out.z1.reshape(m, k)[:, PED_HIDDEN_TOP] = np.inf
    out.z0.reshape(m, k)[:, PED_HIDDEN_BOTTOM] = -np.inf
    return out


def actor_prisms(actors: ActorFrame, templates: VehicleTemplates) -> ActorPrisms:
    """The prisms of ``actors``: vehicles first (one each), then pedestrians (six parts each)."""
    kind = np.asarray(actors.kind)
    parts = []
    if np.any(kind == VEHICLE):
        parts.append(_vehicle_prisms(actors.select(kind == VEHICLE), templates))
    if np.any(kind == PEDESTRIAN):
        parts.append(_pedestrian_prisms(actors.select(kind == PEDESTRIAN)))
    return ActorPrisms.concat(parts)


class ActorScene:
    """The static :class:`PrismTable` with room for a frame's actor prisms after its rows (module docstring).

    ``join(actors, near_ids, x, y, distance)`` -> (table, ids): the table to draw and the prism ids in it,
    ``near_ids`` (static prisms near the ego) followed by the actors within ``distance`` metres of world
    (x, y). The returned table is rewritten by the next ``join``; its static rows equal the static table's
    (it is for drawing only: its ``near`` would see the spare rows)."""

    MIN_ROOM = {"prism": 64, "vert": 512, "face": 256, "quad": 512}

    def __init__(self, static: PrismTable, style: Style):
        self.static = static
        self.templates = VehicleTemplates(style)
        self.base = {kind: len(getattr(static, names[0])) for kind, names in ROW_FIELDS.items()}  # static rows per kind
        self.group0 = int(static.quad_group.max()) + 1 if len(static.quad_group) else 0
        self.table: PrismTable | None = None
        self.room = {kind: 0 for kind in ROW_FIELDS}

    def _make_room(self, need: dict[str, int]) -> None:
        """A copy of the static table with at least ``need`` spare rows of each kind (twice, when grown)."""
        if self.table is not None and all(need[k] <= self.room[k] for k in need):
            return
        room = {k: max(self.MIN_ROOM[k], 2 * need[k], self.room[k]) for k in need}
        t = copy.copy(self.static)
        for kind, names in ROW_FIELDS.items():
            for name in names:
                arr = getattr(self.static, name)
                out = np.zeros((len(arr) + room[kind],) + arr.shape[1:], arr.dtype)
                out[: len(arr)] = arr
                setattr(t, name, out)
        F0 = self.base["face"]
        t.face_lv[F0:] = np.tile(BOX_FACES, (room["face"] // 4 + 1, 1))[: room["face"]]  # every actor prism is a box
        t.scene_index[self.base["prism"]:] = -1
        t.mode[self.base["prism"]:] = 0  # "faces"
        t.nside[self.base["prism"]:] = 4
        t.fcount[self.base["prism"]:] = 4
        t.nvert[self.base["prism"]:] = 8
        self.table, self.room = t, room

    def near(self, actors: ActorFrame, x: float, y: float, distance: float) -> np.ndarray:
        """Actors [N] bool to draw: a vehicle or pedestrian, finite numbers, positive size, within ``distance``
        metres of world (x, y) (a circle test on the box)."""
        size = np.stack([actors.length, actors.width, actors.height], -1).astype(np.float64)  # [N,3]
        ok = np.isin(actors.kind, (VEHICLE, PEDESTRIAN)) & np.isfinite(size).all(1) & (size > 0).all(1)
        ok &= np.isfinite(actors.yaw) & np.isfinite(actors.phase) & np.isfinite(actors.speed)
        reach = 0.5 * np.hypot(size[:, 0], size[:, 1]) + 0.5  # +0.5 m: swung limbs
        with np.errstate(invalid="ignore"):
            return ok & (np.hypot(actors.xy[:, 0] - x, actors.xy[:, 1] - y) - reach < distance)

    def join(self, actors: ActorFrame, near_ids: np.ndarray, x: float, y: float, distance: float) -> tuple[PrismTable, np.ndarray]:
        sel = self.near(actors, x, y, distance)
        ap = actor_prisms(actors.select(sel), self.templates) if sel.any() else ActorPrisms.concat([])
        n, nq = len(ap), len(ap.quads)
        if n == 0:
            return self.static, near_ids
        self._make_room({"prism": n, "vert": 8 * n, "face": 4 * n, "quad": nq})
        t = self.table
        P0, V0, F0, Q0 = self.base["prism"], self.base["vert"], self.base["face"], self.base["quad"]
        ps = slice(P0, P0 + n)
        t.centroids[ps] = ap.centroids
        t.radii[ps] = ap.radii
        t.z0[ps], t.z1[ps] = ap.z0, ap.z1
        t.wall[ps], t.roof[ps] = ap.wall, ap.roof
        t.vstart[ps] = V0 + 8 * np.arange(n)
        t.fstart[ps] = F0 + 4 * np.arange(n)
        t.qcount[ps] = ap.qcount
        t.qstart[ps] = Q0 + np.cumsum(ap.qcount) - ap.qcount
        t.verts[V0 : V0 + 8 * n] = ap.verts
        t.face_normal[F0 : F0 + 4 * n] = ap.face_normal
        if nq:
            qs = slice(Q0, Q0 + nq)
            t.quads[qs] = ap.quads
            t.quad_face[qs] = F0 + ap.quad_face
            t.quad_colour[qs] = ap.quad_colour
            t.quad_sky[qs] = ap.quad_sky
            t.quad_group[qs] = self.group0 + ap.quad_group
            t.quad_feature[qs] = ap.quad_feature
        return t, np.concatenate([np.asarray(near_ids, np.int64), P0 + np.arange(n)])
