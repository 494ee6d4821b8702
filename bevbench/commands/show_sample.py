"""``bevbench show-sample DIR --frame N --out sample.png``: one frame's inputs and targets in one figure."""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser("show-sample", help="draw one frame: camera images, trajectory raster and the BEV targets (paper Fig. 3; vehicle / pedestrian too when stored)")
    p.add_argument("dir", help="dataset folder")
    p.add_argument("--frame", type=int, required=True, help="frame number within the route")
    p.add_argument("--town", default=None, help="town (default: the first town in the dataset)")
    p.add_argument("--route", type=int, default=None, help="route id (default: the town's first route)")
    p.add_argument("--out", required=True, help="output PNG")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from bevbench.data.sample_figure import show_sample

    path = show_sample(args.dir, args.frame, args.out, town=args.town, route=args.route)
    print(f"wrote {path}")
    return 0
