"""End to end on the real models: generate the smoke dataset, train CVT and UNet through the CLI and the library,
evaluate on the unseen Town02 (per-frame parquet), reload the checkpoint with weights_only=True (< 2 min)."""
from __future__ import annotations

import json
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

from bevbench.cli import main
from bevbench.config import resolve
from bevbench.training import tracking
from bevbench.training.metrics import FRAME_COLUMNS


@pytest.fixture(scope="module")
def smoke_data(tmp_path_factory) -> Path:
    from bevbench.data.generate import generate_dataset

    out = tmp_path_factory.mktemp("smoke") / "data"
    generate_dataset(resolve("smoke"), out, progress=False)
    return out


def test_smoke_train_and_evaluate_cvt_cli_and_unet_library(smoke_data, tmp_path, monkeypatch, capsys):
    t0 = time.perf_counter()
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    # CLI: default tracking URI is sqlite:///<cwd>/mlflow.db, runs in ./runs/<run name>/
    rc = main(["train", "--model", "cvt", "--cameras", "4", "--loss", "l1", "--preset", "smoke", "--data", str(smoke_data)])
    assert rc == 0
    run_dir = tmp_path / "runs" / "cvt-l1-4cam"
    run_id = json.loads((run_dir / "run.json").read_text())["run_id"]
    assert (tmp_path / "mlflow.db").is_file()
    ckpt = torch.load(run_dir / "best.ckpt", map_location="cpu", weights_only=True)
    assert ckpt["hyper_parameters"]["config"]["model"]["name"] == "cvt"

    rc = main(["evaluate", "--run", run_id, "--town", "Town02", "--data", str(smoke_data)])
    assert rc == 0
    df = pd.read_parquet(run_dir / "eval" / "test" / "per_frame.parquet")
    assert tuple(df.columns) == FRAME_COLUMNS and len(df) == resolve("smoke").generate.frames_test
    assert set(df["town"]) == {"Town02"}
    client = tracking.client(tracking.default_tracking_uri())
    run = client.get_run(run_id)
    metrics, params = run.data.metrics, run.data.params
    grid = resolve("smoke").train.threshold_grid
    for name in ("road", "lane", "route"):
        assert 0.0 <= metrics[f"test/iou_{name}"] <= 1.0
        assert f"val/iou_{name}" in metrics and f"train/iou_{name}" in metrics
        assert f"test/iou_{name}_valthr" in metrics and float(params[f"eval.threshold_{name}"]) in grid
    curve = pd.read_csv(run_dir / "eval" / "test" / "iou_vs_threshold.csv")
    assert list(curve.columns) == ["threshold", "road", "lane", "route"] and len(curve) == len(grid)
    arts = {a.path for a in client.list_artifacts(run_id, "eval/test")}
    assert "eval/test/iou_vs_threshold.csv" in arts
    assert "eval/threshold_selection.json" in {a.path for a in client.list_artifacts(run_id, "eval")}

    # library: UNet, 3 cameras, focal, as a child of a parent run
    from bevbench.training.run import evaluate, train

    parent = client.create_run(client.get_experiment_by_name("bevbench").experiment_id).info.run_id
    cfg = resolve("smoke", {"model.name": "unet", "loader.cameras": 3, "train.loss": "focal", "train.log_images": False})
    res = train(cfg, smoke_data, parent_run_id=parent, tags={"sweep": "test"})
    assert res["run_name"] == "unet-focal-3cam"
    run = client.get_run(res["run_id"])
    assert run.data.tags["mlflow.parentRunId"] == parent and run.data.tags["cameras"] == "3"
    out = evaluate(res["run_id"], smoke_data, "Town02:00-01")
    assert out["frames"] == len(df)
    assert set(out["metrics"]) >= {"test/iou_road", "test/iou_lane", "test/iou_route", "test/loss",
                                   "test/iou_road_valthr", "test/iou_lane_valthr", "test/iou_route_valthr"}
    print(f"smoke e2e (2 trainings + 2 evaluations): {time.perf_counter() - t0:.0f} s")  # target < 120 s on an idle CPU


def test_cli_errors_are_one_line(smoke_data, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--model", "vit", "--preset", "smoke", "--data", str(smoke_data)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown model 'vit'; valid: cvt, lift, unet" in err  # the registry's models, sorted
    assert main(["train", "--loss", "dice", "--preset", "smoke", "--data", str(smoke_data)]) == 2
    assert "valid: focal, l1" in capsys.readouterr().err
    assert main(["train", "--preset", "tiny", "--data", str(smoke_data)]) == 2
    assert "valid: paper, quick, smoke" in capsys.readouterr().err
    assert main(["evaluate", "--run", "f" * 32, "--town", "Town02", "--data", str(smoke_data)]) == 2
    assert "no MLflow run" in capsys.readouterr().err
