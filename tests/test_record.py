"""Fakes for the recorder tests: a simulator behind the narrow Server interface, and a tiny town layer.

The fake server is kinematic (bicycle model) in drive mode and exact in teleport mode; its camera images
and the fake BEV are deterministic functions of the ego pose, so a resumed run can be compared byte for byte
with an uninterrupted one.
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from bevbench.config import CameraConfig, resolve
from bevbench.errors import BevbenchError
from bevbench.record.recorder import TownLayer
from bevbench.record.server import CameraSpec, EgoState, ServerLost, weather_kwargs
from bevbench.towns.town import Route

XODR = '<?xml version="1.0"?><OpenDRIVE><header name="{name}"/></OpenDRIVE>'


class FakeServer:
    """Implements bevbench.record.server.Server. ``fail_at_tick``: the n-th tick (1-based) raises ServerLost."""

    def __init__(self, *, fail_at_tick: int | None = None, teleport_error_m: float = 0.0):
        self.fail_at_tick = fail_at_tick
        self.teleport_error_m = teleport_error_m
        self.ticks = 0
        self.frame = 1000
        self.sync = False
        self.fixed_delta = None
        self.sync_history: list[bool] = []
        self.map = "Carla/Maps/Town10HD"
        self.xodr = XODR.format(name="Town10HD")
        self.weather_log: list[dict] = []
        self.cameras: list[CameraSpec] = []
        self.ego = None  # dict x, y, z, pitch, yaw, roll, speed
        self.physics = None
        self.pending = None
        self.ctl = (0.0, 0.0, 0.0)
        self.images: dict[str, np.ndarray] = {}
        self.destroyed = False
        self.loaded_opendrive: list[str] = []
        self.teleports = 0

    # Server interface ---------------------------------------------------------------
    def describe(self) -> str:
        return "fake CARLA 0.9.16"

    def map_name(self) -> str:
        return self.map

    def load_map(self, town: str) -> None:
        self.map, self.xodr = f"Carla/Maps/{town}", XODR.format(name=town)

    def load_opendrive(self, xodr: str) -> None:
        self.loaded_opendrive.append(xodr)
        self.map, self.xodr = "OpenDriveMap", xodr

    def opendrive(self) -> str:
        return self.xodr

    def set_synchronous(self, fixed_delta_s: float) -> None:
        self.sync, self.fixed_delta = True, fixed_delta_s
        self.sync_history.append(True)

    def restore_asynchronous(self) -> None:
        self.sync, self.fixed_delta = False, None
        self.sync_history.append(False)

    def set_weather(self, weather: dict) -> None:
        self.weather_log.append(weather_kwargs(weather))

    def spawn_ego(self, pose, *, blueprint: str, physics: bool) -> None:
        assert self.sync, "spawn before synchronous mode"
        self.ego = {**pose, "speed": 0.0}
        self.physics = physics

    def attach_cameras(self, cameras) -> None:
        assert self.ego is not None
        self.cameras = list(cameras)

    def road_pose(self, pose):
        return dict(pose)  # flat roads

    def teleport(self, pose, speed: float = 0.0) -> None:
        self.pending = ({**pose, "x": pose["x"] + self.teleport_error_m}, speed)
        self.teleports += 1

    def control(self, throttle: float, steer: float, brake: float) -> None:
        assert 0 <= throttle <= 1 and -1 <= steer <= 1 and 0 <= brake <= 1
        self.ctl = (throttle, steer, brake)

    def ego_state(self) -> EgoState:
        e = self.ego
        return EgoState({k: e[k] for k in ("x", "y", "z", "pitch", "yaw", "roll")}, e["speed"])

    def tick(self) -> int:
        assert self.sync, "tick in asynchronous mode"
        self.ticks += 1
        if self.fail_at_tick is not None and self.ticks >= self.fail_at_tick:
            raise ServerLost("tick failed (time-out of 20000ms while waiting for the simulator)", path="carla://fake:2000")
        if self.pending is not None:  # like CARLA: a teleport is applied at the next tick, then physics runs
            pose, speed = self.pending
            self.ego = {**pose, "speed": speed}
            self.pending = None
        if self.physics:
            self._integrate(self.fixed_delta)
        self.frame += 1
        self.images = {c.name: pose_image(c, self.ego) for c in self.cameras}
        return self.frame

    def read_images(self, frame: int):
        assert frame == self.frame, f"asked for frame {frame}, latest is {self.frame}"
        return dict(self.images)

    def destroy_actors(self) -> None:
        self.destroyed = True
        self.ego = None
        self.cameras = []

    # kinematic bicycle ----------------------------------------------------------------
    def _integrate(self, dt: float) -> None:
        throttle, steer, brake = self.ctl
        e = self.ego
        accel = 4.0 * throttle - 8.0 * brake - 0.05 * e["speed"]
        e["speed"] = max(0.0, e["speed"] + accel * dt)
        wheel = math.radians(70.0) * steer
        yaw = math.radians(e["yaw"])
        e["x"] += e["speed"] * math.cos(yaw) * dt
        e["y"] += e["speed"] * math.sin(yaw) * dt
        e["yaw"] = math.degrees(yaw + e["speed"] * math.tan(wheel) / 2.9 * dt)


def pose_image(cam: CameraSpec, pose: dict) -> np.ndarray:
    """A smooth RGB uint8 [H,W,3] image that depends on the camera and the ego pose."""
    rows, cols = np.mgrid[0 : cam.height, 0 : cam.width]
    r = (rows * 3 + pose["x"] * 7) % 256
    g = (cols * 2 + pose["y"] * 5) % 256
    b = (rows + cols + pose["yaw"] + 40 * (zlib.crc32(cam.name.encode()) % 5)) % 256
    return np.stack([r, g, b], -1).astype(np.uint8)


# -------------------------------------------------------------------------------- town layer
def make_route(town: str, route_id: int, weather: dict | None = None) -> Route:
    """Dense (1 m) route: 40 m east, a 90 degree right turn of radius 12 m, 30 m south. Length about 88.8 m."""
    pts, yaws, segs = [], [], []
    for s in np.arange(0.0, 40.0, 1.0):
        pts.append((s, 0.0)); yaws.append(0.0); segs.append("straight")
    arc = math.pi / 2 * 12.0
    for s in np.arange(0.0, arc, 1.0):
        a = s / 12.0
        pts.append((40.0 + 12.0 * math.sin(a), 12.0 - 12.0 * math.cos(a))); yaws.append(math.degrees(a)); segs.append("turn")
    for s in np.arange(0.0, 30.01, 1.0):
        pts.append((52.0, 12.0 + s)); yaws.append(90.0); segs.append("straight")
    xy = np.array(pts, dtype=np.float64) + [100.0 * route_id, 0.0]
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(steps)])
    n = len(s)
    return Route(town, route_id, keypoints=np.zeros((2, 6)), xy=xy, z=np.zeros(n), yaw=np.array(yaws), s=s,
                 lane_width=np.full(n, 4.0), segment=np.array(segs), weather=weather or {})


def fake_frame_pose(route: Route, s_m: float) -> dict:
    s = float(np.clip(s_m, 0.0, route.length_m))
    x = float(np.interp(s, route.s, route.xy[:, 0]))
    y = float(np.interp(s, route.s, route.xy[:, 1]))
    return {"x": x, "y": y, "z": 0.0, "pitch": 0.0, "yaw": float(np.interp(s, route.s, np.unwrap(route.yaw, period=360.0))), "roll": 0.0}


def fake_segment_at(route: Route, s_m: float) -> str:
    return str(route.segment[int(np.clip(np.searchsorted(route.s, s_m), 0, len(route.s) - 1))])


@dataclass
class FakeTown:
    name: str
    xodr: str
    source: str


class FakeBev:
    """Deterministic BEV from the pose (frame_pose(route, s) or the given pose)."""

    calls: list = []

    def __init__(self, town, grid, bev_cfg):
        self.town, self.grid = town, grid

    def _bits(self, route, s_m, pose, salt):
        FakeBev.calls.append((route.route_id, round(s_m, 3), pose is not None))
        if pose is None:
            p = fake_frame_pose(route, s_m)
            pose = (p["x"], p["y"], p["yaw"])
        seed = zlib.crc32(repr((salt, *(round(v, 4) for v in pose))).encode())
        return np.random.default_rng(seed)

    def targets(self, route, s_m, pose=None):
        return (self._bits(route, s_m, pose, "t").random((3, self.grid.height, self.grid.width)) > 0.5).astype(np.uint8)

    def trajectory(self, route, s_m, pose=None):
        return (self._bits(route, s_m, pose, "j").random((self.grid.height, self.grid.width)) > 0.9).astype(np.uint8)


def fake_layer(weathers: dict[int, dict] | None = None) -> TownLayer:
    weathers = weathers if weathers is not None else {0: {"cloudiness": 30.0, "sun_altitude_angle": 45.0}, 1: {}}
    loaded: dict = {}

    def load_town(name, *, xodr=None, cfg=None):
        if xodr is None:
            return FakeTown(name, XODR.format(name=f"procedural {name}"), "procedural")
        loaded["xodr"] = str(xodr)
        return FakeTown(name, open(xodr).read(), str(xodr))

    def load_routes(town, routes_file=None, route_ids=None):
        ids = sorted(weathers) if route_ids is None else route_ids
        missing = [i for i in ids if i not in weathers]
        if missing:  # as bevbench.towns.load_routes
            raise BevbenchError(f"route ids {missing} not found", path=routes_file, field="route.id")
        return [make_route(town.name, i, weathers[i]) for i in ids]

    layer = TownLayer(load_town, load_routes, fake_frame_pose, fake_segment_at, FakeBev, ("Town01", "Town02"))
    layer.loaded = loaded  # type: ignore[attr-defined]
    return layer


def small_config(**overrides):
    """Smoke preset with a tiny 2-camera rig (32 x 24) so the tests write little."""
    cfg = resolve("smoke", overrides)
    cfg.rig = [
        CameraConfig("front", 1.2, 0.0, 1.3, yaw=0.0, fov=90.0, width=32, height=24),
        CameraConfig("rear", -1.5, 0.0, 1.3, yaw=180.0, fov=100.0, width=32, height=24),
    ]
    return cfg


# ================================================================================ tests
import hashlib  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from bevbench.data import format as fmt  # noqa: E402
from bevbench.errors import BevbenchError  # noqa: E402
from bevbench.geometry import carla_matrix, intrinsics_from_fov  # noqa: E402
from bevbench.geometry import BevGrid  # noqa: E402
from bevbench.record.recorder import RecordJob, frame_positions, project_on_route, record, route_spacings  # noqa: E402
from bevbench.towns.driver import STUDY_STEER, STUDY_THROTTLE  # noqa: E402
from dataclasses import asdict  # noqa: E402


def tree_digest(root: Path) -> dict[str, str]:
    """sha1 of every file under root (hidden recorder state excluded)."""
    return {
        str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and ".record" not in p.parts
    }


def run_job(out: Path, cfg, server=None, layer=None, **job):
    server = server or FakeServer()
    layer = layer or fake_layer()
    job = RecordJob(town=job.pop("town", "Town01"), out=out, **job)
    return server, record(server, job, cfg, layer=layer, show_progress=False)


def test_frame_positions_spacing():
    s = frame_positions(10.0, 2.0)
    assert s.tolist() == [1.0, 3.0, 5.0, 7.0, 9.0]
    assert len(frame_positions(88.8, 3.0)) == 30 and frame_positions(88.8, 3.0)[-1] < 88.8
    assert len(frame_positions(0.5, 2.0)) == 0
    with pytest.raises(BevbenchError, match="spacing"):
        frame_positions(10.0, 0.0)


def test_route_spacings_follow_generate_splits():
    cfg = small_config()  # smoke: train Town01:01-02 (16 frames), val Town01:00 (8 frames)
    routes = [make_route("Town01", 0), make_route("Town01", 1), make_route("Town01", 2), make_route("Town01", 7)]
    sp = route_spacings(routes, cfg, None)
    L = routes[0].length_m
    assert sp[0] == pytest.approx(L / 8)
    assert sp[1] == sp[2] == pytest.approx(2 * L / 16)
    assert sp[7] == cfg.record.spacing_m  # in no split
    assert route_spacings(routes, cfg, 1.5) == {0: 1.5, 1: 1.5, 2: 1.5, 7: 1.5}


def test_spacing_of_a_partial_split_matches_the_whole(tmp_path):
    cfg = small_config()  # smoke: train = Town01:01-02, 16 frames
    layer = fake_layer({0: {}, 1: {}, 2: {}})
    run_job(tmp_path / "a", cfg, layer=layer, route_ids=[1])  # route 2 of the split is not recorded here
    idx = fmt.read_index(fmt.route_dir(tmp_path / "a", "Town01", 1))
    assert len(idx) == 8  # half of the split's 16 frames: spacing from both routes' length
    with pytest.raises(BevbenchError, match="lacks routes"):
        run_job(tmp_path / "b", cfg, layer=fake_layer({0: {}, 1: {}}), route_ids=[1])


def test_carla_maps_are_the_servers():
    from bevbench.record.recorder import CARLA_MAPS

    assert "Town10" not in CARLA_MAPS and {"Town10HD", "Town10HD_Opt", "Town01_Opt", "Town15"} <= set(CARLA_MAPS)


def test_project_on_route():
    r = make_route("Town01", 0)
    s, lat = project_on_route(r, (10.0, 1.5), 10.0)
    assert s == pytest.approx(10.0) and lat == pytest.approx(1.5)  # y right of an eastward route is right
    s, lat = project_on_route(r, (20.0, -0.7), 18.0)
    assert s == pytest.approx(20.0) and lat == pytest.approx(-0.7)
    s, lat = project_on_route(r, (52.0 - 1.0, 30.0), 70.0)  # heading south (+y): x smaller is right
    assert lat == pytest.approx(1.0, abs=1e-6) and s == pytest.approx(r.length_m - 12.0, abs=0.2)


def test_teleport_recording_writes_dataset(tmp_path):
    cfg = small_config()
    server, results = run_job(tmp_path, cfg, spacing_m=4.0)
    assert [r.route_id for r in results] == [0, 1] and all(r.new_frames == 22 for r in results)
    # the server: synchronous while recording, asynchronous afterwards, actors gone, weather from the route file
    assert server.sync_history[0] is True and server.sync is False and server.destroyed
    assert server.weather_log == [{"cloudiness": 30.0, "sun_altitude_angle": 45.0}, {}]
    assert server.physics is False and server.fixed_delta == None  # noqa: E711 (restored)
    assert server.ticks == 2 * 22 * (1 + cfg.record.settle_ticks)
    # the ground truth went through the town layer from the server's own map, stored in the folder
    assert (tmp_path / "Town01" / "map.xodr").read_text() == XODR.format(name="Town01")
    meta = fmt.read_manifest(tmp_path)
    assert meta["source"] == "carla" and meta["routes"] == {"Town01:00": {"frames": 22}, "Town01:01": {"frames": 22}}
    assert meta["splits"]["val"] == ["Town01:00"] and meta["splits"]["train"] == ["Town01:01"]
    for rid in (0, 1):
        rdir = fmt.route_dir(tmp_path, "Town01", rid)
        idx = fmt.read_index(rdir)
        assert idx["frame"].tolist() == list(range(22))
        assert np.allclose(idx["s_m"], np.arange(22) * 4.0 + 2.0)
        route = make_route("Town01", rid)
        for _, row in idx.iterrows():
            pose = fake_frame_pose(route, row.s_m)
            assert row.x == pytest.approx(pose["x"], abs=1e-5) and row.yaw == pytest.approx(pose["yaw"], abs=1e-5)
            assert row.segment == fake_segment_at(route, row.s_m)
        # images are the ones the server rendered at that pose; BEV the town layer's
        k = 11
        pose = fake_frame_pose(route, float(idx.s_m[k]))
        got = fmt.read_image(fmt.image_path(rdir, "front", k))
        want = pose_image(CameraSpec("front", 0, 0, 0, 0, 0, 0, 90, 32, 24), pose)
        assert got.shape == (24, 32, 3) and np.abs(got.astype(int) - want).mean() < 8
        bev = FakeBev(None, type("G", (), {"height": 48, "width": 48})(), None).targets(route, float(idx.s_m[k]))
        assert np.array_equal(fmt.read_bev(fmt.bev_path(rdir, k)), bev)
        assert fmt.read_trajectory(fmt.trajectory_path(rdir, k)).shape == (48, 48)
    assert not (tmp_path / ".record" / "Town01" / "route_00.json").exists()  # progress gone once complete


def test_calibration_written_from_rig(tmp_path):
    cfg = small_config()
    run_job(tmp_path, cfg, spacing_m=10.0, route_ids=[0])
    cal = fmt.read_calibration(fmt.route_dir(tmp_path, "Town01", 0))
    assert list(cal) == ["front", "rear"]
    rear = cal["rear"]
    assert np.allclose(rear["K"], intrinsics_from_fov(100.0, 32, 24))
    assert np.allclose(rear["E"], carla_matrix(-1.5, 0.0, 1.3, 0.0, 180.0, 0.0))
    assert (rear["width"], rear["height"]) == (32, 24)


def test_cameras_attached_from_rig(tmp_path):
    cfg = small_config()
    server = FakeServer()
    attached = []
    orig = server.attach_cameras
    server.attach_cameras = lambda cams: (attached.extend(cams), orig(cams))
    run_job(tmp_path, cfg, server=server, spacing_m=20.0, route_ids=[0])
    assert [(c.name, c.x, c.yaw, c.fov, c.width, c.height) for c in attached] == [
        ("front", 1.2, 0.0, 90.0, 32, 24), ("rear", -1.5, 180.0, 100.0, 32, 24)]


@pytest.mark.parametrize("mode,noise", [("teleport", True), ("drive", True), ("drive", False)], ids=["teleport", "drive-noise", "drive-no-noise"])
def test_resume_after_lost_connection_equals_uninterrupted(tmp_path, mode, noise):
    cfg = small_config(**{"record.mode": mode, "record.noise": noise})
    ref = tmp_path / "ref"
    ref_server, _ = run_job(ref, cfg, spacing_m=3.0)
    want = tree_digest(ref)

    out = tmp_path / "out"
    server = FakeServer(fail_at_tick=int(ref_server.ticks * 0.7))  # mid route 1
    with pytest.raises(BevbenchError, match="tick failed"):
        run_job(out, cfg, server=server, spacing_m=3.0)
    assert server.sync is False and server.destroyed  # returned to asynchronous mode despite the loss
    # frames so far intact: every frame the progress file lists has all its files, readable
    partial = [p for p in (out / ".record" / "Town01").glob("route_*.json")]
    assert len(partial) == 1
    saved = json.loads(partial[0].read_text())
    rows = saved["rows"]
    assert 0 < len(rows)
    if mode == "drive":  # the noisers' state went into the progress file with the rest of the drive state
        assert (saved["drive"]["noise"] is not None) == noise and saved["fingerprint"]["noise"] == (noise and {
            "seed": 0, "steer": {**asdict(STUDY_STEER), "extra_s": list(STUDY_STEER.extra_s)},
            "throttle": {**asdict(STUDY_THROTTLE), "extra_s": list(STUDY_THROTTLE.extra_s)}})
        if noise:
            assert saved["drive"]["noise"]["steer"]["rng"]["bit_generator"] == "PCG64"
    rdir = out / "Town01" / partial[0].stem
    assert not (rdir / fmt.INDEX).exists()
    for row in rows:
        for cam in ("front", "rear"):
            fmt.read_image(fmt.image_path(rdir, cam, row["frame"]))
        fmt.read_bev(fmt.bev_path(rdir, row["frame"]))
        fmt.read_trajectory(fmt.trajectory_path(rdir, row["frame"]))
    # the same command on a restarted server resumes and gives the same dataset
    server2, results = run_job(out, cfg, spacing_m=3.0)
    assert sum(r.new_frames for r in results) < sum(r.frames for r in results)
    got = tree_digest(out)
    assert got.keys() == want.keys()
    assert got == want
    for rdir in sorted((out / "Town01").glob("route_*")):  # checksums of every file, the first process's frames too
        sums = fmt.read_checksums(rdir)
        assert sums and all(fmt.file_checksum(rdir / name) == entry for name, entry in sums.items())
        assert len(sums) == sum(1 for p in rdir.rglob("*") if p.is_file()) - 1  # all but checksums.csv itself
    from bevbench.data.check import check_dataset

    problems, counts = check_dataset(out, decode=False)
    assert not problems and counts["routes_without_checksums"] == 0
    # a third run has nothing to do
    server3, results = run_job(out, cfg, spacing_m=3.0)
    assert all(r.skipped for r in results) and server3.ticks == 0 and server3.sync_history == [False]


def test_crash_in_recorder_restores_async(tmp_path):
    cfg = small_config()
    server = FakeServer()
    layer = fake_layer()

    class Boom(RuntimeError):
        pass

    def bad_targets(self, route, s_m, pose=None):
        if s_m > 20:
            raise Boom("bug")
        return FakeBev.targets(self, route, s_m, pose)

    layer.bev_targets = type("BadBev", (FakeBev,), {"targets": bad_targets})
    with pytest.raises(Boom):
        run_job(tmp_path, cfg, server=server, layer=layer, spacing_m=4.0)
    assert server.sync is False and server.destroyed


def test_resume_with_other_settings_is_an_error(tmp_path):
    cfg = small_config()
    with pytest.raises(BevbenchError):
        run_job(tmp_path, cfg, server=FakeServer(fail_at_tick=30), spacing_m=3.0)
    with pytest.raises(BevbenchError, match="spacing_m") as exc:
        run_job(tmp_path, cfg, spacing_m=2.0)
    assert "route_00.json" in str(exc.value)


def test_other_map_in_folder_is_an_error(tmp_path):
    cfg = small_config()
    run_job(tmp_path, cfg, spacing_m=20.0, route_ids=[0])
    server = FakeServer()
    server.load_map = lambda town: None  # the server keeps its other map
    with pytest.raises(BevbenchError, match="differs") as exc:
        run_job(tmp_path, cfg, server=server, spacing_m=20.0, route_ids=[0])
    assert "map.xodr" in str(exc.value)


def test_procedural_town_loaded_into_server(tmp_path):
    cfg = small_config()
    layer = fake_layer()
    server, _ = run_job(tmp_path, cfg, layer=layer, spacing_m=20.0, route_ids=[0], procedural=True)
    assert server.loaded_opendrive == [XODR.format(name="procedural Town01")]
    assert (tmp_path / "Town01" / "map.xodr").read_text() == XODR.format(name="procedural Town01")
    assert layer.loaded["xodr"] == str(tmp_path / "Town01" / "map.xodr")
    # an embedded town name the server has no map of is procedural without the flag
    server, _ = run_job(tmp_path / "b", cfg, layer=fake_layer(), spacing_m=20.0, route_ids=[0], town="Town01")
    assert server.loaded_opendrive == []  # Town01 is also a CARLA map: loaded by name


def test_teleport_not_applied_is_an_error(tmp_path):
    with pytest.raises(BevbenchError, match="not at the requested"):
        run_job(tmp_path, small_config(), server=FakeServer(teleport_error_m=1.0), spacing_m=10.0)


def test_bad_weather_in_route_file_is_an_error(tmp_path):
    layer = fake_layer({0: {"cloudyness": 3.0}})
    with pytest.raises(BevbenchError, match="weather.cloudyness"):
        run_job(tmp_path, small_config(), layer=layer, spacing_m=10.0)


def test_drive_mode_follows_route(tmp_path):
    cfg = small_config(**{"record.mode": "drive", "record.noise": False})  # the noise-free follower
    FakeBev.calls.clear()
    server, results = run_job(tmp_path, cfg, spacing_m=2.0, route_ids=[0])
    assert server.physics is True
    route = make_route("Town01", 0)
    idx = fmt.read_index(fmt.route_dir(tmp_path, "Town01", 0))
    assert len(idx) == len(frame_positions(route.length_m, 2.0))
    s_want = frame_positions(route.length_m, 2.0)
    # each frame is captured on the first tick past its s_k: at most one tick of travel (< 0.5 m) late
    assert np.all(idx.s_m.to_numpy() >= s_want - 1e-9) and np.all(idx.s_m.to_numpy() - s_want < 0.5)
    lat = [abs(project_on_route(route, (x, y), s)[1]) for x, y, s in zip(idx.x, idx.y, idx.s_m)]
    assert max(lat) < 0.6  # pure pursuit keeps the ego on the lane through the 12 m turn
    assert all(with_pose for _, _, with_pose in FakeBev.calls)  # BEV at the ego's own pose
    turn = idx[idx.segment == "turn"]
    assert len(turn) > 3 and (turn.yaw.diff().dropna() > 0).all()  # turning right (yaw increasing)


def test_drive_mode_stuck_is_an_error(tmp_path):
    cfg = small_config(**{"record.mode": "drive", "record.target_speed_mps": 0.0, "record.turn_speed_mps": 0.0, "record.stuck_s": 2.0})
    server = FakeServer()
    with pytest.raises(BevbenchError, match="stuck"):
        run_job(tmp_path, cfg, server=server, spacing_m=2.0, route_ids=[0])
    assert server.sync is False


def test_cli_lost_connection_one_line_exit_2(capsys, tmp_path):
    from bevbench.cli import main

    code = main(["record", "--host", "127.0.0.1", "--port", "1", "--town", "Town01", "--out", str(tmp_path / "d"), "--timeout", "0.2", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "carla://127.0.0.1:1" in err[0] and "run the same command again to resume" in err[0]


def test_cli_records_with_a_server(monkeypatch, capsys, tmp_path):
    import bevbench.record.recorder as recorder
    import bevbench.record.server as server_mod
    from bevbench.cli import main

    made = []

    class CliFake(FakeServer):
        def __init__(self, host, port, timeout_s, load_timeout_s):
            super().__init__()
            made.append((host, port, timeout_s, load_timeout_s))

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.restore_asynchronous()

    monkeypatch.setattr(server_mod, "CarlaServer", CliFake)
    monkeypatch.setattr(recorder.TownLayer, "default", classmethod(lambda cls: fake_layer()))
    routes = tmp_path / "routes.xml"
    routes.write_text("<routes/>")
    args = ["record", "--host", "h", "--port", "2001", "--town", "Town01", "--routes", str(routes), "--route-ids", "1",
            "--out", str(tmp_path / "d"), "--preset", "smoke", "--spacing", "8", "--set", "record.settle_ticks=0", "--no-progress"]
    assert main(args) == 0
    assert made == [("h", 2001, 20.0, 120.0)]
    assert fmt.list_routes(tmp_path / "d") == [("Town01", 1)]
    assert "11 frames" in capsys.readouterr().out
    assert main(args[:-1] + ["--routes", str(tmp_path / "nope.xml")]) == 2


def test_real_town_layer_on_carla_town01(carla_data, tmp_path):
    """The whole recorder on CARLA's real Town01 map and route 1 through the real town layer (both modes)."""
    import functools

    from bevbench.towns import BevTargets

    xodr = (carla_data / "Town01.xodr").read_text()
    layer = TownLayer.default()
    real_load = layer.load_town
    built = functools.lru_cache(maxsize=1)(lambda text: real_load("Town01", xodr=tmp_path / "Town01.xodr"))
    (tmp_path / "Town01.xodr").write_text(xodr)

    def load_town(name, *, xodr=None, cfg=None):
        assert Path(xodr).read_text() == (carla_data / "Town01.xodr").read_text()  # the server's map, as stored
        return built(Path(xodr).read_text())

    layer.load_town = load_town
    for mode in ("teleport", "drive"):
        server = FakeServer()
        server.load_map = lambda town, s=server: (setattr(s, "map", "Carla/Maps/Town01"), setattr(s, "xodr", xodr))
        cfg = small_config(**{"record.mode": mode})
        out = tmp_path / mode
        run_job(out, cfg, server=server, layer=layer, routes_file=carla_data / "routes_training.xml", route_ids=[1], spacing_m=40.0)
        rdir = fmt.route_dir(out, "Town01", 1)
        idx = fmt.read_index(rdir)
        route = layer.load_routes(built(xodr), carla_data / "routes_training.xml", [1])[0]
        assert len(idx) == len(frame_positions(route.length_m, 40.0)) > 10
        gt = BevTargets(built(xodr), BevGrid(48, 48, 0.8, 10), cfg.bev)
        for k in (0, len(idx) // 2, len(idx) - 1):
            row = idx.iloc[k]
            bev = fmt.read_bev(fmt.bev_path(rdir, k))
            assert np.array_equal(bev[:2], gt.road_lane(row.x, row.y, row.yaw))  # road + lane at the written pose
            assert bev[0, 38, 24] == 1 and bev[2, 30, 24] == 1  # the ego stands on road on its route
            if mode == "drive":
                assert abs(project_on_route(route, (row.x, row.y), row.s_m)[1]) < 0.5
            else:
                assert np.array_equal(bev, gt.targets(route, float(row.s_m)))
        assert (out / "Town01" / "map.xodr").read_text() == xodr


def test_recorded_frame_positions_equal_the_generators():
    """Routes of unequal length: the recorder places exactly the generator's frames (counts and positions)."""
    from dataclasses import replace

    from bevbench.data.generate import allocate_frames
    from bevbench.data.generate import frame_positions as generator_positions

    cfg = small_config()  # smoke: train = Town01:01-02, 16 frames
    long_route = make_route("Town01", 1)
    full = make_route("Town01", 2)
    short = replace(full, xy=full.xy[:55], z=full.z[:55], yaw=full.yaw[:55], s=full.s[:55],
                    lane_width=full.lane_width[:55], segment=full.segment[:55])
    routes = [short, long_route]  # not in the split's order: ties must still follow the generator
    sp = route_spacings(routes, cfg, None)
    counts = allocate_frames([long_route.length_m, short.length_m], cfg.generate.frames_train)
    assert counts[0] != counts[1] and sum(counts) == cfg.generate.frames_train
    for r, n in zip([long_route, short], counts):
        np.testing.assert_allclose(frame_positions(r.length_m, sp[r.route_id]), generator_positions(r.length_m, n))
