"""``bevbench record``: write the dataset format from a real CARLA server (see docs/recording.md)."""
from __future__ import annotations

import argparse
from pathlib import Path


def _route_ids(text: str) -> list[int]:
    """``"0-3,7"`` or ``"0 1 2"`` -> [0, 1, 2, 3, 7]."""
    out: list[int] = []
    for token in text.replace(" ", ",").split(","):
        token = token.strip()
        if not token:
            continue
        try:
            if "-" in token:
                a, b = token.split("-", 1)
                out.extend(range(int(a), int(b) + 1))
            else:
                out.append(int(token))
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"bad route id {token!r} (expected e.g. 0-9 or 1,3,5)") from exc
    return out


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "record",
        help="record the dataset format from a CARLA 0.9.x server",
        description="Record camera images, poses and BEV ground truth along routes from a running CARLA server, "
        "in the format `bevbench generate` writes. A lost connection stops cleanly (exit 2) with the frames "
        "written so far intact; the same command resumes.",
    )
    p.add_argument("--host", default=None, help="server host (default: record.host, localhost)")
    p.add_argument("--port", type=int, default=None, help="server RPC port (default: record.port, 2000)")
    p.add_argument("--town", required=True, help="map to record, e.g. Town01 (a server map, or an embedded procedural town)")
    p.add_argument("--routes", type=Path, default=None, help="leaderboard routes XML (default: the town's embedded procedural routes)")
    p.add_argument("--route-ids", type=_route_ids, nargs="+", default=None, metavar="IDS", help="route ids to record, e.g. 0-9 or 1 3 5 (default: all of the town's)")
    p.add_argument("--out", type=Path, required=True, help="dataset folder (created; resumed when it exists)")
    p.add_argument("--preset", default="paper", help="config preset: rig, BEV grid, frame counts (default: paper)")
    p.add_argument("--timeout", type=float, default=None, help="seconds before a silent server counts as lost (default: record.timeout_s)")
    p.add_argument("--load-timeout", type=float, default=None, help="seconds a map load may take (default: record.load_timeout_s, 120)")
    p.add_argument("--spacing", type=float, default=None, help="frame spacing in metres (default: the generator's spacing for the route's split)")
    p.add_argument("--mode", choices=("teleport", "drive"), default=None, help="teleport along the route (default) or drive it with a controller")
    world = p.add_mutually_exclusive_group()
    world.add_argument("--procedural", action="store_true", help="load our embedded procedural town into the server (generate_opendrive_world)")
    world.add_argument("--xodr", type=Path, default=None, help="load this OpenDRIVE file into the server (generate_opendrive_world)")
    p.add_argument("--vehicles-per-km", type=float, default=None, metavar="N",
                   help="moving vehicles (Traffic Manager) per km of driving lane (default: generate.vehicles_per_km, 0)")
    p.add_argument("--pedestrians-per-km", type=float, default=None, metavar="N",
                   help="walking pedestrians per km of sidewalk (default: generate.pedestrians_per_km, 0)")
    p.add_argument("--tm-port", type=int, default=None, help="record.tm_port: Traffic Manager port (default: 8000)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any config key, e.g. record.fixed_delta_s=0.1")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args) -> int:
    """Handler: resolve the config, connect, record, print a summary. Returns the exit code."""
    from bevbench.config import parse_set_args, resolve
    from bevbench.record.recorder import RecordJob, record
    from bevbench.record.server import CarlaServer

    overrides = parse_set_args(args.set)
    for key, value in (("record.host", args.host), ("record.port", args.port), ("record.tm_port", args.tm_port),
                       ("record.timeout_s", args.timeout),
                       ("record.load_timeout_s", args.load_timeout), ("record.mode", args.mode),
                       ("generate.vehicles_per_km", args.vehicles_per_km), ("generate.pedestrians_per_km", args.pedestrians_per_km)):
        if value is not None:
            overrides[key] = value
    cfg = resolve(args.preset, overrides)
    ids = sorted({i for group in args.route_ids for i in group}) if args.route_ids else None
    job = RecordJob(
        town=args.town, out=args.out, routes_file=args.routes, route_ids=ids, spacing_m=args.spacing,
        procedural=args.procedural, xodr_file=args.xodr, tm_port=cfg.record.tm_port,
    )
    if job.routes_file is not None and not job.routes_file.is_file():
        from bevbench.errors import BevbenchError

        raise BevbenchError("no such routes file", path=job.routes_file, field="--routes")
    with CarlaServer(cfg.record.host, cfg.record.port, cfg.record.timeout_s, load_timeout_s=cfg.record.load_timeout_s) as server:
        results = record(server, job, cfg, show_progress=not args.no_progress)
    new = sum(r.new_frames for r in results)
    total = sum(r.frames for r in results)
    skipped = sum(r.skipped for r in results)
    print(f"recorded {len(results)} routes of {args.town} into {args.out}: {total} frames ({new} new, {skipped} routes already complete)")
    if new and (cfg.generate.vehicles_per_km or cfg.generate.pedestrians_per_km):
        from bevbench.data import format as fmt

        t = fmt.read_manifest(args.out).get("traffic", {}).get(args.town, {})
        print(f"traffic: {t.get('vehicles', 0)} vehicles, {t.get('pedestrians', 0)} pedestrians (spawned with seed {t.get('seed')}, destroyed at the end)")
    return 0
