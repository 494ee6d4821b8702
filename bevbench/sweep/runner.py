"""The sweep runner: :func:`run_sweep` trains and evaluates each pending child of the grid under the sweep's
parent MLflow run (rank 0), or follows rank 0's plan (DDP ranks > 0); the package docstring
(:mod:`bevbench.sweep`) has how a sweep resumes."""
from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from bevbench.config import Config
from bevbench.errors import BevbenchError
from bevbench.sweep.grid import Child, child_config, eval_splits, plan_children
from bevbench.sweep.key import dataset_id, sweep_key
from bevbench.sweep.plan import PLAN_ENV, PLAN_FILE, follow_plan, write_plan
from bevbench.sweep.tracking import (TAG_CHILD, TAG_KEY, TAG_STAGE, children_of, experiment_id, find_or_create_parent,
                                     finish_parent, missing_splits, parent_params, resolve_tracking_uri, stage)

TrainFn = Callable[..., dict]
EvaluateFn = Callable[..., dict]


@dataclass
class _Action:
    child: Child
    cfg: Config
    run_id: str | None  # existing child run (None: train creates it)
    train: bool  # needs training
    resume: bool  # train(resume=True) from last.ckpt
    evaluate: list[tuple[str, str]] = field(default_factory=list)  # splits still to evaluate
    status: str = "pending"  # pending | skipped | done


def _rank() -> int:
    """Global rank of this process (0 when not distributed; see :mod:`bevbench.training.distributed`)."""
    from bevbench.training.distributed import global_rank

    return global_rank()


def _tags(child: Child, key: str, where: str) -> dict[str, str]:
    return {TAG_CHILD: child.key, TAG_KEY: key, TAG_STAGE: where, "seed": str(child.seed), "bevbench.grid_entry": child.name}


def _reconcile(client, exp_id: str, parent_id: str, children: list[Child], cfgs: list[Config], splits, key: str, console) -> list[_Action]:
    """Rank 0: compare each child with MLflow and its run folder; clean what cannot be resumed; decide the action."""
    runs = children_of(client, exp_id, parent_id)
    by_child: dict[str, list] = {}
    for run in runs:
        by_child.setdefault(run.data.tags.get(TAG_CHILD, ""), []).append(run)
    rank_stage = {"done": 3, "trained": 2}
    actions = []
    for child, ccfg in zip(children, cfgs):
        cands = by_child.get(child.key, [])
        run_dir = Path(ccfg.train.runs_dir) / child.name
        # several runs for one child (should not happen; e.g. a run deleted and restored): keep the most advanced
        cands.sort(key=lambda r: (rank_stage.get(stage(r), 0), r.info.start_time or 0), reverse=True)
        for dup in cands[1:]:
            console.print(f"[yellow]sweep: {child.key}: duplicate run {dup.info.run_id} deleted[/]")
            if dup.info.status == "RUNNING":
                client.set_terminated(dup.info.run_id, "KILLED")
            client.delete_run(dup.info.run_id)
        run = cands[0] if cands else None
        if run is None:
            if run_dir.exists():  # folder without a live run (run deleted by a user): start clean
                shutil.rmtree(run_dir)
            actions.append(_Action(child, ccfg, None, train=True, resume=False, evaluate=list(splits)))
            continue
        where, rid = stage(run), run.info.run_id
        if where in ("done", "trained"):
            missing = missing_splits(run, splits)
            if where == "done" and not missing:
                actions.append(_Action(child, ccfg, rid, train=False, resume=False, status="skipped"))
                continue
            if run.info.status == "RUNNING":  # killed while evaluating
                client.set_terminated(rid, "KILLED")
            actions.append(_Action(child, ccfg, rid, train=False, resume=False, evaluate=missing))
            continue
        if run.info.status == "RUNNING":  # left RUNNING by a kill: mark it before anything else
            client.set_terminated(rid, "KILLED")
        if _run_file_id(run_dir) == rid:  # train's run.json names this run: resume it (from last.ckpt if any)
            last = run_dir / "last.ckpt"
            console.print(f"sweep: {child.key}: resuming run {rid} from {last if last.is_file() else 'scratch'}")
            actions.append(_Action(child, ccfg, rid, train=True, resume=True, evaluate=list(splits)))
        else:  # killed between creating its run and writing run.json: nothing to resume
            console.print(f"sweep: {child.key}: run {rid} has no run folder; deleted, training afresh")
            client.delete_run(rid)
            if run_dir.exists():
                shutil.rmtree(run_dir)
            actions.append(_Action(child, ccfg, None, train=True, resume=False, evaluate=list(splits)))
    return actions


def _run_file_id(run_dir: Path) -> str | None:
    """The MLflow run id in train's ``run.json`` of a run folder (None if absent or unreadable)."""
    try:
        return json.loads((run_dir / "run.json").read_text()).get("run_id")
    except (FileNotFoundError, json.JSONDecodeError, AttributeError):
        return None


def _plan_trainings(actions: list[_Action], key: str) -> list[dict[str, Any]]:
    return [{"child": a.child.key, "run_name": a.child.name, "resume": a.resume, "tags": _tags(a.child, key, "training"),
             "config": a.cfg.to_dict()} for a in actions if a.train]


def _default_fns() -> tuple[TrainFn, EvaluateFn]:
    from bevbench.training.run import evaluate, train

    return train, evaluate


def run_sweep(
    cfg: Config,
    data_dir: str | Path,
    *,
    only: list[str] | None = None,
    overrides: dict[str, Any] | None = None,
    tracking_uri: str | None = None,
    train_fn: TrainFn | None = None,
    evaluate_fn: EvaluateFn | None = None,
    console=None,
) -> dict:
    """Run (or resume) the sweep of ``cfg.sweep`` over ``data_dir``.

    ``overrides`` are the user's dotted overrides already applied to ``cfg`` (they enter the sweep key);
    ``only`` restricts to some run names. ``train_fn`` / ``evaluate_fn`` default to
    :mod:`bevbench.training.run` (injectable for tests). Returns ``{"parent_run_id", "sweep_key", "sweep_dir",
    "children": [{"child", "name", "seed", "run_id", "status", "metrics"}], "complete"}`` where ``status`` is
    ``trained`` (this call trained and evaluated it), ``evaluated`` or ``skipped``.
    """
    from rich.console import Console

    started = time.time()
    console = console or Console(stderr=True)
    data_dir = Path(data_dir).resolve()
    if not data_dir.is_dir():
        raise BevbenchError("dataset folder does not exist", path=data_dir)
    overrides = dict(overrides or {})
    children = plan_children(cfg, only)
    all_children = plan_children(cfg, None)
    splits = eval_splits(cfg)
    key = sweep_key(cfg, overrides, dataset_id(data_dir))
    sweep_dir = (Path(cfg.train.runs_dir) / cfg.sweep.dir / key).resolve()
    uri = resolve_tracking_uri(tracking_uri, cfg)
    cfgs = [child_config(cfg, c, sweep_dir, uri) for c in children]
    if train_fn is None or evaluate_fn is None:
        default_train, default_eval = _default_fns()
        train_fn, evaluate_fn = train_fn or default_train, evaluate_fn or default_eval
    plan_path = sweep_dir / PLAN_FILE
    if _rank() != 0:
        plan = follow_plan(plan_path, data_dir, train_fn, started)
        return {"parent_run_id": plan["parent_run_id"], "sweep_key": key, "rank": _rank(), "children": []}

    from bevbench.training.tracking import client as tracking_client

    client = tracking_client(uri)
    exp_id = experiment_id(client, cfg.train.experiment, uri)
    parent_id, created = find_or_create_parent(
        client, exp_id, key, run_name=f"sweep-{cfg.preset}", tags={"preset": cfg.preset},
        params=parent_params(cfg, data_dir, overrides, key))
    console.print(f"sweep {key} ({'new' if created else 'resumed'}): parent run {parent_id}, "
                  f"{len(children)} of {len(all_children)} children, tracking {uri}")
    client.update_run(parent_id, status="RUNNING")
    actions = _reconcile(client, exp_id, parent_id, children, cfgs, splits, key, console)
    invocation = uuid.uuid4().hex
    os.environ[PLAN_ENV] = invocation  # inherited by ranks Lightning starts
    write_plan(plan_path, invocation, parent_id, _plan_trainings(actions, key))

    try:
        _execute(client, actions, data_dir, parent_id, key, uri, train_fn, evaluate_fn, console)
    except BaseException as exc:
        status = "KILLED" if isinstance(exc, (KeyboardInterrupt, SystemExit)) else "FAILED"
        for action in actions:
            if action.status == "running" and action.run_id:
                run = client.get_run(action.run_id)
                if run.info.status == "RUNNING":
                    client.set_terminated(action.run_id, status)
            elif action.status == "running":  # train created the run; find it by its tag
                for run in children_of(client, exp_id, parent_id):
                    if run.data.tags.get(TAG_CHILD) == action.child.key and run.info.status == "RUNNING":
                        client.set_terminated(run.info.run_id, status)
        client.set_terminated(parent_id, status)
        raise
    return _finish(client, exp_id, parent_id, key, sweep_dir, actions, all_children, splits, console)


def _execute(client, actions, data_dir, parent_id, key, uri, train_fn, evaluate_fn, console) -> None:
    """Rank 0: train / evaluate each pending child in order, with a rich progress line over the grid."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(
        TextColumn("[bold]sweep[/]"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TextColumn("{task.description}"), console=console, transient=False,
    )
    todo = [a for a in actions if a.status != "skipped"]
    task = progress.add_task("", total=len(actions), completed=len(actions) - len(todo))
    for action in actions:
        if action.status == "skipped":
            console.print(f"sweep: {action.child.key}: done already, skipped")
    for action in todo:
        child = action.child
        action.status = "running"
        client.update_run(parent_id, status="RUNNING")
        if action.train:
            progress.update(task, description=f"{child.key}: {'resuming' if action.resume else 'training'}")
            progress.start()
            progress.stop()  # leave the grid line on screen; the trainer draws its own progress below
            result = train_fn(action.cfg, data_dir, run_name=child.name, parent_run_id=parent_id,
                              resume=action.resume, tags=_tags(child, key, "training"))
            new_id = result["run_id"]
            if action.run_id and new_id != action.run_id:  # train did not reuse the run: drop the old one
                client.delete_run(action.run_id)
            action.run_id = new_id
            client.set_tag(new_id, TAG_STAGE, "trained")
        for split, spec in action.evaluate:
            progress.update(task, description=f"{child.key}: evaluating {split}")
            progress.start()
            progress.stop()
            evaluate_fn(action.run_id, data_dir, spec, tracking_uri=uri, split_name=split)
        run = client.get_run(action.run_id)
        missing = missing_splits(run, action.evaluate)
        if missing:
            raise RuntimeError(f"evaluate() logged no {missing[0][0]}/iou_* metrics to run {action.run_id}")
        client.set_tag(action.run_id, TAG_STAGE, "done")
        if client.get_run(action.run_id).info.status != "FINISHED":
            client.set_terminated(action.run_id, "FINISHED")
        action.status = "trained" if action.train else "evaluated"
        progress.update(task, advance=1, description=f"{child.key}: done")
    progress.update(task, description="finished")
    progress.start()
    progress.stop()


def _finish(client, exp_id, parent_id, key, sweep_dir: Path, actions, all_children, splits, console) -> dict:
    from bevbench.data.format import atomic_write_json

    # complete: FINISHED; a subset (--only) finished: SCHEDULED (more children to run, none left running here)
    done, runs = finish_parent(client, exp_id, parent_id, [c.key for c in all_children], splits)
    complete = done == len(all_children)
    children = []
    for action in actions:
        run = runs.get(action.child.key)
        metrics = {k: v for k, v in run.data.metrics.items() if any(k.startswith(f"{s}/") for s, _ in splits)} if run else {}
        children.append({
            "child": action.child.key, "name": action.child.name, "seed": action.child.seed,
            "run_id": run.info.run_id if run else action.run_id, "status": action.status, "metrics": metrics,
        })
    summary = {"parent_run_id": parent_id, "sweep_key": key, "sweep_dir": str(sweep_dir), "complete": complete,
               "done": done, "total": len(all_children), "children": children}
    atomic_write_json(sweep_dir / "sweep.json", summary)
    _print_table(console, children, splits)
    return summary


def _print_table(console, children: list[dict], splits) -> None:
    from rich.table import Table

    table = Table(title="sweep results (IoU)")
    table.add_column("run")
    table.add_column("seed", justify="right")
    extra = [c for c in ("vehicle", "pedestrian") if any(f"{s}/iou_{c}" in ch["metrics"] for ch in children for s, _ in splits)]
    cols = [(s, c) for s, _ in splits for c in ("road", "lane", "route", *extra)]  # optional channels where trained
    for s, c in cols:
        table.add_column(f"{s} {c}", justify="right")
    for ch in children:
        table.add_row(ch["name"], str(ch["seed"]), *[
            f"{ch['metrics'][f'{s}/iou_{c}']:.3f}" if f"{s}/iou_{c}" in ch["metrics"] else "-" for s, c in cols
        ])
    console.print(table)
