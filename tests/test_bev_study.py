"""The study's label convention (bev.labels=study): 0.4 m lane lines at any resolution, a 3.2 m route band along
the next 80 m, targets cropped at a driven (off-centre) pose."""
import math

import numpy as np
import pytest

from bevbench.config import BevConfig
from bevbench.geometry import BevGrid
from bevbench.towns import BevTargets
from bevbench.towns.routes import label_segments
from bevbench.towns.town import RASTER_LAYERS, LaneSamples, Route, Town, WorldRaster


def _route(yaw_deg: float, length: float = 200.0) -> Route:
    s = np.arange(0.0, length + 1e-9, 1.0)
    d = np.array([math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))])
    xy = s[:, None] * d
    n = len(s)
    return Route("Synth", 0, np.zeros((2, 6)), xy, np.zeros(n), np.full(n, yaw_deg), s, np.full(n, 4.0), label_segments(xy, np.zeros(n, bool)))


def _town(markings, res=0.1, size=(3000, 3000), origin=(-150.0, -150.0)) -> Town:
    layers = np.zeros((len(RASTER_LAYERS), *size), np.uint8)
    layers[0] = 1  # all road
    empty = np.zeros(0)
    lanes = LaneSamples(*(np.zeros((0, 2)),) + (empty,) * 12)
    return Town("Synth", "", "synthetic", lanes, WorldRaster(layers, origin, res, markings=markings), [])


def _ego_to_world(pts_ego: np.ndarray, ex: float, ey: float, yaw: float) -> np.ndarray:
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    return np.stack([ex + c * pts_ego[:, 0] - s * pts_ego[:, 1], ey + s * pts_ego[:, 0] + c * pts_ego[:, 1]], -1)


@pytest.mark.parametrize("res,width_px", [(0.2, 2.0), (0.4, 1.0)])
def test_known_lane_marking_lands_in_expected_pixels(res, width_px):
    yaw = 30.0
    route = _route(yaw)
    ex, ey = 20.0 * math.cos(math.radians(yaw)), 20.0 * math.sin(math.radians(yaw))
    # a marking from 5 m ahead, 4.0 m to the right, to 15 m ahead, 4.5 m to the right (ego frame): nearly parallel
    # to the heading, so the BEV rows cross it at every sub-pixel phase
    a, b = np.array([5.0, 4.0]), np.array([15.0, 4.5])
    pts = _ego_to_world(np.stack([a, b]), ex, ey, yaw)
    t = math.radians(yaw) + math.atan2(b[1] - a[1], b[0] - a[0])
    nrm = np.repeat(np.array([[-math.sin(t), math.cos(t)]]), 2, 0)
    grid = BevGrid(192, 192, res, 40)
    bev = BevTargets(_town([(pts, nrm)]), grid, BevConfig(height=192, width=192, resolution=res, ego_offset_px=40))
    lane = bev.targets(route, 20.0, pose=(ex, ey, yaw))[1]
    rows = np.arange(int(grid.ego_row - 14.0 / res), int(grid.ego_row - 6.0 / res))  # inside the piece
    x = (grid.ego_row - rows) * res  # ego metres ahead of each row centre
    col = grid.ego_col + (4.0 + 0.05 * (x - 5.0)) / res  # the line's column at that row
    widths = np.array([lane[r].sum() for r in rows])
    centres = np.array([np.nonzero(lane[r])[0].mean() for r in rows])
    # about 0.4 m wide (2 px at 0.2 m/px, 1 px at 0.4 m/px: a rotated line rasterises 1 px either way here and there)
    assert abs(widths.mean() - width_px) <= 0.6 and widths.min() >= 1 and widths.max() <= width_px + 1
    assert np.all(np.abs(centres - col) <= 0.75)
    # nothing outside the piece: rows more than 1 m before its start or after its end stay empty
    assert lane[int(grid.ego_row - 3.5 / res)].sum() == 0 and lane[int(grid.ego_row - 16.5 / res)].sum() == 0


@pytest.mark.parametrize("res", [0.2, 0.4, 0.8])
def test_route_band_width_and_length(res):
    route = _route(-60.0)
    grid = BevGrid(192, 192, res, 40)
    cfg = BevConfig(height=192, width=192, resolution=res, ego_offset_px=40)
    bev = BevTargets(_town([]), grid, cfg)
    band = bev.targets(route, 30.0)[2]
    px = 3.2 / res  # 16 px at 0.2 m/px, 8 at 0.4, 4 at 0.8
    ahead_rows = [int(grid.ego_row - d / res) for d in (5.0, 12.0, 25.0) if grid.ego_row - d / res > 0]
    for r in ahead_rows:
        cols = np.nonzero(band[r])[0]
        assert abs(len(cols) - px) <= 1.0 and abs(cols.mean() - grid.ego_col) <= 0.6
    # the band starts at the ego (no 2 m behind, unlike the painted lane area) ...
    assert band[int(round(grid.ego_row + px / 2 + 2))].sum() == 0
    # ... and ends 80 m ahead (within the pen's half width), where the grid reaches that far
    top = grid.ego_row - 80.0 / res
    if top > 0:
        rows = np.nonzero(band.any(1))[0]
        assert abs(rows.min() - (top - px / 2)) <= 1.5


def test_targets_follow_a_driven_pose():
    """1 m to the right of the route with the same heading: the route band is 1 m (5 px) left of the ego."""
    yaw = 10.0
    route = _route(yaw)
    grid = BevGrid()
    bev = BevTargets(_town([]), grid, BevConfig())
    s = 40.0
    on = np.array([s * math.cos(math.radians(yaw)), s * math.sin(math.radians(yaw))])
    right = np.array([-math.sin(math.radians(yaw)), math.cos(math.radians(yaw))])
    pose = (*(on + right * 1.0), yaw)
    band = bev.targets(route, s, pose=pose)[2]
    cols = np.nonzero(band[80])[0]
    assert abs(cols.mean() - (grid.ego_col - 5.0)) <= 0.6
    traj = bev.trajectory(route, s, pose=pose)
    assert abs(np.nonzero(traj[100:140])[1].mean() - (grid.ego_col - 5.0)) <= 0.6
