"""The sweep's state in MLflow: tags, searches, the one parent run per sweep key, the parent's final status.

Several processes or machines may run parts of one sweep at once against one tracking server (or one sqlite
file), each with its own ``--only`` subset (docs/sweep.md, "Scaling out"). What they share lives here:

* **The parent** (:func:`find_or_create_parent`): every parent run of a sweep carries the tag
  ``bevbench.sweep_key``; whoever finds none creates one. Two workers starting together may both create one, so a
  creator waits :data:`PARENT_SETTLE_S` for rival candidates to become visible, then every worker elects the
  **smallest run id** among the active parents of that key: the same answer on every machine, whatever their
  clocks (start times are set by the clients). Losers delete their own candidate (MLflow trash) and any worker
  deletes a losing candidate that has no child runs, so exactly one parent survives.
* **The parent's status** (:func:`finish_parent`): FINISHED once every child of the grid is done, SCHEDULED
  while some are still to run (elsewhere), re-checked after writing so that two workers finishing together
  cannot leave a complete sweep SCHEDULED.
"""
from __future__ import annotations

import json
import time
from typing import Any

from bevbench.config import Config

TAG_SWEEP = "bevbench.sweep"
TAG_KEY = "bevbench.sweep_key"
TAG_CHILD = "bevbench.sweep.child"
TAG_STAGE = "bevbench.sweep.stage"
TAG_PROGRESS = "bevbench.sweep.progress"
TAG_PARENT = "mlflow.parentRunId"
#: After creating a parent, how long to wait for other workers' simultaneous candidates to show (seconds).
PARENT_SETTLE_S = 1.0
METRIC_CHANNELS = ("road", "lane", "route")


def experiment_id(client, name: str, uri: str) -> str:
    """Id of experiment ``name`` (created if missing; safe against a concurrent creation)."""
    from bevbench.training.tracking import ensure_experiment

    return ensure_experiment(client, name, uri)


def search(client, exp_id: str, filter_string: str) -> list:
    """Every active run of ``exp_id`` matching ``filter_string``, oldest first (all pages)."""
    from mlflow.entities import ViewType

    runs, token = [], None
    while True:
        page = client.search_runs(
            [exp_id], filter_string, run_view_type=ViewType.ACTIVE_ONLY, max_results=1000,
            order_by=["attributes.start_time ASC"], page_token=token,
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def children_of(client, exp_id: str, parent_id: str) -> list:
    """The active child runs of a parent run."""
    return search(client, exp_id, f"tags.`{TAG_PARENT}` = '{parent_id}'")


def stage(run) -> str:
    """The child's stage tag: ``training`` -> ``trained`` -> ``done`` (empty if unset)."""
    return run.data.tags.get(TAG_STAGE, "")


def missing_splits(run, splits: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """The ``(split, spec)`` pairs whose ``{split}/iou_*`` metrics the run lacks."""
    metrics = run.data.metrics
    return [(n, s) for n, s in splits if not all(f"{n}/iou_{c}" in metrics for c in METRIC_CHANNELS)]


def _parents(client, exp_id: str, key: str) -> list:
    return search(client, exp_id, f"tags.`{TAG_KEY}` = '{key}' and tags.`{TAG_SWEEP}` = '1'")


def _elect(client, exp_id: str, candidates: list) -> str:
    """The smallest run id wins; losing candidates without children are deleted (they belong to nobody)."""
    from mlflow.exceptions import MlflowException

    ids = sorted(r.info.run_id for r in candidates)
    for loser in ids[1:]:
        if not children_of(client, exp_id, loser):
            try:
                client.delete_run(loser)
            except MlflowException:  # deleted meanwhile by its own creator
                pass
    return ids[0]


def find_or_create_parent(client, exp_id: str, key: str, *, run_name: str, tags: dict[str, str],
                          params: dict[str, Any]) -> tuple[str, bool]:
    """The parent run of sweep ``key``: ``(run_id, created)``; exactly one survives a creation race."""
    from mlflow.entities import Param
    from mlflow.exceptions import MlflowException

    found = _parents(client, exp_id, key)
    if found:
        return _elect(client, exp_id, found), False
    run = client.create_run(exp_id, run_name=run_name, tags={**tags, TAG_SWEEP: "1", TAG_KEY: key})
    mine = run.info.run_id
    client.log_batch(mine, params=[Param(k, str(v)[:6000]) for k, v in params.items()])
    time.sleep(PARENT_SETTLE_S)  # let a rival worker's simultaneous candidate become visible
    winner = _elect(client, exp_id, _parents(client, exp_id, key))
    if winner != mine:  # lost the race: use the winner, drop ours (if _elect did not already)
        try:
            client.delete_run(mine)
        except MlflowException:
            pass
        return winner, False
    return mine, True


def parent_params(cfg, data_dir, overrides: dict, key: str) -> dict[str, str]:
    """The parent run's params: what the sweep computes (its identity, readable)."""
    return {
        "preset": cfg.preset,
        "grid": json.dumps(cfg.sweep.grid, sort_keys=True),
        "seeds": json.dumps(cfg.sweep.seeds),
        "evaluate": json.dumps(cfg.sweep.evaluate),
        "data": str(data_dir),
        "overrides": json.dumps({k: str(v) for k, v in sorted(overrides.items())}),
        "sweep_key": key,
    }


def count_done(client, exp_id: str, parent_id: str, child_keys: list[str], splits) -> tuple[int, dict]:
    """``(number of grid children done with every split evaluated, {child key: run})``."""
    runs = {r.data.tags.get(TAG_CHILD): r for r in children_of(client, exp_id, parent_id)}
    done = sum(1 for k in child_keys if k in runs and stage(runs[k]) == "done" and not missing_splits(runs[k], splits))
    return done, runs


def finish_parent(client, exp_id: str, parent_id: str, child_keys: list[str], splits) -> tuple[int, dict]:
    """Set the parent FINISHED (all of ``child_keys`` done) or SCHEDULED; returns :func:`count_done`'s answer.

    Another worker may finish its last child between our count and our write; counting again after writing
    SCHEDULED and then writing FINISHED makes the last writer see every child.
    """
    done, runs = count_done(client, exp_id, parent_id, child_keys, splits)
    total = len(child_keys)
    if done < total:
        client.set_tag(parent_id, TAG_PROGRESS, f"{done}/{total}")
        client.set_terminated(parent_id, "SCHEDULED")
        done, runs = count_done(client, exp_id, parent_id, child_keys, splits)
    client.set_tag(parent_id, TAG_PROGRESS, f"{done}/{total}")
    if done == total:
        client.set_terminated(parent_id, "FINISHED")
    return done, runs


def resolve_tracking_uri(explicit: str | None, cfg: Config) -> str:
    """--tracking-uri > ``train.tracking_uri`` > $MLFLOW_TRACKING_URI > ``sqlite:///<cwd>/mlflow.db``.

    The rule is :func:`bevbench.training.tracking.resolve_tracking_uri`'s (one rule for train, sweep, ui).
    """
    from bevbench.training.tracking import resolve_tracking_uri as rule

    return rule(explicit or cfg.train.tracking_uri or None)
