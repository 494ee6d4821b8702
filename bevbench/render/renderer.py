"""The multi-camera renderer: photo-like RGB images of a town from a rigid rig on flat ground.

Needs only ``Town.raster``, ``Town.scene``, ``Town.style`` and ``Town.name``, so it renders procedural towns and
real CARLA maps alike. :class:`Renderer` composes the stages, one file each:

* :mod:`~bevbench.render.materials` -- town styles and the world-frame ground texture with its mip pyramid
  (built once per town);
* :mod:`~bevbench.render.conditions` -- lighting and weather of a frame (:class:`Conditions`,
  :func:`conditions_for`, drifting along a route with ``t_s``) and the :class:`~bevbench.render.conditions.Light`;
* :mod:`~bevbench.render.parking` -- parked vehicles moved to the curb, and the ones that would block a route;
* :mod:`~bevbench.render.prisms` -- scene objects prepared as prisms with facade detail, in flat tables;
* :mod:`~bevbench.render.ground` -- the per-camera ground LUT; the ground sampled, lit and hazed;
* :mod:`~bevbench.render.sky` -- the sky of all cameras, and the haze colour;
* :mod:`~bevbench.render.objects` -- culling, near clipping, lighting and drawing of the prisms;
* :mod:`~bevbench.render.actors` -- moving vehicles and pedestrians (an ``ActorFrame``) as prisms joined with
  the static ones, so that they occlude and are occluded by the scene like parked cars;
* :mod:`~bevbench.render.post` -- exposure and lens vignette.

How a frame is drawn (per camera)
---------------------------------
1. **Ground** (``ground.py``) -- the ego ground point of every pixel is fixed for a rigid rig on flat ground;
   per frame one ``cv2.transform`` takes them to texture pixels with the ego pose, one ``cv2.remap`` per mip
   level samples the two levels around each pixel's footprint (trilinear), one gather puts them in image
   order. Exact: a world ground point projects through the stored K and E to the pixel that shows it.
2. **Lighting and distance haze** of the ground (``ground.py``) -- the haze per pixel depends only on the
   camera and the fog, so the mip weights with ``1 - haze`` folded in and the added haze colour are built once
   per (fog, haze colour) (cached here, :meth:`Renderer._haze`) and applied in uint8; wet roads add a Fresnel
   sky reflection (float32, planar).
3. **Sky** above the horizon (``sky.py``): zenith-to-horizon gradient, sun glow, a cloud layer at 1.5 km fixed
   in the world; evaluated once per frame for all cameras on a 1/4-resolution grid of rays and upsampled.
4. **Objects** (``prisms.py``, ``objects.py``) -- ``SceneObject`` prisms (buildings, trees, poles, parked
   vehicles) near the ego are culled per camera and projected with the same E in one matrix product; back
   faces, lighting, haze and colours are computed for all faces and facade quads at once; faces through the
   near plane are clipped; then far to near (painter's algorithm) each face is one anti-aliased sub-pixel
   ``cv2.fillConvexPoly`` and each run of same-coloured facade quads one ``cv2.fillPoly``. Moving actors
   (``render(..., actors=)``) near the ego are built as prisms once per frame for all cameras
   (``actors.py``) and drawn in the same far-to-near pass.
5. **Exposure** and a mild lens vignette (``post.py``): ``cv2.multiply`` with a fixed per-pixel gain.

Parked vehicles (``kind == "vehicle"``) are moved to the curb when the renderer is built (:func:`park_at_curb`);
:meth:`Renderer.route_hidden` gives, once per route, the ones that would still block it (footprint within
:data:`ROUTE_CLEARANCE_M` of its dense path), and the generator does not draw those on that route.

Lighting and weather (:class:`Conditions`) vary per route from the seed (or the route's CARLA ``<weather>``):
sun azimuth and elevation, brightness, cloudiness, fog, wetness (darker asphalt reflecting the sky at grazing
angles); with ``t_s`` they drift smoothly along the route (:func:`conditions_for`).

The names callers use are importable from here: :class:`Renderer`, :class:`Conditions`, :func:`conditions_for`,
:func:`park_at_curb`, :func:`path_clearance_mask`, :data:`CURB_GAP_M`, :data:`ROUTE_CLEARANCE_M`.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np

from bevbench.render.actors import ActorScene
from bevbench.render.conditions import Conditions, Light, conditions_for
from bevbench.render.ground import CameraLUT
from bevbench.render.materials import cached_ground_pyramid, get_style, stable_seed
from bevbench.render.objects import draw_objects
from bevbench.render.parking import CURB_GAP_M, ROUTE_CLEARANCE_M, park_at_curb, path_clearance_mask
from bevbench.render.post import finish, vignette_gain
from bevbench.render.prisms import PrismTable
from bevbench.render.rig import Camera
from bevbench.render.sky import Sky, horizon_colour, sky_size
from bevbench.towns.actors import ActorFrame
from bevbench.towns.town import Town

cv2.setNumThreads(1)

__all__ = ["CURB_GAP_M", "ROUTE_CLEARANCE_M", "Conditions", "Renderer", "conditions_for", "park_at_curb", "path_clearance_mask"]

HAZE_CACHE = 8  # (fog, haze colour) entries of per-camera haze weights kept (see Renderer._haze)


class Renderer:
    """Renders the rig's images of one town. Build once per town (the ground texture takes a second or two).

    ``render(pose, cond, hidden, actors)`` -> ``{camera name: RGB uint8 [H,W,3]}`` for an ego pose dict with
    ``x``, ``y`` (metres) and ``yaw`` (degrees); the ego origin is on the ground; ``actors`` (an
    :class:`~bevbench.towns.actors.ActorFrame`) are the moving vehicles and pedestrians at that instant.
    ``parked_vehicles`` toggles the scene objects of kind ``"vehicle"``; with ``curb_parking`` they are first moved sideways to the curb
    (:func:`park_at_curb`), and :meth:`route_hidden` says which of them block a route (the generator hides
    those for that route's frames). ``texture_cache`` is a folder for the ground texture (see
    :func:`bevbench.render.materials.cached_ground_pyramid`; None: no cache). ``timing`` accumulates seconds
    per stage (ground, sky_haze, objects, post).
    """

    def __init__(
        self,
        town: Town,
        rig: list[Camera],
        *,
        parked_vehicles: bool = True,
        curb_parking: bool = True,
        max_distance: float = 160.0,
        object_distance: float = 90.0,
        mip_levels: int = 9,
        texture_seed: int = 0,
        texture_cache: str | Path | None = None,
    ):
        self.town_name = town.name
        self.style = get_style(town.style)
        self.rig = list(rig)
        raster = town.raster
        self.origin = (float(raster.origin[0]), float(raster.origin[1]))
        self.res = float(raster.resolution)
        tex_seed = stable_seed("ground", town.name, self.style.name, texture_seed)
        self.pyramid = cached_ground_pyramid(np.asarray(raster.layers), self.res, self.style, tex_seed, mip_levels, texture_cache)
        g = self.style.grass
        self.border = (float(g[0]), float(g[1]), float(g[2]), 26.0)  # RGBA (texture channel order) beyond the raster
        self.max_distance = float(max_distance)
        self.object_distance = float(object_distance)
        self.luts = [CameraLUT(cam, self.res, len(self.pyramid), self.max_distance, sky_size(cam)) for cam in self.rig]
        self.sky = Sky(self.rig, town.name, self.style)
        self.vignettes = [vignette_gain(cam.width, cam.height) for cam in self.rig]  # [H,W,3] uint8 each
        #: the scene as drawn: parked vehicles moved to the curb (``Town.scene`` itself is left alone)
        self.scene = park_at_curb(town.scene, raster) if curb_parking else list(town.scene)
        self.objects = PrismTable(self.scene, self.style)
        self.actor_scene = ActorScene(self.objects, self.style)  # moving actors joined with the static prisms per frame
        self.parked_vehicles = bool(parked_vehicles)
        self._haze_cache: dict[tuple, list[dict[str, np.ndarray]]] = {}
        self.timing: dict[str, float] = {"ground": 0.0, "sky_haze": 0.0, "objects": 0.0, "post": 0.0}

    # ------------------------------------------------------------------------------------------ routes
    def route_hidden(self, path_xy: np.ndarray, clearance_m: float = ROUTE_CLEARANCE_M) -> np.ndarray:
        """Parked vehicles that would block a route: bool [len(self.scene)], True for vehicles whose
        footprint (after curb parking) comes within ``clearance_m`` metres of the dense path ``path_xy``
        [N,2] (world metres, e.g. ``Route.xy``). Pass it as ``render(..., hidden=...)``."""
        return path_clearance_mask(self.scene, path_xy, clearance_m)

    # ------------------------------------------------------------------------------------------ haze
    def _haze(self, fog: float, haze_rgb: np.ndarray) -> list[dict[str, np.ndarray]]:
        """Per camera :meth:`CameraLUT.haze_weights` (cached: fog and haze colour are fixed per route, or move
        through a few quantised levels along a route when the weather drifts; see :func:`conditions_for`)."""
        key = (float(fog), tuple(np.round(np.asarray(haze_rgb, np.float64), 4).tolist()))
        hit = self._haze_cache.get(key)
        if hit is None:
            if len(self._haze_cache) >= HAZE_CACHE:
                self._haze_cache.clear()
            hit = self._haze_cache[key] = [lut.haze_weights(fog, haze_rgb) for lut in self.luts]
        return hit

    # ------------------------------------------------------------------------------------------ frame
    def render(self, pose: dict[str, float], cond: Conditions | None = None, hidden: np.ndarray | None = None,
               actors: ActorFrame | None = None) -> dict[str, np.ndarray]:
        """Images ``{camera: RGB uint8 [H,W,3]}`` of the ego at ``pose`` (``x``, ``y`` metres, ``yaw`` degrees).

        ``hidden``: optional bool [len(self.scene)] of scene objects not to draw (see :meth:`route_hidden`).
        ``actors``: the moving vehicles and pedestrians at this instant (None or empty: none), drawn with
        the same occlusion as the scene objects (:mod:`bevbench.render.actors`)."""
        cond = cond or Conditions()
        ex, ey, yaw = float(pose["x"]), float(pose["y"]), float(pose["yaw"])
        cy, sy = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        light = Light.of(cond)
        sun_w = light.sun
        sun_e = np.array([cy * sun_w[0] + sy * sun_w[1], -sy * sun_w[0] + cy * sun_w[1], sun_w[2]])  # world -> ego
        haze_col = horizon_colour(self.style, cond.cloudiness) * cond.brightness
        tm = self.timing
        t0 = time.process_time()
        near_ids = self.objects.near(ex, ey, self.object_distance, vehicles=self.parked_vehicles, hidden=hidden)
        table = self.objects
        if actors is not None and len(actors):  # static near prisms + this frame's actor prisms, one table
            table, near_ids = self.actor_scene.join(actors, near_ids, ex, ey, self.object_distance)
        # world -> ego (the ego origin is on the ground, so object z is height above the ground)
        W2E = np.array([[cy, sy, 0.0, -(cy * ex + sy * ey)], [-sy, cy, 0.0, sy * ex - cy * ey], [0, 0, 1, 0], [0, 0, 0, 1]])
        t1 = time.process_time()
        tm["objects"] += t1 - t0
        sky_all = self.sky.colours(sun_e, cond, (ex, ey), yaw)  # per camera [n,3]
        haze_w = self._haze(cond.fog, haze_col)
        tm["sky_haze"] += time.process_time() - t1
        x0, y0 = self.origin
        affine = np.array([[cy, -sy, ex - x0], [sy, cy, ey - y0]]) / self.res  # ego metres -> level-0 texture pixels

        images = {}
        for k, (lut, sky_lo, hw) in enumerate(zip(self.luts, sky_all, haze_w)):
            t0 = time.process_time()
            lo, hi = lut.ground_samples(self.pyramid, affine, self.border)  # [P/ROW, ROW, 4] uint8 each
            t1 = time.process_time()
            tm["ground"] += t1 - t0
            sky_u8, sky = self.sky.images(k, sky_lo)
            img = lut.compose(lut.shade(lo, hi, hw, light.top, cond.wetness, sky_u8), sky)  # [H,W,3]
            t2 = time.process_time()
            tm["sky_haze"] += t2 - t1
            draw_objects(img, lut, table, near_ids, W2E, light, haze_col, object_distance=self.object_distance,
                         sky_horizon=self.style.sky_horizon)
            t3 = time.process_time()
            tm["objects"] += t3 - t2
            images[lut.cam.name] = finish(img, self.vignettes[k], cond, lut)
            tm["post"] += time.process_time() - t3
        return images
