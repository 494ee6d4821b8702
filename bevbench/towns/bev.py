"""BEV ground truth for any ego pose: road / lane / route targets and the sparse trajectory raster.

Grid and axes are :class:`bevbench.geometry.BevGrid`'s (row 0 far ahead, col 0 left; ego ``ego_offset_px``
above the bottom edge; ``row = ego_row - x/res``, ``col = ego_col + y/res`` for ego (x fwd, y right)).

Two label conventions (``bev.labels``; docs/towns.md shows them side by side):

* ``study`` (default) -- the study's pipeline (Roach's birdview, which draws markings 1 px wide on a 5 px/m
  map, warps them bilinearly and casts to bool: lines about 2 px = 0.4 m wide; and the route as a 16 px =
  3.2 m thick polyline through the next 80 route waypoints):
  * **lane**: every painted line piece redrawn ``bev.lane_width_m`` (0.4 m) wide about its centre line on the
    world raster (:func:`bevbench.towns.raster.marking_layer`), box-filtered to a coverage raster at the BEV
    cell size and, per frame, warped *bilinearly* (like Roach) and cut at half the peak coverage of such a line
    (``0.5 * min(1, lane_width_m / cell)``; 0.3 instead of 0.5 where the line is narrower than two cells, the
    highest cut that leaves no gaps), so lines stay about 0.4 m wide at any resolution and orientation
    (measured mean width across: 2.0 px at 0.2 m/px, 1.6 px at 0.4 m/px, 1.7 px at 0.8 m/px; no gaps).
  * **route**: the dense route from the ego's progress ``s`` to ``s + bev.route_ahead_m`` (80 m) drawn as one
    ``cv2.polylines`` of thickness ``round(bev.route_width_m / res)`` px (16 px at 0.2 m/px).
* ``painted`` -- markings at their painted width (**lane** when a cell holds any paint, so 0.125-0.15 m lines
  survive as 1-2 px lines at 0.2-0.8 m/px) and the **route** as its lane area: the dense route from 2 m behind
  the ego (``ROUTE_BEHIND_M``) to the first point where it leaves the grid ahead (plus one point), per 1 m
  step a quad of the path offset by +-lane width / 2, as strip polygons of 8 steps each filled by its own
  ``cv2.fillPoly`` call (so overlapping pieces never cancel under OpenCV's even-odd rule).

Common to both:

* **road**: the world raster is first box-filtered once (``cv2.INTER_AREA``, integer factor
  ``f = floor(bev_res / raster_res)``) to a *coverage* raster near the BEV resolution (fraction of each cell
  covered) and thresholded there: a cell is **road** when at least half of it is road. Road and lane bits are
  packed into one uint8 layer (bit 0 road, bit 1 lane) and each frame is ONE ``cv2.warpAffine`` of it with
  :func:`bevbench.geometry.bev_to_raster_affine` (``INTER_NEAREST | WARP_INVERSE_MAP``, border 0): a BEV
  pixel takes the cell its centre falls in.
* **trajectory** (the model input): route keypoints at every multiple of ``trajectory_spacing_m`` of the
  route's s (fixed on the route, they do not slide with the ego), from where the route last entered the grid
  behind the ego to where it first leaves it ahead, drawn as filled discs of radius ``trajectory_radius_px``
  (``cv2.circle``, sub-pixel centres).

The ego pose is the frame's *driven* pose (``pose=(x, y, yaw)``, off the lane centre with a heading error)
and ``s_m`` its progress along the route (the projection of the ego on the route); without ``pose`` the ego
sits on the route at ``s_m`` (the ``rails`` driver).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from bevbench.geometry import BevGrid, bev_to_raster_affine, world_to_ego_xy
from bevbench.towns.raster import marking_layer
from bevbench.towns.routes import frame_pose
from bevbench.towns.town import Route, Town

ROUTE_BEHIND_M = 2.0
LABELS = ("study", "painted")
_SHIFT = 4  # sub-pixel bits for drawing
_CHUNK = 8  # route steps per strip polygon


def _coverage(layer: np.ndarray, f: int) -> np.ndarray:
    """Box-filter a {0,1} layer [H,W] by an integer factor: uint8 coverage 0..255 [ceil(H/f), ceil(W/f)]."""
    img = layer.astype(np.uint8) * 255
    if f == 1:
        return img
    h, w = img.shape
    hh, ww = -(-h // f), -(-w // f)
    pad = np.zeros((hh * f, ww * f), np.uint8)
    pad[:h, :w] = img
    return cv2.resize(pad, (ww, hh), interpolation=cv2.INTER_AREA)


class BevTargets:
    """The BEV ground truth of one town for a BEV grid (``bev_cfg``: a :class:`bevbench.config.BevConfig`)."""

    def __init__(self, town: Town, grid: BevGrid, bev_cfg):
        self.town = town
        self.grid = grid
        self.cfg = bev_cfg
        r = town.raster
        self.labels = str(getattr(bev_cfg, "labels", "painted"))
        if self.labels not in LABELS:
            from bevbench.errors import unknown_name

            raise unknown_name("bev.labels", self.labels, LABELS)
        self.factor = max(1, int(math.floor(grid.resolution / r.resolution + 1e-6)))
        self.res = r.resolution * self.factor
        # centre of coarse cell (0,0) = centre of the block of fine pixels 0..f-1
        self.origin = (r.origin[0] + (self.factor - 1) / 2 * r.resolution, r.origin[1] + (self.factor - 1) / 2 * r.resolution)
        road = _coverage(r.layer("road"), self.factor) >= 128  # >= half the cell is road
        if self.labels == "study":
            width = float(bev_cfg.lane_width_m)
            # lane coverage stays continuous: warped bilinearly per frame, then cut at half its peak
            self.lane_cov = _coverage(marking_layer(r, width), self.factor)  # [H',W'] uint8 0..255
            # cut at half the peak of such a line; a line narrower than two cells needs a lower cut (0.3) or
            # bilinear sampling between cell centres leaves gaps in it
            frac = 0.5 if width >= 2.0 * self.res - 1e-9 else 0.3
            self.lane_cut = max(1, int(round(255 * frac * min(1.0, width / self.res))))
            lane = np.zeros_like(road)
            self.route_px = max(1, int(round(float(bev_cfg.route_width_m) / grid.resolution)))
        else:
            lane = _coverage(r.layer("lane"), self.factor) > 0  # any paint in the cell
        self.packed = (road.astype(np.uint8) | (lane.astype(np.uint8) << 1))  # [H',W'] bit 0 road, bit 1 lane
        self._last: tuple | None = None
        ext = grid.extent_m
        self._half_diag = math.hypot(max(ext["ahead"], ext["behind"]), max(ext["left"], ext["right"]))
        self._yaw_cache: dict[int, tuple[Route, np.ndarray]] = {}

    # ------------------------------------------------------------------------------------------- helpers
    def _pose(self, route: Route, s_m: float) -> tuple[float, float, float]:
        """(x, y, yaw) of :func:`frame_pose` (same interpolation; the unwrapped heading is cached per route)."""
        key = id(route)
        hit = self._yaw_cache.get(key)
        if hit is None or hit[0] is not route:
            if len(self._yaw_cache) > 64:
                self._yaw_cache.clear()
            frame_pose(route, s_m)  # validates s_m and the route once
            hit = (route, np.degrees(np.unwrap(np.radians(route.yaw))))
            self._yaw_cache[key] = hit
        if not (0.0 <= s_m <= route.length_m):
            frame_pose(route, s_m)  # raises the BevbenchError naming the route
        yaw = float(np.interp(s_m, route.s, hit[1]))
        yaw = (yaw + 180.0) % 360.0 - 180.0
        return float(np.interp(s_m, route.s, route.xy[:, 0])), float(np.interp(s_m, route.s, route.xy[:, 1])), yaw

    def _inside(self, pix: np.ndarray, margin_px: float) -> np.ndarray:
        """[N] bool: (row, col) within the grid grown by margin_px."""
        h, w = self.grid.height, self.grid.width
        return (pix[:, 0] > -0.5 - margin_px) & (pix[:, 0] < h - 0.5 + margin_px) & (pix[:, 1] > -0.5 - margin_px) & (pix[:, 1] < w - 0.5 + margin_px)

    def _window(self, route: Route, s_m: float, pose, behind: float | None) -> tuple[float, float]:
        """(s_start, s_end) metres: from ``behind`` m back (None: where the route last entered the grid) to the
        first point ahead outside the grid (+1 point). The entry/exit search is cached for the last frame, so
        ``targets`` and ``trajectory`` of one frame share it."""
        key = (id(route), float(s_m), tuple(float(v) for v in pose))
        if self._last is not None and self._last[0] == key and self._last[1] is route:
            s_in, s_end = self._last[2]
        else:
            s_in, s_end = self._entry_exit(route, s_m, pose)
            self._last = (key, route, (s_in, s_end))
        return (max(0.0, s_m - behind) if behind is not None else s_in), s_end

    def _entry_exit(self, route: Route, s_m: float, pose) -> tuple[float, float]:
        x, y, yaw = pose
        s = route.s
        lo = int(np.searchsorted(s, s_m - self._half_diag * 3 - 10.0))
        hi = int(np.searchsorted(s, s_m + self._half_diag * 3 + 10.0))
        seg = slice(max(0, lo - 1), min(len(s), hi + 1))
        pix = self.grid.ego_to_pixel(world_to_ego_xy(route.xy[seg], x, y, yaw))  # [M,2] (row, col)
        margin = float(np.max(route.lane_width[seg])) / 2 / self.grid.resolution + 1.0
        inside = self._inside(pix, margin)
        ss = s[seg]
        ahead = np.flatnonzero((ss > s_m) & ~inside)
        s_end = float(ss[ahead[0]]) if len(ahead) else float(ss[-1])
        back = np.flatnonzero((ss < s_m) & ~inside)
        s_in = float(ss[back[-1]]) if len(back) else float(ss[0])
        return s_in, s_end

    def _path(self, route: Route, s0: float, s1: float) -> tuple[np.ndarray, np.ndarray]:
        """World xy [M,2] and lane width [M] of the dense route between s0 and s1 (end points interpolated)."""
        s = route.s
        inner = np.flatnonzero((s > s0) & (s < s1))
        ss = np.concatenate([[s0], s[inner], [s1]])
        xy = np.stack([np.interp(ss, s, route.xy[:, 0]), np.interp(ss, s, route.xy[:, 1])], -1)
        w = np.interp(ss, s, route.lane_width)
        return xy, w

    # ------------------------------------------------------------------------------------------- public
    def road_lane(self, x: float, y: float, yaw: float) -> np.ndarray:
        """uint8 {0,1} [2,h,w]: road and lane channels for an ego at world (x, y) metres, heading yaw degrees."""
        g = self.grid
        M = bev_to_raster_affine(g, x, y, yaw, self.origin, self.res)
        size = (g.width, g.height)
        packed = cv2.warpAffine(self.packed, M, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out = np.empty((2, g.height, g.width), np.uint8)
        np.bitwise_and(packed, 1, out=out[0])
        if self.labels == "study":  # bilinear warp of the lane coverage, cut at half the peak of a lane_width line
            cov = cv2.warpAffine(self.lane_cov, M, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            np.greater_equal(cov, self.lane_cut, out=out[1], casting="unsafe")
        else:
            np.right_shift(packed, 1, out=out[1])
        return out

    def route_mask(self, route: Route, s_m: float, pose=None) -> np.ndarray:
        """uint8 {0,1} [h,w]: the route channel under ``bev.labels`` (module docstring)."""
        pose = pose or self._pose(route, s_m)
        if self.labels == "study":
            return self.route_band(route, s_m, pose)
        return self.route_area(route, s_m, pose)

    def route_band(self, route: Route, s_m: float, pose) -> np.ndarray:
        """uint8 {0,1} [h,w]: the study's route: a ``route_width_m`` thick polyline along the next ``route_ahead_m``."""
        g = self.grid
        s0 = min(max(float(s_m), 0.0), route.length_m)
        s1 = min(route.length_m, s0 + float(self.cfg.route_ahead_m))
        xy, _ = self._path(route, s0, s1)
        pix = g.ego_to_pixel(world_to_ego_xy(xy, *pose))[:, ::-1]  # [M,2] (col, row)
        pts = np.round(pix * float(1 << _SHIFT)).astype(np.int32)
        mask = np.zeros((g.height, g.width), np.uint8)
        cv2.polylines(mask, [pts], False, 1, thickness=self.route_px, lineType=cv2.LINE_8, shift=_SHIFT)
        return mask

    def route_area(self, route: Route, s_m: float, pose) -> np.ndarray:
        """uint8 {0,1} [h,w]: the route's lane area from 2 m behind the ego to where it leaves the grid ahead."""
        g = self.grid
        s0, s1 = self._window(route, s_m, pose, ROUTE_BEHIND_M)
        xy, w = self._path(route, s0, s1)
        ego = world_to_ego_xy(xy, *pose)  # [M,2] ego metres
        d = np.gradient(ego, axis=0) if len(ego) > 1 else np.array([[1.0, 0.0]])
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        right = np.stack([-d[:, 1], d[:, 0]], -1)  # [M,2] right-normal in ego (x fwd, y right)
        left_pts = g.ego_to_pixel(ego - right * (w / 2)[:, None])[:, ::-1]  # [M,2] (col, row)
        right_pts = g.ego_to_pixel(ego + right * (w / 2)[:, None])[:, ::-1]
        scale = float(1 << _SHIFT)
        L = np.round(left_pts * scale).astype(np.int32)
        R = np.round(right_pts * scale).astype(np.int32)
        mask = np.zeros((g.height, g.width), np.uint8)
        # strip polygons of <= CHUNK steps, each filled on its own (a 8 m piece of a road path cannot
        # self-intersect; separate calls keep overlapping pieces from cancelling under cv2's even-odd rule)
        for i in range(0, max(1, len(L) - 1), _CHUNK):
            j = min(len(L), i + _CHUNK + 1)
            poly = np.concatenate([L[i:j], R[i:j][::-1]])  # [2(j-i),2]
            cv2.fillPoly(mask, [poly], 1, lineType=cv2.LINE_8, shift=_SHIFT)
        return mask

    def trajectory(self, route: Route, s_m: float, pose=None) -> np.ndarray:
        """uint8 {0,1} [h,w]: the sparse route raster (keypoints every ``trajectory_spacing_m`` drawn as discs)."""
        g = self.grid
        pose = pose or self._pose(route, s_m)
        s0, s1 = self._window(route, s_m, pose, None)
        sp = float(self.cfg.trajectory_spacing_m)
        ks = np.arange(math.ceil(s0 / sp) * sp, s1 + 1e-9, sp)
        mask = np.zeros((g.height, g.width), np.uint8)
        if len(ks) == 0:
            return mask
        xy = np.stack([np.interp(ks, route.s, route.xy[:, 0]), np.interp(ks, route.s, route.xy[:, 1])], -1)
        pix = g.ego_to_pixel(world_to_ego_xy(xy, *pose))  # [K,2] (row, col)
        scale = float(1 << _SHIFT)
        rad = int(self.cfg.trajectory_radius_px)
        for r, c in pix:
            cv2.circle(mask, (int(round(c * scale)), int(round(r * scale))), rad * (1 << _SHIFT), 1, thickness=-1, lineType=cv2.LINE_8, shift=_SHIFT)
        return mask

    def targets(self, route: Route, s_m: float, pose=None) -> np.ndarray:
        """uint8 {0,1} [3,h,w]: road, lane, route channels of an ego at ``pose`` (x, y, yaw; default: on the
        route) with progress ``s_m`` metres along ``route``."""
        pose = tuple(pose) if pose is not None else self._pose(route, s_m)
        out = np.empty((3, self.grid.height, self.grid.width), np.uint8)
        out[:2] = self.road_lane(*pose)
        out[2] = self.route_mask(route, s_m, pose)
        return out
