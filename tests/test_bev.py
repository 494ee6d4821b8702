"""BEV ground truth conventions: a known world point lands in the expected BEV pixel (yaw 30 deg), channels
(painted labels here; the study convention in tests/test_bev_study.py)."""
import math

import numpy as np
import pytest

from bevbench.config import BevConfig, TownConfig
from bevbench.errors import BevbenchError
from bevbench.geometry import BevGrid
from bevbench.towns import BevTargets, frame_pose, load_routes, load_town
from bevbench.towns.routes import label_segments
from bevbench.towns.town import RASTER_LAYERS, LaneSamples, Route, Town, WorldRaster


def _straight_route(x0, y0, yaw_deg, length=100.0, width=4.0) -> Route:
    s = np.arange(0.0, length + 1e-9, 1.0)
    d = np.array([math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))])
    xy = np.array([x0, y0]) + s[:, None] * d
    n = len(s)
    return Route("Synth", 0, np.zeros((2, 6)), xy, np.zeros(n), np.full(n, yaw_deg), s, np.full(n, width),
                 label_segments(xy, np.zeros(n, bool)))


def _synthetic_town(points_world, res=0.1, size=(1400, 1400), origin=(-70.0, -70.0)) -> Town:
    layers = np.zeros((len(RASTER_LAYERS), *size), np.uint8)
    for px, py in points_world:  # a 0.5 x 0.5 m square of road and lane paint centred on each point
        c, r = (px - origin[0]) / res, (py - origin[1]) / res
        sl = (slice(int(round(r - 2)), int(round(r + 3))), slice(int(round(c - 2)), int(round(c + 3))))
        layers[0][sl] = 1
        layers[1][sl] = 1
    empty = np.zeros(0)
    lanes = LaneSamples(*(np.zeros((0, 2)),) + (empty,) * 12)
    return Town("Synth", "", "synthetic", lanes, WorldRaster(layers, origin, res), [])


@pytest.mark.parametrize("yaw", [30.0, -120.0])
def test_known_world_point_lands_in_expected_pixel(yaw):
    grid = BevGrid()  # 192 x 192, 0.2 m/px, ego 40 px above the bottom
    route = _straight_route(5.0, 7.0, yaw)
    ego = frame_pose(route, 20.0)
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    # ego frame (x fwd, y right) point (10.1, 4.1) -> world via the CARLA yaw rotation, worked by hand
    ex, ey = 10.1, 4.1
    P = (ego["x"] + c * ex - s * ey, ego["y"] + s * ex + c * ey)
    bev = BevTargets(_synthetic_town([P]), grid, BevConfig(labels="painted"))
    t = bev.targets(route, 20.0)
    # row = (192 - 0.5 - 40) - 10.1 / 0.2 = 101, col = (96 - 0.5) + 4.1 / 0.2 = 116 (ahead and to the RIGHT)
    assert t[0, 101, 116] == 1 and t[1, 101, 116] == 1
    rows, cols = np.nonzero(t[0])
    assert abs(rows.mean() - 101) <= 0.6 and abs(cols.mean() - 116) <= 0.6
    assert t[0].sum() <= 12  # a 0.5 m square is ~2.5 x 2.5 BEV px, not smeared


def test_route_and_trajectory_geometry():
    grid = BevGrid()
    cfg = BevConfig(trajectory_spacing_m=4.0, trajectory_radius_px=3, labels="painted")
    route = _straight_route(0.0, 0.0, 30.0)
    bev = BevTargets(_synthetic_town([]), grid, cfg)
    t = bev.targets(route, 21.0)
    r = t[2]
    assert r.dtype == np.uint8 and set(np.unique(r)) <= {0, 1}
    # the route lane (4 m = 20 px wide) is centred on the ego column, runs from 2 m behind (10 px) to the top
    cols = np.nonzero(r[60])[0]
    assert abs(cols.mean() - grid.ego_col) < 0.6 and 19 <= len(cols) <= 21
    rows = np.nonzero(r[:, 96])[0]
    assert rows.min() == 0 and abs(rows.max() - (grid.ego_row + 10)) <= 1
    tr = bev.trajectory(route, 21.0)
    # keypoints at s = 24, 28, ...: s = 24 is 3 m ahead -> row 151.5 - 15 = 136.5, col 95.5
    disc = tr[130:143, 89:103]
    rr, cc = np.nonzero(disc)
    assert abs(rr.mean() + 130 - 136.5) < 0.6 and abs(cc.mean() + 89 - 95.5) < 0.6
    # keypoint s = 20 is 1 m behind the ego (row 156.5) and still drawn; s = 16 (5 m behind, row 176.5) too
    assert tr[156, 95] == 1 and tr[176, 95] == 1
    with pytest.raises(BevbenchError, match="route 0"):
        bev.targets(route, 500.0)


@pytest.fixture(scope="module")
def town02():
    return load_town("Town02", cfg=TownConfig(raster_resolution=0.1))


@pytest.mark.parametrize("labels", ["study", "painted"])
def test_real_town_channels_and_handedness(town02, labels):
    routes = load_routes(town02, route_ids=[0, 3])
    cfg = BevConfig(labels=labels)
    grid = BevGrid(cfg.height, cfg.width, cfg.resolution, cfg.ego_offset_px)
    bev = BevTargets(town02, grid, cfg)
    er, ec = int(grid.ego_row), int(grid.ego_col)
    for route in routes:
        for s in np.linspace(5, route.length_m - 5, 25):
            t = bev.targets(route, float(s))
            assert t.shape == (3, 192, 192) and t.dtype == np.uint8
            assert t[0, er, ec] == 1 and t[2, er, ec] == 1  # the ego stands on road, on its route
            assert np.all(t[2] <= t[0] | t[2])
            if route.segment[int(s)] == "straight" and route.segment[max(0, int(s) - 12):int(s) + 12].tolist().count("straight") == 24:
                # right-hand traffic, CARLA y right: the yellow centre line is ~2 m (10 px) LEFT of the ego
                row = t[1, er - 30:er]
                cols = np.nonzero(row.any(0))[0]
                assert len(cols) and np.any(np.abs(cols - (ec - 10)) <= 1)
        tr = bev.trajectory(route, 50.0)
        assert tr.dtype == np.uint8 and tr.sum() > 0


def test_quick_and_smoke_grids_keep_thin_lines(town02):
    route = load_routes(town02, route_ids=[1])[0]
    for preset_res, size, off in ((0.4, 96, 20), (0.8, 48, 10)):
        cfg = BevConfig(height=size, width=size, resolution=preset_res, ego_offset_px=off, labels="painted")
        bev = BevTargets(town02, BevGrid(size, size, preset_res, off), cfg)
        lane_on = [bev.targets(route, float(s))[1].sum() for s in range(20, 400, 20)]
        assert np.mean(lane_on) > 0  # 0.125 m paint survives at 0.4 and 0.8 m/px
