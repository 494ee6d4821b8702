"""DDP on CPU the way it is used: 2 processes, gloo, Lightning re-running the command for rank 1.

``bevbench train ... --accelerator cpu --devices 2 --strategy ddp`` and ``bevbench sweep ... --only cvt-l1-4cam``
(same flags) run as real subprocesses through a small entry script that writes each rank's exit code to a file
(Lightning starts rank 1 by re-running that script). Checked: one MLflow run per child, created and written by
rank 0 only (every metric logged once per step), ``last.ckpt``/``best.ckpt`` written once and loadable with
``weights_only=True``, evaluation on rank 0, exit 0 on every rank; a SIGKILL of the launcher mid-run leaves no
rank behind and the same command resumes the child in its own run.
"""
from __future__ import annotations

import glob
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bevbench.config import resolve
from bevbench.data.synthetic import write_synthetic_dataset

ENTRY = """
import os, sys
from pathlib import Path
from bevbench.cli import main
code = main(sys.argv[1:])
Path(os.environ["RC_DIR"], "rank-" + os.environ.get("LOCAL_RANK", "0")).write_text(str(code))
sys.exit(code)
"""
DDP = ["--accelerator", "cpu", "--devices", "2", "--strategy", "ddp"]


@pytest.fixture(scope="module")
def ddp_data(tmp_path_factory) -> Path:
    """4 frames per route: with 2 ranks at batch 4 the training routes Town01:01-02 make one step per epoch."""
    data = tmp_path_factory.mktemp("ddp") / "data"
    routes = [("Town01", 0), ("Town01", 1), ("Town01", 2), ("Town02", 0)]
    return write_synthetic_dataset(data, routes, 4, bev=resolve("smoke").bev)


def _env(rc_dir: Path) -> dict:
    rc_dir.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k not in ("LOCAL_RANK", "RANK", "WORLD_SIZE", "MASTER_PORT", "NODE_RANK")}
    return {**env, "RC_DIR": str(rc_dir), "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false",
            "PYTHONPATH": str(Path(__file__).resolve().parents[1])}


def _rank_codes(rc_dir: Path) -> dict:
    return {p.name: p.read_text() for p in sorted(rc_dir.glob("rank-*"))}


def _experiment_runs(uri: str):
    from mlflow import MlflowClient
    from mlflow.entities import ViewType

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(resolve("smoke").train.experiment)
    return client, client.search_runs([exp.experiment_id], "", run_view_type=ViewType.ALL)


def _live(pgid: int) -> list[str]:
    """Processes of a process group that are not zombies."""
    out = subprocess.run(["ps", "-o", "pid=,stat=", "-g", str(pgid)], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if line.split() and "Z" not in line.split()[1]]


def _load(path: Path) -> dict:
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)


def test_ddp_train_two_cpu_processes(tmp_path, ddp_data):
    entry = tmp_path / "entry.py"
    entry.write_text(ENTRY)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    argv = [sys.executable, str(entry), "train", "--preset", "smoke", "--data", str(ddp_data), *DDP, "--epochs", "2",
            "--tracking-uri", uri, "--set", "loader.train=Town01:01-02"]
    proc = subprocess.run(argv, env=_env(tmp_path / "rc"), cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _rank_codes(tmp_path / "rc") == {"rank-0": "0", "rank-1": "0"}  # both ranks ran the command, exit 0

    client, runs = _experiment_runs(uri)
    assert len(runs) == 1, [r.info.run_name for r in runs]  # rank 1 attached to rank 0's run, created none
    run = runs[0]
    assert run.info.status == "FINISHED" and run.info.run_name == "cvt-focal-4cam"
    assert run.data.params["train.strategy"] == "ddp" and run.data.params["train.devices"] == "2"
    for key in set(run.data.metrics) - {"epoch"}:  # logged once: no metric twice at one step ("epoch" rides along each)
        steps = [m.step for m in client.get_metric_history(run.info.run_id, key)]
        assert len(steps) == len(set(steps)), (key, steps)
    assert len(client.get_metric_history(run.info.run_id, "train_seconds")) == 1
    assert len(client.get_metric_history(run.info.run_id, "val/loss")) == 2  # one validation per epoch, rank 0's
    assert sorted(f.path for f in client.list_artifacts(run.info.run_id, "checkpoints")) == [
        "checkpoints/best.ckpt", "checkpoints/last.ckpt"]
    run_dir = tmp_path / "runs" / "cvt-focal-4cam"
    assert sorted(p.name for p in run_dir.glob("*.ckpt")) == ["best.ckpt", "last.ckpt"]  # no -v1 copies
    last = _load(run_dir / "last.ckpt")
    # the last step's, also when val/loss did not improve in the last epoch (this seeded smoke fit's second epoch does
    # not: Lightning 2.6's save_last=True then left last.ckpt at step 1; training/run.py writes it on its own)
    assert last["global_step"] == 2 and last["hyper_parameters"]["config"]["train"]["strategy"] == "ddp"
    assert _load(run_dir / "best.ckpt")["state_dict"].keys() == last["state_dict"].keys()


def test_ddp_sweep_sigkill_launcher_then_rerun_resumes(tmp_path, ddp_data):
    entry = tmp_path / "entry.py"
    entry.write_text(ENTRY)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    argv = [sys.executable, str(entry), "sweep", "--preset", "smoke", "--data", str(ddp_data), "--only", "cvt-l1-4cam",
            *DDP, "--tracking-uri", uri, "--runs-dir", str(tmp_path / "runs"),
            "--set", "train.epochs=10", "train.max_steps=3", "train.log_images=false", "loader.train=Town01:01-02",
            "model.backbone=tf_efficientnet_lite0"]  # kill / resume mechanics: the lighter backbone, 3x faster steps
    proc = subprocess.Popen(argv, env=_env(tmp_path / "rc1"), cwd=tmp_path, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pattern = str(tmp_path / "runs" / "sweeps" / "*" / "seed-0" / "cvt-l1-4cam" / "last.ckpt")
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and not glob.glob(pattern):
            assert proc.poll() is None, "the sweep ended before it could be killed"
            time.sleep(0.05)
        assert glob.glob(pattern), "timed out waiting for the first checkpoint"
        os.kill(proc.pid, signal.SIGKILL)  # the launcher (rank 0) only; rank 1 must notice and exit by itself
        proc.wait(timeout=30)
        deadline = time.monotonic() + 60
        while _live(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _live(proc.pid), "rank 1 outlived its launcher"
    finally:
        if _live(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)  # this test's own process group only
    _, runs = _experiment_runs(uri)
    killed = [r for r in runs if r.info.run_name == "cvt-l1-4cam"]
    assert len(killed) == 1 and killed[0].info.status == "RUNNING"  # the kill left it RUNNING

    rerun = subprocess.run(argv, env=_env(tmp_path / "rc2"), cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert _rank_codes(tmp_path / "rc2") == {"rank-0": "0", "rank-1": "0"}
    client, runs = _experiment_runs(uri)
    assert not [r.info.run_name for r in runs if r.info.status == "RUNNING"]
    parents = [r for r in runs if r.data.tags.get("bevbench.sweep") == "1"]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId")]
    assert len(parents) == 1 and len(children) == 1 and len(runs) == 2  # no duplicate, nothing deleted
    child = children[0]
    assert child.info.run_id == killed[0].info.run_id  # resumed in its own run
    assert child.info.status == "FINISHED" and child.data.tags["bevbench.sweep.stage"] == "done"
    assert child.data.tags["resumed_from"].endswith("last.ckpt")
    for split in ("Town01", "Town02"):  # evaluated (on rank 0, one device) after the DDP fit
        assert all(0 <= child.data.metrics[f"{split}/iou_{c}"] <= 1 for c in ("road", "lane", "route"))
    run_dir = Path(child.data.tags["run_dir"])
    assert _load(run_dir / "last.ckpt")["global_step"] == 3
    assert _load(run_dir / "best.ckpt")["hyper_parameters"]["config"]["train"]["devices"] == "2"


def test_ddp_validation_is_reduced_over_the_ranks(tmp_path, ddp_data):
    """val/loss and the validation IoUs of a 2-process DDP fit are those of the whole validation split: equal (1e-5)
    to one process validating the same weights on the same data and seed; best.ckpt is chosen on that value."""
    import lightning as L
    from mlflow import MlflowClient

    from bevbench.data.datamodule import BevDataModule
    from bevbench.training.module import load_checkpoint

    entry = tmp_path / "entry.py"
    entry.write_text(ENTRY)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    # validation on Town01:00 (4 frames): 2 per rank under DDP, one batch of 4 in one process
    argv = [sys.executable, str(entry), "train", "--preset", "smoke", "--data", str(ddp_data), *DDP, "--epochs", "2",
            "--tracking-uri", uri, "--set", "loader.train=Town01:01-02", "--set", "train.log_images=false"]
    proc = subprocess.run(argv, env=_env(tmp_path / "rc"), cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    client, runs = _experiment_runs(uri)
    run = runs[0]
    hist = {k: sorted(client.get_metric_history(run.info.run_id, k), key=lambda m: m.step)
            for k in ("val/loss", "val/iou_road", "val/iou_lane", "val/iou_route", "val/loss_road")}
    assert all(len(h) == 2 for h in hist.values())  # one validation per epoch, logged once

    run_dir = tmp_path / "runs" / "cvt-focal-4cam"
    last = load_checkpoint(run_dir / "last.ckpt")  # the weights the second validation ran with
    cfg = last.cfg
    one = L.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                    enable_model_summary=False)
    got = one.validate(last, datamodule=BevDataModule(cfg, ddp_data), verbose=False)[0]
    for key, h in hist.items():
        assert h[-1].value == pytest.approx(got[key], abs=1e-5), key

    best = _load(run_dir / "best.ckpt")
    state = next(v for k, v in best["callbacks"].items() if k.startswith("ModelCheckpoint{'monitor': 'val/loss'"))
    losses = [m.value for m in hist["val/loss"]]
    assert float(state["best_model_score"]) == pytest.approx(min(losses), abs=1e-6)  # chosen on the reduced value
    assert best["epoch"] == losses.index(min(losses))  # the epoch of the lowest reduced val/loss
