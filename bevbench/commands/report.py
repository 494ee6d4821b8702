"""``bevbench report``: the tables and figures of a sweep on one town (see :mod:`bevbench.report.build`)."""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report",
        help="tables and figures of a sweep on one town (reads MLflow)",
        description="Write the study's tables (Markdown, LaTeX, CSV) and figures for one town of a sweep into "
        "reports/<sweep>/<town>/ (or --out) and log them onto the sweep's parent run.",
    )
    p.add_argument("--town", required=True, help="Town01 (validation route) or Town02 (test routes): the evaluated split")
    p.add_argument("--sweep", default=None, metavar="RUN_ID", help="parent run id of the sweep (default: the latest sweep)")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default: reports/<sweep id>/<town>/)")
    p.add_argument("--data", default=None, metavar="DIR", help="dataset folder (default: the one recorded on the sweep)")
    p.add_argument("--route", type=int, default=None, help="route id for the frame and route figures (default: that of the default frame)")
    p.add_argument("--frame", type=int, default=None,
                   help="frame number for Table 1 and the inference grid (default: a T-junction frame, else a junction frame, else mid-route)")
    p.add_argument("--models", nargs="+", default=None, metavar="MODEL",
                   help="models for loss curves / route figure, e.g. cvt-l1-4cam (default: all / the best run of each model)")
    p.add_argument("--speed-frames", type=int, default=5,
                   help="frames per timed round at batch 1; each architecture is timed once, best of 5 rounds (default 5)")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else sqlite:///./mlflow.db)")
    p.add_argument("--no-log", action="store_true", help="do not log the report onto the sweep's parent run")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bevbench.errors import BevbenchError
    from bevbench.report.build import build_report

    if args.speed_frames < 1:
        raise BevbenchError("must be >= 1", field="--speed-frames")
    result = build_report(
        args.town,
        sweep_id=args.sweep,
        out=args.out,
        data_dir=args.data,
        frame=args.frame,
        route=args.route,
        models=args.models,
        tracking_uri=args.tracking_uri,
        speed_frames=args.speed_frames,
        log_to_mlflow=not args.no_log,
        progress=True,
    )
    print(result.summary)
    for note in result.notes:
        print(f"note: {note}")
    print(f"wrote {len(result.files)} files to {result.out_dir}" + ("" if args.no_log else f" and logged them onto run {result.sweep.parent_id}"))
    return 0
