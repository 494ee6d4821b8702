"""The sweep runner: the study's grid as one parent MLflow run with one nested child run per (entry, seed).

``bevbench sweep`` calls :func:`run_sweep`. The grid is config (``cfg.sweep``, see
:class:`bevbench.config.SweepConfig`): each entry names a model, camera layout and loss and may carry any
dotted config override. Every child is trained with :func:`bevbench.training.run.train` and then evaluated with
:func:`bevbench.training.run.evaluate` on each split of ``cfg.sweep.evaluate`` (study: ``Town01`` = validation
route 00, ``Town02`` = all Town02 routes), which logs ``{split}/iou_road|iou_lane|iou_route`` (and
``iou_vehicle`` / ``iou_pedestrian`` for an entry whose ``bev.channels`` has them) and the per-frame IoU table to
the child run.

Resuming (the sweep can be SIGKILLed at any moment and the same command rerun):

* The parent run is found again by its **sweep key**, a hash of preset, user overrides, grid, seeds, test
  splits and the dataset's manifest, stored as the tag ``bevbench.sweep_key``. Hardware flags, the tracking
  URI and ``--only`` are not part of the key, so machines with different GPUs or subsets share one parent.
* A child is found by the tags ``mlflow.parentRunId`` and ``bevbench.sweep.child`` (``name/seed=S``). Its
  stage tag ``bevbench.sweep.stage`` moves ``training`` -> ``trained`` -> ``done``; a ``done`` child is skipped,
  a ``trained`` one is only evaluated on the splits whose metrics are missing, any other one is marked KILLED if
  it was left RUNNING and resumed from ``last.ckpt`` in its own MLflow run (``train(resume=True)``). A child
  killed before its first checkpoint has nothing to resume: its run is marked KILLED and deleted (MLflow
  trash) and it is trained afresh, so no duplicate and no orphan is left.
* Checkpoints live in ``<train.runs_dir>/<sweep.dir>/<key>/seed-<S>/<run name>/``; ``sweep.json`` there is a
  human-readable summary (MLflow is the source of truth).

Distributed training (``--strategy ddp --devices N``, ``--num-nodes``): Lightning starts the other ranks by
re-running the same command. Only global rank 0 reads or writes sweep state; it writes ``plan.json`` (the
ordered list of trainings) before training and the other ranks follow that plan, calling ``train`` with the
same arguments and never ``evaluate`` (:mod:`bevbench.sweep.plan`). Multi-node runs therefore need
``train.runs_dir`` on a shared file system.

Several workers on one tracking server (or sqlite file), each with its own ``--only`` subset, share one parent
run: :mod:`bevbench.sweep.tracking` elects exactly one parent per sweep key and sets its final status.

The package, bottom up: :mod:`~bevbench.sweep.grid` (entries, children, splits), :mod:`~bevbench.sweep.key`
(the sweep key), :mod:`~bevbench.sweep.tracking` (MLflow state), :mod:`~bevbench.sweep.plan` (the DDP hand-over)
and :mod:`~bevbench.sweep.runner` (:func:`run_sweep`). Import every name from here (``from bevbench.sweep import
run_sweep``).
"""
from bevbench.sweep.grid import SHORTHANDS, Child, GridEntry, child_config, entry_name, eval_splits, expand_grid, plan_children
from bevbench.sweep.key import NON_IDENTITY_KEYS, dataset_id, sweep_key
from bevbench.sweep.plan import PLAN_ENV, PLAN_FILE, follow_plan, read_plan, write_plan
from bevbench.sweep.runner import EvaluateFn, TrainFn, run_sweep
from bevbench.sweep.tracking import (TAG_CHILD, TAG_KEY, TAG_PARENT, TAG_PROGRESS, TAG_STAGE, TAG_SWEEP, children_of,
                                     count_done, experiment_id, find_or_create_parent, finish_parent, missing_splits,
                                     parent_params, resolve_tracking_uri, search, stage)

__all__ = [
    "NON_IDENTITY_KEYS", "PLAN_ENV", "PLAN_FILE", "SHORTHANDS", "TAG_CHILD", "TAG_KEY", "TAG_PARENT", "TAG_PROGRESS",
    "TAG_STAGE", "TAG_SWEEP", "Child", "EvaluateFn", "GridEntry", "TrainFn", "child_config", "children_of", "count_done",
    "dataset_id", "entry_name", "eval_splits", "expand_grid", "experiment_id", "find_or_create_parent", "finish_parent",
    "follow_plan", "missing_splits", "parent_params", "plan_children", "read_plan", "resolve_tracking_uri", "run_sweep",
    "search", "stage", "sweep_key", "write_plan",
]
