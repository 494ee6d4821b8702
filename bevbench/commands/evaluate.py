"""``bevbench evaluate``: evaluate a trained run's best checkpoint on a town or route list."""
from __future__ import annotations

from pathlib import Path

from bevbench.console import add_verbose_argument


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="evaluate a training run on a town / routes (per-frame IoU parquet + summary to the run)",
        description="Load a run's best checkpoint and logged config, evaluate on every route of --town (or on "
        "--routes), and write dataset-level IoU metrics ({split}/iou_road ... at train.threshold, and "
        "{split}/iou_road_valthr ... at the per-channel thresholds selected once per run on its validation routes), "
        "eval/<split>/per_frame.parquet, summary.json and iou_vs_threshold.csv to that MLflow run.",
    )
    p.add_argument("--run", required=True, help="MLflow run id of a `bevbench train` run")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--town", default=None, help="evaluate on all of this town's routes in the dataset, e.g. Town02")
    where.add_argument("--routes", default=None, help='route list, e.g. "Town02:00-09"')
    p.add_argument("--data", type=Path, required=True, help="dataset folder")
    p.add_argument("--split-name", default=None, help="metric prefix / artifact folder (default: test)")
    p.add_argument("--tracking-uri", default=None, help="MLflow URI (default: $MLFLOW_TRACKING_URI, else sqlite:///<cwd>/mlflow.db)")
    add_verbose_argument(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Handler: evaluate and print the summary table. Returns 0."""
    from rich.console import Console
    from rich.table import Table

    from bevbench.training.run import evaluate

    res = evaluate(args.run, args.data, args.routes or args.town, tracking_uri=args.tracking_uri, split_name=args.split_name)
    split = res["split"]
    table = Table(title=f"run {res['run_id']}  {res['routes']}  ({res['frames']} frames)")
    table.add_column("channel")
    table.add_column("IoU (dataset)", justify="right")
    table.add_column("IoU (mean of frames)", justify="right")
    table.add_column("val threshold", justify="right")
    table.add_column("IoU at it (dataset)", justify="right")
    for name in res["thresholds"]:  # every channel of the run's bev.channels, in order
        table.add_row(name, f"{res['metrics'][f'{split}/iou_{name}']:.4f}", f"{res['summary'][f'frame_mean_iou_{name}']:.4f}",
                      f"{res['thresholds'][name]:.2f}", f"{res['metrics'][f'{split}/iou_{name}_valthr']:.4f}")
    console = Console()
    console.print(table)
    console.print(f"loss {res['metrics'].get(f'{split}/loss', float('nan')):.4f}   per-frame: {res['parquet']}")
    return 0
