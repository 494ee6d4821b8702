"""Several workers sharing one sweep through one MLflow tracking server, the way several machines would.

A module fixture starts ``mlflow server --backend-store-uri sqlite:///... --artifacts-destination DIR`` on
127.0.0.1 at a free port (its own process group, stopped by the fixture). Two ``bevbench sweep --preset smoke``
processes run at the same time against it (``$MLFLOW_TRACKING_URI``, as on a worker machine) with disjoint
``--only`` halves of the grid and their own ``--runs-dir``; one is SIGKILLed mid-way and rerun; a third process
builds ``bevbench report --town Town02``. Expected: one parent, six FINISHED children, no duplicates, nothing left
RUNNING, artifacts stored through the server (``mlflow-artifacts:``), the report's six rows. The parent-creation
race itself is forced (both workers search before either creates) in the first test: exactly one parent survives.
"""
from __future__ import annotations

import glob
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from bevbench.config import resolve
from bevbench.data.synthetic import write_synthetic_dataset

HALVES = (["cvt-focal-3cam", "cvt-l1-3cam", "cvt-focal-4cam"], ["cvt-l1-4cam", "unet-focal-4cam", "unet-l1-4cam"])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("server")
    port = _free_port()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    env.pop("MLFLOW_TRACKING_URI", None)
    log = open(root / "server.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
         "--backend-store-uri", f"sqlite:///{root / 'server.db'}", "--artifacts-destination", str(root / "artifacts")],
        env=env, cwd=root, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    uri = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, (root / "server.log").read_text()[-3000:]
            try:
                with urllib.request.urlopen(f"{uri}/health", timeout=2) as resp:
                    if resp.status == 200:
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, "mlflow server did not come up in 120 s"
            time.sleep(0.25)
        yield {"uri": uri, "artifacts": root / "artifacts", "root": root}
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)  # the server's own process group only
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
        log.close()


def test_parent_creation_race_keeps_exactly_one(mlflow_server, monkeypatch):
    """Two workers that both search before either creates: both candidates exist for a moment, one survives."""
    from mlflow import MlflowClient
    from mlflow.entities import ViewType

    import bevbench.sweep.tracking as st

    uri, key = mlflow_server["uri"], "race0123456789ab"
    exp_id = MlflowClient(uri).create_experiment("race")
    real, barrier, state = st._parents, threading.Barrier(2, timeout=60), threading.local()

    def parents_after_both_searched(client, exp, k):
        found = real(client, exp, k)
        if not getattr(state, "searched", False):
            state.searched = True
            barrier.wait()  # both workers have searched (nothing found) before either creates
        return found

    monkeypatch.setattr(st, "_parents", parents_after_both_searched)
    results, errors = [], []

    def worker():
        try:
            results.append(st.find_or_create_parent(MlflowClient(uri), exp_id, key, run_name="sweep-smoke",
                                                    tags={"preset": "smoke"}, params={"sweep_key": key}))
        except Exception as exc:  # noqa: BLE001 (reported below)
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors and len(results) == 2, errors
    client = MlflowClient(uri)
    flt = f"tags.`bevbench.sweep_key` = '{key}'"
    active = client.search_runs([exp_id], flt, run_view_type=ViewType.ACTIVE_ONLY)
    deleted = client.search_runs([exp_id], flt, run_view_type=ViewType.DELETED_ONLY)
    assert len(active) == 1 and len(deleted) == 1  # both created a candidate; the loser's is in the trash
    winner = active[0].info.run_id
    assert winner == min(winner, deleted[0].info.run_id)  # the smallest run id: the same answer everywhere
    assert {r[0] for r in results} == {winner} and sorted(r[1] for r in results) == [False, True]


def _runs(uri: str, view: str = "ACTIVE_ONLY"):
    from mlflow import MlflowClient
    from mlflow.entities import ViewType

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(resolve("smoke").train.experiment)
    return client, client.search_runs([exp.experiment_id], "", run_view_type=getattr(ViewType, view), max_results=1000)


def test_two_workers_one_server_kill_one_rerun_then_report(mlflow_server, tmp_path):
    import pandas as pd

    uri = mlflow_server["uri"]
    data = write_synthetic_dataset(tmp_path / "data", [("Town01", 0), ("Town01", 1), ("Town01", 2), ("Town02", 0)], 4,
                                   bev=resolve("smoke").bev)
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "OMP_NUM_THREADS": "1", "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"}

    def worker(i: int) -> list[str]:
        return [sys.executable, "-m", "bevbench.cli", "sweep", "--preset", "smoke", "--data", str(data),
                "--only", *HALVES[i], "--runs-dir", str(tmp_path / f"machine-{i}"), "--accelerator", "cpu",
                "--devices", "1", "--set", "train.max_steps=2", "train.epochs=10", "train.log_images=false",
                "loader.train=Town01:01",  # 1 step per epoch: last.ckpt after step 1 of 2
                "model.backbone=tf_efficientnet_lite0"]  # sharing / resume mechanics: the lighter backbone, faster steps

    t0 = time.perf_counter()
    logs = [open(tmp_path / f"worker-{i}.log", "w") for i in (0, 1)]
    procs = [subprocess.Popen(worker(i), env=env, cwd=tmp_path, stdout=logs[i], stderr=subprocess.STDOUT) for i in (0, 1)]
    try:
        # SIGKILL worker 1 once its second child has a checkpoint: one child done, one mid-way, one not started
        pattern = str(tmp_path / "machine-1" / "sweeps" / "*" / "seed-0" / HALVES[1][1] / "last.ckpt")
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not glob.glob(pattern):
            assert procs[1].poll() is None, (tmp_path / "worker-1.log").read_text()[-3000:]
            time.sleep(0.05)
        assert glob.glob(pattern), "timed out waiting for worker 1's second child"
        procs[1].kill()
        procs[1].wait(timeout=30)
        _, runs = _runs(uri)
        assert any(r.info.run_name == HALVES[1][1] and r.info.status == "RUNNING" for r in runs)
        rerun = subprocess.run(worker(1), env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert rerun.returncode == 0, rerun.stderr[-3000:]
        assert procs[0].wait(timeout=300) == 0, (tmp_path / "worker-0.log").read_text()[-3000:]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for f in logs:
            f.close()
    sweep_s = time.perf_counter() - t0

    client, runs = _runs(uri)
    parents = [r for r in runs if r.data.tags.get("bevbench.sweep") == "1"]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId")]
    assert len(parents) == 1 and len(runs) == 7, [(r.info.run_name, r.info.status) for r in runs]
    assert sorted(r.info.run_name for r in children) == sorted(HALVES[0] + HALVES[1])  # no duplicates
    assert {r.data.tags["mlflow.parentRunId"] for r in children} == {parents[0].info.run_id}
    assert all(r.info.status == "FINISHED" for r in runs), [(r.info.run_name, r.info.status) for r in runs]
    resumed = {r.info.run_name: r.data.tags.get("resumed_from", "") for r in children}
    assert resumed[HALVES[1][1]].endswith("last.ckpt") and not resumed[HALVES[1][0]]  # done one skipped, killed one resumed
    assert all(r.info.artifact_uri.startswith("mlflow-artifacts:") for r in runs)  # through the server
    stored = list(Path(mlflow_server["artifacts"]).rglob("per_frame.parquet"))
    assert len(stored) == 12  # 6 children x (Town01, Town02), in the server's artifact store
    _, all_runs = _runs(uri, "ALL")
    print(f"\ntwo workers + kill + rerun: {sweep_s:.0f} s; parent candidates made by the race: "
          f"{sum(r.data.tags.get('bevbench.sweep') == '1' for r in all_runs)}")

    out = tmp_path / "report"
    report = subprocess.run([sys.executable, "-m", "bevbench.cli", "report", "--town", "Town02", "--out", str(out),
                             "--speed-frames", "1"], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert report.returncode == 0, report.stderr[-3000:]
    iou = pd.read_csv(out / "iou.csv")
    assert len(iou[iou["source"] == "ours"]) == 6 and len(pd.read_csv(out / "frame.csv")) == 6
