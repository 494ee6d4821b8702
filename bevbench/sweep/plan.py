"""The hand-over from a DDP sweep's rank 0 to its other ranks: ``plan.json`` in the sweep folder.

Lightning starts the other ranks of ``--strategy ddp`` by re-running ``bevbench sweep ...`` (SLURM's ``srun``
starts them all at once). Only global rank 0 reads or writes MLflow; before its first training it writes the
ordered list of trainings of this invocation (config, run name, resume flag, tags, parent run), and every other
rank calls ``train`` with exactly those arguments, in that order, and never ``evaluate``. Inside ``train`` a
non-zero rank waits for the child's ``run.json`` and attaches to the run rank 0 created
(:mod:`bevbench.training.run`); after each fit the process group is torn down, so rank 0 evaluates on one device
while the others wait for the next child's ``run.json``.

A rank started by Lightning inherits ``$BEVBENCH_SWEEP_INVOCATION`` and waits for the plan of exactly that
invocation; a rank started by SLURM takes a plan written at most two minutes before it started.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Callable

PLAN_FILE = "plan.json"
PLAN_ENV = "BEVBENCH_SWEEP_INVOCATION"
PLAN_WAIT_S = 600.0  # how long a non-zero rank waits for rank 0's plan.json
PLAN_SLACK_S = 120.0  # a plan this much older than a SLURM-started rank still counts as its invocation's


def write_plan(path: Path, invocation: str, parent_id: str, trainings: list[dict[str, Any]]) -> None:
    """Rank 0: the trainings of this invocation (``child``, ``run_name``, ``resume``, ``tags``, ``config``)."""
    from bevbench.io import atomic_write_json

    atomic_write_json(path, {"invocation": invocation, "created": time.time(), "parent_run_id": parent_id,
                             "trainings": trainings})


def read_plan(path: Path, started: float) -> dict:
    """Non-zero rank: wait (bounded; given up when the launcher exits) for rank 0's plan of this invocation."""
    from bevbench.training.distributed import wait_for_file

    want = os.environ.get(PLAN_ENV)

    def ours(p: Path) -> bool:
        try:
            plan = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            return False
        return plan.get("invocation") == want if want else plan.get("created", 0) >= started - PLAN_SLACK_S

    wait_for_file(path, ours, timeout_s=PLAN_WAIT_S, what="sweep plan", field="train.runs_dir")
    return json.loads(path.read_text())


def follow_plan(path: Path, data_dir: Path, train_fn: Callable[..., dict], started: float) -> dict:
    """Non-zero rank: run rank 0's trainings with the same arguments; returns the parent run id."""
    from bevbench.config import Config

    plan = read_plan(path, started)
    for item in plan["trainings"]:
        train_fn(Config.from_dict(item["config"]), data_dir, run_name=item["run_name"],
                 parent_run_id=plan["parent_run_id"], resume=item["resume"], tags=item["tags"])
    return plan
