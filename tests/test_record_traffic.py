"""Moving traffic in ``bevbench record``: planning, the server calls (fake ``carla.Client`` with a Traffic
Manager and batches), the dynamic BEV channels, clean-up on success and on errors, nothing changed without it.

Two fakes, as in test_record.py / test_record_server.py: :class:`TrafficServer` extends the recorder's fake
``Server``; :class:`TrafficClient` extends the fake ``carla.Client`` under the real :class:`CarlaServer`.
"""
from __future__ import annotations

import fnmatch
import itertools
import json
import math
from types import SimpleNamespace

import carla
import numpy as np
import pytest

import test_record_server as trs
from test_record import FakeServer, fake_layer, run_job, small_config, tree_digest

from bevbench.data import format as fmt
from bevbench.errors import BevbenchError
from bevbench.geometry import BevGrid
from bevbench.record.actors import actor_frame, dynamic_channels, with_actor_channels
from bevbench.record.recorder import RecordJob, record
from bevbench.record.server import CarlaServer, ServerLost
from bevbench.record.traffic import (TrafficCount, TrafficPlan, lane_km, pick_spawn_points, plan_traffic,
                                     traffic_counts, traffic_settings, walker_speeds)
from bevbench.towns.actors import PEDESTRIAN, VEHICLE, ActorFrame

#: A straight 200 m street along +x: one driving lane each way, a sidewalk on each side (one behind a shoulder).
STREET_XODR = """<?xml version="1.0" standalone="yes"?>
<OpenDRIVE>
  <header revMajor="1" revMinor="4" name="street" version="1.00" north="0" south="0" east="0" west="0"/>
  <road name="street" length="200.0" id="1" junction="-1">
    <link/>
    <planView><geometry s="0.0" x="0.0" y="0.0" hdg="0.0" length="200.0"><line/></geometry></planView>
    <elevationProfile/><lateralProfile/>
    <lanes>
      <laneSection s="0.0">
        <left>
          <lane id="2" type="sidewalk" level="false"><link/><width sOffset="0.0" a="3.0" b="0" c="0" d="0"/></lane>
          <lane id="1" type="driving" level="false"><link/><width sOffset="0.0" a="3.5" b="0" c="0" d="0"/></lane>
        </left>
        <center><lane id="0" type="none" level="false"><link/></lane></center>
        <right>
          <lane id="-1" type="driving" level="false"><link/><width sOffset="0.0" a="3.5" b="0" c="0" d="0"/></lane>
          <lane id="-2" type="shoulder" level="false"><link/><width sOffset="0.0" a="0.3" b="0" c="0" d="0"/></lane>
          <lane id="-3" type="sidewalk" level="false"><link/><width sOffset="0.0" a="3.0" b="0" c="0" d="0"/></lane>
        </right>
      </laneSection>
    </lanes>
  </road>
</OpenDRIVE>
"""


# ==================================================================================== recorder-level fake
def box(ego: dict, ahead: float, right: float, yaw_off: float, extent: tuple, offset: tuple = (0.0, 0.0), aid: int = 1, kind=VEHICLE):
    """An actor-like object whose *box centre* is ``ahead`` / ``right`` metres of the ego (ego frame)."""
    yaw_e = math.radians(ego["yaw"])
    cx = ego["x"] + ahead * math.cos(yaw_e) - right * math.sin(yaw_e)
    cy = ego["y"] + ahead * math.sin(yaw_e) + right * math.cos(yaw_e)
    yaw = ego["yaw"] + yaw_off
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    ox, oy = offset  # box centre in the actor frame: the actor origin is the centre minus the rotated offset
    loc = carla.Location(x=cx - (ox * c - oy * s), y=cy - (ox * s + oy * c), z=0.0)
    return SimpleNamespace(
        id=aid, type_id="vehicle.audi.tt" if kind == VEHICLE else "walker.pedestrian.0001",
        attributes={"color": "10,20,30"} if kind == VEHICLE else {},
        bounding_box=carla.BoundingBox(carla.Location(x=ox, y=oy, z=extent[2]), carla.Vector3D(*extent)),
        get_transform=lambda: carla.Transform(loc, carla.Rotation(yaw=yaw)),
        get_velocity=lambda: carla.Vector3D(3.0 * c, 3.0 * s, 0.0),
    )


def scene(ego: dict) -> ActorFrame:
    """One car whose box spans x 8.0..11.2 m ahead, y 1.6..4.0 m right of the ego; one pedestrian x 3.2..4.0 m,
    y -2.4..-1.6 m: edges on pixel borders of the smoke grid (0.8 m/px), so the expected pixels are exact."""
    car = box(ego, 9.6, 2.8, 0.0, (1.6, 1.2, 0.7), offset=(0.8, 0.0), aid=7)
    walker = box(ego, 3.6, -2.0, 0.0, (0.4, 0.4, 0.9), aid=9, kind=PEDESTRIAN)
    me = box(ego, 0.0, 0.0, 0.0, (2.4, 1.0, 0.8), aid=1)  # the ego itself: excluded
    return actor_frame([me, car], [walker], exclude_ids=[1])


class TrafficServer(FakeServer):
    """FakeServer + the traffic calls: lane lengths, spawning (counted, order checked), actors, destruction."""

    def __init__(self, *, km=(2.0, 1.5), fail_in_spawn: bool = False, **kw):
        super().__init__(**kw)
        self.km = km
        self.plans: list[TrafficPlan] = []
        self.alive = {"vehicles": 0, "pedestrians": 0}
        self.fail_in_spawn = fail_in_spawn
        self.actor_reads = 0

    def lane_km(self):
        return self.km

    def spawn_traffic(self, plan):
        assert self.sync and self.ego is not None and not self.cameras, "traffic: after the ego, before the cameras"
        self.plans.append(plan)
        self.alive = {"vehicles": plan.vehicles, "pedestrians": plan.walkers}
        if self.fail_in_spawn:
            raise KeyboardInterrupt
        return TrafficCount(plan.vehicles, plan.walkers)

    def actors(self):
        self.actor_reads += 1
        return scene(self.ego)

    def destroy_actors(self):
        super().destroy_actors()
        self.alive = {"vehicles": 0, "pedestrians": 0}


class NoTrafficServer(FakeServer):
    """A server on which any traffic call is a test failure."""

    def lane_km(self):
        raise AssertionError("lane_km called without traffic")

    def spawn_traffic(self, plan):
        raise AssertionError("spawn_traffic called without traffic")

    def actors(self):
        raise AssertionError("actors called without dynamic channels")


@pytest.fixture
def written_bevs(monkeypatch):
    """Every BEV array [C,h,w] the recorder hands to format.write_frame (which stores it: C > 3 in bev_extra/)."""
    seen: list[np.ndarray] = []
    real = fmt.write_frame

    def spy(rdir, frame, images, bev, trajectory, *a, **kw):
        seen.append(np.array(bev))
        return real(rdir, frame, images, bev, trajectory, *a, **kw)

    monkeypatch.setattr(fmt, "write_frame", spy)
    return seen


# ==================================================================================== planning
def test_counts_are_density_times_lane_km():
    assert traffic_counts(8.2, 3.1, 20.0, 20.0) == (164, 62)
    assert traffic_counts(8.2, 3.1, 0.0, 0.0) == (0, 0)
    with pytest.raises(BevbenchError, match="generate.pedestrians_per_km"):
        traffic_counts(1.0, 1.0, 1.0, -2.0)
    cfg = small_config()
    assert traffic_settings(cfg) is None  # the study: no traffic
    cfg = small_config(**{"generate.vehicles_per_km": 5.0, "generate.seed": 3})
    plan = plan_traffic(traffic_settings(cfg), 2.0, 1.5, [(1.0, 2.0)], 8123)
    assert (plan.vehicles, plan.walkers, plan.seed, plan.tm_port, plan.avoid_xy) == (10, 0, 3, 8123, ((1.0, 2.0),))


def test_spawn_points_shuffled_by_seed_and_away_from_the_ego():
    pts = np.stack([np.arange(50.0) * 10.0, np.zeros(50)], -1)  # [50,2] every 10 m along x
    a = pick_spawn_points(pts, 20, seed=1, avoid_xy=[(0.0, 0.0), (300.0, 0.0)], radius_m=15.0)
    assert a == pick_spawn_points(pts, 20, seed=1, avoid_xy=[(0.0, 0.0), (300.0, 0.0)], radius_m=15.0)
    assert a != pick_spawn_points(pts, 20, seed=2, avoid_xy=[(0.0, 0.0), (300.0, 0.0)], radius_m=15.0)
    assert len(a) == len(set(a)) == 20 and not {0, 1, 29, 30, 31} & set(a)
    assert a != sorted(a)
    assert len(pick_spawn_points(pts, 100, seed=1, avoid_xy=[(0.0, 0.0)], radius_m=15.0)) == 48  # fewer left
    v = walker_speeds(200, seed=4)
    assert v.min() >= 1.0 and v.max() <= 1.6 and np.array_equal(v, walker_speeds(200, seed=4))


def test_lane_km_of_a_street_with_sidewalks():
    driving, sidewalk = lane_km(carla.Map("street", STREET_XODR), carla.LaneType)
    assert driving == pytest.approx(0.4, rel=0.02) and sidewalk == pytest.approx(0.4, rel=0.02)  # 2 x 200 m each


# ==================================================================================== actors -> BEV pixels
def test_actor_from_transform_and_bounding_box_lands_on_the_expected_pixels():
    grid = BevGrid(48, 48, 0.8, 10)
    ego = {"x": 120.0, "y": -35.0, "z": 0.0, "pitch": 0.0, "yaw": 127.0, "roll": 0.0}
    frame = scene(ego)
    assert frame.ids.tolist() == [7, 9] and frame.kind.tolist() == [VEHICLE, PEDESTRIAN]
    assert frame.length.tolist() == pytest.approx([3.2, 0.8]) and frame.width.tolist() == pytest.approx([2.4, 0.8])
    assert frame.height[0] == pytest.approx(1.4) and frame.color[0].tolist() == [10, 20, 30] and frame.speed[0] == pytest.approx(3.0)
    bev = with_actor_channels(np.zeros((3, 48, 48), np.uint8), frame, ego, grid, ["vehicle", "pedestrian"])
    assert bev.shape == (5, 48, 48) and bev.dtype == np.uint8 and not bev[:3].any()
    want_car = np.zeros((48, 48), np.uint8)
    want_car[24:28, 26:29] = 1  # rows: 37.5 - x / 0.8 for x in 8.0..11.2; cols: 23.5 + y / 0.8 for y in 1.6..4.0
    want_walker = np.zeros((48, 48), np.uint8)
    want_walker[33, 21] = 1
    assert np.array_equal(bev[3], want_car) and np.array_equal(bev[4], want_walker)
    assert dynamic_channels(["road", "lane", "route", "pedestrian"]) == ["pedestrian"]


# ==================================================================================== the recorder
@pytest.mark.parametrize("mode", ["teleport", "drive"])
def test_traffic_spawned_for_the_density_and_destroyed(tmp_path, mode, written_bevs):
    cfg = small_config(**{"record.mode": mode, "generate.vehicles_per_km": 5.0, "generate.pedestrians_per_km": 4.0,
                          "generate.seed": 11, "bev.channels": ["road", "lane", "route", "vehicle", "pedestrian"]})
    server = TrafficServer(km=(2.0, 1.5))
    server, results = run_job(tmp_path, cfg, server=server, spacing_m=8.0)
    plan, = server.plans  # one spawn for the whole job
    assert (plan.vehicles, plan.walkers, plan.seed) == (10, 6, 11)  # 5 x 2.0 km, 4 x 1.5 km
    assert plan.avoid_xy == ((0.0, 0.0), (100.0, 0.0))  # both routes' starts (make_route: route 1 is 100 m east)
    assert server.alive == {"vehicles": 0, "pedestrians": 0} and server.destroyed and server.sync is False
    frames = sum(r.frames for r in results)
    assert server.actor_reads == frames == len(written_bevs)
    for bev in written_bevs:  # every frame: the car and the pedestrian at their place in the ego's grid
        assert bev.shape == (5, 48, 48)
        assert np.argwhere(bev[3]).tolist() == [[r, c] for r in range(24, 28) for c in range(26, 29)]
        assert np.argwhere(bev[4]).tolist() == [[33, 21]]
    meta = fmt.read_manifest(tmp_path)
    assert meta["traffic"]["Town01"] == {"vehicles_per_km": 5.0, "pedestrians_per_km": 4.0, "seed": 11, "vehicles": 10,
                                         "pedestrians": 6, "planned": {"vehicles": 10, "pedestrians": 6}}
    channels = meta.get("bev_channels") or meta.get("bev", {}).get("channels")
    assert channels == ["road", "lane", "route", "vehicle", "pedestrian"]


def test_traffic_destroyed_after_an_error_mid_recording(tmp_path):
    cfg = small_config(**{"generate.vehicles_per_km": 3.0})
    server = TrafficServer(fail_at_tick=9)
    with pytest.raises(ServerLost):
        run_job(tmp_path, cfg, server=server, spacing_m=4.0)
    assert server.plans[0].vehicles == 6 and server.plans[0].walkers == 0
    assert server.alive == {"vehicles": 0, "pedestrians": 0} and server.destroyed and server.sync is False
    server = TrafficServer(fail_in_spawn=True)  # Ctrl-C while spawning
    with pytest.raises(KeyboardInterrupt):
        run_job(tmp_path / "b", cfg, server=server, spacing_m=4.0)
    assert server.alive == {"vehicles": 0, "pedestrians": 0} and server.destroyed and server.sync is False


def test_resume_respawns_with_the_same_seed_and_refuses_other_traffic(tmp_path):
    cfg = small_config(**{"generate.vehicles_per_km": 3.0, "generate.seed": 5})
    with pytest.raises(ServerLost):
        run_job(tmp_path, cfg, server=TrafficServer(fail_at_tick=30), spacing_m=4.0)
    saved = json.loads(next((tmp_path / ".record" / "Town01").glob("route_*.json")).read_text())
    assert saved["fingerprint"]["traffic"] == {"vehicles_per_km": 3.0, "pedestrians_per_km": 0.0, "seed": 5}
    for other in ({"generate.vehicles_per_km": 0.0}, {"generate.vehicles_per_km": 4.0}, {"generate.seed": 6}):  # without traffic / another one
        with pytest.raises(BevbenchError, match="traffic") as exc:
            run_job(tmp_path, small_config(**{**{"generate.vehicles_per_km": 3.0, "generate.seed": 5}, **other}),
                    server=TrafficServer(), spacing_m=4.0)
        assert "route_00.json" in str(exc.value)
    server, results = run_job(tmp_path, cfg, server=TrafficServer(), spacing_m=4.0)
    assert server.plans[0].seed == 5 and server.plans[0].vehicles == 6 and all(r.frames == 22 for r in results)
    assert server.alive["vehicles"] == 0


def test_resumed_dynamic_channels_check_clean(tmp_path):
    """A killed recording with dynamic channels resumes into a dataset check-data accepts (bev_extra checksummed,
    the first process's frames too) and the loader reads back the channels written."""
    from bevbench.data.check import check_dataset

    cfg = small_config(**{"generate.vehicles_per_km": 3.0, "bev.channels": ["road", "lane", "route", "vehicle", "pedestrian"]})
    with pytest.raises(ServerLost):
        run_job(tmp_path, cfg, server=TrafficServer(fail_at_tick=30), spacing_m=4.0)
    run_job(tmp_path, cfg, server=TrafficServer(), spacing_m=4.0)
    problems, _counts = check_dataset(tmp_path, decode=True)
    assert not problems
    assert fmt.manifest_bev_channels(fmt.read_manifest(tmp_path)) == ["road", "lane", "route", "vehicle", "pedestrian"]
    rdir = fmt.route_dir(tmp_path, "Town01", 0)
    bev = fmt.read_bev(fmt.bev_path(rdir, 3), channels=["vehicle", "pedestrian"], stored=cfg.bev.channels)
    assert np.argwhere(bev[0]).tolist() == [[r, c] for r in range(24, 28) for c in range(26, 29)] and np.argwhere(bev[1]).tolist() == [[33, 21]]


def test_without_traffic_nothing_is_spawned_and_the_output_is_unchanged(tmp_path):
    for mode in ("teleport", "drive"):
        cfg = small_config(**{"record.mode": mode})
        run_job(tmp_path / f"{mode}-plain", cfg, server=FakeServer(), spacing_m=6.0)
        run_job(tmp_path / f"{mode}-guarded", cfg, server=NoTrafficServer(), spacing_m=6.0)  # no traffic call made
        assert tree_digest(tmp_path / f"{mode}-plain") == tree_digest(tmp_path / f"{mode}-guarded")
        meta = fmt.read_manifest(tmp_path / f"{mode}-guarded")
        assert "traffic" not in meta and "bev_channels" not in meta


def test_cli_density_flags(monkeypatch, capsys, tmp_path):
    import bevbench.record.recorder as recorder
    import bevbench.record.server as server_mod
    from bevbench.cli import main

    made: list = []

    class CliFake(TrafficServer):
        def __init__(self, host, port, timeout_s, load_timeout_s):
            super().__init__()
            made.append(self)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.destroy_actors()
            self.restore_asynchronous()

    monkeypatch.setattr(server_mod, "CarlaServer", CliFake)
    monkeypatch.setattr(recorder.TownLayer, "default", classmethod(lambda cls: fake_layer()))
    args = ["record", "--town", "Town01", "--route-ids", "0", "--out", str(tmp_path / "d"), "--preset", "smoke",
            "--spacing", "20", "--vehicles-per-km", "2.5", "--pedestrians-per-km", "2", "--tm-port", "8010", "--no-progress"]
    assert main(args) == 0
    plan = made[0].plans[0]
    assert (plan.vehicles, plan.walkers, plan.tm_port) == (5, 3, 8010)
    assert "traffic: 5 vehicles, 3 pedestrians" in capsys.readouterr().out


# ==================================================================================== CarlaServer over a fake client
class Attr:
    def __init__(self, value, recommended=()):
        self.value, self.recommended_values = str(value), list(recommended)

    def as_int(self):
        return int(self.value)


class BP(trs.FakeBlueprint):
    def __init__(self, bp_id, **meta):
        super().__init__(bp_id)
        self.meta = meta

    def has_attribute(self, key):
        return key in self.meta

    def get_attribute(self, key):
        return self.meta[key]


def library():
    colors = Attr("0,0,0", ["255,0,0", "0,255,0", "0,0,255"])
    return [BP("vehicle.lincoln.mkz_2020", number_of_wheels=Attr(4), color=colors), BP("vehicle.audi.tt", number_of_wheels=Attr(4), color=colors),
            BP("vehicle.bh.crossbike", number_of_wheels=Attr(2)), BP("vehicle.yamaha.yzf", number_of_wheels=Attr(2)),
            BP("walker.pedestrian.0001", is_invincible=Attr("true")), BP("walker.pedestrian.0002", is_invincible=Attr("true")),
            BP("controller.ai.walker"), BP("sensor.camera.rgb")]


class Library:
    def __init__(self):
        self.bps = library()

    def filter(self, pattern):
        return [b for b in self.bps if fnmatch.fnmatch(b.id, pattern)]

    def find(self, bp_id):
        for b in self.bps:
            if b.id == bp_id:
                return BP(bp_id, **b.meta)
        raise IndexError(bp_id)


_ids = itertools.count(100)


class Actor(trs.FakeActor):
    def __init__(self, world, bp, transform, parent):
        super().__init__(world, bp, transform, parent)
        self.id, self.type_id = next(_ids), bp.id
        self.attributes = dict(bp.attrs)
        size = (0.25, 0.25, 0.9) if bp.id.startswith("walker") else (2.4, 1.0, 0.8)
        self.bounding_box = carla.BoundingBox(carla.Location(x=0.2 if bp.id.startswith("vehicle") else 0.0), carla.Vector3D(*size))
        self.autopilot = None
        self.ai = []  # controller calls

    def start(self):
        self.ai.append(("start",))

    def stop(self):
        self.ai.append(("stop",))
        self.callback = None

    def go_to_location(self, loc):
        self.ai.append(("go_to_location", loc))

    def set_max_speed(self, v):
        self.ai.append(("set_max_speed", v))


class ActorList(list):
    def filter(self, pattern):
        return ActorList(a for a in self if fnmatch.fnmatch(a.type_id, pattern))


class TrafficMap(trs.FakeMap):
    def __init__(self, name, xodr):
        super().__init__(name, xodr)
        self.points = [carla.Transform(carla.Location(x=float(x), y=1.75, z=0.3)) for x in range(5, 200, 10)]  # 20 points

    def get_spawn_points(self):
        return list(self.points)

    def generate_waypoints(self, d):
        return carla.Map("street", self.xodr).generate_waypoints(d)


class TrafficWorld(trs.FakeWorld):
    def __init__(self, client, name="Carla/Maps/Town01", xodr=STREET_XODR):
        super().__init__(client, name, xodr)
        self.map = TrafficMap(name, xodr)
        self.library = Library()
        self.nav = True
        self.ped_seed = self.cross = None
        self.interrupt_at_frame = None

    def get_blueprint_library(self):
        return self.library

    def spawn_actor(self, bp, transform, attach_to=None):
        if self.blocked and attach_to is None:
            raise RuntimeError("Spawn failed because of collision at spawn position")
        a = Actor(self, bp, transform, attach_to)
        self.actors.append(a)
        return a

    def get_actors(self, ids=None):
        alive = [a for a in self.actors if not a.destroyed]
        return ActorList(a for a in alive if ids is None or a.id in ids)

    def set_pedestrians_seed(self, seed):
        self.ped_seed = seed
        self.rng = np.random.default_rng(seed)

    def set_pedestrians_cross_factor(self, p):
        self.cross = p

    def get_random_location_from_navigation(self):
        if not self.nav:
            return None
        return carla.Location(x=float(self.rng.uniform(0, 200)), y=float(self.rng.choice([-6.5, 6.0])), z=0.0)

    def tick(self, seconds=10.0):
        if self.interrupt_at_frame is not None and self.frame + 1 >= self.interrupt_at_frame:
            raise KeyboardInterrupt
        return super().tick(seconds)


class TM:
    def __init__(self, port):
        self.port, self.sync, self.seed, self.leading = port, None, None, None
        self.sync_history = []

    def set_synchronous_mode(self, on):
        self.sync = on
        self.sync_history.append(on)

    def set_random_device_seed(self, seed):
        self.seed = seed

    def set_global_distance_to_leading_vehicle(self, d):
        self.leading = d


class Commands:
    """Stand-in for ``carla.command`` (the real SpawnActor wants a real ActorBlueprint)."""

    FutureActor = object()

    class SpawnActor:
        def __init__(self, bp, transform, parent=None):
            self.bp, self.transform, self.parent, self.next = bp, transform, parent, []

        def then(self, command):
            self.next.append(command)
            return self

    class SetAutopilot:
        def __init__(self, actor, enabled, port):
            self.actor, self.enabled, self.port = actor, enabled, port

    class DestroyActor:
        def __init__(self, actor_id):
            self.actor_id = actor_id


class TrafficClient(trs.FakeClient):
    def __init__(self, host, port):
        super().__init__(host, port)
        self.world = TrafficWorld(self)
        self.tms: dict[int, TM] = {}
        self.batches: list[tuple[list, bool]] = []

    def get_trafficmanager(self, port):
        return self.tms.setdefault(port, TM(port))

    def apply_batch_sync(self, commands, do_tick=False):
        if self.dead:
            raise RuntimeError("time-out of 200ms while waiting for the simulator")
        self.batches.append((commands, do_tick))
        out = []
        w = self.world
        for c in commands:
            if isinstance(c, Commands.DestroyActor):
                hit = [a for a in w.actors if a.id == c.actor_id and not a.destroyed]
                for a in hit:
                    a.destroy()
                out.append(SimpleNamespace(error="" if hit else "not found", actor_id=c.actor_id))
                continue
            parent = next((a for a in w.actors if a.id == c.parent), None) if c.parent is not None else None
            taken = any(not a.destroyed and a.parent is None and a.transform.location.distance(c.transform.location) < 1.0 for a in w.actors)
            if c.parent is None and taken:
                out.append(SimpleNamespace(error="Spawn failed because of collision at spawn position", actor_id=0))
                continue
            a = w.spawn_actor(c.bp, c.transform, attach_to=parent)
            for n in c.next:
                assert isinstance(n, Commands.SetAutopilot) and n.actor is Commands.FutureActor
                a.autopilot = (n.enabled, n.port)
            out.append(SimpleNamespace(error="", actor_id=a.id))
        if do_tick:
            w.tick()
        return out


@pytest.fixture
def client(monkeypatch):
    trs.FakeClient.instances.clear()
    monkeypatch.setattr(carla, "Client", TrafficClient)
    monkeypatch.setattr(carla, "command", Commands)
    return lambda: trs.FakeClient.instances[-1]


EGO = {"x": 15.0, "y": 1.75, "z": 0.0, "pitch": 0.0, "yaw": 0.0, "roll": 0.0}


def test_carla_server_spawns_through_the_traffic_manager_and_destroys_everything(client):
    server = CarlaServer("simhost", 2000, timeout_s=0.2)
    c = client()
    world = c.world
    with server:
        server.set_synchronous(0.05)
        server.spawn_ego(EGO, blueprint="vehicle.lincoln.mkz_2020", physics=False)
        assert server.lane_km() == pytest.approx((0.4, 0.4), rel=0.02)
        plan = TrafficPlan(vehicles=5, walkers=4, seed=21, tm_port=8001, avoid_xy=((15.0, 1.75),), avoid_radius_m=12.0, warmup_ticks=3)
        frame0 = world.frame
        got = server.spawn_traffic(plan)
        assert got == TrafficCount(5, 4)
        tm = c.tms[8001]
        assert tm.sync is True and tm.seed == 21 and tm.leading == pytest.approx(2.5)
        vehicles = [a for a in world.actors if a.autopilot]
        assert len(vehicles) == 5 and all(a.autopilot == (True, 8001) for a in vehicles)
        assert all(a.type_id in ("vehicle.lincoln.mkz_2020", "vehicle.audi.tt") for a in vehicles)  # 4 wheels only
        assert all(abs(a.transform.location.x - 15.0) >= 12.0 for a in vehicles)  # none beside the ego's start
        assert all(a.attributes["role_name"] == "autopilot" and a.attributes["color"] in ("255,0,0", "0,255,0", "0,0,255") for a in vehicles)
        walkers = [a for a in world.actors if a.type_id.startswith("walker.pedestrian")]
        controllers = [a for a in world.actors if a.type_id == "controller.ai.walker"]
        assert len(walkers) == len(controllers) == 4 and [k.parent for k in controllers] == walkers
        assert world.ped_seed == 21 and world.cross == pytest.approx(0.1)
        for k in controllers:
            steps = [s[0] for s in k.ai]
            assert steps == ["start", "go_to_location", "set_max_speed"] and 1.0 <= k.ai[2][1] <= 1.6
        assert all(do_tick for _cmds, do_tick in c.batches)  # the recorder is the synchronous master
        assert world.frame - frame0 == 3 + 1 + 3  # one per batch, one before the controllers start, the warm-up
        frame = server.actors()  # the ego excluded
        assert sorted(frame.ids.tolist()) == sorted(a.id for a in vehicles + walkers)
        v = vehicles[0]
        i = frame.ids.tolist().index(v.id)
        assert frame.xy[i].tolist() == pytest.approx([v.transform.location.x + 0.2, 1.75])  # the box offset, yaw 0
        assert (frame.length[i], frame.width[i]) == pytest.approx((4.8, 2.0))
        # same seed, same spawn points
        first_points = sorted(a.transform.location.x for a in vehicles)
    assert all(a.destroyed for a in world.actors)  # traffic, controllers, cameras and ego
    assert all(("stop",) in k.ai for k in controllers) and tm.sync_history[-1] is False
    assert world.settings.synchronous_mode is False

    server = CarlaServer("simhost", 2000, timeout_s=0.2)
    c = client()
    with server:
        server.set_synchronous(0.05)
        server.spawn_ego(EGO, blueprint="vehicle.lincoln.mkz_2020", physics=False)
        server.spawn_traffic(TrafficPlan(vehicles=5, walkers=0, seed=21, tm_port=8001, avoid_xy=((15.0, 1.75),), avoid_radius_m=12.0, warmup_ticks=0))
        assert sorted(a.transform.location.x for a in c.world.actors if a.autopilot) == first_points
    assert all(a.destroyed for a in c.world.actors)


def test_carla_server_without_navigation_is_a_named_error_and_cleans_up(client):
    server = CarlaServer("simhost", 2000, timeout_s=0.2)
    world = client().world
    world.nav = False
    with server:
        server.set_synchronous(0.05)
        server.spawn_ego(EGO, blueprint="vehicle.lincoln.mkz_2020", physics=False)
        with pytest.raises(BevbenchError, match="generate.pedestrians_per_km") as exc:
            server.spawn_traffic(TrafficPlan(vehicles=3, walkers=2, seed=0, warmup_ticks=0))
        assert "navigation" in str(exc.value)
    assert len(world.actors) == 4 and all(a.destroyed for a in world.actors)  # ego + 3 vehicles


def test_recording_through_carla_server_destroys_traffic_on_ctrl_c(client, monkeypatch, tmp_path, written_bevs):
    """The whole recorder on CarlaServer with traffic: vehicles in the BEV; Ctrl-C mid-route leaves nothing."""
    cfg = small_config(**{"generate.vehicles_per_km": 10.0, "generate.pedestrians_per_km": 5.0,
                          "bev.channels": ["road", "lane", "route", "vehicle", "pedestrian"]})
    job = RecordJob(town="Town01", out=tmp_path / "a", route_ids=[0], spacing_m=10.0)
    server = CarlaServer("simhost", 2000, timeout_s=0.2)
    world = client().world
    world.map.points = [carla.Transform(carla.Location(x=x, y=1.75, z=0.3)) for x in (10.0, 22.0, 26.0, 30.0, 34.0)]
    with server:  # the route's first 40 m run east along y = 0: those cars are ahead, except the one by its start
        record(server, job, cfg, layer=fake_layer(), show_progress=False)
    assert sum(1 for a in world.actors if a.autopilot) == 4 and sum(1 for a in world.actors if a.type_id.startswith("walker")) == 2
    assert all(a.destroyed for a in world.actors) and world.settings.synchronous_mode is False
    assert written_bevs and all(b.shape == (5, 48, 48) for b in written_bevs)
    assert any(b[3].any() for b in written_bevs)  # the route runs along the street: cars ahead in the grid
    meta = fmt.read_manifest(tmp_path / "a")
    assert meta["traffic"]["Town01"]["vehicles"] == 4 and meta["traffic"]["Town01"]["pedestrians"] == 2

    job = RecordJob(town="Town01", out=tmp_path / "b", route_ids=[0], spacing_m=10.0)
    server = CarlaServer("simhost", 2000, timeout_s=0.2)
    world = client().world
    world.interrupt_at_frame = world.frame + 30  # after spawning, mid-route
    with pytest.raises(KeyboardInterrupt):
        with server:
            record(server, job, cfg, layer=fake_layer(), show_progress=False)
    assert sum(1 for a in world.actors if a.autopilot) == 4 and (tmp_path / "b" / ".record").exists()
    assert all(a.destroyed for a in world.actors) and world.settings.synchronous_mode is False
    assert client().tms[8000].sync_history[-1] is False
