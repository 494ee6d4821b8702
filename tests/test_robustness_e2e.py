"""End to end: ``bevbench robustness`` on the real smoke sweep of the test session (tests/conftest.py)."""
from __future__ import annotations

import json
import tempfile

import mlflow
import pandas as pd
import pytest

from bevbench.cli import main
from bevbench.report.figures import png_is_nonblank
from bevbench.report.tables import MODEL_ORDER
from bevbench.robustness import outputs

CORRUPTIONS = ["camera-crash", "frame-lost", "camera-removed", "extrinsic-yaw", "fog", "jpeg"]


@pytest.fixture(scope="module")
def robust(smoke_sweep, tmp_path_factory):
    out = tmp_path_factory.mktemp("robust") / "Town02"
    argv = ["robustness", "--town", "Town02", "--tracking-uri", smoke_sweep["uri"], "--out", str(out), "--frames", "6",
            "--corruptions", *CORRUPTIONS, "--severities", "1", "3", "--workers", "1", "--threads", "1"]
    tmp = tmp_path_factory.mktemp("tempdir")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tempfile, "tempdir", str(tmp))
        assert main(argv) == 0
    assert sorted(p.name for p in tmp.iterdir()) == []  # downloaded checkpoints are removed once loaded
    return out


def test_writes_every_file(robust):
    for name in outputs.OUTPUT_FILES:
        assert (robust / name).is_file() and (robust / name).stat().st_size > 0, name
    assert png_is_nonblank(robust / "robustness.png") and png_is_nonblank(robust / "robustness_gain.png")
    md = (robust / "robustness.md").read_text()
    assert "## Summary" in md and "mRR" in md and all(m in md for m in MODEL_ORDER)
    assert r"\toprule" in (robust / "robustness.tex").read_text()
    js = json.loads((robust / "robustness.json").read_text())
    assert js["frames"] == 6 and js["corruptions"] == CORRUPTIONS and js["severities"] == [1, 3]
    assert set(js["summary"]) == set(MODEL_ORDER)
    assert js["runtime"]["wall_s"] > 0 and js["runtime"]["cpu_s"] > 0


def test_cvt_runs_with_a_camera_removed_and_unet_rows_say_not_applicable(robust):
    df = pd.read_csv(robust / "robustness.csv")
    agg = df[df["variant"] == "all"].set_index(["model", "corruption", "severity"])
    for m in ("cvt-l1-4cam", "cvt-focal-3cam"):
        row = agg.loc[(m, "camera-removed", 1)]
        assert bool(row["applicable"]) and pd.notna(row["iou_lane"])
    assert int(agg.loc[("cvt-l1-4cam", "camera-removed", 1), "variants"]) == 4  # each camera in turn
    assert not bool(agg.loc[("cvt-focal-3cam", "camera-removed", 3), "applicable"])  # would leave no camera
    for m in ("unet-focal-4cam", "unet-l1-4cam"):
        row = agg.loc[(m, "camera-removed", 1)]
        assert not bool(row["applicable"]) and pd.isna(row["iou_road"]) and "fixed order" in row["note"]
        yaw, clean = agg.loc[(m, "extrinsic-yaw", 3)], agg.loc[(m, "clean", 0)]
        assert yaw["iou_road"] == clean["iou_road"] and "does not depend on K and E" in yaw["note"]
    md = (robust / "robustness.md").read_text()
    assert "n/a" in md


def test_blind_reference_row_is_reported_and_left_out_of_the_mrr(robust):
    js = json.loads((robust / "robustness.json").read_text())
    agg = outputs.aggregate(pd.read_csv(robust / "robustness.csv"))
    for m in MODEL_ORDER:
        s = js["summary"][m]
        blind = agg[(agg["model"] == m) & (agg["corruption"] == "blind")].iloc[0]
        assert blind["group"] == "reference" and int(blind["variants"]) == 1
        rr = float(blind["rr"])  # NaN (None in the JSON) where a random smoke model's clean IoU is 0
        assert abs(s["blind_mean_iou"] - float(blind["mean_iou"])) < 1e-9
        assert (s["blind_rr"] is None and rr != rr) or abs(s["blind_rr"] - rr) < 1e-9, (m, s["blind_rr"], rr)
        cor = agg[(agg["model"] == m) & ~agg["corruption"].isin(["clean", "blind"]) & agg["applicable"]]
        mrr = cor.groupby("corruption")["rr"].mean().mean()  # over the catalogue's corruptions only
        assert ((s["mrr"] is None and mrr != mrr) or abs(s["mrr"] - mrr) < 1e-9) and s["worst"] != "blind", (m, s["mrr"], mrr)
    md = (robust / "robustness.md").read_text()
    assert "Blind mIoU (ratio)" in md and "| blind | – |" in md


def test_share_of_the_vision_gain_kept_is_in_the_csv_and_summary(robust):
    from bevbench.robustness.gain import BLIND_GAIN

    js = json.loads((robust / "robustness.json").read_text())
    csv = pd.read_csv(robust / "robustness.csv")
    agg = csv[csv["variant"] == "all"]
    for m in MODEL_ORDER:
        a = agg[agg["model"] == m].set_index(["corruption", "severity"])
        clean, blind = a.loc[("clean", 0)], a.loc[("blind", 0)]
        s = js["summary"][m]
        for c in ("road", "lane", "route"):
            gain = clean[f"iou_{c}"] - blind[f"iou_{c}"]
            assert abs(s[f"vision_gain_{c}"] - gain) < 1e-9
            fog = a.loc[("fog", 3)]
            want = (fog[f"iou_{c}"] - blind[f"iou_{c}"]) / gain if abs(gain) >= BLIND_GAIN else float("nan")
            assert (pd.isna(want) and pd.isna(fog[f"gain_kept_{c}"])) or abs(fog[f"gain_kept_{c}"] - want) < 1e-9
        assert s["blind_model"] == (abs(s["vision_gain"]) < BLIND_GAIN)
    assert "## Vision gain and the share of it each corruption keeps" in (robust / "robustness.md").read_text()


def test_blind_reference_equals_evaluate_on_the_same_frames(smoke_sweep, tmp_path):
    """The blind row (every camera the normalisation's mean image) on all of Town02's frames equals each child's
    ``Town02/blind/iou_<ch>`` from evaluate (the sweep's Town02 split) to 1e-4, and clean / vision gain likewise. Settings
    that keep the arithmetic evaluate's: fp32, torch on the CPU, BatchNorms not folded, the whole batch per encoder call
    and evaluate's batch size (the smoke preset's loader.batch_size, 4)."""
    from bevbench.config import resolve

    out = tmp_path / "same"
    argv = ["robustness", "--town", "Town02", "--tracking-uri", smoke_sweep["uri"], "--out", str(out), "--no-log",
            "--corruptions", "camera-crash", "--severities", "1", "--workers", "0", "--threads", "1", "--accelerator", "cpu",
            "--precision", "32-true", "--engine", "torch", "--no-fold", "--encoder-batch", "0",
            "--batch-size", str(resolve("smoke").loader.batch_size)]
    assert main(argv) == 0
    js = json.loads((out / "robustness.json").read_text())
    client = mlflow.MlflowClient(smoke_sweep["uri"])
    children = client.search_runs([client.get_run(smoke_sweep["parent"]).info.experiment_id],
                                  f"tags.mlflow.parentRunId = '{smoke_sweep['parent']}'")
    metrics = {r.info.run_name: r.data.metrics for r in children}
    assert set(js["summary"]) == set(MODEL_ORDER) and js["frames"] >= 8
    for m, s in js["summary"].items():
        for c in ("road", "lane", "route"):
            assert abs(s[f"blind_iou_{c}"] - metrics[m][f"Town02/blind/iou_{c}"]) <= 1e-4, (m, c)
            assert abs(s[f"clean_iou_{c}"] - metrics[m][f"Town02/iou_{c}"]) <= 1e-4, (m, c)
            assert abs(s[f"vision_gain_{c}"] - metrics[m][f"Town02/vision_gain/iou_{c}"]) <= 1e-4, (m, c)


def test_metrics_on_children_and_files_on_parent(robust, smoke_sweep):
    client = mlflow.MlflowClient(smoke_sweep["uri"])
    children = client.search_runs([client.get_run(smoke_sweep["parent"]).info.experiment_id],
                                  f"tags.mlflow.parentRunId = '{smoke_sweep['parent']}'")
    by_name = {r.info.run_name: r.data.metrics for r in children}
    cvt, unet = by_name["cvt-l1-4cam"], by_name["unet-l1-4cam"]
    for key in ("Town02-robust/clean/iou_road", "Town02-robust/camera-crash-1/iou_lane", "Town02-robust/fog-3/iou_route",
                "Town02-robust/camera-removed-1/iou_road", "Town02-robust/vision_gain", "Town02-robust/vision_gain_road"):
        assert key in cvt, key
    assert "Town02-robust/fog-1/iou_road" in unet and "Town02-robust/camera-removed-1/iou_road" not in unet
    arts = {a.path for a in client.list_artifacts(smoke_sweep["parent"], "report/Town02")}
    assert {f"report/Town02/{n}" for n in outputs.OUTPUT_FILES} <= arts


def test_report_md_gains_a_robustness_section(robust):
    report = robust / "report.md"
    report.write_text("# bevbench report: Town02\n\nbody\n\n## Notes\n\n- a note\n")
    assert outputs.update_report_md(robust) and outputs.update_report_md(robust)  # twice: replaced, not repeated
    text = report.read_text()
    assert text.count("## Robustness") == 1 and text.index("## Robustness") < text.index("## Notes")
    assert "robustness.png" in text and "cvt-l1-4cam" in text
    from types import SimpleNamespace

    from bevbench.report.build import ReportResult
    from bevbench.report.document import report_md

    iou = pd.DataFrame({"Road": [0.5], "Trajectory": [0.4], "Lane": [0.2]}, index=["cvt-l1-4cam"])
    result = ReportResult(out_dir=robust, sweep=SimpleNamespace(parent_name="s", parent_id="p", uri="u"), town="Town02", tables={"iou": iou})
    built = report_md(result, "one seed")  # what `bevbench report` writes into the same folder
    assert built.count("## Robustness") == 1
    assert built.index("cvt-focal-3cam | ") < built.index("unet-l1-4cam | ")  # paper order


@pytest.mark.parametrize("extra,needle", [
    (["--corruptions", "haze"], "unknown corruption 'haze'"),
    (["--severities", "4"], "severity 4 out of range"),
    (["--camera", "roof"], "unknown camera 'roof'"),
    (["--scene", "night=/no/such/dir"], "not a bevbench dataset"),
    (["--encoder-batch", "-1"], "--encoder-batch"),
    (["--models", "vit-l1-4cam"], "models ['vit-l1-4cam'] not in the sweep"),
])
def test_bad_input_is_one_line_and_exit_2(extra, needle, smoke_sweep, tmp_path, capsys):
    argv = ["robustness", "--town", "Town02", "--tracking-uri", smoke_sweep["uri"], "--out", str(tmp_path), "--no-log",
            "--corruptions", "camera-crash", "--frames", "2", "--workers", "0"]
    if extra[0] == "--corruptions":
        argv = argv[: argv.index("--corruptions")] + argv[argv.index("--corruptions") + 2:]
    assert main(argv + extra) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err


def test_sweep_without_checkpoints_is_one_line_and_exit_2(smoke_sweep, tmp_path, monkeypatch, capsys):
    uri = f"sqlite:///{tmp_path / 'empty.db'}"
    client = mlflow.MlflowClient(uri)
    exp = client.create_experiment("bevbench")
    parent = client.create_run(exp, tags={"bevbench.sweep": "1", "mlflow.runName": "sweep-empty"})
    client.create_run(exp, tags={"mlflow.parentRunId": parent.info.run_id, "mlflow.runName": "cvt-l1-4cam", "model": "cvt"})
    monkeypatch.chdir(tmp_path)
    argv = ["robustness", "--town", "Town02", "--tracking-uri", uri, "--data", str(smoke_sweep["data"]), "--no-log"]
    assert main(argv) == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]  # (MLflow logs creating the new store)
    assert len(lines) == 1 and lines[0].startswith("bevbench robustness: error: --sweep: ")
    assert "no checkpoint for any child (cvt-l1-4cam)" in lines[0] and parent.info.run_id in lines[0]


def test_models_restricts_the_run_to_those_children(smoke_sweep, tmp_path):
    out = tmp_path / "two"
    argv = ["robustness", "--town", "Town02", "--tracking-uri", smoke_sweep["uri"], "--out", str(out), "--no-log",
            "--corruptions", "camera-crash", "--severities", "1", "--frames", "2", "--workers", "0",
            "--models", "unet-l1-4cam", "cvt-l1-4cam"]
    assert main(argv) == 0
    js = json.loads((out / "robustness.json").read_text())
    assert list(js["summary"]) == ["cvt-l1-4cam", "unet-l1-4cam"]  # the sweep's order, not the flag's
