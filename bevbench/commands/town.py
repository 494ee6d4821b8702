"""``bevbench town export|check|show``: write a procedural town, check routes against a map, draw a town map."""
from __future__ import annotations

import argparse

#: limits of ``town check`` (metres): dense point to nearest driving-lane centre, and step between dense points
MAX_LANE_DISTANCE_M = 1.0
MAX_STEP_M = 2.0


def register(subparsers) -> None:
    p = subparsers.add_parser("town", help="towns: export a procedural town, check routes, draw a town map")
    sub = p.add_subparsers(dest="town_command", metavar="ACTION")
    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])

    e = sub.add_parser("export", help="write an embedded procedural town as OpenDRIVE (.xodr)")
    e.add_argument("--town", required=True, help="Town01 or Town02")
    e.add_argument("--out", required=True, help="output .xodr path")
    e.set_defaults(func=_export)

    c = sub.add_parser("check", help="densify routes on a map; per route: length, max lane-centre distance, max step")
    c.add_argument("--xodr", required=True, help="OpenDRIVE file")
    c.add_argument("--routes", required=True, help="leaderboard 1.0 route XML")
    c.add_argument("--town", default=None, help="town name the routes refer to (default: the .xodr file's stem)")
    c.set_defaults(func=_check)

    s = sub.add_parser("show", help="draw the town map with its routes (train red, validation blue, test green)")
    s.add_argument("--town", required=True, help="town name (Town01/Town02 procedural unless --xodr)")
    s.add_argument("--xodr", default=None, help="OpenDRIVE file (default: the embedded procedural town)")
    s.add_argument("--routes", default=None, help="route XML (default: the town's embedded routes)")
    s.add_argument("--out", required=True, help="output PNG")
    s.set_defaults(func=_show)

    lb = sub.add_parser("labels", help="draw one frame's BEV targets under the study and painted label conventions")
    lb.add_argument("--town", required=True, help="town name (Town01/Town02 procedural unless --xodr)")
    lb.add_argument("--xodr", default=None, help="OpenDRIVE file (default: the embedded procedural town)")
    lb.add_argument("--routes", default=None, help="route XML (default: the town's embedded routes)")
    lb.add_argument("--route", type=int, default=0, help="route id (default 0)")
    lb.add_argument("--s", type=float, default=None, help="metres along the route (default: the first turn)")
    lb.add_argument("--out", required=True, help="output PNG")
    lb.set_defaults(func=_labels)


def _export(args: argparse.Namespace) -> int:
    from bevbench.data.format import atomic_write_text
    from bevbench.towns import embedded_xodr

    atomic_write_text(args.out, embedded_xodr(args.town))
    print(f"wrote {args.out}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from pathlib import Path

    import carla
    import numpy as np

    from bevbench.errors import BevbenchError
    from bevbench.towns import load_town
    from bevbench.towns.routes import make_route, read_routes_xml

    name = args.town or Path(args.xodr).stem
    town = load_town(name, xodr=args.xodr)
    specs = [r for r in read_routes_xml(args.routes) if r["town"] == name]
    if not specs:
        raise BevbenchError(f"no route with town={name!r}", path=args.routes, field="route.town")
    failed = 0
    print(f"{'route':>5} {'length_m':>9} {'max_lane_dist_m':>15} {'max_step_m':>10}  status")
    for spec in specs:
        try:
            r = make_route(town, spec["id"], spec["keypoints"], spec["weather"], args.routes)
        except BevbenchError as exc:
            print(f"{spec['id']:>5} {'-':>9} {'-':>15} {'-':>10}  FAIL {exc}")
            failed += 1
            continue
        dist = []
        for (x, y), z in zip(r.xy, r.z):
            wp = town.carla_map.get_waypoint(carla.Location(float(x), float(y), float(z)), project_to_road=True, lane_type=carla.LaneType.Driving)
            loc = wp.transform.location
            dist.append(np.hypot(loc.x - x, loc.y - y))
        dmax = float(np.max(dist))
        smax = float(np.max(np.linalg.norm(np.diff(r.xy, axis=0), axis=1)))
        ok = dmax <= MAX_LANE_DISTANCE_M and smax <= MAX_STEP_M
        failed += not ok
        print(f"{r.route_id:>5} {r.length_m:>9.1f} {dmax:>15.3f} {smax:>10.3f}  {'ok' if ok else 'FAIL'}")
    print(f"{len(specs) - failed}/{len(specs)} routes ok (limits: lane distance <= {MAX_LANE_DISTANCE_M} m, step <= {MAX_STEP_M} m)")
    return 1 if failed else 0


def _show(args: argparse.Namespace) -> int:
    from bevbench.towns import load_routes, load_town
    from bevbench.towns.plot import plot_town

    town = load_town(args.town, xodr=args.xodr)
    routes = load_routes(town, args.routes)
    plot_town(town, routes, args.out)
    print(f"wrote {args.out}")
    return 0


def _labels(args: argparse.Namespace) -> int:
    import numpy as np

    from bevbench.towns import load_routes, load_town
    from bevbench.towns.plot import plot_label_conventions

    town = load_town(args.town, xodr=args.xodr)
    route = load_routes(town, args.routes, [args.route])[0]
    s = args.s
    if s is None:  # a little before the first turn, so the picture shows a bend
        turns = np.flatnonzero(route.segment == "turn")
        s = float(max(0.0, route.s[turns[0]] - 12.0)) if len(turns) else route.length_m / 2
    plot_label_conventions(town, route, float(s), args.out)
    print(f"wrote {args.out}")
    return 0
