"""``bevbench generate``: render a dataset (format v1) from procedural towns or real OpenDRIVE maps."""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "generate",
        help="render a camera/BEV dataset (format v1) from the towns and routes of a preset",
        description="Render every split's routes (config generate.train/val/test) into DIR. Deterministic for a "
        "seed, atomic and resumable: rerun the same command after an interruption.",
    )
    p.add_argument("--preset", default="paper", help="smoke | quick | paper (default: paper)")
    p.add_argument("--out", required=True, help="dataset folder")
    p.add_argument("--seed", type=int, default=None, help="generate.seed (lighting/weather variation)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (generate.workers); output is the same for any value")
    p.add_argument("--xodr-dir", default=None, help="folder of <Town>.xodr files (real maps) instead of the procedural towns")
    p.add_argument("--routes", action="append", default=None, metavar="XML",
                   help="leaderboard route XML for the towns (default: the towns' embedded routes); repeat for several "
                   "files, e.g. routes_training.xml (Town01) and routes_testing.xml (Town02)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any config key, e.g. generate.frames_train=100")
    p.add_argument("--no-texture-cache", action="store_true", help="do not cache ground textures in $BEVBENCH_CACHE (~/.cache/bevbench)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from bevbench.config import parse_set_args, resolve
    from bevbench.data.generate import generate_dataset

    overrides = parse_set_args(args.set)
    if args.seed is not None:
        overrides["generate.seed"] = args.seed
    if args.workers is not None:
        overrides["generate.workers"] = args.workers
    cfg = resolve(args.preset, overrides)
    console = Console(stderr=True)
    res = generate_dataset(cfg, args.out, xodr_dir=args.xodr_dir, routes_file=args.routes, progress=not args.quiet,
                           texture_cache=None if args.no_texture_cache else "default", console=console)
    table = Table(title=f"dataset {args.out} (preset {cfg.preset}, seed {cfg.generate.seed})")
    for col in ("split", "routes", "frames", "images", "files", "size"):
        table.add_column(col, justify="right" if col != "split" else "left")
    total = {"routes": 0, "frames": 0, "images": 0, "files": 0, "bytes": 0}
    for split, s in res["summary"].items():
        table.add_row(split, str(s["routes"]), f"{s['frames']:,}", f"{s['images']:,}", f"{s['files']:,}", _size(s["bytes"]))
        for k in total:
            total[k] += s[k]
    table.add_row("total", str(total["routes"]), f"{total['frames']:,}", f"{total['images']:,}", f"{total['files']:,}", _size(total["bytes"]))
    Console().print(table)
    n = res["rendered_frames"]
    rate = n / res["seconds"] if res["seconds"] > 0 else 0.0
    console.print(f"rendered {n:,} frames now ({rate:.1f} frames/s over {res['seconds']:.1f} s including setup)")
    return 0


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return f"{n:.1f} GB"
