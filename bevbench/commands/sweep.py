"""``bevbench sweep``: train and evaluate the study's grid under one parent MLflow run (resumable)."""
from __future__ import annotations

import argparse

from bevbench.console import add_verbose_argument
from bevbench.data.cli_args import add_loader_arguments, loader_overrides

#: CLI hardware flags -> config keys (passed through to every child's Lightning Trainer).
HARDWARE_FLAGS = {"accelerator": "train.accelerator", "devices": "train.devices", "num_nodes": "train.num_nodes",
                  "strategy": "train.strategy", "precision": "train.precision", "runs_dir": "train.runs_dir"}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="train + evaluate the model grid (CVT/UNet x cameras x loss) as nested MLflow runs; resumable",
        description="Train every grid entry (cfg.sweep.grid) at every seed as a child of one parent MLflow run, "
        "evaluate each on the sweep's test splits, and skip/resume what an earlier (killed) run of the same "
        "command already did. See docs/sweep.md.",
    )
    p.add_argument("--preset", default="paper", help="smoke | quick | paper (default: paper, the study's protocol)")
    p.add_argument("--data", required=True, metavar="DIR", help="dataset folder (format v1)")
    p.add_argument("--grid", default=None, metavar="NAME",
                   help="named grid: study (default: the study's six models) | extended (the six + lift-focal-3cam, "
                   "lift-focal-4cam, lift-l1-4cam); sweep.grid=[...] sets any other")
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these grid entries, e.g. cvt-l1-4cam")
    p.add_argument("--seeds", nargs="+", type=int, metavar="S", help="seeds (the grid is repeated per seed)")
    p.add_argument("--tracking-uri", help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI or sqlite:///mlflow.db)")
    p.add_argument("--accelerator", help="Lightning accelerator: auto | cpu | gpu | ...")
    p.add_argument("--devices", help="Lightning devices: auto | N | list")
    p.add_argument("--num-nodes", type=int, help="Lightning num_nodes (multi-node DDP)")
    p.add_argument("--strategy", help="Lightning strategy: auto | ddp | ...")
    p.add_argument("--precision", help="Lightning precision: 32-true (default) | bf16-mixed | 16-mixed | ...")
    p.add_argument("--runs-dir", help="checkpoint root (train.runs_dir)")
    p.add_argument("--set", action="append", nargs="+", default=[], metavar="KEY=VALUE",
                   help="dotted config override, e.g. --set train.lr=1e-3 'sweep.grid=[...]'")
    p.add_argument("--dry-run", action="store_true", help="print the sweep key and the children; train nothing")
    add_loader_arguments(p)  # --resample segment, --skip-bad, ... for every child
    add_verbose_argument(p)
    p.set_defaults(func=run)


def grid_override(name: str | None) -> dict:
    """``--grid NAME`` as the override ``sweep.grid`` (the named grid's entries); None: nothing."""
    if name is None:
        return {}
    from bevbench.config import GRIDS
    from bevbench.errors import unknown_name

    if name not in GRIDS:
        raise unknown_name("--grid", name, list(GRIDS))
    return {"sweep.grid": [dict(e) for e in GRIDS[name]]}


def run(args: argparse.Namespace) -> int:
    import signal
    import threading

    from rich.console import Console

    from bevbench.config import parse_set_args, resolve

    user = {**loader_overrides(args), **grid_override(args.grid), **parse_set_args([item for group in args.set for item in group])}
    if args.seeds:
        user["sweep.seeds"] = ",".join(str(s) for s in args.seeds)
    hardware = {key: getattr(args, flag) for flag, key in HARDWARE_FLAGS.items() if getattr(args, flag) is not None}
    cfg = resolve(args.preset, {**user, **hardware})
    console = Console(stderr=True)
    if args.dry_run:
        return _dry_run(cfg, args, user, console)

    from bevbench.sweep import run_sweep

    if threading.current_thread() is threading.main_thread():  # SIGTERM -> clean KILLED statuses, like Ctrl-C
        signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(SystemExit(143)))
    summary = run_sweep(cfg, args.data, only=args.only, overrides=user, tracking_uri=args.tracking_uri, console=console)
    if "done" in summary:
        print(f"sweep {summary['sweep_key']}: parent run {summary['parent_run_id']}, "
              f"{summary['done']}/{summary['total']} children done; summary in {summary['sweep_dir']}/sweep.json")
    return 0


def _dry_run(cfg, args, user, console) -> int:
    from pathlib import Path

    from bevbench.sweep import dataset_id, eval_splits, plan_children, sweep_key

    children = plan_children(cfg, args.only)
    key = sweep_key(cfg, user, dataset_id(args.data))
    console.print(f"sweep key {key}; checkpoints in {Path(cfg.train.runs_dir) / cfg.sweep.dir / key}")
    console.print("test splits: " + ", ".join(f"{n} = {s}" for n, s in eval_splits(cfg)))
    for child in children:
        console.print(f"  {child.key}: {child.entry.overrides}")
    return 0
