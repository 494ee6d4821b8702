"""Moving actors in the cameras (bevbench/render/actors.py via Renderer.render(actors=...)): where they are drawn
(the projected 3D box, and the same footprint in the BEV), occlusion both ways with buildings and parked cars,
pedestrian limbs, determinism, and unchanged images without actors."""
import math

import cv2
import numpy as np
import pytest

from bevbench.config import default_rig
from bevbench.geometry import BevGrid, project_points, world_to_ego_xy
from bevbench.render.actors import PED_PARTS, ActorScene, VehicleTemplates, actor_prisms
from bevbench.render.prisms import ROW_FIELDS, PrismTable, make_prism
from bevbench.render.renderer import Conditions, Renderer
from bevbench.render.rig import build_rig
from bevbench.render.synthetic import synthetic_town
from bevbench.towns.actors import PEDESTRIAN, VEHICLE, ActorFrame
from bevbench.towns.footprints import actor_channels
from bevbench.towns.town import SceneObject

COND = Conditions(fog=0.0)


@pytest.fixture(scope="module")
def rig():
    return build_rig(default_rig())


@pytest.fixture(scope="module")
def renderer(rig):
    return Renderer(synthetic_town(), rig, texture_cache=None)


def actors(*rows) -> ActorFrame:
    """rows of (kind, x, y, yaw, length, width, height, colour, speed, phase)."""
    cols = list(zip(*rows)) if rows else [[]] * 10
    return ActorFrame(ids=np.arange(len(rows), dtype=np.int32), kind=np.array(cols[0], np.int8),
                      xy=np.array([cols[1], cols[2]], float).T.reshape(-1, 2), yaw=np.array(cols[3], float), length=np.array(cols[4], float), width=np.array(cols[5], float),
                      height=np.array(cols[6], float), color=np.array(cols[7], np.uint8).reshape(-1, 3), speed=np.array(cols[8], float),
                      phase=np.array(cols[9], float))


def car(x, y, yaw=0.0, colour=(170, 30, 30), length=4.5, width=1.8, height=1.5):
    return (VEHICLE, x, y, yaw, length, width, height, colour, 8.0, 0.0)


def walker(x, y, yaw=0.0, height=1.75, colour=(40, 200, 60), speed=1.4, phase=1.0):
    return (PEDESTRIAN, x, y, yaw, 0.5, 0.5, height, colour, speed, phase)


def box_uv(cam, pose, xy, yaw, length, width, height):
    """Pixels [8,2] and depths [8] of an oriented 3D box (world centre xy, yaw) in ``cam`` for the ego ``pose``."""
    one = actors((VEHICLE, xy[0], xy[1], yaw, length, width, height, (0, 0, 0), 0.0, 0.0))
    ego = world_to_ego_xy(one.corners()[0], pose["x"], pose["y"], pose["yaw"])  # [4,2]
    pts = np.concatenate([np.c_[ego, np.zeros(4)], np.c_[ego, np.full(4, height)]])  # [8,3]
    return project_points(pts, cam.K, cam.E)


def hull_mask(uv, shape, grow=0):
    """bool [H,W]: pixels whose centre lies in the convex hull of ``uv`` [N,2] (pixel i spans [i, i+1)), grown."""
    m = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(m, np.round((cv2.convexHull(uv.astype(np.float32))[:, 0] - 0.5) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    if grow:
        m = cv2.dilate(m, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8))
    return m.astype(bool)


def changed(a, b):
    return np.any(a != b, axis=-1)  # [H,W]


def test_vehicle_in_the_camera_and_the_bev_where_its_box_projects(renderer, rig):
    """A 4.5 x 1.8 x 1.5 m car 10 m ahead (0.05 m right): the pixels it changes in the front camera lie in the
    hull of its projected 3D box (+1 px of anti-aliasing) and fill >= 90 % of it; its BEV footprint is exactly
    the grid pixels whose centres lie inside the box (rows / cols from BevGrid.ego_to_pixel)."""
    pose = dict(x=70.0, y=2.0, yaw=0.0)
    a = actors(car(80.0, 2.05))
    cam = rig[1]
    base = renderer.render(pose, COND)
    img = renderer.render(pose, COND, actors=a)
    diff = changed(img["front"], base["front"])
    uv, depth = box_uv(cam, pose, (80.0, 2.05), 0.0, 4.5, 1.8, 1.5)
    assert (depth > 0).all()
    hull = hull_mask(uv, diff.shape)
    assert diff.any() and not (diff & ~hull_mask(uv, diff.shape, grow=1)).any()
    assert (diff & hull).sum() >= 0.9 * hull.sum()
    assert hull.sum() > 1000  # ~36 x 25 px: a real check
    assert not changed(img["rear"], base["rear"]).any()  # behind the rear camera
    # the BEV footprint of the same actor
    grid = BevGrid()
    bev = actor_channels(a, pose, grid, ["vehicle", "pedestrian"])
    corners = grid.ego_to_pixel(world_to_ego_xy(a.corners()[0], pose["x"], pose["y"], pose["yaw"]))  # [4,2] (row, col)
    r0, r1 = corners[:, 0].min(), corners[:, 0].max()  # 90.25 .. 112.75
    c0, c1 = corners[:, 1].min(), corners[:, 1].max()  # 91.25 .. 100.25
    expect = np.zeros((grid.height, grid.width), np.uint8)
    expect[math.ceil(r0) : math.floor(r1) + 1, math.ceil(c0) : math.floor(c1) + 1] = 1
    assert (math.ceil(r0), math.floor(r1), math.ceil(c0), math.floor(c1)) == (91, 112, 92, 100)
    np.testing.assert_array_equal(bev[0], expect)
    assert not bev[1].any()


def _building_at(renderer, x, y):
    """The building whose footprint's bounding box holds world (x, y)."""
    return next(o for o in renderer.scene if o.kind == "building"
                and np.asarray(o.footprint)[:, 0].min() < x < np.asarray(o.footprint)[:, 0].max()
                and np.asarray(o.footprint)[:, 1].min() < y < np.asarray(o.footprint)[:, 1].max())


def test_building_hides_a_vehicle_behind_it_and_is_covered_by_one_in_front(renderer, rig):
    """Facing the 15.9 m concrete block at x 39.9..61.9, y -24.8..-12.1 squarely: a car behind it changes no
    pixel (its projected box lies inside the facade's), a car between the road and the facade covers facade
    pixels and only inside its own projected box."""
    cam = rig[1]
    pose = dict(x=50.9, y=0.0, yaw=-90.0)  # facing -y
    block = _building_at(renderer, 50.9, -18.0)
    fp, z1 = np.asarray(block.footprint), block.z1
    assert z1 > 15.0 and np.ptp(fp[:, 0]) > 20.0
    facade = np.array([[fp[:, 0].min(), fp[:, 1].max()], [fp[:, 0].max(), fp[:, 1].max()]])  # near wall, y = -12.1
    ego = world_to_ego_xy(facade, pose["x"], pose["y"], pose["yaw"])
    wall_uv, _ = project_points(np.concatenate([np.c_[ego, np.zeros(2)], np.c_[ego, np.full(2, z1)]]), cam.K, cam.E)
    wall = hull_mask(wall_uv, (cam.height, cam.width))
    base = renderer.render(pose, COND)
    behind = (50.9, -28.0)
    uv, depth = box_uv(cam, pose, behind, 0.0, 4.5, 1.8, 1.5)
    assert (depth > 0).all() and hull_mask(uv, wall.shape, grow=2).any()
    assert not (hull_mask(uv, wall.shape, grow=2) & ~wall).any()  # the box is in view, inside the facade
    img = renderer.render(pose, COND, actors=actors(car(*behind, colour=(20, 200, 20))))
    assert all(np.array_equal(img[k], base[k]) for k in img)
    front = (50.9, -9.0)
    img = renderer.render(pose, COND, actors=actors(car(*front, colour=(20, 200, 20))))
    diff = changed(img["front"], base["front"])
    uv, _ = box_uv(cam, pose, front, 0.0, 4.5, 1.8, 1.5)
    assert not (diff & ~hull_mask(uv, diff.shape, grow=1)).any()
    assert (diff & wall).sum() > 300  # facade pixels covered by the car


def test_parked_car_hides_a_pedestrian_behind_it_and_one_in_front_covers_it(renderer, rig):
    """Facing the side of the parked blue car at x 58 (y about -3.25): a 1.2 m child behind it is hidden; a
    walker between the camera and the car covers car pixels, and changes pixels only around itself."""
    cam = rig[1]
    pose = dict(x=58.0, y=3.0, yaw=-90.0)
    fp = next(np.asarray(o.footprint) for o in renderer.scene if o.kind == "vehicle" and abs(np.asarray(o.footprint)[:, 0].mean() - 58.0) < 0.1)
    c = fp.mean(0)
    uv_car, _ = box_uv(cam, pose, c, 0.0, np.ptp(fp[:, 0]), np.ptp(fp[:, 1]), 1.5)
    car_px = hull_mask(uv_car, (cam.height, cam.width))
    base = renderer.render(pose, COND)
    child = walker(58.0, -5.2, yaw=0.0, height=1.2)
    uv, depth = box_uv(cam, pose, (58.0, -5.2), 0.0, 0.7, 0.7, 1.2)  # a conservative box around the figure
    assert (depth > 0).all() and not (hull_mask(uv, car_px.shape, grow=2) & ~car_px).any()
    img = renderer.render(pose, COND, actors=actors(child))
    assert np.array_equal(img["front"], base["front"])
    img = renderer.render(pose, COND, actors=actors(walker(58.0, -1.0, yaw=0.0, height=1.7, colour=(230, 200, 30))))
    diff = changed(img["front"], base["front"])
    uv, _ = box_uv(cam, pose, (58.0, -1.0), 0.0, 0.7, 0.7, 1.7)
    assert not (diff & ~hull_mask(uv, diff.shape, grow=1)).any()
    assert (diff & car_px).sum() > 150  # the walker stands in front of the car


def test_pedestrian_seen_ahead_not_behind_and_its_limbs_move_with_phase(renderer, rig):
    cam = rig[1]
    pose = dict(x=70.0, y=2.0, yaw=0.0)
    base = renderer.render(pose, COND)
    a = renderer.render(pose, COND, actors=actors(walker(77.0, 2.0, yaw=90.0, phase=0.0)))
    b = renderer.render(pose, COND, actors=actors(walker(77.0, 2.0, yaw=90.0, phase=math.pi / 2)))
    assert changed(a["front"], base["front"]).sum() > 150
    assert np.array_equal(a["rear"], base["rear"]) and np.array_equal(b["rear"], base["rear"])
    moved = changed(a["front"], b["front"])
    assert moved.sum() > 10  # legs and arms swing
    # only the limbs move: nothing above the shoulders (0.82 x height) changes between the two phases
    shoulder_uv, _ = project_points(np.array([[7.0, -0.4, 0.82 * 1.75], [7.0, 0.4, 0.82 * 1.75]]), cam.K, cam.E)
    assert not moved[: int(math.floor(shoulder_uv[:, 1].min())) - 1].any()
    # standing still, the phase does not matter
    c = renderer.render(pose, COND, actors=actors(walker(77.0, 2.0, yaw=90.0, speed=0.0, phase=0.0)))
    d = renderer.render(pose, COND, actors=actors(walker(77.0, 2.0, yaw=90.0, speed=0.0, phase=math.pi / 2)))
    assert np.array_equal(c["front"], d["front"])


def test_same_inputs_same_bytes_and_no_actors_is_todays_image(renderer):
    pose = dict(x=50.0, y=1.0, yaw=3.0)
    cond = Conditions(cloudiness=0.4, wetness=0.3)
    today = renderer.render(pose, cond)
    many = actors(*[car(55.0 + 7 * i, -1.9, 180.0, (30 * i, 90, 150)) for i in range(6)],
                  *[walker(48.0 + 2.5 * i, 5.8 - 11.6 * (i % 2), 90.0 * i, 1.5 + 0.01 * i, (200, 6 * i, 90), phase=i) for i in range(40)])
    one = renderer.render(pose, cond, actors=many)
    assert not all(np.array_equal(one[k], today[k]) for k in one)
    for extra in (None, ActorFrame.empty(), actors(car(500.0, 0.0)), actors()):  # none, empty, all far away
        again = renderer.render(pose, cond, actors=extra)
        assert all(np.array_equal(again[k], today[k]) for k in today)
    small = renderer.render(pose, cond, actors=many.select(np.arange(3)))  # after a bigger frame: no stale rows
    assert all(np.array_equal(renderer.render(pose, cond, actors=many)[k], one[k]) for k in one)
    kept = renderer.actor_scene
    try:
        renderer.actor_scene = ActorScene(renderer.objects, renderer.style)  # as if it had never drawn `many`
        assert all(np.array_equal(renderer.render(pose, cond, actors=many.select(np.arange(3)))[k], small[k]) for k in small)
    finally:
        renderer.actor_scene = kept


def test_moving_vehicle_is_the_parked_car_prism(renderer):
    """The vectorised vehicle prism equals make_prism of a parked "vehicle" SceneObject of the same box."""
    a = actors(car(12.3, -4.5, 37.0, (10, 120, 230), 4.9, 2.0, 1.6), car(3.0, 1.0, -120.0, (200, 200, 200), 2.2, 1.5, 1.4))
    ap = actor_prisms(a, VehicleTemplates(renderer.style))
    qstart = np.cumsum(ap.qcount) - ap.qcount
    for j in range(len(a)):
        i = int(np.argmin(np.linalg.norm(ap.centroids - a.xy[j], axis=1)))  # vehicles come grouped by size
        qa = int(qstart[i])
        p = make_prism(SceneObject("vehicle", a.corners()[j], 0.0, float(a.height[j]), "paint", tuple(int(c) for c in a.color[j])), 0, renderer.style)
        np.testing.assert_allclose(ap.verts[8 * i : 8 * i + 8], p.verts, atol=1e-9)
        np.testing.assert_allclose(ap.face_normal[4 * i : 4 * i + 4], p.normals, atol=1e-9)
        np.testing.assert_allclose(ap.wall[i], p.colour)
        np.testing.assert_allclose(ap.roof[i], p.roof)
        nq = int(ap.qcount[i])
        assert nq == len(p.quads) > 0
        np.testing.assert_allclose(ap.quads[qa : qa + nq], p.quads, atol=1e-9)
        np.testing.assert_array_equal(ap.quad_face[qa : qa + nq] - 4 * i, p.quad_side)
        np.testing.assert_allclose(ap.quad_colour[qa : qa + nq], p.quad_colour)
        np.testing.assert_allclose(ap.quad_sky[qa : qa + nq], p.quad_sky)
        g = ap.quad_group[qa : qa + nq]
        np.testing.assert_array_equal(g - g[0], p.quad_group)
    assert len(set(ap.quad_group[: int(ap.qcount[0])]) & set(ap.quad_group[int(ap.qcount[0]) :])) == 0  # runs never merge across cars


def test_pedestrian_figure_stands_on_the_ground_at_its_height(renderer):
    a = actors(walker(1.0, 2.0, 30.0, 1.62, (90, 20, 200), speed=1.4, phase=0.7), walker(-3.0, 0.0, 200.0, 1.9, (0, 0, 0), speed=0.0))
    ap = actor_prisms(a, VehicleTemplates(renderer.style))
    k = len(PED_PARTS)
    assert len(ap) == 2 * k and len(ap.quads) == 0
    v = ap.verts.reshape(2, k, 8, 3)
    np.testing.assert_allclose(v[..., 2].min((1, 2)), 0.0)  # feet on the ground
    np.testing.assert_allclose(v[..., 2].max((1, 2)), [1.62, 1.9])  # head at the actor's height
    reach = np.linalg.norm(v[..., :2] - a.xy[:, None, None, :], axis=-1).max((1, 2))
    assert (reach < 0.45).all() and (reach > 0.2).all()  # a ~0.5 m figure
    np.testing.assert_allclose(ap.wall.reshape(2, k, 3)[:, 2], a.color)  # the torso wears the actor's colour
    # parts drawn without their top (legs) or bottom (head) face have it inside the torso's footprint
    for i in range(2):
        c, (cs, sn) = a.xy[i], (math.cos(math.radians(a.yaw[i])), math.sin(math.radians(a.yaw[i])))
        local = (v[i, ..., :2] - c) @ np.array([[cs, -sn], [sn, cs]])  # [k,8,2] (forward, right) metres
        torso = np.abs(local[2, 4:]).max(0)  # half depth, half width of the torso's top ring
        z0, z1 = ap.z0.reshape(2, k)[i], ap.z1.reshape(2, k)[i]
        hidden = [(j, 1) for j in range(k) if z1[j] == np.inf] + [(j, 0) for j in range(k) if z0[j] == -np.inf]
        assert len(hidden) == 3
        for j, ring in hidden:
            assert (np.abs(local[j, 4 * ring : 4 * ring + 4]) <= torso + 1e-9).all()


def test_joined_table_keeps_the_static_rows_and_grows(renderer):
    table = renderer.objects
    names = [n for names in ROW_FIELDS.values() for n in names]
    assert sorted(names) == sorted(k for k, v in vars(table).items() if isinstance(v, np.ndarray))  # every flat array is listed
    scene = ActorScene(table, renderer.style)
    near = table.near(50.0, 0.0, 90.0)
    big = actors(*[walker(50.0 + 0.1 * i, 0.0) for i in range(60)], *[car(60.0 + i, 0.0) for i in range(30)])
    t, ids = scene.join(big, near, 50.0, 0.0, 90.0)
    assert len(ids) == len(near) + 60 * len(PED_PARTS) + 30
    for kind, fields in ROW_FIELDS.items():
        n0 = len(getattr(table, fields[0]))
        for f in fields:
            np.testing.assert_array_equal(getattr(t, f)[:n0], getattr(table, f))
    t2, ids2 = scene.join(big.select(np.arange(2)), near, 50.0, 0.0, 90.0)
    assert t2 is t and len(ids2) == len(near) + 2 * len(PED_PARTS)
    assert scene.join(big, near, 5000.0, 0.0, 90.0)[0] is table  # none near: the static table itself
    assert isinstance(t, PrismTable)
    empty = ActorScene(PrismTable([], renderer.style), renderer.style)  # a town without scene objects
    t3, ids3 = empty.join(big.select(np.arange(3)), np.zeros(0, np.int64), 50.0, 0.0, 90.0)
    assert ids3.tolist() == list(range(3 * len(PED_PARTS))) and t3.verts.shape[1] == 3


def test_degenerate_and_unknown_actors_do_not_break_a_frame(renderer):
    pose = dict(x=70.0, y=2.0, yaw=0.0)
    base = renderer.render(pose, COND)
    odd = actors(car(80.0, 2.0, length=0.0, width=0.0), car(85.0, 2.0, length=float("nan")), (7, 78.0, 2.0, 0.0, 1.0, 1.0, 1.0, (9, 9, 9), 0.0, 0.0),
                 (VEHICLE, float("nan"), 2.0, 0.0, 4.5, 1.8, 1.5, (9, 9, 9), 0.0, 0.0))
    img = renderer.render(pose, COND, actors=odd)
    assert all(np.array_equal(img[k], base[k]) for k in img)  # none of them is drawn
    assert not renderer.actor_scene.near(odd, 70.0, 2.0, 90.0).any()
