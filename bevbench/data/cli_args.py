"""Data-loading flags shared by the commands that load data (train, evaluate, sweep): one spelling everywhere.

``add_loader_arguments(parser)`` adds the flags; ``loader_overrides(args)`` turns the ones given into dotted
config overrides for :func:`bevbench.config.resolve` (flags left out leave the preset's values). Import-light:
no torch here, so command modules can use it at import time.
"""
from __future__ import annotations

import argparse
from typing import Any

#: flag dest -> config key
FLAG_KEYS = {
    "camera_names": "loader.camera_names",
    "resample": "loader.resample",
    "skip_bad": "loader.skip_bad",
    "verify": "loader.verify",
    "augment": "loader.augment",
    "batch_size": "loader.batch_size",
    "workers": "loader.workers",
    "train_routes": "loader.train",
    "val_routes": "loader.val",
    "test_routes": "loader.test",
}


def add_loader_arguments(parser: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """Add ``--camera-names --resample --skip-bad --verify --no-augment --batch-size --workers --train/val/test-routes``."""
    g = parser.add_argument_group("data loading")
    g.add_argument("--camera-names", default=None, metavar="NAMES", help="loader.camera_names: comma list, e.g. front,rear (overrides --cameras)")
    g.add_argument("--resample", default=None, choices=("none", "segment"), help="loader.resample: 'segment' draws straight/turn/junction frames equally often")
    g.add_argument("--skip-bad", action="store_true", default=None,
                   help="loader.skip_bad: skip frames with missing, corrupt or changed (checksum) files (logged) instead of failing")
    g.add_argument("--verify", action="store_true", default=None, help="loader.verify: check every file read against its route's checksums")
    g.add_argument("--no-augment", dest="augment", action="store_false", default=None, help="loader.augment off (photometric training augmentation)")
    g.add_argument("--batch-size", type=int, default=None, help="loader.batch_size")
    g.add_argument("--workers", type=int, default=None, help="loader.workers (DataLoader worker processes)")
    g.add_argument("--train-routes", default=None, metavar="SPEC", help="loader.train, e.g. Town01:01-09")
    g.add_argument("--val-routes", default=None, metavar="SPEC", help="loader.val, e.g. Town01:00")
    g.add_argument("--test-routes", default=None, metavar="SPEC", help="loader.test, e.g. Town02:00-09")
    return g


def loader_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """Dotted overrides (``{"loader.resample": "segment", ...}``) for the loader flags given on the command line."""
    out: dict[str, Any] = {}
    for dest, key in FLAG_KEYS.items():
        value = getattr(args, dest, None)
        if value is not None:
            out[key] = value
    return out
