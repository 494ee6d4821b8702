"""Traffic simulation: no overlaps (actors, ego, parked cars), bounded steps, on lanes / sidewalks, seeded, density."""
import cv2
import numpy as np
import pytest

from bevbench.config import resolve
from bevbench.towns import load_routes, load_town
from bevbench.towns.actors import PEDESTRIAN, VEHICLE, ActorFrame
from bevbench.towns.driver import DriverParams, drive_route
from bevbench.towns.lane_graph import sidewalk_graph
from bevbench.towns.traffic import EGO_LENGTH, EGO_WIDTH, EgoTrack, TrafficParams, parked_footprints, simulate_traffic, traffic_graph
from bevbench.towns.walkers import crossings

PARAMS = TrafficParams(vehicles_per_km=20.0, pedestrians_per_km=20.0)
HORIZON_S = 45.0  # simulated seconds of each route (plus the warm-up): enough for junctions, queues and crossings


def _rect(xy, yaw, length, width):
    return ((float(xy[0]), float(xy[1])), (float(length), float(width)), float(yaw))


def _overlap_area(a, b) -> float:
    """Area (m^2) shared by two oriented rectangles (cv2.rotatedRectangleIntersection), 0 when apart."""
    flag, pts = cv2.rotatedRectangleIntersection(a, b)
    if flag == cv2.INTERSECT_NONE or pts is None or len(pts) < 3:
        return 0.0
    return float(cv2.contourArea(cv2.convexHull(pts.astype(np.float32))))


def _pair_overlaps(f: ActorFrame, tol: float = 1e-3) -> list[tuple[int, int, float]]:
    d = np.hypot(f.xy[:, None, 0] - f.xy[None, :, 0], f.xy[:, None, 1] - f.xy[None, :, 1])
    reach = np.hypot(f.length, f.width) / 2
    ii, jj = np.nonzero(np.triu(d < reach[:, None] + reach[None, :], 1))
    out = []
    for i, j in zip(ii, jj):
        area = _overlap_area(_rect(f.xy[i], f.yaw[i], f.length[i], f.width[i]), _rect(f.xy[j], f.yaw[j], f.length[j], f.width[j]))
        if area > tol:
            out.append((int(f.ids[i]), int(f.ids[j]), area))
    return out


@pytest.fixture(scope="module")
def runs():
    """Per procedural town, route 0 driven and its traffic at every tick of the first HORIZON_S seconds."""
    out = {}
    for name in ("Town01", "Town02"):
        town = load_town(name)
        route = load_routes(town)[0]
        drive = drive_route(route, DriverParams(), [0, route.route_id])
        times = np.arange(0.0, min(HORIZON_S, drive.duration_s), PARAMS.tick_s)
        stats: dict = {}
        frames = simulate_traffic(town, drive, PARAMS, [7, route.route_id], times, route_xy=route.xy, stats=stats)
        out[name] = {"town": town, "route": route, "drive": drive, "times": times, "frames": frames, "stats": stats}
    return out


@pytest.mark.parametrize("name", ["Town01", "Town02"])
def test_no_actor_overlaps_another_or_the_ego(runs, name):
    r = runs[name]
    ego = EgoTrack(r["drive"])
    for t, f in zip(r["times"], r["frames"]):
        assert not _pair_overlaps(f), f"{name} t={t:.1f}: {_pair_overlaps(f)[:3]}"
        ex, ey, eyaw = (float(v) for v in ego.pose(t))
        box = _rect((ex, ey), eyaw, EGO_LENGTH, EGO_WIDTH)
        hits = [int(f.ids[i]) for i in range(len(f)) if _overlap_area(box, _rect(f.xy[i], f.yaw[i], f.length[i], f.width[i])) > 1e-3]
        assert not hits, f"{name} t={t:.1f}: actors {hits} overlap the ego"
    assert r["stats"]["removed_near_ego"] <= 3  # the last-resort removal stays rare


@pytest.mark.parametrize("name", ["Town01", "Town02"])
def test_steps_are_physically_bounded_and_traffic_moves(runs, name):
    r = runs[name]
    dt = PARAMS.tick_s
    vmax = {VEHICLE: PARAMS.speed_mps[1], PEDESTRIAN: PARAMS.walk_speed_mps[1]}
    speeds = []
    for a, b in zip(r["frames"][:-1], r["frames"][1:]):
        _, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
        step = np.hypot(*(b.xy[ib] - a.xy[ia]).T)  # [n] metres in one tick
        for kind, v in vmax.items():
            m = a.kind[ia] == kind
            assert np.all(step[m] <= v * dt * 1.02 + 1e-3), (name, kind, float(step[m].max()))
        speeds.append(step[a.kind[ia] == VEHICLE] / dt)
    v = np.concatenate(speeds)
    assert 2.5 < v.mean() < 9.0 and (v > 5.5).mean() > 0.2  # town speeds, slowing for junctions and queues
    f = r["frames"][-1]
    car = f.kind == VEHICLE
    assert f.length[car].min() >= 3.7 and f.length[car].max() <= 5.2 and f.width[car].min() >= 1.7 and f.width[car].max() <= 2.1
    assert f.height[car].min() >= 1.4 and f.height[car].max() <= 1.9 and len(np.unique(f.color[car], axis=0)) > 4
    ped = f.kind == PEDESTRIAN
    assert f.height[ped].min() >= 1.5 and f.height[ped].max() <= 1.9 and np.allclose(f.length[ped], 0.5)
    # the walking phase advances with the distance walked
    a, b = r["frames"][0], r["frames"][-1]
    _, ia, ib = np.intersect1d(a.ids[a.kind == PEDESTRIAN], b.ids[b.kind == PEDESTRIAN], return_indices=True)
    assert np.mean(a.phase[a.kind == PEDESTRIAN][ia] != b.phase[b.kind == PEDESTRIAN][ib]) > 0.8


@pytest.mark.parametrize("name", ["Town01", "Town02"])
def test_vehicles_on_driving_lanes_and_pedestrians_on_sidewalks_or_crossings(runs, name):
    r = runs[name]
    lanes = r["town"].lanes
    drv = lanes.lane_type == "Driving"
    sw = lanes.lane_type == "Sidewalk"
    cross = crossings(sidewalk_graph(r["town"]))
    for f in r["frames"][::10]:
        car = f.kind == VEHICLE
        d = np.hypot(f.xy[car, None, 0] - lanes.xy[None, drv, 0], f.xy[car, None, 1] - lanes.xy[None, drv, 1])  # [n,L]
        j = d.argmin(1)
        assert np.all(d[np.arange(len(j)), j] <= lanes.width[drv][j]), name  # within a lane width of a lane centre
        ped = f.xy[f.kind == PEDESTRIAN]
        d = np.hypot(ped[:, None, 0] - lanes.xy[None, sw, 0], ped[:, None, 1] - lanes.xy[None, sw, 1])
        j = d.argmin(1)
        on_walk = d[np.arange(len(j)), j] <= lanes.width[sw][j] / 2 + 0.05
        for p in ped[~on_walk]:  # off the sidewalk: on a crossing's line
            gap = [np.hypot(*(p - c["a"] - np.clip((p - c["a"]) @ c["u"], 0, c["d"]) * c["u"])) for c in cross]
            assert min(gap) < 1.8, (name, p)


def test_pedestrians_cross_and_density_matches(runs):
    for name, r in runs.items():
        st = r["stats"]
        assert st["crossings"] >= 1, name
        f = r["frames"][0]
        n_car, n_ped = int((f.kind == VEHICLE).sum()), int((f.kind == PEDESTRIAN).sum())
        assert abs(n_car - 20 * st["vehicle_lane_km"]) <= 0.1 * 20 * st["vehicle_lane_km"] + 1, (name, n_car, st)
        assert abs(n_ped - 20 * st["sidewalk_km"]) <= 0.1 * 20 * st["sidewalk_km"] + 1, (name, n_ped, st)
        assert st["vehicle_lane_km"] > 1.0 and st["sidewalk_km"] > 1.0


def test_same_seed_same_arrays_other_seed_other(runs):
    r = runs["Town02"]
    times = r["times"][:60]
    a = simulate_traffic(r["town"], r["drive"], PARAMS, [7, r["route"].route_id], times, route_xy=r["route"].xy)
    c = simulate_traffic(r["town"], r["drive"], PARAMS, [8, r["route"].route_id], times, route_xy=r["route"].xy)
    for fa, fb in zip(a, r["frames"][:60]):  # the reference ran further: the past does not depend on the horizon
        for k in ActorFrame.__dataclass_fields__:
            assert getattr(fa, k).tobytes() == getattr(fb, k).tobytes(), k
    assert a[-1].xy.shape != c[-1].xy.shape or not np.array_equal(a[-1].xy, c[-1].xy)
    # any order of times, and the same instants
    rev = simulate_traffic(r["town"], r["drive"], PARAMS, [7, r["route"].route_id], times[::-1], route_xy=r["route"].xy)
    assert np.array_equal(rev[0].xy, a[-1].xy)
    assert all(len(f) == 0 for f in simulate_traffic(r["town"], r["drive"], TrafficParams(), [7], times[:3]))


def test_moving_vehicles_pass_kept_parked_cars_without_touching():
    from bevbench.render.parking import park_at_curb

    town = load_town("Town02")
    route = load_routes(town)[1]
    drive = drive_route(route, DriverParams(), [0, route.route_id])
    scene = park_at_curb(town.scene, town.raster)
    parked = parked_footprints(scene)
    _, hide = traffic_graph(town, route.xy, PARAMS, parked)
    kept = [fp for fp, h in zip(parked, hide) if not h]
    assert len(kept) >= len(parked) // 2 > 0  # most parked cars stay: traffic is shifted past them
    times = np.arange(0.0, 30.0, 0.1)
    frames = simulate_traffic(town, drive, TrafficParams(vehicles_per_km=30.0), [3], times, parked=parked, route_xy=route.xy)
    rects = [cv2.minAreaRect(fp.astype(np.float32)) for fp in kept]
    centres = np.array([r[0] for r in rects])
    for a, b in zip(frames[:-1], frames[1:]):  # the shifted lanes keep the steps bounded (no jump at a lane's end)
        _, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
        assert np.hypot(*(b.xy[ib] - a.xy[ia]).T).max() <= PARAMS.speed_mps[1] * 0.1 * 1.02 + 1e-3
    for f in frames[::2]:
        for i in range(len(f)):
            near = np.flatnonzero(np.hypot(*(centres - f.xy[i]).T) < 7.0)
            for k in near:
                assert _overlap_area(rects[k], _rect(f.xy[i], f.yaw[i], f.length[i], f.width[i])) < 1e-3


def test_params_from_config():
    cfg = resolve("smoke", {"generate.variant": "traffic"})
    p = TrafficParams.from_config(cfg.generate)
    assert (p.vehicles_per_km, p.pedestrians_per_km, p.tick_s) == (20.0, 20.0, cfg.generate.tick_s) and p.enabled
    assert not TrafficParams.from_config(resolve("smoke").generate).enabled


def test_real_carla_town01(carla_data):
    town = load_town("Town01", xodr=carla_data / "Town01.xodr")
    route = load_routes(town, carla_data / "routes_training.xml", [0])[0]
    drive = drive_route(route, DriverParams(), [0, route.route_id])
    times = np.arange(0.0, 20.0, 0.1)
    frames = simulate_traffic(town, drive, PARAMS, [1], times, route_xy=route.xy)
    assert len(frames[-1]) > 10
    for f in frames[::5]:
        assert not _pair_overlaps(f)


def test_too_close_matches_the_full_distance_matrix():
    from bevbench.towns.walkers import too_close

    rng = np.random.default_rng(0)
    for k in range(100):
        x, y = rng.uniform(0, 20, 60), rng.uniform(0, 20, 60)
        if k % 2:
            x = np.round(x)  # lined up along y, as on a sidewalk
        d = np.hypot(x[:, None] - x[None], y[:, None] - y[None])
        np.fill_diagonal(d, np.inf)
        assert np.array_equal(too_close(x, y, 0.75), (d < 0.75).any(1))
