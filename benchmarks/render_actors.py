"""Benchmark of moving actors in the renderer: extra CPU milliseconds per frame (4 cameras) for N actors in
view, against the same frames without actors, in one process (``time.process_time``).

Renders ``--frames`` poses along the preset's first training route of the procedural town (every 5 m), each
with no actors, then with N actors (``--counts``) placed around the ego where the rig sees them: half
vehicles on the road 6-45 m ahead or 6-25 m behind (lateral offset +-1.9 m), half pedestrians on either side
(+-5.5 m). Also counts how many actors a traffic density of ``--per-km`` per km of road would put within
the renderer's object distance (road length near each pose from the town's driving-lane samples, both
directions of a two-lane road counted once).

    python benchmarks/render_actors.py --out reports/benchmarks/render_actors.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _ring(route, i: int, n: int, rng: np.random.Generator):
    """N actors around the pose at route index ``i`` (half vehicles, half pedestrians)."""
    from bevbench.towns.actors import PEDESTRIAN, VEHICLE, ActorFrame

    nv = n // 2
    kind = np.r_[np.full(nv, VEHICLE), np.full(n - nv, PEDESTRIAN)].astype(np.int8)
    ahead = rng.uniform(6.0, 45.0, n) * np.where(rng.random(n) < 0.7, 1.0, -0.55)  # metres along the route
    j = np.clip(i + np.round(ahead).astype(int), 0, len(route.xy) - 1)  # the dense path is ~1 m apart
    yaw = route.yaw[j]
    r = np.radians(yaw)
    right = np.stack([-np.sin(r), np.cos(r)], -1)
    side = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    lateral = np.where(kind == VEHICLE, 1.9, 5.5) * side
    veh = kind == VEHICLE
    return ActorFrame(ids=np.arange(n, dtype=np.int32), kind=kind, xy=route.xy[j] + lateral[:, None] * right,
                      yaw=np.where(veh, yaw + np.where(side < 0, 180.0, 0.0), yaw + 90.0 * side),
                      length=np.where(veh, rng.uniform(3.8, 5.2, n), 0.5), width=np.where(veh, rng.uniform(1.7, 2.0, n), 0.5),
                      height=np.where(veh, rng.uniform(1.4, 1.8, n), rng.uniform(1.5, 1.9, n)),
                      color=rng.integers(0, 256, (n, 3)).astype(np.uint8), speed=np.where(veh, 8.0, 1.3), phase=rng.uniform(0, 6.3, n))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--out", default=None, help="JSON report path")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--counts", default="10,30")
    ap.add_argument("--per-km", type=float, default=40.0, help="vehicles + pedestrians per km of road")
    ap.add_argument("--png", default=None, help="write the 2x2 camera grid of the last frame with the most actors")
    args = ap.parse_args(argv)

    from bevbench.config import parse_route_list, resolve
    from bevbench.render.renderer import Conditions, Renderer
    from bevbench.render.rig import build_rig
    from bevbench.towns import load_routes, load_town

    cfg = resolve(args.preset)
    town_name, rid = (parse_route_list(cfg.generate.train) or [("Town01", 0)])[0]
    town = load_town(str(town_name), cfg=cfg.town)
    routes = load_routes(town)
    route = next((r for r in routes if int(r.route_id) == int(rid)), routes[0])
    renderer = Renderer(town, build_rig(cfg.rig), parked_vehicles=cfg.generate.parked_vehicles, texture_cache=None)
    hidden = renderer.route_hidden(route.xy)
    idx = np.arange(30, len(route.xy) - 50, 5)[: args.frames]
    counts = [int(c) for c in args.counts.split(",") if c]
    rng = np.random.default_rng(0)
    frames = {n: [_ring(route, int(i), n, rng) for i in idx] for n in counts}
    cond = Conditions()

    def run(n: int) -> float:
        t0 = time.process_time()
        for k, i in enumerate(idx):
            pose = {"x": float(route.xy[i, 0]), "y": float(route.xy[i, 1]), "yaw": float(route.yaw[i])}
            renderer.render(pose, cond, hidden=hidden, actors=frames[n][k] if n else None)
        return 1000.0 * (time.process_time() - t0) / len(idx)

    run(0)  # warm-up (haze cache, vehicle templates)
    for n in counts:
        run(n)
    ms = {0: [], **{n: [] for n in counts}}
    for _ in range(3):  # interleaved repeats: the same load for every count
        for n in [0, *counts]:
            ms[n].append(run(n))
    best = {n: float(np.median(v)) for n, v in ms.items()}
    # how many of the N actors at least one camera has in its view (centre at half height, in front, in the image)
    from bevbench.geometry import world_to_ego_xy

    in_view = {}
    for n in counts:
        seen = []
        for k, i in enumerate(idx):
            f = frames[n][k]
            ego = world_to_ego_xy(f.xy, float(route.xy[i, 0]), float(route.xy[i, 1]), float(route.yaw[i]))
            pts = np.c_[ego, 0.5 * f.height]  # [N,3]
            vis = np.zeros(n, bool)
            for cam in renderer.rig:
                uv, depth = cam.project(pts)
                vis |= (depth > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            seen.append(int(vis.sum()))
        in_view[str(n)] = round(float(np.mean(seen)), 1)
    # actors a density of per_km would put within the object distance: road length near each pose
    lanes = town.lanes
    drive = np.asarray(lanes.lane_type).astype(str) == "Driving"
    pts = lanes.xy[drive]
    near_km = []
    for i in idx:
        d = np.hypot(pts[:, 0] - route.xy[i, 0], pts[:, 1] - route.xy[i, 1])
        near_km.append(np.sum(d < renderer.object_distance) * cfg.town.lane_sample_m / 2.0 / 1000.0)  # two lanes per road
    expected = float(np.mean(near_km)) * args.per_km
    report = {
        "preset": args.preset, "town": town.name, "route": int(route.route_id), "frames": int(len(idx)),
        "cameras": [c.name for c in cfg.rig], "image_size": [cfg.rig[0].width, cfg.rig[0].height],
        "cpu_ms_per_frame": {str(n): round(v, 2) for n, v in best.items()},
        "extra_cpu_ms_per_frame": {str(n): round(best[n] - best[0], 2) for n in counts},
        "extra_cpu_ms_per_actor": {str(n): round((best[n] - best[0]) / n, 3) for n in counts},
        "actors_in_a_camera_view_mean": in_view,
        "road_km_within_object_distance": round(float(np.mean(near_km)), 3),
        "actors_near_at_per_km": round(expected, 1), "per_km": args.per_km,
        "note": "median of 3 interleaved repeats; process_time of Renderer.render (ground, sky, objects, post) only",
    }
    print(json.dumps(report, indent=1))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    if args.png:
        import cv2

        i = int(idx[-1])
        pose = {"x": float(route.xy[i, 0]), "y": float(route.xy[i, 1]), "yaw": float(route.yaw[i])}
        im = renderer.render(pose, cond, hidden=hidden, actors=frames[max(counts)][-1])
        grid = np.vstack([np.hstack([im[c.name] for c in cfg.rig[:2]]), np.hstack([im[c.name] for c in cfg.rig[2:4]])])
        cv2.imwrite(args.png, grid[..., ::-1])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
