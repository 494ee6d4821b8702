"""Actor footprints in the BEV grid (bevbench/towns/footprints.py) and the ActorFrame record."""
from __future__ import annotations

import numpy as np
import pytest

from bevbench.geometry import BevGrid
from bevbench.towns.actors import PEDESTRIAN, VEHICLE, ActorFrame
from bevbench.towns.footprints import actor_channels


def _actors(kinds, xy, yaw, length, width):
    n = len(kinds)
    return ActorFrame(ids=np.arange(n, dtype=np.int32), kind=np.array(kinds, np.int8), xy=np.array(xy, float),
                      yaw=np.array(yaw, float), length=np.array(length, float), width=np.array(width, float),
                      height=np.full(n, 1.5), color=np.zeros((n, 3), np.uint8), speed=np.zeros(n), phase=np.zeros(n))


def test_corners_follow_the_carla_convention():
    a = _actors([VEHICLE], [[10.0, 5.0]], [90.0], [4.0], [2.0])  # heading +y (to the right of +x)
    c = a.corners()[0]
    np.testing.assert_allclose(c[0], [11.0, 7.0], atol=1e-9)  # front-left: ahead (+y), left of heading (+x)
    np.testing.assert_allclose(c[1], [9.0, 7.0], atol=1e-9)  # front-right


def test_a_car_ahead_lands_on_its_rows_and_columns():
    grid = BevGrid(192, 192, 0.2, 40)
    pose = {"x": 100.0, "y": -20.0, "yaw": 30.0}
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    centre = np.array([100.0, -20.0]) + 10.0 * np.array([c, s]) + 0.1 * np.array([-s, c])  # 10 m ahead, 0.1 m right
    car = _actors([VEHICLE], [centre], [30.0], [4.5], [1.8])
    ch = actor_channels(car, pose, grid, ["vehicle", "pedestrian"])
    assert ch.shape == (2, 192, 192) and ch.dtype == np.uint8 and ch[1].sum() == 0
    rows, cols = np.nonzero(ch[0])
    # 10 m ahead -> 50 px above the ego row: rows 90.25..112.75 -> pixels 91..112 more than half covered;
    # 0.1 m right, 1.8 m wide: columns 91.5..100.5 -> pixels 92..100
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (91, 112, 92, 100)
    assert ch[0].sum() == 22 * 9


def test_kinds_go_to_their_channels_and_out_of_grid_actors_draw_nothing():
    grid = BevGrid(48, 48, 0.8, 10)
    pose = {"x": 0.0, "y": 0.0, "yaw": 0.0}
    a = _actors([VEHICLE, PEDESTRIAN, VEHICLE], [[5, 0], [0, 4], [500, 0]], [0, 0, 0], [4, 0.5, 4], [2, 0.5, 2])
    ped, veh = actor_channels(a, pose, grid, ["pedestrian", "vehicle"])
    r, c = np.nonzero(ped)
    assert ped.sum() >= 1 and np.all(c > grid.ego_col)  # the pedestrian stands to the right (+y)
    assert veh.sum() > 0 and np.all(veh[:, : int(grid.ego_col) - 3] == 0)
    assert actor_channels(ActorFrame.empty(), pose, grid, ["vehicle"]).sum() == 0
    with pytest.raises(ValueError, match="road"):
        actor_channels(a, pose, grid, ["road"])


def test_select_and_concat_keep_rows_together():
    a = _actors([VEHICLE, PEDESTRIAN], [[0, 0], [1, 1]], [0, 0], [4, 0.5], [2, 0.5])
    b = ActorFrame.concat([a.select(a.kind == PEDESTRIAN), ActorFrame.empty(), a.select(np.array([0]))])
    assert b.kind.tolist() == [PEDESTRIAN, VEHICLE] and b.xy.tolist() == [[1, 1], [0, 0]]
