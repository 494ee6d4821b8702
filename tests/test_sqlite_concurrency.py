"""Several sweeps at once on the plain default ``sqlite:///<cwd>/mlflow.db``, starting on a FRESH file.

Two processes that open a new MLflow sqlite database together both run its alembic schema migration and one of
them crashes ("duplicate column", "expected to match one row"); ``tracking.client`` serialises that first open
with a file lock beside the database. Here two sweep processes (disjoint ``--only`` halves of the grid, the
contract doubles of train/evaluate from tests/test_sweep.py, so that the MLflow traffic is dense and cheap) are
released at the same instant on a new ``mlflow.db``: all must exit 0 without "database is locked", the database
must pass SQLite's integrity check and hold one parent (they also race to create it) with six FINISHED children.
"""
from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from bevbench.config import STUDY_GRID
from bevbench.data.format import write_manifest

REPO = Path(__file__).resolve().parents[1]
NAMES = ["cvt-focal-3cam", "cvt-l1-3cam", "cvt-focal-4cam", "cvt-l1-4cam", "unet-focal-4cam", "unet-l1-4cam"]
WORKER = """
import sys, time
from pathlib import Path
sys.path.insert(0, {tests!r})
from rich.console import Console
from bevbench.config import resolve
from bevbench.sweep import run_sweep
from test_sweep import fake_train, fake_evaluate
Path(sys.argv[2]).write_text("ready")  # everything imported: start the MLflow work together
deadline = time.monotonic() + 120
while not Path(sys.argv[1]).exists() and time.monotonic() < deadline:
    time.sleep(0.005)
cfg = resolve("smoke", {{"train.runs_dir": sys.argv[4], "train.max_steps": 3}})
run_sweep(cfg, {data!r}, only=sys.argv[3].split(","), tracking_uri=None, train_fn=fake_train,
          evaluate_fn=fake_evaluate, console=Console(quiet=True))
"""


def test_two_sweeps_at_once_on_a_fresh_default_sqlite_db(tmp_path):
    from mlflow import MlflowClient
    from mlflow.entities import ViewType

    data = tmp_path / "data"
    write_manifest(data, {"source": "test", "splits": {}})
    script = tmp_path / "worker.py"
    script.write_text(WORKER.format(tests=str(REPO / "tests"), data=str(data)))
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}  # the plain default URI
    env["OMP_NUM_THREADS"] = "1"
    go = tmp_path / "go"
    halves = [NAMES[:3], NAMES[3:]]
    procs = [subprocess.Popen([sys.executable, str(script), str(go), str(tmp_path / f"ready-{i}"), ",".join(only),
                               str(tmp_path / f"runs-{i}")], env=env, cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i, only in enumerate(halves)]
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not all((tmp_path / f"ready-{i}").exists() for i in range(2)):
            assert all(p.poll() is None for p in procs), "a worker died before the start"
            time.sleep(0.05)
        assert not (tmp_path / "mlflow.db").exists()  # fresh: nobody has opened it yet
        go.touch()
        outs = [p.communicate(timeout=180) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
        assert "database is locked" not in err and "Traceback" not in err, err[-3000:]

    db = tmp_path / "mlflow.db"
    assert sqlite3.connect(db).execute("PRAGMA integrity_check").fetchone() == ("ok",)
    assert (tmp_path / "mlflow.db.lock").exists()  # the lock that serialised the first open
    client = MlflowClient(f"sqlite:///{db}")
    exp = client.get_experiment_by_name("bevbench")
    runs = client.search_runs([exp.experiment_id], "", run_view_type=ViewType.ACTIVE_ONLY)
    parents = [r for r in runs if r.data.tags.get("bevbench.sweep") == "1"]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId")]
    assert len(parents) == 1 and len(runs) == 7, [r.info.run_name for r in runs]
    assert sorted(r.info.run_name for r in children) == sorted(NAMES)
    assert {r.data.tags["mlflow.parentRunId"] for r in children} == {parents[0].info.run_id}
    assert all(r.info.status == "FINISHED" for r in runs)  # the parent too: the last worker saw 6/6
    assert parents[0].data.tags["bevbench.sweep.progress"] == "6/6"
    assert len(STUDY_GRID) == len(NAMES)
