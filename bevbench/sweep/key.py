"""The sweep key: a hash of what a sweep computes (preset, overrides, resolved config, grid, seeds, test splits,
dataset), by which a rerun finds its parent run again (tag ``bevbench.sweep_key``)."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from bevbench.config import Config

#: Dotted keys that do not change what a sweep computes (hardware, bookkeeping): left out of the sweep key.
NON_IDENTITY_KEYS = frozenset(
    {
        "train.accelerator", "train.devices", "train.num_nodes", "train.strategy", "train.precision",
        "train.tracking_uri", "train.runs_dir", "train.experiment", "loader.workers", "sweep.dir", "sweep.grid", "sweep.seeds",
        "sweep.evaluate",
    }
)


def dataset_id(data_dir: str | Path) -> str:
    """SHA-256 of the dataset's manifest (canonical JSON): the same data gives the same id on any machine."""
    from bevbench.data.format import read_manifest

    meta = read_manifest(data_dir)
    return hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()


def sweep_key(cfg: Config, overrides: dict[str, Any] | None, data_id: str) -> str:
    """Hash (16 hex) of what a sweep computes: preset, user overrides, the resolved config (so a changed preset
    definition, e.g. after an upgrade, starts a new sweep instead of reusing runs made with other settings),
    grid, seeds, test splits, dataset. Hardware and tracking keys (``NON_IDENTITY_KEYS``) are left out."""
    ident = {
        "preset": cfg.preset,
        "config": {k: v for k, v in cfg.flat().items() if k not in NON_IDENTITY_KEYS},
        "overrides": {k: str(v) for k, v in sorted((overrides or {}).items()) if k not in NON_IDENTITY_KEYS},
        "grid": cfg.sweep.grid,
        "seeds": [int(s) for s in cfg.sweep.seeds],
        "evaluate": list(cfg.sweep.evaluate),
        "data": data_id,
    }
    return hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()[:16]

