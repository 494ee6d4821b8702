"""End to end: the report of a real smoke sweep (tests/conftest.py ``smoke_sweep``) checked for content."""
from __future__ import annotations

import json

import pandas as pd
import pytest

from bevbench.report.figures import png_is_nonblank
from bevbench.report.tables import MODEL_ORDER

FIGURES = ("inference_grid.png", "loss_curves.png", "route_iou.png", "segment_iou.png", "speed_accuracy.png")


@pytest.fixture(scope="module")
def town02_result(smoke_sweep, tmp_path_factory):
    """The Town02 report of the smoke sweep, built once (the CLI is a thin wrapper over build_report)."""
    from bevbench.report.build import build_report

    out = tmp_path_factory.mktemp("report") / "Town02"
    return build_report("Town02", out=out, data_dir=smoke_sweep["data"], tracking_uri=smoke_sweep["uri"], speed_frames=2)


@pytest.fixture(scope="module")
def town02_report(town02_result):
    return town02_result.out_dir


def test_smoke_report_tables_have_six_rows_with_numbers(town02_report):
    out = town02_report
    iou = pd.read_csv(out / "iou.csv")
    ours = iou[iou["source"] == "ours"]
    assert list(ours["model"]) == list(MODEL_ORDER)
    assert list(iou.loc[iou["source"] == "study", "model"]) == [f"{m} (study)" for m in MODEL_ORDER]  # the study's Table 3
    for col in ("Road", "Trajectory", "Lane"):
        assert iou[col].between(0, 1).all(), col  # a number for every model and channel
        assert ours[f"{col} Δ"].notna().all(), col
    for col in ("Road", "Trajectory", "Lane"):  # every evaluation logs its blind pass: the vision gain is IoU minus blind IoU
        assert ours[f"{col} blind"].between(0, 1).all() and ours[f"{col} vision gain"].to_numpy() == pytest.approx(
            (ours[col] - ours[f"{col} blind"]).to_numpy(), abs=1e-6), col
    assert ours["Weights"].str.endswith("random init").all()  # the smoke preset: model.pretrained=none, logged
    md = (out / "iou.md").read_text().strip().splitlines()
    assert len(md) == 2 + 12 and all(line.count("|") == 12 for line in md)
    assert md[0] == ("| Model | Road | Trajectory | Lane | Road Δ | Trajectory Δ | Lane Δ | Road vision gain | Trajectory vision gain | "
                     "Lane vision gain | Weights |") and sum("**" in line for line in md[2:]) >= 3
    tex = (out / "iou.tex").read_text()
    assert tex.count(r"\\") == 13 and r"\toprule" in tex and r"\bottomrule" in tex and r"tf\_efficientnet\_lite0 random init" in tex
    frame = pd.read_csv(out / "frame.csv")
    assert len(frame) == 6
    eff = pd.read_csv(out / "efficiency.csv")
    assert len(eff) == 6 and (eff["Frames/s"] > 0).all() and (eff["Params (M)"] > 0).all()
    fps = eff.set_index("model")["Frames/s"]  # timed once per architecture: the losses share it
    assert fps["cvt-focal-4cam"] == fps["cvt-l1-4cam"] and fps["unet-focal-4cam"] == fps["unet-l1-4cam"] and eff["Architecture"].nunique() == 3
    seg = pd.read_csv(out / "segments.csv")
    assert len(seg) == 6


def test_smoke_report_figures_exist_and_are_not_blank(town02_report):
    for name in FIGURES:
        assert png_is_nonblank(town02_report / name), name
    report = (town02_report / "report.md").read_text()
    for name in FIGURES:
        assert f"]({name})" in report
    assert "## IoU per channel" in report and "Summary on Town02" in report and "## Findings" in report
    js = json.loads((town02_report / "report.json").read_text())
    assert [f["id"] for f in js["findings"]] == [f"F{i}" for i in range(0, 8)]
    f0 = js["findings"][0]
    assert f0["fixed"]["verdict"] != "not checked" and len(f0["fixed"]["checks"]) == 6  # one comparison per model
    assert "**Vision**" in (town02_report / "summary.md").read_text() and set(js["vision"]) == set(MODEL_ORDER)
    if js["iou_valthr"] is not None:  # the evaluation selected thresholds on the validation route
        assert png_is_nonblank(town02_report / "iou_threshold.png") and "](iou_valthr.csv)" in report


def test_inference_grid_agrees_with_evaluation(town02_result, smoke_sweep):
    """The report's own forward pass on the chosen frame gives the evaluation's per-frame IoU (same weights, the
    model's own normalisation), and its blind pass the evaluation's per-frame blind IoU."""
    from bevbench.report.data import load_sweep, per_frame_blind

    ours, logged = town02_result.tables["inference_iou"], town02_result.tables["frame"]
    assert list(ours.index) == list(logged.index) == list(MODEL_ORDER)
    pd.testing.assert_frame_equal(ours[list(logged.columns)].astype(float), logged.astype(float), check_names=False, atol=1e-5)
    pf = per_frame_blind(load_sweep(smoke_sweep["parent"], smoke_sweep["uri"]), "Town02")
    pf = pf[(pf["route"] == town02_result.route) & (pf["frame"] == town02_result.frame) & (pf["seed"] == 0)].set_index("label")
    blind = town02_result.tables["inference_blind_iou"]
    for heading, key in (("Road", "road"), ("Trajectory", "route"), ("Lane", "lane")):
        pd.testing.assert_series_equal(blind[heading].astype(float), pf.loc[blind.index, f"iou_{key}"].astype(float),
                                       check_names=False, atol=1e-5)


def test_smoke_report_logged_on_parent(town02_report, smoke_sweep):
    import mlflow

    client = mlflow.MlflowClient(smoke_sweep["uri"])
    arts = {a.path for a in client.list_artifacts(smoke_sweep["parent"], "report/Town02")}
    assert {"report/Town02/report.md", "report/Town02/iou.csv", "report/Town02/inference_grid.png"} <= arts
    js = json.loads((town02_report / "report.json").read_text())
    assert js["sweep"] == smoke_sweep["parent"] and set(js["iou"]) == set(MODEL_ORDER)
