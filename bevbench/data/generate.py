"""Dataset generator: renders every split's routes into a dataset folder of format v1.

* **Plan** — each split (``generate.train`` / ``val`` / ``test``: ``Town:ids`` lists) gets ``generate.frames_*``
  frames, spread over its routes in proportion to route length (largest remainder, so the split total is
  exact; ``max_frames_per_route`` caps a route). Where each frame is follows ``generate.driver``
  (:mod:`bevbench.data.frames`): ``study`` drives the route once with the study's noisy agent and spreads its
  ``n`` frames uniformly in driving time; ``rails`` puts the ego on the lane centre at
  ``s_k = (k + 0.5) * L / n`` metres. The paper preset gives exactly 19,287 / 2,000 / 25,376 frames.
  A split spec may name every route of a town (``Town02:all``); ``--routes`` may be given several times (the
  leaderboard keeps Town01 in ``routes_training.xml`` and Town02 in ``routes_testing.xml``).
* **Traffic** — with ``generate.vehicles_per_km`` or ``generate.pedestrians_per_km`` > 0 each route's worker
  simulates its moving actors once (:func:`bevbench.data.frames.route_traffic`, seeded per (seed, town, route);
  a route is then one worker task) and each frame gets its :class:`~bevbench.towns.actors.ActorFrame`: drawn by
  the renderer and, for ``bev.channels`` after road, lane, route (``vehicle``, ``pedestrian``), rasterised into
  the BEV targets (stored in ``bev_extra``). Parked cars stay; the ones moving traffic cannot pass are hidden on
  that route too. The manifest records ``traffic`` (densities, tick, dynamic channels) and ``bev_channels``.
* **Determinism** — a frame depends only on (seed, town, route, frame): its driven pose, its lighting and
  weather drifting along the route (:func:`bevbench.render.renderer.conditions_for` at the frame's driving
  time) and the deterministic encoders. ``--workers`` only changes who renders it, so the output is
  byte-identical for the same seed whatever the worker count.
* **Atomic and resumable** — every file is written by temp file + rename; ``calibration.json`` first,
  ``index.csv`` last (its presence marks the route complete). A rerun skips complete routes and complete
  frames, deletes stray temp files of a killed run and renders the rest, so the result equals an
  uninterrupted run.
* **Checksums** — each worker returns the size and CRC32 of every file it wrote, computed from the bytes it
  wrote; the parent writes them into the route's ``checksums.csv`` just before ``index.csv``. Frames a killed
  run left on disk (kept by the resume) are hashed from their files then, so the result is byte-identical. ``dataset.json`` (the plan, the rig, the config; no timestamps) is written first; a
  rerun into a folder made with other settings is an error.

The plan is :mod:`bevbench.data.plan`, the towns / routes / renderers :mod:`bevbench.data.world`, the
``dataset.json`` content and the summary :mod:`bevbench.data.manifest`; their names are re-exported here. This
module renders: the workers run :func:`render_frames` (``forkserver`` processes that load ``_WORLD`` from a pickle, :func:`_run`).
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from bevbench.config import Config
from bevbench.data.frames import dynamic_channels, frame_positions, frame_states, index_frame, route_traffic, traffic_on  # noqa: F401
from bevbench.data.manifest import SOURCE, _jsonable, dataset_summary, manifest_meta  # noqa: F401
from bevbench.data.plan import SPLITS, RoutePlan, allocate_frames, plan_dataset, split_routes  # noqa: F401
from bevbench.data.world import World, build_world, routes_file_list  # noqa: F401
from bevbench.errors import BevbenchError

CHUNK_FRAMES = 16  # frames per worker task


# ----------------------------------------------------------------------------------------------- frames
_WORLD: World | None = None  # the world being rendered: set in the parent, and in each worker by _worker_init
_TRAFFIC: dict[tuple[str, int], list] = {}  # per worker process: the actors of the route it renders (simulated once)


def route_actors(world: World, key: tuple[str, int]) -> list:
    """The ActorFrame of every frame of route ``key`` (simulated on first use in this process; the last route only)."""
    hit = _TRAFFIC.get(key)
    if hit is None:
        _TRAFFIC.clear()
        hit = _TRAFFIC[key] = route_traffic(world.cfg, world.towns[key[0]], world.routes[key], world.states[key], world.drives.get(key),
                                            world.traffic_graphs.get(key))
    return hit


def frame_files(rdir: Path, cameras: list[str], frame: int, bev_extra: bool = False) -> list[Path]:
    """All files of one frame (images per camera, bev, trajectory; the extra BEV channels' PNG with ``bev_extra``)."""
    from bevbench.data import format as fmt

    return [rdir / rel for rel in fmt.frame_relpaths(cameras, frame, bev_extra)]


def render_frames(task: tuple[str, str, int, list[int]]) -> dict[str, Any]:
    """Worker: render and write frames ``task = (out dir, town, route id, frames)``. Returns bytes,
    per-stage CPU seconds (``time.process_time``, so they do not grow with other processes' load) and the
    worker's CPU seconds for the chunk."""
    from bevbench.data import format as fmt
    from bevbench.render.renderer import conditions_for
    from bevbench.towns.footprints import actor_channels

    world = _WORLD
    assert world is not None, "generator world not initialised"
    out, town, rid, frames = task
    st = world.states[(town, rid)]
    cfg = world.cfg
    route = world.routes[(town, rid)]
    renderer = world.renderers[town]
    targets = world.targets[town]
    hidden = world.hidden.get((town, rid))
    rdir = fmt.route_dir(out, town, rid)
    before = dict(renderer.timing)
    t = {"pose": 0.0, "bev_targets": 0.0, "encode_write": 0.0}
    nbytes = 0
    sums: dict[str, tuple[int, str]] = {}
    cpu0 = time.process_time()
    dyn = dynamic_channels(cfg)
    actors = None
    if traffic_on(cfg):
        actors = route_actors(world, (town, rid))
        t["traffic"] = time.process_time() - cpu0
    for frame in frames:
        t0 = time.process_time()
        s = float(st["s_m"][frame])
        xy_yaw = (float(st["x"][frame]), float(st["y"][frame]), float(st["yaw"][frame]))
        pose = {"x": xy_yaw[0], "y": xy_yaw[1], "z": float(st["z"][frame]), "pitch": 0.0, "yaw": xy_yaw[2], "roll": 0.0}
        cond = conditions_for(cfg.generate.seed, town, rid, frame, vary=cfg.generate.weather, route_weather=route.weather,
                              t_s=float(st["t_s"][frame]), drift=cfg.generate.weather_drift, force=cfg.generate.force_weather)
        t1 = time.process_time()
        frame_actors = actors[frame] if actors is not None else None
        if frame_actors is not None and len(frame_actors):
            images = renderer.render(pose, cond, hidden=hidden, actors=frame_actors)
        else:
            images = renderer.render(pose, cond, hidden=hidden)
        t2 = time.process_time()
        bev = targets.targets(route, s, pose=xy_yaw)
        if dyn:  # [3 + len(dyn), H, W]: the study's channels, then the moving actors' footprints
            bev = np.concatenate([bev, actor_channels(frame_actors, pose, targets.grid, dyn)])
        traj = targets.trajectory(route, s, pose=xy_yaw)
        t3 = time.process_time()
        nbytes += fmt.write_frame(rdir, frame, images, bev, traj, jpeg_quality=cfg.generate.jpeg_quality, checksums=sums)
        t4 = time.process_time()
        t["pose"] += t1 - t0
        t["bev_targets"] += t3 - t2
        t["encode_write"] += t4 - t3
    for k, v in renderer.timing.items():
        t[f"render_{k}"] = v - before.get(k, 0.0)
    return {"town": town, "route": rid, "frames": len(frames), "bytes": nbytes, "seconds": t, "cpu_seconds": time.process_time() - cpu0,
            "checksums": sums}


def _clean_temp(folder: Path) -> int:
    """Delete stray ``.*.tmp`` files of a killed run under ``folder``. Returns how many."""
    n = 0
    if folder.is_dir():
        for p in folder.rglob(".*.tmp"):
            p.unlink(missing_ok=True)
            n += 1
    return n


def generate_dataset(
    cfg: Config,
    out: str | Path,
    *,
    xodr_dir: str | Path | None = None,
    routes_file: str | Path | None = None,
    workers: int | None = None,
    progress: bool = True,
    texture_cache: str | Path | None = "default",
    console=None,
) -> dict[str, Any]:
    """Generate (or resume) the dataset of ``cfg`` into ``out``. Returns ``{"plan", "summary", "seconds",
    "render_seconds", "rendered_frames", "timing", "cpu_seconds", "parent_cpu_seconds"}``: ``seconds``
    includes building towns and renderers, ``render_seconds`` is the rendering and writing only (wall);
    ``timing`` sums the per-stage worker CPU seconds of the frames rendered now, ``cpu_seconds`` the workers'
    CPU seconds and ``parent_cpu_seconds`` this process's CPU seconds while they ran (with one worker it
    renders in-process, so that includes the rendering)."""
    from rich.console import Console

    from bevbench.data import format as fmt
    from bevbench.render.rig import build_rig, rig_calibration

    global _WORLD
    console = console or Console(stderr=True)
    log = console.print if progress else None
    out = Path(out)
    workers = int(cfg.generate.workers if workers is None else workers)
    if workers < 1:
        raise BevbenchError(f"must be >= 1, got {workers}", field="--workers")
    if out.exists() and not out.is_dir():
        raise BevbenchError("exists and is not a folder", path=out, field="--out")
    t_start = time.perf_counter()
    rig = build_rig(cfg.rig, source="config rig")
    rig_cal = rig_calibration(rig)
    cameras = [c.name for c in rig]
    bev_extra = len(cfg.bev.channels) > 3

    world = build_world(cfg, xodr_dir=xodr_dir, routes_file=routes_file, texture_cache=texture_cache, log=log)
    plans = plan_dataset(cfg, world.routes)
    for p in plans:
        key = (p.town, p.route_id)
        world.states[key] = frame_states(cfg, world.routes[key], p.frames, world.drives.get(key))
    meta = manifest_meta(cfg, plans, rig_cal, xodr_dir=xodr_dir, routes_file=routes_file, states=world.states)
    out.mkdir(parents=True, exist_ok=True)
    _clean_temp_root(out)
    manifest = out / fmt.MANIFEST
    if manifest.is_file():
        old = fmt.read_manifest(out)
        old_cmp = {k: v for k, v in old.items() if k not in ("format", "version")}
        if _jsonable(old_cmp) != _jsonable(meta):
            raise BevbenchError("this folder holds a dataset made with other settings (seed, preset, rig, routes ...); "
                                "use a new --out or delete it", path=manifest, field="config")
    else:
        fmt.write_manifest(out, meta)

    # which frames are still to do
    tasks: list[tuple[str, str, int, list[int]]] = []
    pending: dict[tuple[str, int], int] = {}
    todo_frames: dict[tuple[str, int], int] = {}
    for p in plans:
        rdir = fmt.route_dir(out, p.town, p.route_id)
        if (rdir / fmt.INDEX).is_file():
            continue
        _clean_temp(rdir)
        fmt.write_calibration(rdir, rig_cal)
        missing = [k for k in range(p.frames) if not all(f.is_file() for f in frame_files(rdir, cameras, k, bev_extra))]
        key = (p.town, p.route_id)
        pending[key] = 0
        todo_frames[key] = len(missing)
        # with traffic a route is one task: its worker simulates the route's traffic once for all its frames
        step = max(len(missing), 1) if traffic_on(cfg) else CHUNK_FRAMES
        for i in range(0, len(missing), step):
            chunk = missing[i : i + step]
            tasks.append((str(out), p.town, p.route_id, chunk))
            pending[key] += 1

    plan_by_key = {(p.town, p.route_id): p for p in plans}
    route_sums: dict[tuple[str, int], dict[str, tuple[int, str]]] = {key: {} for key in pending}
    timing: dict[str, float] = {}
    cpu_seconds = 0.0
    rendered = 0

    def finish(key: tuple[str, int]) -> None:
        p = plan_by_key[key]
        rdir = fmt.route_dir(out, *key)
        sums = route_sums.pop(key)
        for k in range(p.frames):  # frames a killed run wrote (kept, not rendered now): hashed from their files
            for rel in fmt.frame_relpaths(cameras, k, bev_extra):
                if rel not in sums:
                    sums[rel] = fmt.file_checksum(rdir / rel)
        fmt.write_index(rdir, index_frame(world.routes[key], world.states[key]), checksums=sums)

    _WORLD = world
    _TRAFFIC.clear()  # a cache of an earlier run in this process (other settings) must not leak into this one
    try:
        with _progress(console, progress) as bar:
            bars = {}
            for key in pending:
                p = plan_by_key[key]
                done = p.frames - todo_frames[key]
                bars[key] = bar.add_task(f"{p.split:5s} {p.town} route {p.route_id:02d}", total=p.frames, completed=done) if bar else None
            for key in [k for k, n in pending.items() if n == 0]:  # all frames were there: only the index is missing
                finish(key)
            t_render = time.perf_counter()
            cpu_parent = time.process_time()
            results = _run(tasks, workers, world, out)
            for res in results:
                key = (res["town"], res["route"])
                rendered += res["frames"]
                route_sums[key].update(res["checksums"])
                cpu_seconds += res["cpu_seconds"]
                for k, v in res["seconds"].items():
                    timing[k] = timing.get(k, 0.0) + v
                if bar:
                    bar.advance(bars[key], res["frames"])
                pending[key] -= 1
                if pending[key] == 0:
                    finish(key)
        render_seconds = time.perf_counter() - t_render
        parent_cpu = time.process_time() - cpu_parent
    finally:
        _WORLD = None
        _TRAFFIC.clear()
    summary = dataset_summary(out, plans)
    return {"plan": [p.to_dict() | {"split": p.split} for p in plans], "summary": summary, "seconds": time.perf_counter() - t_start,
            "render_seconds": render_seconds, "rendered_frames": rendered, "timing": timing, "cpu_seconds": cpu_seconds,
            "parent_cpu_seconds": parent_cpu}


def _clean_temp_root(out: Path) -> None:
    for p in out.glob(".*.tmp"):
        p.unlink(missing_ok=True)


def _run(tasks: list, workers: int, world: World, out: Path):
    """Yield worker results: in-process for one worker, else a pool of ``forkserver`` processes.

    The workers do not fork this process: it may be running threads (a progress bar's, torch's OpenMP pool after
    training in the same process, pyarrow's allocator), and a child forked from a threaded process can deadlock
    on a lock some thread held at the fork. Each worker starts from the clean fork server and loads the world
    from one pickle, ``out/.world-<pid>.tmp``: removed when the pool ends, and, after a kill -9, by the next run
    into ``out`` (every ``.*.tmp`` there is a leftover), so a killed run leaves nothing in the system temp folder."""
    if workers == 1 or len(tasks) <= 1:
        for t in tasks:
            yield render_frames(t)
        return
    import multiprocessing as mp
    import pickle

    ctx = mp.get_context("forkserver")
    path = Path(out) / f".world-{os.getpid()}.tmp"
    try:
        with open(path, "wb") as f:
            pickle.dump(world, f, protocol=pickle.HIGHEST_PROTOCOL)
        with ctx.Pool(processes=min(workers, len(tasks)), initializer=_worker_init, initargs=(str(path),)) as pool:
            yield from pool.imap_unordered(render_frames, tasks)
    finally:
        path.unlink(missing_ok=True)


def _worker_init(world_file: str) -> None:
    import pickle
    import signal

    global _WORLD
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and terminates the pool
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass
    with open(world_file, "rb") as f:
        _WORLD = pickle.load(f)


class _NoBar:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


def _progress(console, enabled: bool):
    if not enabled:
        return _NoBar()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn(),
                    console=console, transient=False)
