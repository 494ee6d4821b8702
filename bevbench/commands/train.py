"""``bevbench train``: train one registered model (CVT, UNet, lift, ...) on a dataset folder, tracked in MLflow."""
from __future__ import annotations

from pathlib import Path

from bevbench.console import add_verbose_argument
from bevbench.data.cli_args import add_loader_arguments, loader_overrides


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help="train CVT or UNet on a dataset (MLflow tracking, checkpoints in runs/<run name>/)",
        description="Train one model on the dataset's training routes, validating on its validation routes. "
        "Checkpoints (best.ckpt by val/loss, last.ckpt) go to <train.runs_dir>/<run name>/; metrics, the config, "
        "checkpoints and per-epoch prediction figures go to MLflow. --resume continues a killed run.",
    )
    p.add_argument("--model", default=None, help="a registered model (`bevbench models` lists them; default: the preset's model.name)")
    p.add_argument("--cameras", default=None, help="3 | 4 (default: the preset's loader.cameras)")
    p.add_argument("--loss", default=None, help="focal | l1 (default: the preset's train.loss)")
    p.add_argument("--preset", default="paper", help="config preset: smoke | quick | paper (default: paper)")
    p.add_argument("--data", type=Path, required=True, help="dataset folder (bevbench generate / record)")
    p.add_argument("--epochs", type=int, default=None, help="train.epochs")
    p.add_argument("--seed", type=int, default=None, help="train.seed (run name gets -s<seed> when not 0)")
    p.add_argument("--run-name", default=None, help="run and folder name (default: {model}-{loss}-{n}cam[-s{seed}])")
    p.add_argument("--tracking-uri", default=None, help="MLflow URI (default: $MLFLOW_TRACKING_URI, else sqlite:///<cwd>/mlflow.db)")
    p.add_argument("--resume", action="store_true", help="continue the run in the run folder from last.ckpt (same MLflow run)")
    p.add_argument("--accelerator", default=None, help="train.accelerator: auto | cpu | gpu | ...")
    p.add_argument("--devices", default=None, help="train.devices: auto | N | 0,1")
    p.add_argument("--num-nodes", type=int, default=None, help="train.num_nodes")
    p.add_argument("--strategy", default=None, help="train.strategy: auto | ddp | ...")
    p.add_argument("--precision", default=None,
                   help="train.precision: 32-true | bf16-mixed (CPU, Ampere+ GPUs) | 16-mixed (older GPUs) | ...")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any config key, e.g. train.lr=1e-3 (repeatable)")
    add_loader_arguments(p)  # --resample segment, --skip-bad, --camera-names, ...
    add_verbose_argument(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Handler: resolve the config, train, print a summary. Returns 0."""
    from rich.console import Console

    from bevbench.config import parse_set_args, resolve
    from bevbench.training.run import train

    overrides = {
        "model.name": args.model,
        "loader.cameras": args.cameras,
        "train.loss": args.loss,
        "train.epochs": args.epochs,
        "train.seed": args.seed,
        "train.tracking_uri": args.tracking_uri,
        "train.accelerator": args.accelerator,
        "train.devices": args.devices,
        "train.num_nodes": args.num_nodes,
        "train.strategy": args.strategy,
        "train.precision": args.precision,
    }
    overrides.update(loader_overrides(args))
    overrides.update(parse_set_args(args.set))
    cfg = resolve(args.preset, overrides)
    res = train(cfg, args.data, run_name=args.run_name, resume=args.resume)
    console = Console()
    console.print(f"[bold]{res['run_name']}[/bold]  run {res['run_id']}  ({res['steps']} steps, {res['train_seconds']:.0f} s)")
    for key in ("val/loss", *[f"val/iou_{c}" for c in cfg.bev.channels]):
        if key in res["metrics"]:
            console.print(f"  {key:14s} {res['metrics'][key]:.4f}")
    console.print(f"  best: {res['best_checkpoint']}\n  last: {res['last_checkpoint']}\n  tracking: {res['tracking_uri']}")
    return 0
