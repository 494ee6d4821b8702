"""``bevbench robustness`` on a smoke sweep whose children differ in ``bev.channels``: a study child (road, lane,
route) and a child adding ``vehicle``, trained on a 5-channel synthetic dataset. Each model is scored on its own
channels; the vehicle child gets iou_vehicle rows and MLflow metrics, the study child none, and the study
child's numbers equal a 3-channel evaluation of the same frames.

Two UNet children of 2 steps each (the cheapest real models), 4 frames, two corruptions at one severity.
"""
from __future__ import annotations

import copy
import json

import numpy as np
import pandas as pd
import pytest

from bevbench.config import resolve
from bevbench.data.synthetic import write_synthetic_dataset
from bevbench.robustness import outputs

ALL = ["road", "lane", "route", "vehicle", "pedestrian"]
GRID = [{"model": "unet", "cameras": 4, "loss": "l1"},
        {"model": "unet", "cameras": 4, "loss": "l1", "name": "unet-l1-4cam-vehicle", "bev.channels": ["road", "lane", "route", "vehicle"]}]
CORRUPTIONS = ["frame-lost", "jpeg"]
ROUTES = [("Town01", 0), ("Town01", 1), ("Town01", 2)]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> dict:
    import os

    from bevbench.cli import main

    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    root = tmp_path_factory.mktemp("robust_channels")
    bev = copy.deepcopy(resolve("smoke").bev)
    bev.channels = ALL
    data = write_synthetic_dataset(root / "data", ROUTES, 2, bev=bev)
    uri = f"sqlite:///{root / 'mlflow.db'}"
    argv = ["sweep", "--preset", "smoke", "--data", str(data), "--tracking-uri", uri, "--runs-dir", str(root / "runs"),
            "--accelerator", "cpu", "--devices", "1",
            "--set", "train.max_steps=2", "loader.train=Town01:01-02",
            f"sweep.grid={json.dumps(GRID)}", 'sweep.evaluate=["Town01=@val"]']
    assert main(argv) == 0
    out = root / "robust"
    argv = ["robustness", "--town", "Town01", "--tracking-uri", uri, "--out", str(out), "--corruptions", *CORRUPTIONS,
            "--severities", "2", "--workers", "0", "--threads", "1"]
    assert main(argv) == 0
    return {"data": data, "uri": uri, "root": root, "out": out}


def test_each_model_on_its_own_channels(sweep):
    out = sweep["out"]
    for name in outputs.FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    csv = pd.read_csv(out / "robustness.csv")
    assert "iou_vehicle" in csv.columns and "rr_vehicle" in csv.columns and "iou_pedestrian" not in csv.columns
    veh, study = csv[csv["model"] == "unet-l1-4cam-vehicle"], csv[csv["model"] == "unet-l1-4cam"]
    assert len(veh) and veh["iou_vehicle"].between(0, 1).all()  # rr_vehicle: NaN where 2 steps give clean IoU 0
    assert len(study) and study["iou_vehicle"].isna().all()
    js = json.loads((out / "robustness.json").read_text())
    assert "mrr_vehicle" in js["summary"]["unet-l1-4cam-vehicle"] and "clean_iou_vehicle" in js["summary"]["unet-l1-4cam-vehicle"]
    assert not any("vehicle" in k for k in js["summary"]["unet-l1-4cam"])
    # the overall mean stays over the study's three channels
    s = js["summary"]["unet-l1-4cam-vehicle"]
    three = [s[f"mrr_{c}"] for c in ("road", "lane", "route") if s[f"mrr_{c}"] is not None]
    assert s["mrr"] == pytest.approx(np.mean(three))
    header = next(line for line in (out / "robustness.md").read_text().splitlines() if line.startswith("| Model"))
    assert "mRR Vehicle" in header and "Pedestrian" not in header


def test_vehicle_metrics_on_the_vehicle_child_only(sweep):
    from mlflow import MlflowClient

    client = MlflowClient(sweep["uri"])
    exp = client.get_experiment_by_name(resolve("smoke").train.experiment)
    kids = {r.info.run_name: r.data.metrics for r in client.search_runs([exp.experiment_id], "") if r.data.tags.get("mlflow.parentRunId")}
    veh, study = kids["unet-l1-4cam-vehicle"], kids["unet-l1-4cam"]
    for key in ("Town01-robust/clean/iou_vehicle", "Town01-robust/jpeg-2/iou_vehicle", "Town01-robust/frame-lost-2/iou_vehicle"):
        assert key in veh, key
    assert "Town01-robust/jpeg-2/iou_road" in study
    assert not any(k.startswith("Town01-robust") and "vehicle" in k for k in study)


def test_study_child_unchanged_vs_a_three_channel_evaluation(sweep):
    """The study child alone loads only road, lane, route (the dataset's 3-channel path): same numbers."""
    from bevbench.report.data import load_sweep
    from bevbench.robustness import catalogue as cat
    from bevbench.robustness.runner import evaluate_models, load_models

    sw = load_sweep(None, sweep["uri"])
    models = load_models(sw, sweep["root"] / "ckpt", [])
    sel = cat.make_selection(CORRUPTIONS, [2])
    both, *_ = evaluate_models(models, sweep["data"], "Town01", sel, workers=0)
    alone, *_ = evaluate_models([m for m in load_models(sw, sweep["root"] / "ckpt2", []) if m.label == "unet-l1-4cam"],
                                sweep["data"], "Town01", sel, workers=0)
    cols = ["iou_road", "iou_lane", "iou_route"]
    a = both[both["model"] == "unet-l1-4cam"].reset_index(drop=True)
    assert "iou_vehicle" not in alone.columns
    pd.testing.assert_frame_equal(a[cols], alone[cols].reset_index(drop=True))


def test_model_channels_missing_from_the_dataset_is_one_line(sweep, tmp_path, capsys):
    from bevbench.cli import main

    three = write_synthetic_dataset(tmp_path / "three", ROUTES, 2, bev=copy.deepcopy(resolve("smoke").bev))
    argv = ["robustness", "--town", "Town01", "--tracking-uri", sweep["uri"], "--out", str(tmp_path / "o"), "--data", str(three),
            "--corruptions", "jpeg", "--severities", "1", "--workers", "0", "--no-log"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "dataset.json" in err and "bev_channels" in err and "vehicle" in err
