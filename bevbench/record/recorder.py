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

This module is the capture loop (:func:`record`, :func:`record_route`, drive mode's ``_drive``); its parts live
beside it: :mod:`bevbench.record.world` (the :class:`TownLayer` seam, :func:`prepare_world`, :func:`rig_specs`),
:mod:`bevbench.record.schedule` (:func:`frame_positions`, :func:`route_spacings`), :mod:`bevbench.record.follower`
(:class:`RouteFollower`, :func:`project_on_route`), :mod:`bevbench.record.progress` (the progress files),
:mod:`bevbench.record.manifest` (``dataset.json``) and :mod:`bevbench.record.job` (:class:`RecordJob`,
:class:`RouteResult`: what to record and what each route's recording did). Their public names stay importable from here.
"""
from __future__ import annotations

import hashlib
import inspect
import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from bevbench.config import Config
from bevbench.data import format as fmt
from bevbench.errors import BevbenchError
from bevbench.geometry import BevGrid
from bevbench.record.actors import dynamic_channels, with_actor_channels
from bevbench.record.follower import ControllerState, RouteFollower, project_on_route, to_control
from bevbench.record.job import RecordJob, RouteResult
from bevbench.record.manifest import _existing_manifest, _write_manifest
from bevbench.record.noise import DriveNoise, noise_fingerprint
from bevbench.record.progress import PROGRESS_VERSION, _check_fingerprint, _progress_path, _read_progress
from bevbench.record.schedule import _split_routes, frame_positions, route_spacings, split_of
from bevbench.record.server import POSE_KEYS, Server, weather_kwargs
from bevbench.record.traffic import plan_traffic, traffic_settings
from bevbench.record.world import CARLA_MAPS, TownLayer, prepare_world, rig_specs

#: Re-exported: these names were defined here before the recorder was split into its modules, and callers
#: (``bevbench.commands.record``, the tests) import them from ``bevbench.record.recorder``.
__all__ = [
    "CARLA_MAPS", "MODES", "PROGRESS_VERSION", "ControllerState", "RecordJob", "RouteFollower", "RouteResult",
    "TownLayer", "frame_positions", "prepare_world", "project_on_route", "record", "record_route", "rig_specs",
    "route_spacings", "split_of", "to_control",
]

MODES = ("teleport", "drive")


# ============================================================================================ per frame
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
