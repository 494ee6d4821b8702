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
same arguments and never ``evaluate`` (:mod:`bevbench.sweep_plan`). Multi-node runs therefore need
``train.runs_dir`` on a shared file system.

Several workers on one tracking server (or sqlite file), each with its own ``--only`` subset, share one parent
run: :mod:`bevbench.sweep_tracking` elects exactly one parent per sweep key and sets its final status.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from bevbench.config import CAMERA_LAYOUTS, Config, apply_overrides
from bevbench.errors import BevbenchError
from bevbench.sweep_plan import PLAN_ENV, PLAN_FILE, follow_plan, write_plan
from bevbench.sweep_tracking import (  # noqa: F401  (TAG_* re-exported: part of this module's API)
    TAG_CHILD, TAG_KEY, TAG_PARENT, TAG_PROGRESS, TAG_STAGE, TAG_SWEEP, children_of, experiment_id,
    find_or_create_parent, finish_parent, missing_splits, parent_params, search, stage,
)

#: Grid-entry shorthands -> dotted config keys.
SHORTHANDS = {"model": "model.name", "cameras": "loader.cameras", "loss": "train.loss"}
#: Dotted keys that do not change what a sweep computes (hardware, bookkeeping): left out of the sweep key.
NON_IDENTITY_KEYS = frozenset(
    {
        "train.accelerator", "train.devices", "train.num_nodes", "train.strategy", "train.precision",
        "train.tracking_uri", "train.runs_dir", "train.experiment", "loader.workers", "sweep.dir", "sweep.grid", "sweep.seeds",
        "sweep.evaluate",
    }
)
TrainFn = Callable[..., dict]
EvaluateFn = Callable[..., dict]


# ----------------------------------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class GridEntry:
    """One grid entry resolved: run name and its dotted overrides (shorthands expanded)."""

    name: str
    overrides: dict[str, Any]


@dataclass(frozen=True)
class Child:
    """One child run of the sweep: a grid entry at one seed."""

    entry: GridEntry
    seed: int

    @property
    def name(self) -> str:
        return self.entry.name

    @property
    def key(self) -> str:
        """``name/seed=S``: the child's identity inside its sweep (tag ``bevbench.sweep.child``)."""
        return f"{self.entry.name}/seed={self.seed}"


def entry_name(overrides: dict[str, Any]) -> str:
    """Default run name of an entry: ``{model}-{loss}-{n}cam`` (DESIGN.md), e.g. ``cvt-l1-4cam``."""
    names = overrides.get("loader.camera_names")
    n = len(names) if names else overrides.get("loader.cameras", 4)
    return f"{overrides.get('model.name', 'cvt')}-{overrides.get('train.loss', 'focal')}-{n}cam"


def expand_grid(cfg: Config) -> list[GridEntry]:
    """``cfg.sweep.grid`` -> validated :class:`GridEntry` list (unique names, known keys, known layouts)."""
    grid = cfg.sweep.grid
    if not isinstance(grid, list) or not grid:
        raise BevbenchError("the grid must be a non-empty list of entries", field="sweep.grid")
    entries: list[GridEntry] = []
    for i, raw in enumerate(grid):
        where = f"sweep.grid[{i}]"
        if not isinstance(raw, dict):
            raise BevbenchError(f"entry must be a dict, got {type(raw).__name__}", field=where)
        overrides: dict[str, Any] = {}
        name = None
        for key, value in raw.items():
            if key == "name":
                name = str(value)
            elif key in SHORTHANDS:
                overrides[SHORTHANDS[key]] = value
            elif "." in key:
                overrides[key] = value
            else:
                valid = ", ".join(["name", *SHORTHANDS, "<section>.<key>"])
                raise BevbenchError(f"unknown entry key {key!r}; valid: {valid}", field=f"{where}.{key}")
        try:
            child_cfg = apply_overrides(cfg, overrides)
        except BevbenchError as exc:
            raise BevbenchError(f"bad override ({exc})", field=where) from exc
        if not child_cfg.loader.camera_names and child_cfg.loader.cameras not in CAMERA_LAYOUTS:
            raise BevbenchError(
                f"cameras={child_cfg.loader.cameras!r}; valid: {sorted(CAMERA_LAYOUTS)} (or set loader.camera_names)",
                field=f"{where}.cameras",
            )
        name = name or entry_name(overrides)
        if not name or "/" in name:
            raise BevbenchError(f"bad run name {name!r} (non-empty, no '/')", field=f"{where}.name")
        if any(e.name == name for e in entries):
            raise BevbenchError(f"duplicate run name {name!r}; give the entry a distinct 'name'", field=f"{where}.name")
        entries.append(GridEntry(name, overrides))
    return entries


def plan_children(cfg: Config, only: list[str] | None = None) -> list[Child]:
    """Children in run order (seed-major: the whole grid at seed 0, then seed 1, ...), restricted to ``only``."""
    entries = expand_grid(cfg)
    names = [e.name for e in entries]
    for name in only or []:
        if name not in names:
            raise BevbenchError(f"unknown run name {name!r}; valid: {', '.join(names)}", field="--only")
    seeds = cfg.sweep.seeds
    if not isinstance(seeds, list) or not seeds or len(set(seeds)) != len(seeds):
        raise BevbenchError(f"seeds must be a non-empty list of distinct integers, got {seeds!r}", field="sweep.seeds")
    selected = [e for e in entries if not only or e.name in only]
    return [Child(e, int(s)) for s in seeds for e in selected]


def eval_splits(cfg: Config) -> list[tuple[str, str]]:
    """``cfg.sweep.evaluate`` -> ``[(split name, route spec or town), ...]`` (``@val``/``@test`` resolved)."""
    out: list[tuple[str, str]] = []
    for i, item in enumerate(cfg.sweep.evaluate):
        name, sep, spec = str(item).partition("=")
        name, spec = name.strip(), spec.strip()
        if not sep or not name or not spec or "/" in name:
            raise BevbenchError(f"expected NAME=SPEC (e.g. Town02=Town02), got {item!r}", field=f"sweep.evaluate[{i}]")
        if spec.startswith("@"):
            attr = spec[1:]
            if attr not in ("train", "val", "test"):
                raise BevbenchError(f"{spec!r}: valid references are @train, @val, @test", field=f"sweep.evaluate[{i}]")
            spec = getattr(cfg.loader, attr)
        if any(n == name for n, _ in out):
            raise BevbenchError(f"duplicate split name {name!r}", field=f"sweep.evaluate[{i}]")
        out.append((name, spec))
    return out


def child_config(cfg: Config, child: Child, sweep_dir: Path, tracking_uri: str) -> Config:
    """The full config of one child: sweep config + entry overrides + seed + its checkpoint folder."""
    ccfg = apply_overrides(cfg, child.entry.overrides)
    ccfg.train.seed = child.seed
    ccfg.train.runs_dir = str(sweep_dir / f"seed-{child.seed}")
    ccfg.train.tracking_uri = tracking_uri
    return ccfg


# ----------------------------------------------------------------------------------------------- identity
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


# ----------------------------------------------------------------------------------------------- tracking
def resolve_tracking_uri(explicit: str | None, cfg: Config) -> str:
    """--tracking-uri > ``train.tracking_uri`` > $MLFLOW_TRACKING_URI > ``sqlite:///<cwd>/mlflow.db``.

    The rule is :func:`bevbench.training.tracking.resolve_tracking_uri`'s (one rule for train, sweep, ui).
    """
    from bevbench.training.tracking import resolve_tracking_uri as rule

    return rule(explicit or cfg.train.tracking_uri or None)


# ----------------------------------------------------------------------------------------------- the runner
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
