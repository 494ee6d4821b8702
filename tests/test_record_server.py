"""bevbench.record.server.CarlaServer against a fake ``carla.Client`` (real carla value types, no simulator)."""
from __future__ import annotations

import carla
import numpy as np
import pytest

from bevbench.record.server import RESUME_HINT, CameraSpec, CarlaServer, ServerLost, bgra_to_rgb, weather_kwargs
from bevbench.errors import BevbenchError

#: A straight two-lane road along +x whose elevation rises (parabola to s=100 m, then a 10 % grade): CARLA's
#: right lane (-1, y = +1.75 in CARLA's coordinates) climbs eastwards, the left lane (+1, heading west) descends.
SLOPE_XODR = """<?xml version="1.0" standalone="yes"?>
<OpenDRIVE>
  <header revMajor="1" revMinor="4" name="slope" version="1.00" north="0" south="0" east="0" west="0"/>
  <road name="ramp" length="200.0" id="1" junction="-1">
    <link/>
    <planView>
      <geometry s="0.0" x="0.0" y="0.0" hdg="0.0" length="200.0"><line/></geometry>
    </planView>
    <elevationProfile>
      <elevation s="0.0" a="0.0" b="0.0" c="0.0005" d="0.0"/>
      <elevation s="100.0" a="5.0" b="0.1" c="0.0" d="0.0"/>
    </elevationProfile>
    <lateralProfile/>
    <lanes>
      <laneSection s="0.0">
        <left>
          <lane id="1" type="driving" level="false"><link/><width sOffset="0.0" a="3.5" b="0" c="0" d="0"/>
            <roadMark sOffset="0.0" type="solid" weight="standard" color="standard" width="0.15"/></lane>
        </left>
        <center><lane id="0" type="none" level="false"><link/>
          <roadMark sOffset="0.0" type="broken" weight="standard" color="standard" width="0.15"/></lane></center>
        <right>
          <lane id="-1" type="driving" level="false"><link/><width sOffset="0.0" a="3.5" b="0" c="0" d="0"/>
            <roadMark sOffset="0.0" type="solid" weight="standard" color="standard" width="0.15"/></lane>
        </right>
      </laneSection>
    </lanes>
  </road>
</OpenDRIVE>
"""

#: What a CARLA 0.9.16 server (with the additional maps) lists in get_available_maps().
SERVER_MAPS = [f"/Game/Carla/Maps/{m}" for m in (
    "Town01", "Town01_Opt", "Town02", "Town02_Opt", "Town03", "Town03_Opt", "Town04", "Town04_Opt", "Town05",
    "Town05_Opt", "Town06", "Town06_Opt", "Town07", "Town07_Opt", "Town10HD", "Town10HD_Opt", "Town11/Town11",
    "Town12/Town12", "Town13/Town13", "Town15/Town15")]


class FakeImage:
    def __init__(self, frame, width, height, rgb):
        self.frame, self.width, self.height = frame, width, height
        bgra = np.concatenate([rgb[:, :, ::-1], np.full(rgb.shape[:2] + (1,), 255, np.uint8)], -1)
        self.raw_data = bgra.tobytes()


class FakeBlueprint:
    def __init__(self, bp_id):
        self.id, self.attrs = bp_id, {}

    def set_attribute(self, key, value):
        assert isinstance(value, str)
        self.attrs[key] = value


class FakeLibrary:
    def find(self, bp_id):
        if bp_id not in ("vehicle.lincoln.mkz_2020", "sensor.camera.rgb"):
            raise IndexError(f"blueprint {bp_id!r} not found")
        return FakeBlueprint(bp_id)


class FakeActor:
    def __init__(self, world, bp, transform, parent):
        self.world, self.bp, self.transform, self.parent = world, bp, transform, parent
        self.callback = None
        self.destroyed = False
        self.physics = True
        self.velocity = carla.Vector3D()
        self.angular_velocity = carla.Vector3D()  # deg/s

    def listen(self, cb):
        self.callback = cb

    def stop(self):
        self.callback = None

    def destroy(self):
        self.destroyed = True
        return True

    def set_simulate_physics(self, enabled):
        self.physics = enabled

    def set_transform(self, t):
        self.transform = t  # like CARLA's TeleportPhysics: the physics velocities are kept

    def set_target_velocity(self, v):
        self.velocity = v

    def set_target_angular_velocity(self, v):
        self.angular_velocity = v

    def get_transform(self):
        return self.transform

    def get_velocity(self):
        return self.velocity

    def apply_control(self, ctl):
        self.world.controls.append(ctl)


class FakeMap:
    def __init__(self, name, xodr):
        self.name, self.xodr = name, xodr
        self._map = None

    def to_opendrive(self):
        return self.xodr

    def get_waypoint(self, location, project_to_road=True, lane_type=carla.LaneType.Driving):
        if self._map is None:  # CARLA's own OpenDRIVE parser, offline
            self._map = carla.Map(self.name.split("/")[-1], self.xodr)
        return self._map.get_waypoint(location, project_to_road, lane_type)


class FakeWorld:
    def __init__(self, client, name="Carla/Maps/Town01", xodr="<OpenDRIVE/>"):
        self.client = client
        self.settings = carla.WorldSettings()
        self.map = FakeMap(name, xodr)
        self.actors: list[FakeActor] = []
        self.frame = 50
        self.weather = None
        self.controls = []
        self.silent_cameras = False
        self.blocked = False  # spawn_actor: something stands at every spawn position

    def get_settings(self):
        s = carla.WorldSettings()
        s.synchronous_mode, s.fixed_delta_seconds = self.settings.synchronous_mode, self.settings.fixed_delta_seconds
        s.no_rendering_mode = self.settings.no_rendering_mode
        return s

    def apply_settings(self, s):
        if self.client.dead:
            raise RuntimeError("time-out of 2000ms while waiting for the simulator")
        self.settings = s
        return self.frame

    def get_map(self):
        return self.map

    def get_blueprint_library(self):
        return FakeLibrary()

    def spawn_actor(self, bp, transform, attach_to=None):
        if self.blocked and attach_to is None:
            raise RuntimeError("Spawn failed because of collision at spawn position")
        a = FakeActor(self, bp, transform, attach_to)
        self.actors.append(a)
        return a

    def set_weather(self, w):
        self.weather = w

    def tick(self, seconds=10.0):
        if self.client.dead:
            raise RuntimeError("time-out of 2000ms while waiting for the simulator, make sure the simulator is ready")
        assert self.settings.synchronous_mode
        self.frame += 1
        for a in self.actors:  # a server in no-rendering mode sends no camera images
            if a.callback and not self.silent_cameras and not self.settings.no_rendering_mode:
                w, h = int(a.bp.attrs["image_size_x"]), int(a.bp.attrs["image_size_y"])
                rgb = np.zeros((h, w, 3), np.uint8)
                rgb[..., 0], rgb[..., 1], rgb[..., 2] = self.frame % 256, 7, 200
                a.callback(FakeImage(self.frame, w, h, rgb))
        return self.frame


class FakeClient:
    instances: list["FakeClient"] = []

    def __init__(self, host, port):
        self.host, self.port, self.timeout = host, port, None
        self.dead = False
        self.world = FakeWorld(self)
        self.loaded = []
        self.generated = []
        self.load_seconds = 0.1  # how long a map load takes on this server
        FakeClient.instances.append(self)

    def set_timeout(self, s):
        self.timeout = s

    def get_world(self):
        return self.world

    def get_server_version(self):
        if self.dead:
            raise RuntimeError(f"time-out of {self.timeout * 1000:g}ms while waiting for the simulator")
        return "0.9.16"

    def get_available_maps(self):
        return list(SERVER_MAPS)

    def _wait_for_new_episode(self):
        # like Simulator::LoadEpisode: wait for the new episode for the client's time-out, then give up
        if self.load_seconds > self.timeout:
            raise RuntimeError("failed to connect to newly created map")

    def get_client_version(self):
        return "0.9.16"

    def load_world(self, name):
        if not any(m.split("/")[-1] == name or m == name for m in SERVER_MAPS):
            raise RuntimeError(f"Map '{name}' not found")  # CarlaServer.cpp, load_new_episode
        self._wait_for_new_episode()
        self.loaded.append(name)
        self.world = FakeWorld(self, f"Carla/Maps/{name}")
        return self.world

    def generate_opendrive_world(self, text, params):
        if "<OpenDRIVE" not in text:
            raise RuntimeError("opendrive could not be correctly parsed")  # CarlaServer.cpp, copy_opendrive_to_file
        self._wait_for_new_episode()
        self.generated.append((text, params))
        self.world = FakeWorld(self, "OpenDriveMap", text)
        return self.world


@pytest.fixture
def server(monkeypatch):
    FakeClient.instances.clear()
    monkeypatch.setattr(carla, "Client", FakeClient)
    return CarlaServer("simhost", 2000, timeout_s=0.2)


SPECS = [CameraSpec("front", 1.2, 0.0, 1.3, 0.0, 0.0, 0.0, 90.0, 16, 8), CameraSpec("rear", -1.5, 0.0, 1.3, 0.0, 180.0, 0.0, 100.0, 16, 8)]
POSE = {"x": 10.0, "y": -4.0, "z": 0.0, "pitch": 0.0, "yaw": 90.0, "roll": 0.0}


def test_bgra_to_rgb():
    bgra = np.array([[[1, 2, 3, 255], [4, 5, 6, 255]]], np.uint8)  # [1,2,4]
    rgb = bgra_to_rgb(bgra.tobytes(), 2, 1)
    assert rgb.tolist() == [[[3, 2, 1], [6, 5, 4]]] and rgb.flags.c_contiguous
    with pytest.raises(ValueError):
        bgra_to_rgb(bgra.tobytes(), 3, 1)


def test_weather_kwargs_build_carla_weather():
    kw = weather_kwargs({"cloudiness": "30", "sun_altitude_angle": 70, "wetness": 0.5})
    w = carla.WeatherParameters(**kw)
    assert w.cloudiness == pytest.approx(30.0) and w.sun_altitude_angle == pytest.approx(70.0) and w.wetness == pytest.approx(0.5)
    with pytest.raises(BevbenchError, match="weather.fog_density"):
        weather_kwargs({"fog_density": "thick"}, source="routes.xml")


def test_synchronous_then_always_asynchronous(server):
    client = FakeClient.instances[-1]
    assert client.timeout == 0.2
    with server:
        server.set_synchronous(0.05)
        assert client.world.settings.synchronous_mode and client.world.settings.fixed_delta_seconds == pytest.approx(0.05)
        server.spawn_ego(POSE, blueprint="vehicle.lincoln.mkz_2020", physics=False)
        server.attach_cameras(SPECS)
        with pytest.raises(ServerLost, match="run the same command again"):
            client.dead = True
            server.tick()
        client.dead = False
    assert client.world.settings.synchronous_mode is False
    assert not client.world.settings.fixed_delta_seconds
    assert all(a.destroyed for a in client.world.actors)


def test_restore_after_server_gone_does_not_raise(server):
    client = FakeClient.instances[-1]
    server.set_synchronous(0.05)
    client.dead = True
    server.restore_asynchronous()  # must not raise: the server is gone
    server.destroy_actors()


def test_ego_and_cameras(server):
    client = FakeClient.instances[-1]
    server.set_synchronous(0.05)
    server.spawn_ego(POSE, blueprint="vehicle.lincoln.mkz_2020", physics=False)
    ego = client.world.actors[0]
    assert ego.bp.attrs["role_name"] == "hero" and ego.physics is False
    assert ego.transform.location.z == pytest.approx(0.5)  # spawned clear of the road
    server.attach_cameras(SPECS)
    cams = client.world.actors[1:]
    assert [c.parent is ego for c in cams] == [True, True]
    rear = cams[1]
    assert rear.bp.attrs["image_size_x"] == "16" and rear.bp.attrs["image_size_y"] == "8" and float(rear.bp.attrs["fov"]) == 100.0
    assert rear.transform.location.x == pytest.approx(-1.5) and rear.transform.rotation.yaw == pytest.approx(180.0)
    server.teleport(POSE, speed=3.0)
    assert ego.transform.location.x == pytest.approx(10.0) and ego.transform.rotation.yaw == pytest.approx(90.0)
    assert ego.velocity.y == pytest.approx(3.0, abs=1e-6)
    st = server.ego_state()
    assert st.pose["y"] == pytest.approx(-4.0) and st.speed == pytest.approx(3.0, abs=1e-5)
    server.tick()
    f2 = server.tick()  # the queue holds an older image: dropped
    imgs = server.read_images(f2)
    assert set(imgs) == {"front", "rear"} and imgs["front"].shape == (8, 16, 3)
    assert imgs["front"][0, 0].tolist() == [f2 % 256, 7, 200]
    server.control(0.5, -0.2, 0.0)
    assert client.world.controls[-1].throttle == pytest.approx(0.5) and client.world.controls[-1].steer == pytest.approx(-0.2)
    client.world.silent_cameras = True
    f3 = server.tick()
    with pytest.raises(ServerLost, match="sent no image"):
        server.read_images(f3)


def test_maps_and_weather(server):
    client = FakeClient.instances[-1]
    server.load_map("Town01")
    assert client.loaded == []  # already loaded
    server.load_map("Town02")
    assert client.loaded == ["Town02"] and server.map_name() == "Carla/Maps/Town02"
    server.load_opendrive("<OpenDRIVE>ours</OpenDRIVE>")
    assert client.generated[0][0] == "<OpenDRIVE>ours</OpenDRIVE>" and server.opendrive() == "<OpenDRIVE>ours</OpenDRIVE>"
    server.set_weather({"cloudiness": 80.0, "precipitation": 20.0})
    assert client.world.weather.cloudiness == pytest.approx(80.0) and client.world.weather.precipitation == pytest.approx(20.0)
    with pytest.raises(BevbenchError, match="record.vehicle"):
        server.spawn_ego(POSE, blueprint="vehicle.nope", physics=True)


# ================================================================ behaviour a real server would show (issue 18)
def _vec(v):
    return (v.x, v.y, v.z)


def test_drive_teleport_resets_velocity_and_spin(server):
    """set_transform keeps the physics velocity (TeleportPhysics): a drive-mode teleport sets both velocities."""
    client = FakeClient.instances[-1]
    server.set_synchronous(0.05)
    server.spawn_ego(POSE, blueprint="vehicle.lincoln.mkz_2020", physics=True)
    ego = client.world.actors[0]
    server.teleport(POSE, 0.0)  # route 0 starts standing
    ego.velocity, ego.angular_velocity = carla.Vector3D(4.0, 1.5, 0.2), carla.Vector3D(0.0, 0.0, 25.0)  # route 0 driven
    second = dict(POSE, x=200.0, y=30.0, yaw=0.0)
    server.teleport(second, 0.0)  # route 1 starts standing, pointing its own way
    assert ego.transform.location.x == pytest.approx(200.0) and ego.transform.rotation.yaw == pytest.approx(0.0)
    assert _vec(ego.velocity) == pytest.approx((0.0, 0.0, 0.0)) and _vec(ego.angular_velocity) == pytest.approx((0.0, 0.0, 0.0))
    assert server.ego_state().speed == pytest.approx(0.0)
    ego.angular_velocity = carla.Vector3D(0.0, 0.0, -40.0)
    server.teleport(dict(second, yaw=90.0), 3.0)  # a resumed route: its saved speed along its own heading, no spin
    assert _vec(ego.velocity) == pytest.approx((0.0, 3.0, 0.0), abs=1e-6) and _vec(ego.angular_velocity) == pytest.approx((0.0, 0.0, 0.0))


def test_route_without_weather_gets_the_leaderboards_default(server):
    client = FakeClient.instances[-1]
    server.set_weather({"cloudiness": 80.0, "wetness": 30.0})
    server.set_weather({})  # a route without <weather>: the leaderboard's RouteParser default, not the previous route's
    assert client.world.weather == carla.WeatherParameters(sun_altitude_angle=70.0)
    assert client.world.weather != carla.WeatherParameters.ClearNoon


def test_server_faults_are_named_not_a_lost_connection(server):
    """RuntimeErrors that a rerun would repeat: one BevbenchError naming the cause, no resume hint."""
    client = FakeClient.instances[-1]
    with pytest.raises(BevbenchError) as exc:
        server.load_map("Town10")
    assert not isinstance(exc.value, ServerLost) and RESUME_HINT not in str(exc.value)
    assert "no map 'Town10'" in str(exc.value) and "Town10HD" in str(exc.value)  # the server's own maps listed
    with pytest.raises(BevbenchError) as exc:
        server.load_opendrive("this is not OpenDRIVE")
    assert not isinstance(exc.value, ServerLost) and "OpenDRIVE" in str(exc.value) and RESUME_HINT not in str(exc.value)
    server.set_synchronous(0.05)
    client.world.blocked = True
    with pytest.raises(BevbenchError) as exc:
        server.spawn_ego(POSE, blueprint="vehicle.lincoln.mkz_2020", physics=True)
    msg = str(exc.value)
    assert not isinstance(exc.value, ServerLost) and "collision" in msg and "x=10.0" in msg and RESUME_HINT not in msg
    # another error while the server still answers get_server_version: named, not a loss
    def broken(_w):
        raise RuntimeError("internal error: unable to find weather")

    client.world.set_weather = broken
    with pytest.raises(BevbenchError) as exc:
        server.set_weather({})
    assert not isinstance(exc.value, ServerLost) and "unable to find weather" in str(exc.value) and RESUME_HINT not in str(exc.value)
    # the same error from a server that no longer answers: a lost connection, resumable
    client.dead = True
    with pytest.raises(ServerLost, match="run the same command again"):
        server.set_weather({})


def test_cli_unknown_map_one_line_exit_2_no_resume_hint(monkeypatch, capsys, tmp_path):
    from bevbench.cli import main

    FakeClient.instances.clear()
    monkeypatch.setattr(carla, "Client", FakeClient)
    code = main(["record", "--town", "Town10", "--out", str(tmp_path / "d"), "--preset", "smoke", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "'Town10'" in err[0] and "Town10HD_Opt" in err[0]
    assert "resume" not in err[0]
    assert FakeClient.instances[-1].world.settings.synchronous_mode is False


def test_slow_map_load_within_the_load_timeout(monkeypatch):
    FakeClient.instances.clear()
    monkeypatch.setattr(carla, "Client", FakeClient)
    server = CarlaServer("simhost", 2000, timeout_s=20.0)
    client = FakeClient.instances[-1]
    client.load_seconds = 60.0  # a cold load of a big map: longer than the client time-out, within the load time-out
    server.load_map("Town12")
    assert server.map_name() == "Carla/Maps/Town12" and client.timeout == 20.0  # back to the call time-out
    server.load_opendrive(SLOPE_XODR)
    assert server.opendrive() == SLOPE_XODR and client.timeout == 20.0
    short = CarlaServer("simhost", 2000, timeout_s=20.0, load_timeout_s=45.0)
    client = FakeClient.instances[-1]
    client.load_seconds = 60.0  # longer than the load time-out: lost, and the message names the knob
    with pytest.raises(ServerLost, match="record.load_timeout_s") as exc:
        short.load_map("Town13")
    assert "run the same command again" in str(exc.value) and client.timeout == 20.0


def test_load_timeout_default_from_config(monkeypatch):
    from bevbench.config import RecordConfig

    FakeClient.instances.clear()
    monkeypatch.setattr(carla, "Client", FakeClient)
    assert RecordConfig().load_timeout_s == 120.0
    server = CarlaServer("simhost", 2000)
    FakeClient.instances[-1].load_seconds = 60.0
    server.load_map("Town12")
    assert server.map_name() == "Carla/Maps/Town12"


def test_rendering_forced_on_and_restored(server):
    client = FakeClient.instances[-1]
    client.world.settings.no_rendering_mode = True  # left so by another client (e.g. PythonAPI/util/config.py --no-rendering)
    with server:
        server.set_synchronous(0.05)
        assert client.world.settings.synchronous_mode and client.world.settings.no_rendering_mode is False
        server.spawn_ego(POSE, blueprint="vehicle.lincoln.mkz_2020", physics=False)
        server.attach_cameras(SPECS)
        f = server.tick()
        assert server.read_images(f)["front"].shape == (8, 16, 3)  # images arrive
    assert client.world.settings.no_rendering_mode is True and client.world.settings.synchronous_mode is False


def test_sensor_destroyed_when_stop_raises(server):
    client = FakeClient.instances[-1]
    server.set_synchronous(0.05)
    server.spawn_ego(POSE, blueprint="vehicle.lincoln.mkz_2020", physics=False)
    server.attach_cameras(SPECS)

    def stop_fails():
        raise RuntimeError("time-out of 200ms while waiting for the simulator")

    client.world.actors[1].stop = stop_fails
    server.destroy_actors()
    assert [a.destroyed for a in client.world.actors] == [True, True, True]


def test_teleport_pose_follows_the_road_slope(server):
    """pitch, roll and z of a teleport come from the server's map (Map.get_waypoint) on a sloped road."""
    client = FakeClient.instances[-1]
    server.load_opendrive(SLOPE_XODR)
    road_map = carla.Map("slope", SLOPE_XODR)
    for x, y, yaw in ((30.0, 1.75, 0.0), (150.0, 1.75, 0.0), (150.0, -1.75, 180.0)):
        flat = {"x": x, "y": y, "z": 0.0, "pitch": 0.0, "yaw": yaw, "roll": 0.0}  # as bevbench.towns.frame_pose
        got = server.road_pose(flat)
        want = road_map.get_waypoint(carla.Location(x=x, y=y, z=0.0)).transform
        assert (got["x"], got["y"], got["yaw"]) == (x, y, yaw)  # the route's own position and heading
        assert got["z"] == pytest.approx(want.location.z, abs=1e-4) and got["z"] > 0.4
        pitch = (want.rotation.pitch + 180.0) % 360.0 - 180.0
        assert got["pitch"] == pytest.approx(pitch, abs=1e-4) and abs(got["pitch"]) > 1.0
        assert got["roll"] == pytest.approx((want.rotation.roll + 180.0) % 360.0 - 180.0, abs=1e-4)
    assert server.road_pose({"x": 150.0, "y": 1.75, "z": 0.0, "pitch": 0.0, "yaw": 0.0, "roll": 0.0})["pitch"] == pytest.approx(5.7296, abs=1e-3)  # 10 % up
    assert server.road_pose({"x": 150.0, "y": -1.75, "z": 0.0, "pitch": 0.0, "yaw": 180.0, "roll": 0.0})["pitch"] == pytest.approx(-5.7296, abs=1e-3)
    off = {"x": 500.0, "y": 300.0, "z": 1.0, "pitch": 0.0, "yaw": 0.0, "roll": 0.0}  # nowhere near a road: unchanged
    assert server.road_pose(off) == off


def test_recorded_poses_follow_the_road_slope(monkeypatch, tmp_path):
    """The whole recorder (teleport mode) through CarlaServer and the real town layer on a sloped test road:
    the ego is spawned and teleported at the map's z / pitch / roll, and index.csv says so."""
    from bevbench.data import format as fmt
    from bevbench.record.recorder import RecordJob, record
    from test_record import small_config

    FakeClient.instances.clear()
    monkeypatch.setattr(carla, "Client", FakeClient)
    (tmp_path / "slope.xodr").write_text(SLOPE_XODR)
    routes = tmp_path / "routes.xml"  # lane +1: westwards, downhill
    routes.write_text('<routes><route id="0" town="Slope"><waypoint x="190.0" y="-1.75" z="14.0"/>'
                      '<waypoint x="5.0" y="-1.75" z="0.0"/></route></routes>')
    spawned = []
    real_spawn = FakeWorld.spawn_actor
    monkeypatch.setattr(FakeWorld, "spawn_actor", lambda self, bp, t, attach_to=None: (spawned.append(t) if attach_to is None else None, real_spawn(self, bp, t, attach_to))[1])
    out = tmp_path / "d"
    job = RecordJob(town="Slope", out=out, routes_file=routes, xodr_file=tmp_path / "slope.xodr", spacing_m=20.0)
    with CarlaServer("simhost", 2000, timeout_s=0.2) as server:
        record(server, job, small_config(), show_progress=False)
    road_map = carla.Map("slope", SLOPE_XODR)
    idx = fmt.read_index(fmt.route_dir(out, "Slope", 0))
    assert len(idx) == 9
    for _, row in idx.iterrows():
        want = road_map.get_waypoint(carla.Location(x=row.x, y=row.y, z=row.z)).transform
        assert row.z == pytest.approx(want.location.z, abs=1e-3)
        assert row.pitch == pytest.approx((want.rotation.pitch + 180.0) % 360.0 - 180.0, abs=1e-3)
        assert row.roll == pytest.approx(0.0, abs=1e-6)
    assert idx.pitch.max() < -0.5 and idx.pitch.min() == pytest.approx(-5.7296, abs=1e-3)  # downhill, 10 % at the top
    ego = spawned[0]  # spawned on the slope, lifted clear of the road
    assert ego.rotation.pitch == pytest.approx(idx.pitch.iloc[0], abs=1e-3)
    assert ego.location.z == pytest.approx(road_map.get_waypoint(ego.location).transform.location.z + 0.5, abs=0.05)
