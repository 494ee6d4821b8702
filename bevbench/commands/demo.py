"""``bevbench demo``: the main job end to end on the embedded towns: generate, sweep, report (resumable)."""
from __future__ import annotations

import argparse

from bevbench.console import add_verbose_argument


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="generate a dataset of the embedded towns, run the sweep, write the Town01/Town02 reports",
        description="The main job in one command: `generate` (embedded procedural Town01/Town02), `sweep` (the "
        "study's six models under MLflow) and `report` for Town01 and Town02. Every step resumes: rerun the same "
        "command after a kill. Default preset `quick` is the CPU demo (about 20 minutes on 2 cores); `smoke` "
        "finishes in a few minutes; `paper` is the full protocol for a GPU.",
    )
    p.add_argument("--preset", default="quick", help="smoke | quick | paper (default quick)")
    p.add_argument("--data", default=None, metavar="DIR", help="dataset folder (default data/<preset>)")
    p.add_argument("--grid", default=None, metavar="NAME", help="named grid: study (default) | extended (+ the lift model)")
    p.add_argument("--only", nargs="+", metavar="NAME", help="sweep only these models, e.g. cvt-l1-4cam unet-l1-4cam")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI or sqlite:///mlflow.db)")
    p.add_argument("--workers", type=int, default=None, help="generator worker processes (default: the preset's)")
    add_verbose_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rich.console import Console

    from bevbench.config import resolve
    from bevbench.data.generate import generate_dataset
    from bevbench.report.build import build_report
    from bevbench.commands.sweep import grid_override
    from bevbench.sweep import run_sweep

    console = Console(stderr=True)
    user = grid_override(args.grid)
    cfg = resolve(args.preset, user)
    data = Path(args.data or f"data/{args.preset}")
    console.rule(f"1/3 generate {data} (preset {args.preset})")
    generate_dataset(cfg, data, workers=args.workers, console=console)
    console.rule("2/3 sweep")
    summary = run_sweep(cfg, data, only=args.only, overrides=user, tracking_uri=args.tracking_uri, console=console)
    console.rule("3/3 report")
    for town in ("Town01", "Town02"):
        result = build_report(town, sweep_id=summary["parent_run_id"], data_dir=data, tracking_uri=args.tracking_uri, progress=True)
        console.print(result.summary)
        console.print(f"{town}: {len(result.files)} files in {result.out_dir}")
    console.print("browse the runs with: bevbench ui")
    return 0
