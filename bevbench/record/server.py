"""Every call to the CARLA server API, behind one narrow interface (:class:`Server`).

The recorder (:mod:`bevbench.record.recorder`) only ever talks to a :class:`Server`; :class:`CarlaServer` is the
one implementation that touches ``carla.Client`` (moving traffic through :class:`bevbench.record.traffic.CarlaTraffic`,
which it owns). Tests drive the recorder with a fake that implements the
same methods, so nothing else in bevbench needs a simulator.

Poses are plain dicts ``{"x","y","z","pitch","yaw","roll"}`` in CARLA world coordinates (metres, degrees),
the same dicts :func:`bevbench.towns.frame_pose` returns. Images come back RGB uint8 [H,W,3].

Any failure of the connection (a time-out, a crashed or restarted server, a sensor that stops sending) is
raised as :class:`ServerLost`, a :class:`~bevbench.errors.BevbenchError`, so the CLI prints one line and
exits 2 while the recorder keeps the frames written so far. CARLA raises the same ``RuntimeError`` for faults
that a rerun would only repeat (an unknown map, a spawn collision, an OpenDRIVE the server cannot build); those
are told apart by their text, or by the server still answering ``get_server_version``, and raised as a plain
:class:`~bevbench.errors.BevbenchError` that names the cause (:meth:`CarlaServer._server_error`).
"""
from __future__ import annotations

import math
import queue
import re
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from bevbench.errors import BevbenchError
from bevbench.record.actors import actor_frame
from bevbench.record.traffic import CarlaTraffic, TrafficCount, TrafficPlan, lane_km
from bevbench.towns.actors import ActorFrame

#: Keys of a pose dict (CARLA world: metres, degrees).
POSE_KEYS = ("x", "y", "z", "pitch", "yaw", "roll")

#: ``<weather>`` attributes of a leaderboard route file that map onto ``carla.WeatherParameters``.
WEATHER_KEYS = (
    "cloudiness",
    "precipitation",
    "precipitation_deposits",
    "wind_intensity",
    "sun_azimuth_angle",
    "sun_altitude_angle",
    "fog_density",
    "fog_distance",
    "fog_falloff",
    "wetness",
    "scattering_intensity",
    "mie_scattering_scale",
    "rayleigh_scattering_scale",
    "dust_storm",
)


#: The weather of a route without ``<weather>``: the leaderboard's route parser uses
#: ``carla.WeatherParameters(sun_altitude_angle=70)``, every other field at its default.
DEFAULT_WEATHER = {"sun_altitude_angle": 70.0}

#: Said with every lost-connection error.
RESUME_HINT = "frames written so far are kept; run the same command again to resume"


def _angle(deg: float) -> float:
    """Degrees wrapped to (-180, 180]."""
    a = (float(deg) + 180.0) % 360.0 - 180.0
    return 180.0 if a == -180.0 else a


class ServerLost(BevbenchError):
    """The CARLA server stopped answering (time-out, crash, restart). Frames written so far are kept."""


@dataclass(frozen=True)
class CameraSpec:
    """One RGB camera to attach to the ego: pose relative to the ego (metres, degrees), FOV (degrees), size (px)."""

    name: str
    x: float
    y: float
    z: float
    pitch: float
    yaw: float
    roll: float
    fov: float
    width: int
    height: int


@dataclass(frozen=True)
class EgoState:
    """The ego as the server reports it: world pose (metres, degrees) and forward speed (m/s)."""

    pose: dict[str, float]
    speed: float


class Server(Protocol):
    """What the recorder needs from a simulator. :class:`CarlaServer` implements it over ``carla.Client``."""

    def describe(self) -> str:
        """One line naming the server, e.g. ``"CARLA 0.9.16 at localhost:2000"``."""

    def map_name(self) -> str:
        """Name of the loaded map, e.g. ``"Carla/Maps/Town01"`` (``"OpenDriveMap"`` after :meth:`load_opendrive`)."""

    def load_map(self, town: str) -> None:
        """Load one of the server's own maps (``"Town01"``); a no-op when it is already loaded."""

    def load_opendrive(self, xodr: str, pedestrian_navigation: bool = False) -> None:
        """Build a world from OpenDRIVE text (``client.generate_opendrive_world``): our procedural towns.
        ``pedestrian_navigation``: also build the pedestrians' navigation mesh (needed to spawn pedestrians)."""

    def opendrive(self) -> str:
        """OpenDRIVE text of the loaded map (``world.get_map().to_opendrive()``)."""

    def set_synchronous(self, fixed_delta_s: float) -> None:
        """Synchronous mode with a fixed time step of ``fixed_delta_s`` seconds (remembers the old settings)."""

    def restore_asynchronous(self) -> None:
        """Back to asynchronous mode (variable time step). Never raises; safe to call twice or after a loss."""

    def set_weather(self, weather: dict[str, float]) -> None:
        """Apply route-file weather (keys in :data:`WEATHER_KEYS`; missing keys take ``carla.WeatherParameters``
        defaults); an empty dict (a route without ``<weather>``) is the leaderboard's default,
        :data:`DEFAULT_WEATHER`."""

    def road_pose(self, pose: dict[str, float]) -> dict[str, float]:
        """``pose`` with z, pitch and roll of the road under it (the server map's waypoint there), x, y and yaw
        kept; unchanged where no driving lane is under it. Sloped roads: the ego and its cameras follow the road."""

    def spawn_ego(self, pose: dict[str, float], *, blueprint: str, physics: bool) -> None:
        """Spawn the ego vehicle at ``pose``; ``physics=False`` for teleporting (no gravity, no collisions)."""

    def attach_cameras(self, cameras: list[CameraSpec]) -> None:
        """Spawn one ``sensor.camera.rgb`` per spec, rigidly attached to the ego, each feeding its own queue."""

    def teleport(self, pose: dict[str, float], speed: float = 0.0) -> None:
        """Move the ego to ``pose`` (applied at the next tick) with forward speed ``speed`` m/s and, with physics
        on, no rotation: nothing of the ego's motion before the teleport is kept."""

    def control(self, throttle: float, steer: float, brake: float) -> None:
        """Apply a ``carla.VehicleControl`` (throttle, brake in [0, 1]; steer in [-1, 1], positive = right)."""

    def ego_state(self) -> EgoState:
        """Pose and forward speed of the ego after the last tick."""

    def tick(self) -> int:
        """Advance the simulation one fixed step; returns the server's frame number."""

    def read_images(self, frame: int) -> dict[str, np.ndarray]:
        """RGB uint8 [H,W,3] per camera name for server frame ``frame`` (older queued images are dropped)."""

    def lane_km(self) -> tuple[float, float]:
        """(km of driving lane, km of sidewalk) of the loaded map (:func:`bevbench.record.traffic.lane_km`)."""

    def spawn_traffic(self, plan: TrafficPlan) -> TrafficCount:
        """Spawn moving vehicles (Traffic Manager) and pedestrians (AI controllers) as ``plan`` says; after
        :meth:`spawn_ego`, in synchronous mode. Returns what was spawned."""

    def actors(self) -> ActorFrame:
        """Every vehicle and pedestrian of the world but the ego after the last tick (box centre, yaw, size)."""

    def destroy_actors(self) -> None:
        """Destroy the traffic, the cameras and the ego this object spawned. Never raises."""


def bgra_to_rgb(raw: bytes | np.ndarray, width: int, height: int) -> np.ndarray:
    """CARLA ``sensor.camera.rgb`` raw data (BGRA bytes, row-major) -> RGB uint8 [height,width,3] (a copy)."""
    buf = np.frombuffer(raw, dtype=np.uint8) if isinstance(raw, (bytes, bytearray, memoryview)) else np.asarray(raw, np.uint8)
    if buf.size != width * height * 4:
        raise ValueError(f"raw image has {buf.size} bytes, expected {width}x{height}x4")
    bgra = buf.reshape(height, width, 4)  # [H,W,4] B,G,R,A
    return np.ascontiguousarray(bgra[:, :, 2::-1])  # [H,W,3] R,G,B


def weather_kwargs(weather: dict[str, Any], *, source: str = "routes file") -> dict[str, float]:
    """Validate route-file weather attributes -> keyword arguments of ``carla.WeatherParameters``.

    Unknown or non-numeric attributes are a :class:`BevbenchError` naming ``source`` and the attribute.
    """
    out: dict[str, float] = {}
    for key, value in weather.items():
        if key not in WEATHER_KEYS:
            raise BevbenchError(f"unknown weather attribute; valid: {', '.join(WEATHER_KEYS)}", path=source, field=f"weather.{key}")
        try:
            out[key] = float(value)
        except (TypeError, ValueError) as exc:
            raise BevbenchError(f"not a number: {value!r}", path=source, field=f"weather.{key}") from exc
        if not math.isfinite(out[key]):
            raise BevbenchError(f"not finite: {value!r}", path=source, field=f"weather.{key}")
    return out


class CarlaServer:
    """:class:`Server` over a ``carla.Client`` (the only code in bevbench that calls the server).

    ``timeout_s`` bounds every network call, ticks and sensor reads included; ``load_timeout_s`` bounds a map
    load (``load_world`` / ``generate_opendrive_world``), which on a cold server can take minutes. Use as a
    context manager: the exit restores the server's settings (asynchronous mode) and destroys the spawned actors,
    whatever happened inside.
    """

    def __init__(self, host: str = "localhost", port: int = 2000, timeout_s: float = 20.0, load_timeout_s: float = 120.0):
        import carla  # heavy: imported only when a server is actually used

        self._carla = carla
        self.host, self.port, self.timeout_s = host, int(port), float(timeout_s)
        self.load_timeout_s = max(float(load_timeout_s), self.timeout_s)
        self._where = f"{host}:{self.port}"
        self._original_settings = None
        self._ego = None
        self._physics = False
        self._map = None  # carla.Map of the loaded world (road_pose), fetched once
        self._cameras: list[tuple[CameraSpec, Any, queue.Queue]] = []
        self._traffic: CarlaTraffic | None = None
        self._client = carla.Client(host, self.port)
        self._client.set_timeout(self.timeout_s)
        self._world = self._call("connect", self._client.get_world)
        self._version = self._call("get_server_version", self._client.get_server_version)

    # ------------------------------------------------------------------ plumbing
    def _call(self, what: str, fn, *args, **kwargs):
        """Run one client call; a RuntimeError becomes :class:`ServerLost` (time-out, lost connection) or a
        :class:`BevbenchError` naming the cause (:meth:`_server_error`)."""
        try:
            return fn(*args, **kwargs)
        except RuntimeError as exc:
            raise self._server_error(what, exc) from exc

    def _load(self, what: str, fn, *args):
        """A map load under ``load_timeout_s`` (the client waits that long for the new episode), then back."""
        self._map = None
        self._client.set_timeout(self.load_timeout_s)
        try:
            return self._call(what, fn, *args)
        finally:
            self._client.set_timeout(self.timeout_s)

    def _server_error(self, what: str, exc: RuntimeError) -> BevbenchError:
        """Tell a lost server (:class:`ServerLost`: rerun to resume) from a fault that a rerun would repeat."""
        detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        where = f"carla://{self._where}"
        low = detail.lower()
        if "failed to connect to newly created map" in low:  # the client stopped waiting for the new episode
            return ServerLost(
                f"{what} did not finish within record.load_timeout_s = {self.load_timeout_s:g} s ({detail}); a cold "
                f"load of a big map can take longer: raise it (--set record.load_timeout_s=300); {RESUME_HINT}", path=where)
        if "time-out" in low or "timed out" in low:
            return ServerLost(f"{what} failed ({detail}); {RESUME_HINT}", path=where)
        unknown_map = re.search(r"map '(.*)' not found", detail, re.IGNORECASE)
        if unknown_map or low == "map not found":
            name = repr(unknown_map.group(1)) if unknown_map else f"of {what}"
            return BevbenchError(f"the server has no map {name} ({detail}){self._maps_hint()}", path=where, field="--town")
        if "spawn failed because of collision" in low:
            return BevbenchError(
                f"{what} failed ({detail}): another actor (a vehicle left by another client?) or the map's geometry "
                f"is in the way there; destroy it or restart the server", path=where)
        if "spawn failed because of invalid actor description" in low:
            return BevbenchError(f"{what} failed ({detail}): check record.vehicle and the rig's camera sizes and FOV", path=where)
        if "opendrive" in low and ("pars" in low or "generat" in low):
            return BevbenchError(f"the server could not build a world from the OpenDRIVE map ({what}: {detail}); fix the file", path=where)
        try:  # an unknown text: lost only if the server stopped answering
            self._client.get_server_version()
        except RuntimeError:
            return ServerLost(f"{what} failed ({detail}) and the server no longer answers; {RESUME_HINT}", path=where)
        return BevbenchError(
            f"{what} failed ({detail}); the server still answers, so this is not a lost connection and a rerun would "
            f"repeat it until its cause is fixed", path=where)

    def _maps_hint(self) -> str:
        try:
            names = sorted({str(m).split("/")[-1] for m in self._client.get_available_maps()})
        except RuntimeError:
            return ""
        return f"; the server's maps: {', '.join(names)}" if names else ""

    def _transform(self, p: dict[str, float]):
        c = self._carla
        return c.Transform(c.Location(x=float(p["x"]), y=float(p["y"]), z=float(p["z"])), c.Rotation(pitch=float(p["pitch"]), yaw=float(p["yaw"]), roll=float(p["roll"])))

    def __enter__(self) -> "CarlaServer":
        return self

    def __exit__(self, *exc) -> None:
        self.destroy_actors()
        self.restore_asynchronous()

    # ------------------------------------------------------------------ Server interface
    def describe(self) -> str:
        return f"CARLA {self._version} at {self._where} (client {self._client.get_client_version()})"

    def map_name(self) -> str:
        return str(self._call("get_map", self._world.get_map).name)

    def load_map(self, town: str) -> None:
        if self.map_name().split("/")[-1] == town:
            return
        self._world = self._load(f"load_world({town!r})", self._client.load_world, town)

    def load_opendrive(self, xodr: str, pedestrian_navigation: bool = False) -> None:
        c = self._carla
        params = c.OpendriveGenerationParameters(
            vertex_distance=2.0, max_road_length=50.0, wall_height=0.0, additional_width=0.6,
            smooth_junctions=True, enable_mesh_visibility=True, enable_pedestrian_navigation=bool(pedestrian_navigation),
        )
        self._load("generate_opendrive_world", self._client.generate_opendrive_world, xodr, params)
        self._world = self._call("get_world", self._client.get_world)

    def opendrive(self) -> str:
        return str(self._call("to_opendrive", lambda: self._world.get_map().to_opendrive()))

    def set_synchronous(self, fixed_delta_s: float) -> None:
        settings = self._call("get_settings", self._world.get_settings)
        if self._original_settings is None:
            self._original_settings = self._call("get_settings", self._world.get_settings)
        settings.synchronous_mode = True
        settings.fixed_delta_seconds = float(fixed_delta_s)
        settings.no_rendering_mode = False  # a server left in no-rendering mode sends no camera images
        self._call("apply_settings", self._world.apply_settings, settings)

    def restore_asynchronous(self) -> None:
        # the settings found by set_synchronous (no-rendering mode included), asynchronous
        try:
            settings = self._original_settings or self._world.get_settings()
            settings.synchronous_mode = False
            if self._original_settings is None:
                settings.fixed_delta_seconds = None
            self._world.apply_settings(settings)
        except RuntimeError:
            pass  # the server is gone: a restarted server starts asynchronous anyway

    def set_weather(self, weather: dict[str, float]) -> None:
        # a route without <weather> gets the leaderboard's default, never the previous route's weather
        params = self._carla.WeatherParameters(**(weather_kwargs(weather) if weather else DEFAULT_WEATHER))
        self._call("set_weather", self._world.set_weather, params)

    def road_pose(self, pose: dict[str, float]) -> dict[str, float]:
        c = self._carla
        if self._map is None:
            self._map = self._call("get_map", self._world.get_map)
        loc = c.Location(x=float(pose["x"]), y=float(pose["y"]), z=float(pose["z"]))
        wp = self._call("get_waypoint", self._map.get_waypoint, loc, True, c.LaneType.Driving)
        if wp is None:
            return dict(pose)
        t = wp.transform
        if math.hypot(t.location.x - loc.x, t.location.y - loc.y) > max(float(wp.lane_width), 1.0):
            return dict(pose)  # not on a driving lane: nothing to follow
        pitch, roll = _angle(t.rotation.pitch), _angle(t.rotation.roll)
        if abs(_angle(t.rotation.yaw - float(pose["yaw"]))) > 90.0:  # the lane runs the other way
            pitch, roll = -pitch, -roll
        return {**pose, "z": float(t.location.z), "pitch": pitch, "roll": roll}

    def spawn_ego(self, pose: dict[str, float], *, blueprint: str, physics: bool) -> None:
        lib = self._call("get_blueprint_library", self._world.get_blueprint_library)
        try:
            bp = lib.find(blueprint)
        except (IndexError, RuntimeError) as exc:
            raise BevbenchError(f"blueprint {blueprint!r} not on this server", field="record.vehicle") from exc
        bp.set_attribute("role_name", "hero")
        lifted = dict(pose, z=float(pose["z"]) + 0.5)  # spawn clear of the road, then settle
        at = f"x={lifted['x']:.2f}, y={lifted['y']:.2f}, z={lifted['z']:.2f}"
        self._ego = self._call(f"spawn_actor(ego {blueprint} at {at})", self._world.spawn_actor, bp, self._transform(lifted))
        self._physics = bool(physics)
        self._call("set_simulate_physics", self._ego.set_simulate_physics, self._physics)

    def attach_cameras(self, cameras: list[CameraSpec]) -> None:
        lib = self._call("get_blueprint_library", self._world.get_blueprint_library)
        for spec in cameras:
            bp = lib.find("sensor.camera.rgb")
            bp.set_attribute("image_size_x", str(int(spec.width)))
            bp.set_attribute("image_size_y", str(int(spec.height)))
            bp.set_attribute("fov", str(float(spec.fov)))
            bp.set_attribute("sensor_tick", "0.0")
            pose = {k: getattr(spec, k) for k in POSE_KEYS}
            actor = self._call(f"spawn_actor(camera {spec.name})", self._world.spawn_actor, bp, self._transform(pose), attach_to=self._ego)
            q: queue.Queue = queue.Queue()
            actor.listen(q.put)
            self._cameras.append((spec, actor, q))

    def teleport(self, pose: dict[str, float], speed: float = 0.0) -> None:
        transform = self._transform(pose)
        self._call("set_transform", self._ego.set_transform, transform)
        if self._physics or speed:
            # set_transform on a physics actor is a TeleportPhysics teleport, which keeps the velocities: without
            # these the ego would start a route with the last route's speed and spin (zero included, always)
            v = transform.get_forward_vector() * float(speed)
            self._call("set_target_velocity", self._ego.set_target_velocity, v)
            self._call("set_target_angular_velocity", self._ego.set_target_angular_velocity, self._carla.Vector3D(x=0.0, y=0.0, z=0.0))

    def control(self, throttle: float, steer: float, brake: float) -> None:
        ctl = self._carla.VehicleControl(throttle=float(throttle), steer=float(steer), brake=float(brake))
        self._call("apply_control", self._ego.apply_control, ctl)

    def ego_state(self) -> EgoState:
        t = self._call("get_transform", self._ego.get_transform)
        v = self._call("get_velocity", self._ego.get_velocity)
        fwd = t.get_forward_vector()
        pose = {"x": t.location.x, "y": t.location.y, "z": t.location.z, "pitch": t.rotation.pitch, "yaw": t.rotation.yaw, "roll": t.rotation.roll}
        return EgoState(pose=pose, speed=float(v.x * fwd.x + v.y * fwd.y + v.z * fwd.z))

    def tick(self) -> int:
        return int(self._call("tick", self._world.tick, self.timeout_s))

    def read_images(self, frame: int) -> dict[str, np.ndarray]:
        out = {}
        for spec, _actor, q in self._cameras:
            while True:
                try:
                    image = q.get(timeout=self.timeout_s)
                except queue.Empty as exc:
                    raise ServerLost(f"camera {spec.name!r} sent no image for frame {frame} within {self.timeout_s:g} s; {RESUME_HINT}", path=f"carla://{self._where}") from exc
                if image.frame >= frame:
                    break
            if image.frame != frame:
                raise ServerLost(f"camera {spec.name!r} skipped frame {frame} (got {image.frame}); {RESUME_HINT}", path=f"carla://{self._where}")
            out[spec.name] = bgra_to_rgb(image.raw_data, image.width, image.height)
        return out

    def lane_km(self) -> tuple[float, float]:
        if self._map is None:
            self._map = self._call("get_map", self._world.get_map)
        return self._call("generate_waypoints", lane_km, self._map, self._carla.LaneType)

    def spawn_traffic(self, plan: TrafficPlan) -> TrafficCount:
        if self._traffic is None:
            self._traffic = CarlaTraffic(self._carla, self._client, self._world, self._call, self.tick)
        return self._traffic.spawn(plan)

    def actors(self) -> ActorFrame:
        everything = self._call("get_actors", self._world.get_actors)
        ego = [self._ego.id] if self._ego is not None else []
        return actor_frame(everything.filter("vehicle.*"), everything.filter("walker.pedestrian.*"), exclude_ids=ego)

    def destroy_actors(self) -> None:
        if self._traffic is not None:  # first: the Traffic Manager leaves synchronous mode before the world does
            self._traffic.destroy()
            self._traffic = None
        for _spec, actor, _q in self._cameras:
            for step in (actor.stop, actor.destroy):  # apart: a sensor that fails to stop is still destroyed
                try:
                    step()
                except RuntimeError:
                    pass
        self._cameras = []
        if self._ego is not None:
            try:
                self._ego.destroy()
            except RuntimeError:
                pass
            self._ego = None
