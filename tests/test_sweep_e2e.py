"""End to end with the real train/evaluate: ``bevbench sweep --preset smoke`` on a tiny synthetic dataset.

Kept to one child and a few steps (real EfficientNet-B4 models are slow on 2 CPU cores). The kill/resume logic
in all its cases is covered by tests/test_sweep.py with train/evaluate doubles of the same contract; here one
SIGKILL of the real thing checks that a resumed child ends with the metrics of an uninterrupted sweep.
"""
from __future__ import annotations

from bevbench.config import resolve
from bevbench.data.synthetic import write_synthetic_dataset


def test_smoke_sweep_real_training(tmp_path):
    from mlflow import MlflowClient

    from bevbench.cli import main

    cfg = resolve("smoke")
    data = write_synthetic_dataset(tmp_path / "data", [("Town01", 0), ("Town01", 1), ("Town01", 2), ("Town02", 0), ("Town02", 1)],
                                   4, bev=cfg.bev)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    argv = ["sweep", "--preset", "smoke", "--data", str(data), "--only", "unet-l1-4cam", "--tracking-uri", uri,
            "--runs-dir", str(tmp_path / "runs"), "--accelerator", "cpu", "--devices", "1",
            "--set", "train.max_steps=2", "train.log_images=false", "loader.train=Town01:01-02"]
    assert main(argv) == 0
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(cfg.train.experiment)
    runs = client.search_runs([exp.experiment_id], "")
    parent = [r for r in runs if r.data.tags.get("bevbench.sweep") == "1"]
    child = [r for r in runs if r.data.tags.get("mlflow.parentRunId")]
    assert len(parent) == 1 and len(child) == 1 and len(runs) == 2
    child = child[0]
    assert child.info.run_name == "unet-l1-4cam" and child.info.status == "FINISHED"
    assert child.data.tags["bevbench.sweep.stage"] == "done" and child.data.tags["seed"] == "0"
    assert child.data.tags["eval.Town02.routes"] == "Town02:00,01"
    for split in ("Town01", "Town02"):
        for c in ("road", "lane", "route"):
            assert 0.0 <= child.data.metrics[f"{split}/iou_{c}"] <= 1.0
        assert {f"eval/{split}/per_frame.parquet", f"eval/{split}/summary.json"} <= {
            f.path for f in client.list_artifacts(child.info.run_id, f"eval/{split}")}
    # rerun: found again, nothing retrained, no new run
    assert main(argv) == 0
    assert len(client.search_runs([exp.experiment_id], "")) == 2
    assert client.get_run(child.info.run_id).data.metrics == child.data.metrics


def _children(uri: str) -> dict:
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(resolve("smoke").train.experiment)
    runs = client.search_runs([exp.experiment_id], "")
    assert not [r for r in runs if r.info.status == "RUNNING"], "a run was left RUNNING"
    return {r.info.run_name: r for r in runs if r.data.tags.get("mlflow.parentRunId")}


def _eval_metrics(run) -> dict:
    return {k: v for k, v in run.data.metrics.items() if k.startswith(("Town01/", "Town02/"))}


def test_sigkill_real_sweep_midway_then_rerun_equals_uninterrupted(tmp_path):
    """The real train/evaluate: SIGKILL the sweep once the child has a checkpoint, rerun the same command, and the
    child resumes in its own run and ends with exactly the metrics of an uninterrupted sweep."""
    import glob
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg = resolve("smoke")
    data = write_synthetic_dataset(tmp_path / "data", [("Town01", 0), ("Town01", 1), ("Town01", 2), ("Town02", 0)], 4, bev=cfg.bev)

    def argv(name: str) -> list[str]:
        return [sys.executable, "-m", "bevbench.cli", "sweep", "--preset", "smoke", "--data", str(data), "--only", "cvt-l1-4cam",
                "--tracking-uri", f"sqlite:///{tmp_path / name}.db", "--runs-dir", str(tmp_path / name),
                "--accelerator", "cpu", "--devices", "1",
                "--set", "train.max_steps=8", "train.log_images=false", "loader.train=Town01:01-02",  # 2 steps/epoch
                "model.backbone=tf_efficientnet_lite0"]  # kill / resume mechanics: the lighter backbone, 3x faster steps

    env = {**os.environ, "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"}
    proc = subprocess.Popen(argv("killed"), env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    pattern = str(tmp_path / "killed" / "sweeps" / "*" / "seed-0" / "cvt-l1-4cam" / "last.ckpt")
    while time.monotonic() < deadline and not glob.glob(pattern):
        assert proc.poll() is None, "the sweep ended before it could be killed"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert glob.glob(pattern), "timed out waiting for the first checkpoint"
    subprocess.run(argv("killed"), env=env, cwd=tmp_path, check=True, timeout=300, capture_output=True)
    subprocess.run(argv("reference"), env=env, cwd=tmp_path, check=True, timeout=300, capture_output=True)
    killed, reference = _children(f"sqlite:///{tmp_path / 'killed'}.db"), _children(f"sqlite:///{tmp_path / 'reference'}.db")
    assert list(killed) == list(reference) == ["cvt-l1-4cam"]  # one child: resumed in its own run, no duplicate
    child = killed["cvt-l1-4cam"]
    assert child.data.tags.get("resumed_from", "").endswith("last.ckpt")  # continued from the checkpoint
    metrics = _eval_metrics(child)
    assert {f"{t}/iou_{c}" for t in ("Town01", "Town02") for c in ("road", "lane", "route")} <= set(metrics)
    assert metrics == _eval_metrics(reference["cvt-l1-4cam"])
