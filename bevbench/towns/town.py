"""The town data model shared by the town engine (producer) and the renderer / BEV ground truth (consumers).

All coordinates are CARLA world coordinates (left-handed; x forward/east, y right/south, z up; metres;
yaw in degrees). See :mod:`bevbench.geometry` for the frames.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Layers of the world semantic raster, in this order. ``lane`` is every painted marking (any colour);
#: ``lane_yellow`` the subset painted yellow (for the renderer); ``shoulder`` includes curbs.
RASTER_LAYERS = ("road", "lane", "lane_yellow", "sidewalk", "shoulder")


@dataclass
class WorldRaster:
    """World-frame semantic map.

    ``layers`` is uint8 {0,1} [L,H,W] in :data:`RASTER_LAYERS` order; pixel (row, col) has its centre at world
    ``x = origin[0] + col * resolution``, ``y = origin[1] + row * resolution`` (so the image is an unmirrored
    top view: x to the right, y down).
    """

    layers: np.ndarray  # [L,H,W] uint8 {0,1}
    origin: tuple[float, float]  # world (x, y) metres of pixel centre (0, 0)
    resolution: float  # metres per pixel
    #: centre lines of every painted line piece (a dash, a solid run, one line of a double marking): pairs of
    #: points [P,2] and their unit right-normals [P,2], world metres (the study's lane labels redraw them)
    markings: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    def layer(self, name: str) -> np.ndarray:
        """One layer [H,W] by name."""
        return self.layers[RASTER_LAYERS.index(name)]

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.layers.shape[1]), int(self.layers.shape[2])

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """World (x, y) [N,2] metres -> continuous (col, row) [N,2]."""
        return (np.asarray(xy, dtype=np.float64) - self.origin) / self.resolution


@dataclass
class SceneObject:
    """A vertical prism standing on the ground: building, tree trunk or crown, pole, parked vehicle.

    ``footprint`` is a convex polygon [N,2] of world (x, y) metres (any winding); the prism spans
    ``z0``..``z1`` metres. ``material`` names a renderer material (e.g. ``brick``, ``stucco``, ``glass``,
    ``concrete``, ``foliage``, ``bark``, ``metal``, ``paint``); ``color`` is its base RGB.
    """

    kind: str  # "building" | "tree_trunk" | "tree_crown" | "pole" | "vehicle" | ...
    footprint: np.ndarray  # [N,2] world metres
    z0: float
    z1: float
    material: str
    color: tuple[int, int, int]


@dataclass
class LaneSamples:
    """Lane centres sampled every ~0.25 m (one row per sample) with their OpenDRIVE attributes.

    ``lane_type`` is the carla.LaneType name (``Driving``, ``Shoulder``, ``Sidewalk``, ...); markings are the
    carla.LaneMarkingType / Color names of the lane's left and right marking.
    """

    xy: np.ndarray  # [N,2] world metres
    z: np.ndarray  # [N] metres
    yaw: np.ndarray  # [N] degrees, lane direction
    width: np.ndarray  # [N] metres
    lane_type: np.ndarray  # [N] str
    road_id: np.ndarray  # [N] int
    lane_id: np.ndarray  # [N] int
    section_id: np.ndarray  # [N] int
    is_junction: np.ndarray  # [N] bool
    left_marking: np.ndarray  # [N] str, e.g. "Broken", "Solid", "NONE"
    left_marking_color: np.ndarray  # [N] str, e.g. "Yellow", "White"
    right_marking: np.ndarray  # [N] str
    right_marking_color: np.ndarray  # [N] str


@dataclass
class Town:
    """A road network built from OpenDRIVE through ``carla.Map``, with its raster and 3D scene.

    ``carla_map`` is the live ``carla.Map`` (not picklable; workers rebuild it from ``xodr``).
    ``style`` names the town's look for the renderer (materials, palette), e.g. ``"town01"``.
    """

    name: str
    xodr: str  # OpenDRIVE text
    source: str  # file path or "procedural"
    lanes: LaneSamples
    raster: WorldRaster
    scene: list[SceneObject]
    style: str = "town01"
    carla_map: Any = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) metres of the raster."""
        h, w = self.raster.shape
        x0, y0 = self.raster.origin
        r = self.raster.resolution
        return x0, y0, x0 + (w - 1) * r, y0 + (h - 1) * r


@dataclass
class Route:
    """A route through a town: the sparse keypoints as given, and the dense path densified along lanes.

    The dense path has one point per ~1 m: ``xy`` [N,2] world metres, ``z`` [N], ``yaw`` [N] degrees (heading
    of travel), ``s`` [N] metres along the route, ``lane_width`` [N] metres, ``segment`` [N] labels in
    ``("straight", "turn", "junction")``.
    """

    town: str
    route_id: int
    keypoints: np.ndarray  # [K,6] x, y, z, pitch, roll, yaw as in the route file
    xy: np.ndarray
    z: np.ndarray
    yaw: np.ndarray
    s: np.ndarray
    lane_width: np.ndarray
    segment: np.ndarray
    weather: dict[str, float] = field(default_factory=dict)

    @property
    def length_m(self) -> float:
        return float(self.s[-1]) if len(self.s) else 0.0
