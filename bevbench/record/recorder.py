"""Record the dataset format from a CARLA server: world set-up, route following, frame scheduling, writing, resume.

Everything here talks to the simulator only through :class:`bevbench.record.server.Server`, so the whole
recorder runs against a fake server in the tests.

Flow of :func:`record`:

1. the world: ``load_map(town)`` (one of the server's maps) or ``load_opendrive(xodr)`` (our procedural town
   or any .xodr file); then the server's own ``to_opendrive()`` text is written to ``<out>/<town>/map.xodr``
   and the town is built from that file with :func:`bevbench.towns.load_town` -- the BEV ground truth of a
   recorded dataset goes through the same town layer as a generated one;
2. routes from the routes file (:func:`bevbench.towns.load_routes`, densified at 1 m), weather per route;
3. synchronous mode with ``record.fixed_delta_s``, the ego, moving traffic when ``generate.vehicles_per_km`` /
   ``generate.pedestrians_per_km`` ask for it (:mod:`bevbench.record.traffic`: Traffic Manager vehicles and AI
   pedestrians, density x km of the server map's driving lanes / sidewalks, seeded by ``generate.seed``), then
   the config's camera rig;
4. per route, frames at ``s_k`` along the dense route (:func:`frame_positions`), either **teleport**
   (``set_transform``, ``settle_ticks`` ticks, one capture tick; the pose written is the route pose with z,
   pitch and roll of the server's road there, :meth:`Server.road_pose`) or
   **drive** (pure-pursuit steering + PID speed on ``VehicleControl``, perturbed by the study's expert noisers
   unless ``record.noise`` is off, :mod:`bevbench.record.noise`; a frame is captured on the first
   tick at which the ego's projection on the route passes ``s_k``; the pose written is the ego's own);
5. per frame :func:`bevbench.data.format.write_frame` (with ``vehicle`` / ``pedestrian`` in ``bev.channels``,
   the BEV [3+D,h,w] gets the footprints of the server's actors after the capture tick,
   :mod:`bevbench.record.actors`), then the route's progress file
   ``<out>/.record/<town>/route_<id>.json`` (atomic); ``checksums.csv`` (from the bytes written; frames of an
   earlier, interrupted process hashed from their files) and ``index.csv`` last when the route is complete.

Resume: the same command again skips complete routes, checks that a partial route's settings are the ones it
was started with, and continues after its last frame (drive mode: from the saved ego pose, speed,
controller and noiser state). Whatever stops a run (a lost connection, Ctrl-C, a bug), the server is returned to
asynchronous mode and the actors are destroyed.
"""
from __future__ import annotations

import hashlib
import inspect
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from bevbench.config import Config, parse_route_list
from bevbench.data import format as fmt
from bevbench.data.generate import allocate_frames
from bevbench.errors import BevbenchError
from bevbench.geometry import BevGrid, world_to_ego_xy
from bevbench.record.actors import dynamic_channels, with_actor_channels
from bevbench.record.noise import DriveNoise, noise_fingerprint
from bevbench.record.server import POSE_KEYS, CameraSpec, Server, weather_kwargs
from bevbench.record.traffic import TM_PORT, plan_traffic, traffic_settings

#: Version of the progress files under ``<out>/.record/``.
PROGRESS_VERSION = 1
MODES = ("teleport", "drive")
#: Maps the server knows by name (``client.load_world``): CARLA 0.9.16's towns (with the additional maps), the
#: layered ``_Opt`` variants included. There is no ``Town10``: it is ``Town10HD`` / ``Town10HD_Opt``.
CARLA_MAPS = (
    tuple(f"Town{i:02d}{opt}" for i in range(1, 8) for opt in ("", "_Opt"))
    + ("Town10HD", "Town10HD_Opt", "Town11", "Town12", "Town13", "Town15")
)


# ============================================================================================ frame schedule
def frame_positions(length_m: float, spacing_m: float) -> np.ndarray:
    """Distances along a route (metres) of its frames: ``(k + 0.5) * spacing`` for every such point < length.

    [N] float64. ``spacing_m`` must be positive; a route shorter than half a spacing gets no frame.
    """
    if not (spacing_m > 0 and math.isfinite(spacing_m)):
        raise BevbenchError(f"frame spacing must be a positive number of metres, got {spacing_m!r}", field="record.spacing_m")
    n = int(math.floor(length_m / spacing_m + 0.5)) if length_m > 0 else 0
    s = (np.arange(n, dtype=np.float64) + 0.5) * spacing_m
    return s[s < length_m]


def split_of(town: str, route_id: int, cfg: Config) -> str | None:
    """Which split (``train``/``val``/``test``) of ``cfg.generate`` lists ``town:route_id``; None if none does."""
    for split in ("train", "val", "test"):
        if (town, int(route_id)) in parse_route_list(getattr(cfg.generate, split)):
            return split
    return None


def route_spacings(routes: list, cfg: Config, spacing_m: float | None) -> dict[int, float]:
    """Frame spacing (metres) per route id.

    ``spacing_m`` (``--spacing``) wins. Otherwise a route of a split of ``cfg.generate`` gets exactly the
    generator's frames: the split's ``frames_<split>`` allocated over its routes by length
    (:func:`bevbench.data.generate.allocate_frames`), spacing ``length / frames``, so that
    :func:`frame_positions` gives the generator's positions ``(k + 0.5) * length / frames``; any other route
    gets ``cfg.record.spacing_m``.
    """

    if spacing_m is not None:
        return {r.route_id: float(spacing_m) for r in routes}
    out: dict[int, float] = {}
    by_split: dict[str, list] = {}
    for r in routes:
        split = split_of(r.town, r.route_id, cfg)
        if split is None:
            out[r.route_id] = float(cfg.record.spacing_m)
        else:
            by_split.setdefault(split, []).append(r)
    for split, members in by_split.items():
        order = {key: i for i, key in enumerate(parse_route_list(getattr(cfg.generate, split)))}
        members = sorted(members, key=lambda r: order[(r.town, r.route_id)])  # the generator's order (ties)
        frames = int(getattr(cfg.generate, f"frames_{split}"))
        counts = allocate_frames([r.length_m for r in members], frames, int(cfg.generate.max_frames_per_route))
        for r, n in zip(members, counts):
            out[r.route_id] = r.length_m / n if n > 0 else float(cfg.record.spacing_m)
    return out


def _split_routes(routes: list, town, job, layer, cfg: Config) -> list:
    """``routes`` plus the other routes of this town in the same ``cfg.generate`` splits (from the same routes
    file), so that recording a few routes of a split gives them the same spacing as recording all of them."""
    if job.spacing_m is not None:
        return routes
    have = {r.route_id for r in routes}
    want: set[int] = set()
    for r in routes:
        split = split_of(r.town, r.route_id, cfg)
        if split:
            want |= {i for t, i in parse_route_list(getattr(cfg.generate, split)) if t == r.town}
    extra_ids = sorted(want - have)
    if not extra_ids:
        return routes
    try:
        extra = layer.load_routes(town, job.routes_file, extra_ids)
    except BevbenchError as exc:
        raise BevbenchError(
            f"the routes file lacks routes {extra_ids} of the config's splits, needed for the generator's frame "
            f"spacing ({exc}); pass --spacing M or --set generate.train/val/test to match the file",
            path=job.routes_file or "embedded routes",
            field="route.id",
        ) from exc
    return list(routes) + list(extra)


# ============================================================================================ route geometry
def project_on_route(route, xy: tuple[float, float], s_hint: float, window_m: float = 15.0) -> tuple[float, float]:
    """Project a world point (metres) onto the dense route near ``s_hint``: (s along the route, signed lateral
    offset in metres, positive = right of the direction of travel).

    Only the dense segments within ``window_m`` of ``s_hint`` are searched, so a route that crosses itself is
    followed, not jumped.
    """
    s, pts = route.s, route.xy
    lo = max(int(np.searchsorted(s, s_hint - window_m)) - 1, 0)
    hi = min(int(np.searchsorted(s, s_hint + window_m)) + 1, len(s) - 1)
    if hi <= lo:
        return float(s[lo]), 0.0
    a, b = pts[lo:hi], pts[lo + 1 : hi + 1]  # [M,2] segment starts / ends
    d = b - a
    L2 = np.maximum((d**2).sum(-1), 1e-12)
    p = np.asarray(xy, dtype=np.float64)
    t = np.clip(((p - a) * d).sum(-1) / L2, 0.0, 1.0)  # [M]
    foot = a + t[:, None] * d
    dist = np.linalg.norm(foot - p, axis=-1)
    i = int(np.argmin(dist))
    s_proj = float(s[lo + i] + t[i] * (s[lo + i + 1] - s[lo + i]))
    cross = d[i, 0] * (p[1] - a[i, 1]) - d[i, 1] * (p[0] - a[i, 0])  # > 0: right of travel (y right, left-handed)
    return s_proj, float(math.copysign(dist[i], cross) if cross else 0.0)


@dataclass
class ControllerState:
    """The follower's memory: speed-error integral (m) and last error (m/s)."""

    integral: float = 0.0
    last_error: float = 0.0


@dataclass
class RouteFollower:
    """Lateral pure pursuit + longitudinal PID on ``VehicleControl`` (CARLA: steer > 0 turns right).

    Steering: the look-ahead point ``lookahead_m`` ahead along the route, at angle ``alpha`` from the heading
    (ego frame); front-wheel angle ``atan(2 L sin(alpha) / l_d)`` with wheelbase ``L``, normalised by
    ``max_steer_deg``. Speed: PID on ``target_speed - speed`` (m/s), positive output is throttle, negative
    brake; ``turn_speed_mps`` on turn and junction segments.
    """

    target_speed_mps: float
    turn_speed_mps: float
    lookahead_m: float
    wheelbase_m: float
    max_steer_deg: float
    kp: float
    ki: float
    kd: float
    dt: float
    frame_pose: Callable  # (route, s_m) -> pose dict (bevbench.towns.frame_pose)
    segment_at: Callable  # (route, s_m) -> segment label
    state: ControllerState = field(default_factory=ControllerState)

    @classmethod
    def from_config(cls, cfg: Config, layer: "TownLayer") -> "RouteFollower":
        r = cfg.record
        return cls(r.target_speed_mps, r.turn_speed_mps, r.lookahead_m, r.wheelbase_m, r.max_steer_deg, r.kp, r.ki, r.kd, r.fixed_delta_s, layer.frame_pose, layer.segment_at)

    def step(self, route, pose: dict[str, float], speed: float, s_m: float, noise: tuple[float, float] | None = None) -> tuple[float, float, float]:
        """One control step -> (throttle [0,1], steer [-1,1], brake [0,1]) for the ego at ``pose`` / ``speed`` (m/s)
        whose projection on the route is ``s_m`` metres. ``noise`` = (steering offset, throttle offset) of the
        study's noisers (:mod:`bevbench.record.noise`): added to the steer and to the longitudinal command
        before clipping, as the generator's driver does."""
        u, steer = self.command(route, pose, speed, s_m)
        if noise is not None:
            steer, u = steer + noise[0], u + noise[1]
        return to_control(u, steer)

    def command(self, route, pose: dict[str, float], speed: float, s_m: float) -> tuple[float, float]:
        """The follower's own command before clipping -> (longitudinal ``u``: > 0 throttle, < 0 brake; steer);
        advances the PID state."""
        look = self.frame_pose(route, min(s_m + self.lookahead_m, route.length_m))
        tx, ty = world_to_ego_xy(np.array([[look["x"], look["y"]]]), pose["x"], pose["y"], pose["yaw"])[0]
        ld = max(math.hypot(tx, ty), 1e-3)
        alpha = math.atan2(ty, tx)
        wheel = math.atan2(2.0 * self.wheelbase_m * math.sin(alpha), ld)  # radians, > 0 right
        steer = math.degrees(wheel) / self.max_steer_deg
        target = self.turn_speed_mps if self.segment_at(route, s_m) != "straight" else self.target_speed_mps
        error = target - speed
        self.state.integral = float(np.clip(self.state.integral + error * self.dt, -10.0, 10.0))
        deriv = (error - self.state.last_error) / self.dt
        self.state.last_error = error
        u = self.kp * error + self.ki * self.state.integral + self.kd * deriv
        return float(u), float(steer)


def to_control(u: float, steer: float) -> tuple[float, float, float]:
    """Longitudinal command ``u`` and steer -> ``VehicleControl`` (throttle [0,1], steer [-1,1], brake [0,1]):
    both clipped to [-1, 1], positive ``u`` is throttle, negative brake."""
    u = float(np.clip(u, -1.0, 1.0))
    return float(np.clip(u, 0.0, 1.0)), float(np.clip(steer, -1.0, 1.0)), float(np.clip(-u, 0.0, 1.0))


# ============================================================================================ town layer seam
@dataclass
class TownLayer:
    """The town-layer calls the recorder makes (default: :mod:`bevbench.towns`)."""

    load_town: Callable
    load_routes: Callable
    frame_pose: Callable
    segment_at: Callable
    bev_targets: Callable  # (town, grid, bev_cfg) -> object with .targets(route, s_m[, pose]) / .trajectory(...)
    embedded: tuple[str, ...]
    embedded_xodr: Callable | None = None  # name -> OpenDRIVE text of an embedded town (else load_town(name).xodr)

    @classmethod
    def default(cls) -> "TownLayer":
        from bevbench import towns

        return cls(
            towns.load_town, towns.load_routes, towns.frame_pose, towns.segment_at, towns.BevTargets,
            tuple(towns.EMBEDDED_TOWNS), getattr(towns, "embedded_xodr", None),
        )


# ============================================================================================ helpers
def rig_specs(cfg: Config) -> tuple[list[CameraSpec], dict[str, dict[str, Any]]]:
    """Camera specs for the server and the ``calibration.json`` entries, both from ``cfg.rig``, in rig order."""
    from bevbench.render.rig import build_rig, rig_calibration

    rig = build_rig(cfg.rig, source="config")
    specs = [CameraSpec(c.name, *c.pose, fov=c.fov, width=c.width, height=c.height) for c in rig]
    return specs, rig_calibration(rig)


def _progress_path(out: Path, town: str, route_id: int) -> Path:
    return out / ".record" / town / f"route_{int(route_id):02d}.json"


def _read_progress(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        if data.get("version") != PROGRESS_VERSION or not isinstance(data.get("rows"), list):
            raise ValueError("unknown progress version")
        return data
    except (json.JSONDecodeError, ValueError, AttributeError) as exc:
        raise BevbenchError(f"unreadable recorder progress file ({exc}); delete it and the route folder to re-record", path=path) from exc


def _check_fingerprint(path: Path, saved: dict[str, Any], now: dict[str, Any]) -> None:
    for key, value in now.items():
        if saved.get(key) != value:
            raise BevbenchError(
                f"this route was started with {key}={saved.get(key)!r}, now {value!r}: rerun with the same settings, "
                f"or delete {path} and the route folder to re-record it",
                path=path,
                field=key,
            )


def _pose_row(frame: int, pose: dict[str, float], s_m: float, segment: str) -> dict[str, Any]:
    return {"frame": int(frame), **{k: float(pose[k]) for k in POSE_KEYS}, "s_m": float(s_m), "segment": str(segment)}


def _bev(gt, route, s_m: float, pose: dict[str, float] | None) -> tuple[np.ndarray, np.ndarray]:
    """BEV targets [3,h,w] and trajectory [h,w] at ``s_m`` (teleport) or at the ego's own ``pose`` (drive).

    ``gt`` is a :class:`bevbench.towns.BevTargets`; a pose goes to it as ``(x, y, yaw)`` (metres, degrees).
    """
    if pose is None:
        return gt.targets(route, s_m), gt.trajectory(route, s_m)
    p = (float(pose["x"]), float(pose["y"]), float(pose["yaw"]))
    if "pose" in inspect.signature(gt.targets).parameters:
        targets = gt.targets(route, s_m, pose=p)
    elif hasattr(gt, "road_lane") and hasattr(gt, "route_mask"):
        targets = np.concatenate([gt.road_lane(*p), gt.route_mask(route, s_m, p)[None]])  # [3,h,w]
    else:
        raise BevbenchError("drive mode needs BEV ground truth at the ego's own pose, which this town layer lacks; use --mode teleport", field="record.mode")
    return targets, gt.trajectory(route, s_m, pose=p)


@dataclass
class RouteResult:
    """What one route's recording did."""

    town: str
    route_id: int
    frames: int  # frames in the route (complete) or written so far
    new_frames: int  # frames written by this call
    skipped: bool  # already complete
    bytes: int = 0


# ============================================================================================ per route
def record_route(
    server: Server,
    route,
    *,
    out: Path,
    gt,
    layer: TownLayer,
    cfg: Config,
    spacing_m: float,
    fingerprint: dict[str, Any],
    calibration: dict[str, dict[str, Any]],
    on_frame: Callable[[int, int], None] | None = None,
    dynamic: list[str] | None = None,
    grid: BevGrid | None = None,
) -> RouteResult:
    """Record one route into ``out/<town>/route_<id>`` (resuming a partial one). Returns its :class:`RouteResult`.

    ``dynamic`` (the ``vehicle`` / ``pedestrian`` channels of ``bev.channels``): each frame's BEV gets the
    footprints of the server's actors (:meth:`Server.actors`, after the capture tick) in the ``grid``, seen
    from the frame's written pose."""
    rdir = fmt.route_dir(out, route.town, route.route_id)
    ppath = _progress_path(out, route.town, route.route_id)
    s_frames = frame_positions(route.length_m, spacing_m)
    if (rdir / fmt.INDEX).is_file():
        return RouteResult(route.town, route.route_id, len(fmt.read_index(rdir)), 0, True)
    if len(s_frames) == 0:
        raise BevbenchError(f"route {route.route_id} ({route.length_m:.1f} m) is shorter than half the frame spacing ({spacing_m:.2f} m)", field="routes")
    fingerprint = {**fingerprint, "spacing_m": round(float(spacing_m), 9), "frames": int(len(s_frames))}
    progress = _read_progress(ppath)
    if progress is not None:
        if "controller" in progress["fingerprint"]:  # drive mode: progress files from before record.noise were noise-free
            progress["fingerprint"].setdefault("noise", False)
        _check_fingerprint(ppath, progress["fingerprint"], {"traffic": None, **fingerprint})  # started without traffic: None
    else:
        progress = {"version": PROGRESS_VERSION, "fingerprint": fingerprint, "rows": [], "drive": None}
    rows: list[dict[str, Any]] = progress["rows"]
    done = len(rows)
    fmt.write_calibration(rdir, calibration)
    server.set_weather(weather_kwargs(route.weather or {}, source=f"route {route.route_id} <weather>"))
    mode = cfg.record.mode
    quality = int(cfg.generate.jpeg_quality)
    written = 0
    sums: dict[str, tuple[int, str]] = {}

    def commit(frame: int, images, bev, traj, row, drive_state) -> None:
        nonlocal written
        if dynamic:
            bev = with_actor_channels(bev, server.actors(), row, grid, dynamic)  # [3+D,h,w] at the written pose
        written += fmt.write_frame(rdir, frame, images, bev, traj, jpeg_quality=quality, checksums=sums)
        rows.append(row)
        progress["drive"] = drive_state
        fmt.atomic_write_json(ppath, progress)  # after the frame's files: a listed frame is a complete frame
        if on_frame:
            on_frame(len(rows), len(s_frames))

    if mode == "teleport":
        for k in range(done, len(s_frames)):
            s_k = float(s_frames[k])
            pose = server.road_pose(layer.frame_pose(route, s_k))  # cameras follow a sloped road
            server.teleport(pose)
            for _ in range(int(cfg.record.settle_ticks)):
                server.tick()
            images = server.read_images(server.tick())
            got = server.ego_state().pose
            if math.hypot(got["x"] - pose["x"], got["y"] - pose["y"]) > 0.25:
                raise BevbenchError(
                    f"the server put the ego at ({got['x']:.2f}, {got['y']:.2f}), not at the requested "
                    f"({pose['x']:.2f}, {pose['y']:.2f}) (route {route.route_id}, s={s_k:.1f} m)",
                    field="record.mode",
                )
            bev, traj = _bev(gt, route, s_k, None)
            commit(k, images, bev, traj, _pose_row(k, pose, s_k, layer.segment_at(route, s_k)), None)
    elif mode == "drive":
        _drive(server, route, s_frames, rows, progress.get("drive"), gt=gt, layer=layer, cfg=cfg, commit=commit)
    else:
        raise BevbenchError(f"unknown recording mode {mode!r}; valid: {', '.join(MODES)}", field="record.mode")

    for k in range(done):  # frames an earlier (interrupted) process wrote: hashed from their files
        for rel in fmt.frame_relpaths(calibration, int(rows[k]["frame"]), bev_extra=bool(dynamic)):
            if rel not in sums:
                sums[rel] = fmt.file_checksum(rdir / rel)
    fmt.write_index(rdir, pd.DataFrame(rows, columns=list(fmt.INDEX_COLUMNS)), checksums=sums)  # last: the route is complete
    ppath.unlink(missing_ok=True)
    return RouteResult(route.town, route.route_id, len(rows), len(rows) - done, False, written)


def _drive(server: Server, route, s_frames: np.ndarray, rows: list, saved: dict | None, *, gt, layer, cfg, commit) -> None:
    """Drive the ego along the route with :class:`RouteFollower`, capturing a frame as it passes each ``s_k``."""
    rc = cfg.record
    follower = RouteFollower.from_config(cfg, layer)
    noise = DriveNoise.for_route(cfg, route)  # None: record.noise off
    if saved is not None:  # resume: the ego, the controller, the noise and the last command as after the last frame written
        pose, speed, s_now = saved["pose"], float(saved["speed"]), float(saved["s_m"])
        follower.state = ControllerState(**saved["controller"])
        stalled, best = float(saved["stalled_s"]), float(saved["best_s_m"])
        throttle, steer, brake = saved["command"]
        if noise is not None:
            noise = DriveNoise.from_state(saved["noise"])
    else:
        pose, speed, s_now, stalled, best = server.road_pose(layer.frame_pose(route, 0.0)), 0.0, 0.0, 0.0, 0.0
        throttle, steer, brake = follower.step(route, pose, speed, s_now, noise.step(rc.fixed_delta_s) if noise else None)
    server.teleport(pose, speed)  # at `speed`, no spin: nothing of the previous route's motion is kept
    server.control(throttle, steer, brake)
    k = len(rows)
    while k < len(s_frames):
        frame_id = server.tick()
        state = server.ego_state()
        pose, speed = state.pose, state.speed
        s_new, lateral = project_on_route(route, (pose["x"], pose["y"]), s_now)
        if abs(lateral) > rc.max_lateral_m:
            raise BevbenchError(
                f"the ego left route {route.route_id} ({lateral:+.1f} m off at s={s_new:.1f} m); tune record.lookahead_m "
                f"or record.target_speed_mps, or use --mode teleport",
                field="record.mode",
            )
        s_now = s_new
        if s_now > best + 0.05:
            best, stalled = s_now, 0.0
        else:
            stalled += rc.fixed_delta_s
            if stalled > rc.stuck_s:
                raise BevbenchError(f"the ego is stuck on route {route.route_id} at s={s_now:.1f} m for {stalled:.0f} s; use --mode teleport", field="record.mode")
        throttle, steer, brake = follower.step(route, pose, speed, s_now, noise.step(rc.fixed_delta_s) if noise else None)
        if s_now >= s_frames[k]:
            images = server.read_images(frame_id)
            bev, traj = _bev(gt, route, s_now, pose)
            drive_state = {
                "pose": dict(pose), "speed": speed, "s_m": s_now, "best_s_m": best, "stalled_s": stalled,
                "controller": asdict(follower.state), "command": [throttle, steer, brake],
                "noise": noise.to_state() if noise else None,
            }
            commit(k, images, bev, traj, _pose_row(k, pose, s_now, layer.segment_at(route, s_now)), drive_state)
            k += 1
            if k < len(s_frames) and s_now >= s_frames[k]:  # more than one frame spacing in one tick
                raise BevbenchError(
                    f"the ego moves more than the frame spacing in one tick ({s_frames[1] - s_frames[0]:.2f} m); "
                    f"lower record.target_speed_mps or record.fixed_delta_s, or raise --spacing",
                    field="record.spacing_m",
                )
        server.control(throttle, steer, brake)


# ============================================================================================ whole job
@dataclass
class RecordJob:
    """What to record: one town's routes into ``out``."""

    town: str
    out: Path
    routes_file: Path | None = None  # None: the town's embedded procedural routes
    route_ids: list[int] | None = None
    spacing_m: float | None = None  # None: the generator's spacing for the route's split (route_spacings)
    procedural: bool = False  # build the server's world from our embedded procedural town
    xodr_file: Path | None = None  # build the server's world from this OpenDRIVE file
    tm_port: int = TM_PORT  # the Traffic Manager's port (moving traffic, generate.vehicles_per_km > 0)


def prepare_world(server: Server, job: RecordJob, layer: TownLayer, cfg: Config) -> tuple[Any, Path]:
    """Load the job's world into the server, store the server's map as ``<out>/<town>/map.xodr``, build the Town.

    Returns (Town built from that file through the town layer, path of the file). A folder recorded from a
    different map is an error naming the file.
    """
    nav = {"pedestrian_navigation": True} if float(cfg.generate.pedestrians_per_km) > 0 else {}  # walkers need a navmesh
    procedural = job.procedural or (job.xodr_file is None and job.town in layer.embedded and job.town not in CARLA_MAPS)
    if job.xodr_file is not None:
        path = Path(job.xodr_file)
        if not path.is_file():
            raise BevbenchError("no such OpenDRIVE file", path=path, field="--xodr")
        server.load_opendrive(path.read_text(), **nav)
    elif procedural:
        if job.town not in layer.embedded:
            raise BevbenchError(f"no embedded procedural town {job.town!r}; valid: {', '.join(layer.embedded)}", field="--town")
        xodr = layer.embedded_xodr(job.town) if layer.embedded_xodr else layer.load_town(job.town, cfg=cfg.town).xodr
        server.load_opendrive(xodr, **nav)
    else:
        server.load_map(job.town)
    text = server.opendrive()
    if not text.strip():
        raise BevbenchError(f"the server returned an empty OpenDRIVE map for {job.town!r}", path=server.describe())
    map_path = job.out / job.town / "map.xodr"
    if map_path.is_file():
        if map_path.read_text() != text:
            raise BevbenchError(
                f"the server's map ({server.map_name()}) differs from the one this folder was recorded from; "
                f"record into another --out or delete {map_path.parent}",
                path=map_path,
            )
    else:
        fmt.atomic_write_text(map_path, text)
    return layer.load_town(job.town, xodr=map_path, cfg=cfg.town), map_path


def _existing_manifest(out: Path, cfg: Config) -> dict[str, Any]:
    """The folder's ``dataset.json`` without format/version ({} when none); another source, BEV grid or rig is an
    error naming the file."""
    path = out / fmt.MANIFEST
    if not path.is_file():
        return {}
    meta = fmt.read_manifest(out)
    if meta.get("source") != "carla":
        raise BevbenchError(f"this folder holds a {meta.get('source')!r} dataset; record into another --out", path=path, field="source")
    for key, now in (("bev", asdict(cfg.bev)), ("rig", [asdict(c) for c in cfg.rig])):
        if meta.get(key) != now:
            raise BevbenchError(f"this folder was recorded with another {key} (preset or --set); use the same settings", path=path, field=key)
    meta.pop("format", None)
    meta.pop("version", None)
    return meta


def _write_manifest(job: RecordJob, cfg: Config, server_desc: str, results: list[RouteResult], calibration,
                    traffic: dict[str, Any] | None = None) -> None:
    """Create or extend ``dataset.json`` (source ``carla``) with the complete routes in ``results``; ``traffic``
    (this run's settings and spawned counts) goes under ``traffic.<town>``, and a BEV with dynamic channels lists
    its channels (:func:`_channels_meta`)."""
    meta = _existing_manifest(job.out, cfg)
    routes = dict(meta.get("routes", {}))
    for r in results:
        routes[f"{r.town}:{r.route_id:02d}"] = {"frames": r.frames}
    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for key in sorted(routes):
        town, rid = key.split(":")
        split = split_of(town, int(rid), cfg)
        if split:
            splits[split].append(key)
    meta.update(
        source="carla",
        server=server_desc,
        bev=asdict(cfg.bev),
        rig=[asdict(c) for c in cfg.rig],
        cameras=list(calibration),
        routes=routes,
        splits=splits,
        record={"mode": cfg.record.mode, "fixed_delta_s": cfg.record.fixed_delta_s, "vehicle": cfg.record.vehicle,
                **({"noise": cfg.record.noise} if cfg.record.mode == "drive" else {})},
        config=cfg.to_dict(),
    )
    if traffic is not None:
        meta["traffic"] = {**meta.get("traffic", {}), job.town: traffic}
    if dynamic_channels(cfg.bev.channels):
        meta.update(_channels_meta(cfg))
    fmt.write_manifest(job.out, meta)


def _channels_meta(cfg: Config) -> dict[str, Any]:
    """The manifest's channel list, as the generator writes it (``format.bev_channels_meta`` where the format
    module has it, else ``{"bev_channels": [...]}``)."""
    helper = getattr(fmt, "bev_channels_meta", None)
    return dict(helper(list(cfg.bev.channels))) if helper else {"bev_channels": list(cfg.bev.channels)}


def record(server: Server, job: RecordJob, cfg: Config, *, layer: TownLayer | None = None, show_progress: bool = True) -> list[RouteResult]:
    """Record ``job`` from ``server`` into the dataset format. Resumable; always restores asynchronous mode.

    Raises :class:`bevbench.record.server.ServerLost` when the server goes away (frames so far are intact and
    the same call resumes) and :class:`BevbenchError` for bad input.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    layer = layer or TownLayer.default()
    if cfg.record.mode not in MODES:
        raise BevbenchError(f"unknown recording mode {cfg.record.mode!r}; valid: {', '.join(MODES)}", field="record.mode")
    job.out.mkdir(parents=True, exist_ok=True)
    specs, calibration = rig_specs(cfg)
    _existing_manifest(job.out, cfg)  # refuse a folder of another source or grid before touching the server
    results: list[RouteResult] = []
    traffic_meta: dict[str, Any] | None = None
    desc = server.describe()
    try:
        town, map_path = prepare_world(server, job, layer, cfg)
        routes = layer.load_routes(town, job.routes_file, job.route_ids)
        if not routes:
            where = job.routes_file or "embedded routes"
            raise BevbenchError(f"no routes of town {job.town!r}" + (f" with ids {job.route_ids}" if job.route_ids else ""), path=where, field="routes")
        spacings = route_spacings(_split_routes(routes, town, job, layer, cfg), cfg, job.spacing_m)
        grid = BevGrid(cfg.bev.height, cfg.bev.width, cfg.bev.resolution, cfg.bev.ego_offset_px)
        gt = layer.bev_targets(town, grid, cfg.bev)
        fingerprint = {
            "mode": cfg.record.mode,
            "fixed_delta_s": cfg.record.fixed_delta_s,
            "settle_ticks": int(cfg.record.settle_ticks),
            "vehicle": cfg.record.vehicle,
            "jpeg_quality": int(cfg.generate.jpeg_quality),
            "bev": asdict(cfg.bev),
            "calibration_sha1": hashlib.sha1(json.dumps(calibration, sort_keys=True).encode()).hexdigest(),
            "map_sha1": hashlib.sha1(map_path.read_bytes()).hexdigest(),
        }
        traffic = traffic_settings(cfg)  # None: no moving traffic
        if traffic is not None:
            fingerprint["traffic"] = dict(traffic)
        dynamic = dynamic_channels(cfg.bev.channels)
        if cfg.record.mode == "drive":
            fingerprint["controller"] = {k: getattr(cfg.record, k) for k in ("target_speed_mps", "turn_speed_mps", "lookahead_m", "wheelbase_m", "max_steer_deg", "kp", "ki", "kd")}
            fingerprint["noise"] = noise_fingerprint(cfg)
        todo = [r for r in routes if not (fmt.route_dir(job.out, r.town, r.route_id) / fmt.INDEX).is_file()]
        results.extend(RouteResult(r.town, r.route_id, len(fmt.read_index(fmt.route_dir(job.out, r.town, r.route_id))), 0, True) for r in routes if r not in todo)
        if todo:
            server.set_synchronous(cfg.record.fixed_delta_s)
            first = server.road_pose(layer.frame_pose(todo[0], 0.0))
            server.spawn_ego(first, blueprint=cfg.record.vehicle, physics=cfg.record.mode == "drive")
            if traffic is not None:  # before the cameras: no images queue up during the warm-up ticks
                starts = [(p["x"], p["y"]) for p in (layer.frame_pose(r, 0.0) for r in todo)]
                plan = plan_traffic(traffic, *server.lane_km(), starts, job.tm_port)
                spawned = server.spawn_traffic(plan)
                traffic_meta = {**traffic, "vehicles": spawned.vehicles, "pedestrians": spawned.walkers,
                                "planned": {"vehicles": plan.vehicles, "pedestrians": plan.walkers}}
            server.attach_cameras(specs)
            with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), disable=not show_progress) as bar:
                for r in todo:
                    task = bar.add_task(f"{r.town} route {r.route_id:02d}", total=len(frame_positions(r.length_m, spacings[r.route_id])))
                    results.append(
                        record_route(
                            server, r, out=job.out, gt=gt, layer=layer, cfg=cfg, spacing_m=spacings[r.route_id],
                            fingerprint=fingerprint, calibration=calibration,
                            on_frame=lambda n, total, task=task: bar.update(task, completed=n),
                            dynamic=dynamic, grid=grid,
                        )
                    )
    finally:
        server.destroy_actors()
        server.restore_asynchronous()
        if results:
            _write_manifest(job, cfg, desc, results, calibration, traffic_meta)
    return results
