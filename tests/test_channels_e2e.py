"""End to end with the real train/evaluate/report: a smoke sweep on a 5-channel synthetic dataset whose grid has a
study entry (3 channels) and an entry whose ``bev.channels`` adds ``vehicle``; the vehicle child logs
``{split}/iou_vehicle``, its per-frame table carries the column, and the report shows a Vehicle column.

Two UNet children of 2 steps each (the cheapest real models on 2 CPU cores), evaluated on one split.
"""
from __future__ import annotations

import copy
import json

import pandas as pd
import pytest

from bevbench.config import resolve
from bevbench.data.synthetic import write_synthetic_dataset

ALL = ["road", "lane", "route", "vehicle", "pedestrian"]
GRID = [{"model": "unet", "cameras": 4, "loss": "l1"},
        {"model": "unet", "cameras": 4, "loss": "l1", "name": "unet-l1-4cam-vehicle", "bev.channels": ["road", "lane", "route", "vehicle"]}]


@pytest.fixture(scope="module")
def vehicle_sweep(tmp_path_factory) -> dict:
    import os

    from bevbench.cli import main

    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    root = tmp_path_factory.mktemp("channels_sweep")
    bev = copy.deepcopy(resolve("smoke").bev)
    bev.channels = ALL
    data = write_synthetic_dataset(root / "data", [("Town01", 0), ("Town01", 1), ("Town01", 2)], 4, bev=bev)
    uri = f"sqlite:///{root / 'mlflow.db'}"
    argv = ["sweep", "--preset", "smoke", "--data", str(data), "--tracking-uri", uri, "--runs-dir", str(root / "runs"),
            "--accelerator", "cpu", "--devices", "1",
            "--set", "train.max_steps=2", "train.log_images=true", "train.figure_frames=1", "loader.train=Town01:01-02",
            f"sweep.grid={json.dumps(GRID)}", 'sweep.evaluate=["Town01=@val"]']
    assert main(argv) == 0
    return {"data": data, "uri": uri, "root": root}


def _children(uri: str) -> dict:
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(resolve("smoke").train.experiment)
    return {r.info.run_name: r for r in client.search_runs([exp.experiment_id], "") if r.data.tags.get("mlflow.parentRunId")}


def test_grid_entry_with_vehicle_trains_and_evaluates_it(vehicle_sweep):
    from mlflow import MlflowClient

    kids = _children(vehicle_sweep["uri"])
    assert set(kids) == {"unet-l1-4cam", "unet-l1-4cam-vehicle"}
    veh, study = kids["unet-l1-4cam-vehicle"], kids["unet-l1-4cam"]
    assert veh.info.status == "FINISHED" and veh.data.tags["bev_channels"] == "road,lane,route,vehicle"
    assert json.loads(veh.data.params["bev.channels"].replace("'", '"')) == ["road", "lane", "route", "vehicle"]
    for key in ("Town01/iou_vehicle", "Town01/iou_vehicle_valthr", "val/iou_vehicle", "val/loss_vehicle"):
        assert 0.0 <= veh.data.metrics[key] <= 1.0 or key.endswith("loss_vehicle")
    assert "eval.threshold_vehicle" in veh.data.params and "eval.threshold_pedestrian" not in veh.data.params
    assert not any("vehicle" in k or "pedestrian" in k for k in study.data.metrics)  # the study entry: its 3 channels
    client = MlflowClient(vehicle_sweep["uri"])
    local = client.download_artifacts(veh.info.run_id, "eval/Town01/per_frame.parquet", str(vehicle_sweep["root"]))
    df = pd.read_parquet(local)
    assert list(df.columns)[-4:] == ["iou_road", "iou_lane", "iou_route", "iou_vehicle"] and len(df) == 4
    curve = pd.read_csv(client.download_artifacts(veh.info.run_id, "eval/Town01/iou_vs_threshold.csv", str(vehicle_sweep["root"] / "c")))
    assert list(curve.columns) == ["threshold", "road", "lane", "route", "vehicle"]


def test_report_shows_the_vehicle_column(vehicle_sweep, tmp_path):
    from bevbench.report.build import build_report
    from bevbench.report.figures import png_is_nonblank

    res = build_report("Town01", out=tmp_path / "report", data_dir=vehicle_sweep["data"], tracking_uri=vehicle_sweep["uri"],
                       speed_frames=1, log_to_mlflow=False)
    iou = res.tables["iou"]
    assert [c for c in ("Road", "Trajectory", "Lane", "Vehicle") if c in iou.columns] == ["Road", "Trajectory", "Lane", "Vehicle"]
    assert pd.isna(iou.at["unet-l1-4cam", "Vehicle"]) and 0.0 <= iou.at["unet-l1-4cam-vehicle", "Vehicle"] <= 1.0
    md = (tmp_path / "report" / "report.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| Model | Road"))
    assert header.split(" | ")[1:5] == ["Road", "Trajectory", "Lane", "Vehicle"]
    assert "Pedestrian" not in header
    csv = pd.read_csv(tmp_path / "report" / "iou.csv")
    assert "Vehicle" in csv.columns
    assert "Vehicle" in res.tables["frame"].columns and "Vehicle" in res.tables["inference_iou"].columns
    for name in ("inference_grid.png", "route_iou.png", "iou_threshold.png", "segment_iou.png"):
        assert png_is_nonblank(tmp_path / "report" / name), name
