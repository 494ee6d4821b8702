"""Sweep runner: grid expansion, sweep key, MLflow parent/children, resume after failures and SIGKILL.

The logic tests use a small fake ``train``/``evaluate`` pair (below) with the same contract as
``bevbench.training.run``: nested MLflow run per child, ``last.ckpt`` per step in ``<runs_dir>/<run name>/``,
``resume=True`` continues from it under the same run id, and deterministic metrics from the seed.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from bevbench.config import STUDY_GRID, resolve
from bevbench.data.format import atomic_write_json, write_manifest
from bevbench.errors import BevbenchError
from bevbench.sweep import TAG_CHILD, TAG_KEY, TAG_STAGE, eval_splits, expand_grid, plan_children, run_sweep, sweep_key

REPO = Path(__file__).resolve().parents[1]
STUDY_NAMES = ["cvt-focal-3cam", "cvt-l1-3cam", "cvt-focal-4cam", "cvt-l1-4cam", "unet-focal-4cam", "unet-l1-4cam"]


# ----------------------------------------------------------------------------------------------- fakes
def _log(cfg, line: str) -> None:
    path = os.environ.get("FAKE_EVENTS")
    if path:
        with open(path, "a") as fh:
            fh.write(line + "\n")


def fake_train(cfg, data_dir, *, run_name=None, parent_run_id=None, resume=False, tags=None) -> dict:
    """Contract double of ``training.run.train``: a deterministic 'weight' updated once per step."""
    from mlflow import MlflowClient

    client = MlflowClient(cfg.train.tracking_uri)
    run_dir = Path(cfg.train.runs_dir) / run_name
    id_file = run_dir / "run.json"
    state = {"step": 0, "w": 1000 + 17 * cfg.train.seed + sum(map(ord, run_name))}
    if resume != id_file.is_file():
        raise BevbenchError("resume needs run.json, a fresh run needs none (as training.run.train)", path=run_dir)
    if resume:
        run_id = json.loads(id_file.read_text())["run_id"]
        client.update_run(run_id, status="RUNNING")
        if (run_dir / "last.ckpt").is_file():
            state = json.loads((run_dir / "last.ckpt").read_text())
    else:
        exp = client.get_experiment_by_name(cfg.train.experiment)
        run = client.create_run(exp.experiment_id, run_name=run_name,
                                tags={"mlflow.parentRunId": parent_run_id, "run_dir": str(run_dir), **(tags or {})})
        run_id = run.info.run_id
        atomic_write_json(id_file, {"run_id": run_id, "run_name": run_name})
    _log(cfg, f"train {run_name} seed={cfg.train.seed} resume={resume} from={state['step']} run={run_id}")
    while state["step"] < cfg.train.max_steps:
        state["w"] = (state["w"] * 1103515245 + 12345 + state["step"]) % (2**31)
        state["step"] += 1
        time.sleep(float(os.environ.get("FAKE_STEP_S", "0")))
        atomic_write_json(run_dir / "last.ckpt", state)
        client.log_metric(run_id, "train/loss", state["w"] / 2**31, step=state["step"])
        _log(cfg, f"step {run_name} {state['step']}")
        if os.environ.get("FAKE_FAIL") == f"{run_name}:{state['step']}":
            raise RuntimeError("injected failure")
    atomic_write_json(run_dir / "best.ckpt", state)
    client.set_terminated(run_id, "FINISHED")
    return {"run_id": run_id, "run_name": run_name, "metrics": {},
            "checkpoints": {"last": str(run_dir / "last.ckpt"), "best": str(run_dir / "best.ckpt")}}


def fake_evaluate(run_id, data_dir, spec_or_town, *, tracking_uri=None, split_name=None) -> dict:
    """Contract double of ``training.run.evaluate``: IoU from the best checkpoint's weight."""
    import pandas as pd
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri)
    run = client.get_run(run_id)
    state = json.loads((Path(run.data.tags["run_dir"]) / "best.ckpt").read_text())
    metrics = {f"{split_name}/iou_{c}": ((state["w"] >> (3 * i)) % 997) / 997 for i, c in enumerate(("road", "lane", "route"))}
    for k, v in metrics.items():
        client.log_metric(run_id, k, v)
    table = Path(run.data.tags["run_dir"]) / f"iou_{split_name}.parquet"
    pd.DataFrame({"frame": [0, 1], "iou_road": [metrics[f"{split_name}/iou_road"]] * 2}).to_parquet(table)
    client.log_artifact(run_id, str(table), "eval")
    with open(os.environ.get("FAKE_EVENTS", os.devnull), "a") as fh:
        fh.write(f"eval {run.info.run_name} {split_name} {spec_or_town}\n")
    return metrics


# ----------------------------------------------------------------------------------------------- helpers
@pytest.fixture(autouse=True)
def no_parent_settle(monkeypatch):
    """One process per test here: no rival parent candidate can appear, so skip the creation race's settle wait."""
    monkeypatch.setattr("bevbench.sweep.tracking.PARENT_SETTLE_S", 0.0)


@pytest.fixture()
def data_dir(tmp_path) -> Path:
    root = tmp_path / "data"
    write_manifest(root, {"source": "test", "splits": {}})
    return root


@pytest.fixture(scope="module")
def empty_db(tmp_path_factory) -> Path:
    """A migrated, empty MLflow sqlite database (migrating a new one costs seconds: tests copy this one)."""
    from mlflow import MlflowClient

    path = tmp_path_factory.mktemp("mlflow") / "empty.db"
    MlflowClient(f"sqlite:///{path}").search_experiments()
    return path


def new_db(empty_db: Path, path: Path) -> str:
    """Tracking URI of a fresh database at ``path`` (a copy of ``empty_db``)."""
    import shutil

    shutil.copyfile(empty_db, path)
    return f"sqlite:///{path}"


@pytest.fixture(scope="module")
def tracking(empty_db) -> str:
    return new_db(empty_db, empty_db.parent / "mlflow.db")


def _cfg(tmp_path, experiment: str, **over):
    base = {"train.runs_dir": str(tmp_path / "runs"), "train.experiment": experiment, "train.max_steps": 3}
    return resolve("smoke", {**base, **over})


def _runs(tracking: str, experiment: str):
    from mlflow import MlflowClient
    from mlflow.entities import ViewType

    client = MlflowClient(tracking)
    exp = client.get_experiment_by_name(experiment)
    return client.search_runs([exp.experiment_id], "", run_view_type=ViewType.ALL, max_results=1000)


def _children_metrics(runs) -> dict:
    return {r.data.tags[TAG_CHILD]: {k: v for k, v in r.data.metrics.items() if "/iou_" in k}
            for r in runs if TAG_CHILD in r.data.tags and r.info.lifecycle_stage == "active"}


def _sweep(cfg, data_dir, tracking, **kw):
    from rich.console import Console

    return run_sweep(cfg, data_dir, tracking_uri=tracking, train_fn=fake_train, evaluate_fn=fake_evaluate,
                     console=Console(stderr=True, quiet=True), **kw)


# ----------------------------------------------------------------------------------------------- grid
def test_study_grid_names_and_overrides():
    cfg = resolve("smoke")
    entries = expand_grid(cfg)
    assert [e.name for e in entries] == STUDY_NAMES
    assert entries[3].overrides == {"model.name": "cvt", "loader.cameras": 4, "train.loss": "l1"}
    children = plan_children(resolve("smoke", {"sweep.seeds": "0,1,2"}), only=["unet-l1-4cam", "cvt-focal-3cam"])
    assert [c.key for c in children] == [f"{n}/seed={s}" for s in (0, 1, 2) for n in ("cvt-focal-3cam", "unet-l1-4cam")]


def test_grid_extension_and_errors():
    grid = [*STUDY_GRID, {"model": "cvt", "cameras": 4, "loss": "focal", "name": "cvt-focal-4cam-r18", "model.dim": 16}]
    cfg = resolve("smoke", {"sweep.grid": json.dumps(grid)})
    assert expand_grid(cfg)[-1].overrides["model.dim"] == 16
    bad = {
        "duplicate run name": [{"model": "cvt"}, {"model": "cvt"}],
        "unknown entry key": [{"modle": "cvt"}],
        "unknown config key": [{"model.nope": 1}],
        "cameras=5": [{"cameras": 5}],
    }
    for msg, grid in bad.items():
        with pytest.raises(BevbenchError, match=msg) as exc:
            expand_grid(resolve("smoke", {"sweep.grid": json.dumps(grid)}))
        assert "sweep.grid[" in str(exc.value)
    with pytest.raises(BevbenchError, match="--only.*unknown run name 'cvt'"):
        plan_children(resolve("smoke"), only=["cvt"])
    with pytest.raises(BevbenchError, match="sweep.seeds"):
        plan_children(resolve("smoke", {"sweep.seeds": "1,1"}))


def test_eval_splits_and_key():
    cfg = resolve("smoke")
    assert eval_splits(cfg) == [("Town01", "Town01:00"), ("Town02", "Town02")]
    with pytest.raises(BevbenchError, match=r"sweep.evaluate\[0\]"):
        eval_splits(resolve("smoke", {"sweep.evaluate": "Town02"}))
    k = sweep_key(cfg, {}, "d")
    assert k == sweep_key(resolve("smoke", {"train.devices": "2"}), {"train.devices": "2", "train.strategy": "ddp"}, "d")
    assert k != sweep_key(resolve("smoke", {"sweep.seeds": "0,1"}), {}, "d")
    assert k != sweep_key(cfg, {"train.lr": "1e-3"}, "d")
    assert k != sweep_key(cfg, {}, "other data")
    assert k != sweep_key(resolve("quick"), {}, "d")
    changed = resolve("smoke")
    changed.train.pos_weights = [1.0, 5.0, 1.0]  # a preset whose definition changed (same name, no override)
    assert k != sweep_key(changed, {}, "d")


# ----------------------------------------------------------------------------------------------- MLflow
def test_sweep_parent_children_skip_and_subset(tmp_path, data_dir, tracking, monkeypatch):
    events = tmp_path / "events.txt"
    monkeypatch.setenv("FAKE_EVENTS", str(events))
    cfg = _cfg(tmp_path, "t-full")
    first = _sweep(cfg, data_dir, tracking, only=["cvt-l1-4cam", "unet-l1-4cam"])
    assert not first["complete"] and first["done"] == 2
    runs = _runs(tracking, "t-full")
    parent = [r for r in runs if r.data.tags.get("bevbench.sweep") == "1"]
    assert len(parent) == 1 and parent[0].info.status == "SCHEDULED"
    assert parent[0].data.params["preset"] == "smoke" and parent[0].data.params["data"] == str(data_dir.resolve())
    assert json.loads(parent[0].data.params["grid"]) == STUDY_GRID

    full = _sweep(cfg, data_dir, tracking)
    assert full["parent_run_id"] == first["parent_run_id"] and full["complete"]
    assert [c["status"] for c in full["children"]] == ["trained", "trained", "trained", "skipped", "trained", "skipped"]
    runs = _runs(tracking, "t-full")
    assert len(runs) == 7 and all(r.info.status == "FINISHED" for r in runs)
    kids = [r for r in runs if TAG_CHILD in r.data.tags]
    assert sorted(r.info.run_name for r in kids) == sorted(STUDY_NAMES)
    for r in kids:
        assert r.data.tags["mlflow.parentRunId"] == full["parent_run_id"] and r.data.tags[TAG_STAGE] == "done"
        assert r.data.tags["seed"] == "0" and r.data.tags[TAG_KEY] == full["sweep_key"]
        assert {f"{s}/iou_{c}" for s in ("Town01", "Town02") for c in ("road", "lane", "route")} <= set(r.data.metrics)
    assert "eval cvt-l1-4cam Town01 Town01:00" in events.read_text()
    assert "eval cvt-l1-4cam Town02 Town02" in events.read_text()
    n_lines = len(events.read_text().splitlines())
    again = _sweep(cfg, data_dir, tracking)  # everything done: nothing trained or evaluated, no new run
    assert all(c["status"] == "skipped" for c in again["children"]) and len(_runs(tracking, "t-full")) == 7
    assert len(events.read_text().splitlines()) == n_lines
    summary = json.loads((Path(full["sweep_dir"]) / "sweep.json").read_text())
    assert summary["complete"] and len(summary["children"]) == 6


def test_failure_then_resume_from_checkpoint(tmp_path, data_dir, tracking, empty_db, monkeypatch):
    events = tmp_path / "events.txt"
    monkeypatch.setenv("FAKE_EVENTS", str(events))
    cfg = _cfg(tmp_path, "t-fail", **{"train.max_steps": 4})
    only = ["cvt-focal-3cam", "cvt-l1-3cam"]

    # the second child fails after 2 of 4 steps: it and the parent are FAILED, not RUNNING
    monkeypatch.setenv("FAKE_FAIL", "cvt-l1-3cam:2")
    with pytest.raises(RuntimeError, match="injected failure"):
        _sweep(cfg, data_dir, tracking, only=only)
    runs = {r.info.run_name: r for r in _runs(tracking, "t-fail")}
    assert {k: r.info.status for k, r in runs.items()} == {
        "sweep-smoke": "FAILED", "cvt-focal-3cam": "FINISHED", "cvt-l1-3cam": "FAILED"}
    failed_child = runs["cvt-l1-3cam"]

    # rerun: the finished child is skipped, the failed one resumes from its step-2 checkpoint in its own run
    monkeypatch.delenv("FAKE_FAIL")
    resumed = _sweep(cfg, data_dir, tracking, only=only)
    assert [c["status"] for c in resumed["children"]] == ["skipped", "trained"]
    lines = events.read_text().splitlines()
    assert f"train cvt-l1-3cam seed=0 resume=True from=2 run={failed_child.info.run_id}" in lines
    runs = {r.info.run_name: r.info.status for r in _runs(tracking, "t-fail")}
    assert runs == {"sweep-smoke": "SCHEDULED", "cvt-focal-3cam": "FINISHED", "cvt-l1-3cam": "FINISHED"}
    # equal to an uninterrupted run
    ref_uri = new_db(empty_db, tmp_path / "ref.db")
    ref = _sweep(_cfg(tmp_path / "ref", "t-fail", **{"train.max_steps": 4}), data_dir, ref_uri, only=only)
    assert _children_metrics(_runs(tracking, "t-fail")) == _children_metrics(_runs(ref_uri, "t-fail"))
    assert ref["complete"] is False


def test_stale_runs_without_checkpoint_and_unevaluated(tmp_path, data_dir, tracking, monkeypatch):
    from mlflow import MlflowClient

    monkeypatch.setenv("FAKE_EVENTS", str(tmp_path / "events.txt"))
    cfg = _cfg(tmp_path, "t-stale")
    only = ["cvt-l1-4cam", "unet-focal-4cam"]
    first = _sweep(cfg, data_dir, tracking, only=only[:1])
    client = MlflowClient(tracking)
    parent = first["parent_run_id"]
    exp_id = client.get_run(parent).info.experiment_id
    # unet: a RUNNING husk (created, killed before any checkpoint)
    husk = client.create_run(exp_id, run_name="unet-focal-4cam", tags={"mlflow.parentRunId": parent,
                             TAG_CHILD: "unet-focal-4cam/seed=0", TAG_STAGE: "training"})
    # cvt: trained but its evaluation was killed (stage 'trained', run left RUNNING, metrics partly missing)
    cvt = [r for r in _runs(tracking, "t-stale") if r.info.run_name == "cvt-l1-4cam"][0]
    client.set_tag(cvt.info.run_id, TAG_STAGE, "trained")
    client.update_run(cvt.info.run_id, status="RUNNING")
    before = (tmp_path / "events.txt").read_text().count("train ")
    out = _sweep(cfg, data_dir, tracking, only=only)
    assert [c["status"] for c in out["children"]] == ["evaluated", "trained"]
    assert (tmp_path / "events.txt").read_text().count("train ") == before + 1  # cvt not retrained
    assert client.get_run(husk.info.run_id).info.lifecycle_stage == "deleted"
    active = [r for r in _runs(tracking, "t-stale") if r.info.lifecycle_stage == "active"]
    assert len(active) == 3 and not any(r.info.status == "RUNNING" for r in active)


def test_follower_rank_follows_plan(tmp_path, data_dir, tracking, monkeypatch):
    """A non-zero DDP rank makes no MLflow writes: it replays rank 0's plan.json trainings."""
    calls = []
    cfg = _cfg(tmp_path, "t-rank")
    real = _sweep(cfg, data_dir, tracking, only=["cvt-l1-4cam"])
    plan = json.loads((Path(real["sweep_dir"]) / "plan.json").read_text())
    assert [t["child"] for t in plan["trainings"]] == ["cvt-l1-4cam/seed=0"]
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("BEVBENCH_SWEEP_INVOCATION", plan["invocation"])
    n_runs = len(_runs(tracking, "t-rank"))
    out = run_sweep(cfg, data_dir, only=["cvt-l1-4cam"], tracking_uri=tracking,
                    train_fn=lambda c, d, **kw: calls.append((c.model.name, c.train.seed, kw)) or {},
                    evaluate_fn=lambda *a, **k: pytest.fail("evaluate on a non-zero rank"))
    assert out["parent_run_id"] == real["parent_run_id"]
    assert calls == [("cvt", 0, {"run_name": "cvt-l1-4cam", "parent_run_id": real["parent_run_id"], "resume": False,
                                 "tags": calls[0][2]["tags"]})]
    assert len(_runs(tracking, "t-rank")) == n_runs


def test_cli_errors_are_one_line(tmp_path, data_dir):
    from bevbench.cli import main

    assert main(["sweep", "--preset", "smoke", "--data", str(tmp_path / "nope"), "--dry-run"]) == 2
    assert main(["sweep", "--preset", "smoke", "--data", str(data_dir), "--only", "cvt", "--dry-run"]) == 2
    assert main(["sweep", "--preset", "smoke", "--data", str(data_dir), "--seeds", "0", "1", "--dry-run"]) == 0


# ----------------------------------------------------------------------------------------------- SIGKILL
SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from rich.console import Console
from bevbench.config import resolve
from bevbench.sweep import run_sweep
from test_sweep import fake_train, fake_evaluate
cfg = resolve("smoke", {{"train.runs_dir": {runs!r}, "train.max_steps": 4, "train.experiment": "kill"}})
run_sweep(cfg, {data!r}, only=["cvt-l1-4cam", "unet-l1-4cam"], tracking_uri={uri!r}, train_fn=fake_train,
          evaluate_fn=fake_evaluate, console=Console(quiet=True))
"""


def test_sigkill_midway_then_rerun_equals_uninterrupted(tmp_path, data_dir, empty_db):
    uri = new_db(empty_db, tmp_path / "killed.db")
    script = tmp_path / "sweep_script.py"
    script.write_text(textwrap.dedent(SCRIPT.format(tests=str(REPO / "tests"), runs=str(tmp_path / "killed"),
                                                    data=str(data_dir), uri=uri)))

    events = tmp_path / "events.txt"
    env = {**os.environ, "FAKE_EVENTS": str(events), "FAKE_STEP_S": "0.4"}
    proc = subprocess.Popen([sys.executable, str(script)], env=env, cwd=tmp_path)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and "step unet-l1-4cam 2" not in (events.read_text() if events.exists() else ""):
        assert proc.poll() is None, "sweep ended before it could be killed"
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert "step unet-l1-4cam 2" in events.read_text(), "timed out waiting for the second child"
    last_step = max(int(line.split()[-1]) for line in events.read_text().splitlines() if line.startswith("step unet"))
    runs = _runs(uri, "kill")
    assert any(r.info.status == "RUNNING" for r in runs)  # the kill left the parent and one child RUNNING
    parent_id = [r for r in runs if r.data.tags.get("bevbench.sweep") == "1"][0].info.run_id

    env["FAKE_STEP_S"] = "0"
    subprocess.run([sys.executable, str(script)], env=env, cwd=tmp_path, check=True, timeout=300)
    trains = [line.split(" run=") for line in events.read_text().splitlines() if line.startswith("train ")]
    assert [t[0] for t in trains] == [  # the finished child is not retrained; the killed one resumes
        "train cvt-l1-4cam seed=0 resume=False from=0", "train unet-l1-4cam seed=0 resume=False from=0",
        f"train unet-l1-4cam seed=0 resume=True from={last_step}",
    ]
    assert trains[1][1] == trains[2][1]  # in its own MLflow run
    ref_uri = new_db(empty_db, tmp_path / "reference.db")  # the uninterrupted sweep, in-process
    cfg = resolve("smoke", {"train.runs_dir": str(tmp_path / "reference"), "train.max_steps": 4, "train.experiment": "kill"})
    _sweep(cfg, data_dir, ref_uri, only=["cvt-l1-4cam", "unet-l1-4cam"])
    killed, ref = _runs(uri, "kill"), _runs(ref_uri, "kill")
    assert len(killed) == len(ref) == 3 and sorted(r.info.status for r in killed) == ["FINISHED", "FINISHED", "SCHEDULED"]
    assert [r.info.run_id for r in killed if r.data.tags.get("bevbench.sweep") == "1"] == [parent_id]
    metrics = _children_metrics(killed)
    assert metrics == _children_metrics(ref) and len(metrics) == 2 and all(len(m) == 6 for m in metrics.values())
