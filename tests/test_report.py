"""bevbench report against MLflow runs made here with the sweep layout (sqlite in tmp), a synthetic dataset,
fake per-frame IoU artifacts and tiny checkpoints. The e2e test on a real smoke sweep is test_report_e2e.py."""
from __future__ import annotations

import json
import math
import tempfile

import numpy as np
import pandas as pd
import pytest
import torch
from torch import nn

from bevbench.config import resolve
from bevbench.errors import BevbenchError
from bevbench.report import reference as REF
from bevbench.report import tables as T
from bevbench.report.figures import png_is_nonblank

TOWN02_ROUTES = (0, 1)
FRAMES = 6
SEGS = ["straight", "straight", "turn", "turn", "junction", "straight"]


class TinyNet(nn.Module):
    """Logits [B,3,h,w] from the trajectory raster and the mean camera brightness (so cameras matter)."""

    def __init__(self, n_cameras: int):
        super().__init__()
        self.conv = nn.Conv2d(1, 3, 3, padding=1)
        self.cam = nn.Linear(n_cameras, 3)

    def forward(self, batch):
        x = self.conv(batch["trajectory"])  # [B,3,h,w]
        b = self.cam(batch["images"].mean(dim=(2, 3, 4)))  # [B,3]
        return x + b[:, :, None, None]  # [B,3,h,w]


def _cfg(model: str, loss: str, cams: int, seed: int):
    return resolve("smoke", {"model.name": model, "train.loss": loss, "loader.cameras": cams, "train.seed": seed})


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    """A sweep (2 seeds x the six models) in a fresh sqlite store, with a synthetic Town01/Town02 dataset."""
    import mlflow
    from mlflow.entities import Metric, Param

    from bevbench.data.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("report")
    cfg0 = _cfg("cvt", "focal", 4, 0)
    rig = [c for c in cfg0.rig]
    for c in rig:
        c.width, c.height = cfg0.loader.image_width, cfg0.loader.image_height
    data = write_synthetic_dataset(
        root / "data", [("Town01", 0)] + [("Town02", r) for r in TOWN02_ROUTES], FRAMES, rig=rig, bev=cfg0.bev, segments=SEGS
    )
    uri = f"sqlite:///{root / 'mlflow.db'}"
    client = mlflow.MlflowClient(uri)
    exp = client.create_experiment("bevbench", artifact_location=(root / "mlruns").as_uri())
    parent = client.create_run(exp, run_name="sweep-smoke", tags={"bevbench.sweep": "1"})
    rng = np.random.default_rng(0)
    truth = {}
    for seed in (0, 1):
        for i, label in enumerate(T.MODEL_ORDER):
            model, loss, cams = label.split("-")
            cams = int(cams[0])
            cfg = _cfg(model, loss, cams, seed)
            run = client.create_run(
                exp,
                run_name=label,
                tags={"mlflow.parentRunId": parent.info.run_id, "model": model, "loss": loss, "cameras": str(cams), "seed": str(seed)},
            )
            rid = run.info.run_id
            metrics, t0 = [], 1_700_000_000_000
            for epoch in range(3):
                step = 10 * (epoch + 1)
                metrics += [Metric("train/loss", 1.0 / (epoch + 1 + i), t0, step), Metric("val/loss", 1.2 / (epoch + 1 + i), t0, step)]
                metrics.append(Metric("epoch", epoch, t0, step))
            # model i gets IoU ~ 0.4 + 0.05 i, so unet-l1-4cam (i=5) is best everywhere
            for split in ("Town01", "Town02"):
                for k in ("road", "lane", "route"):
                    v = 0.4 + 0.05 * i + 0.01 * seed + (0.1 if k == "road" else 0.0)
                    metrics.append(Metric(f"{split}/iou_{k}", v, t0, 0))
                    truth[(label, seed, split, k)] = v
            client.log_batch(rid, metrics=metrics, params=[Param("model.name", model), Param("train.loss", loss)])
            art = root / "art" / rid
            (art / "eval" / "Town02").mkdir(parents=True)
            (art / "config.json").write_text(cfg.to_json())
            rows = [
                {"town": "Town02", "route": r, "frame": f, "segment": SEGS[f], "iou_road": rng.random(), "iou_lane": rng.random(), "iou_route": 0.2 + 0.1 * i}
                for r in TOWN02_ROUTES
                for f in range(FRAMES)
            ]
            pd.DataFrame(rows).to_parquet(art / "eval" / "Town02" / "per_frame.parquet")
            if seed == 0:  # the report runs the first seed of each model
                (art / "checkpoints").mkdir()
                state = {f"net.{k}": v for k, v in TinyNet(cams).state_dict().items()}  # BevModule keeps the network as .net
                torch.save({"hyper_parameters": {"config": cfg.to_dict()}, "state_dict": state}, art / "checkpoints" / "best.ckpt")
            client.log_artifacts(rid, str(art))
            client.set_terminated(rid)
    client.set_terminated(parent.info.run_id)
    return {"uri": uri, "data": data, "parent": parent.info.run_id, "root": root, "truth": truth, "client": client, "exp": exp}


@pytest.fixture
def tiny_models(monkeypatch):
    """load_checkpoint rebuilds networks through build_network: make it build TinyNet."""
    import bevbench.training.module as module

    monkeypatch.setattr(module, "build_network", lambda cfg: TinyNet(module.n_cameras(cfg)))


# ----------------------------------------------------------------------------------------------- tables
def test_mean_ci_t_distribution():
    mean, half, n = T.mean_ci([1.0, 2.0, 3.0])
    assert (mean, n) == (2.0, 3)
    assert half == pytest.approx(4.302653 / math.sqrt(3), rel=1e-5)  # t_{0.975, 2} * s / sqrt(n), s = 1
    assert math.isnan(T.mean_ci([0.5])[1]) and T.mean_ci([0.5])[0] == 0.5
    assert T.mean_ci([math.nan])[2] == 0


def test_iou_table_order_bold_and_formats():
    runs = pd.DataFrame(
        [{"label": m, "metrics.Town02/iou_road": 0.1 * (i + 1), "metrics.Town02/iou_lane": 0.5 - 0.05 * i, "metrics.Town02/iou_route": 0.3}
         for i, m in enumerate(reversed(T.MODEL_ORDER))]
    )
    table = T.iou_table(runs, "Town02")
    assert list(table.index) == list(T.MODEL_ORDER)
    md = T.to_markdown(table).splitlines()
    assert md[0] == "| Model | Road | Trajectory | Lane |"
    assert len(md) == 2 + 6
    assert "**0.600**" in md[2] and "**0.500**" in md[-1]  # cvt-focal-3cam best road; unet-l1-4cam best lane
    assert md[2].count("**0.300**") == 1 and all("**0.300**" in line for line in md[2:])  # ties all bold
    tex = T.to_latex(table, caption="IoU on Town02")
    for key in (r"\toprule", r"\midrule", r"\bottomrule", r"\textbf{0.600}", r"\caption{IoU on Town02}", "unet-l1-4cam"):
        assert key in tex
    back = pd.read_csv(__import__("io").StringIO(T.to_csv(table)))
    assert list(back["model"]) == list(T.MODEL_ORDER) and back["Road"].iloc[0] == pytest.approx(0.6)


def test_segment_and_frame_tables():
    pf = pd.DataFrame(
        [{"label": m, "seed": 0, "route": 0, "frame": f, "segment": SEGS[f], "iou_road": 0.1 * f, "iou_lane": math.nan, "iou_route": 0.5} for m in T.MODEL_ORDER[:2] for f in range(FRAMES)]
    )
    seg = T.segment_table(pf)
    assert seg.at["cvt-focal-3cam", "turn Road"] == pytest.approx(0.25)  # frames 2, 3
    assert seg.at["cvt-focal-3cam", "junction frames"] == 1
    assert seg.at["cvt-focal-3cam", "straight mean"] == pytest.approx(np.mean([np.mean([0.0, 0.1, 0.5]), 0.5]))  # NaN lane skipped
    ft = T.frame_table(pf, 0, 4)
    assert list(ft.columns) == ["Road", "Trajectory", "Lane"] and ft.at["cvt-l1-3cam", "Road"] == pytest.approx(0.4)
    assert "–" in T.to_markdown(ft)  # NaN lane shown as a dash, never a number


# ----------------------------------------------------------------------------------------------- MLflow reading
def test_load_sweep_latest_and_errors(fake):
    from bevbench.report.data import load_sweep, metric_history

    sweep = load_sweep(None, fake["uri"])
    assert sweep.parent_id == fake["parent"]
    assert len(sweep.runs) == 12 and sweep.labels == list(T.MODEL_ORDER)
    assert set(sweep.runs["cameras"]) == {3, 4} and set(sweep.runs["seed"]) == {0, 1}
    hist = metric_history(sweep, sweep.runs["run_id"].iloc[0], "val/loss")
    assert list(hist["epoch"]) == [1, 2, 3] and list(hist["step"]) == [10, 20, 30]
    with pytest.raises(BevbenchError, match="--sweep"):
        load_sweep("0" * 32, fake["uri"])
    child = sweep.runs["run_id"].iloc[0]
    with pytest.raises(BevbenchError, match="not a sweep"):
        load_sweep(child, fake["uri"])


def test_no_sweep_is_a_user_error(fake, tmp_path):
    """A store whose only sweep was deleted has no sweep (a copy of the fake store: a fresh sqlite one is slow)."""
    import shutil

    import mlflow

    from bevbench.report.data import load_sweep

    shutil.copy(fake["root"] / "mlflow.db", tmp_path / "copy.db")
    uri = f"sqlite:///{tmp_path / 'copy.db'}"
    mlflow.MlflowClient(uri).delete_run(fake["parent"])
    with pytest.raises(BevbenchError, match="no sweep found"):
        load_sweep(None, uri)


# ----------------------------------------------------------------------------------------------- build
def test_build_report_on_fake_sweep(fake, tiny_models, tmp_path):
    from bevbench.report.build import build_report

    out = tmp_path / "rep"
    (tmp_path / "tempdir").mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tempfile, "tempdir", str(tmp_path / "tempdir"))
        res = build_report("Town02", out=out, data_dir=fake["data"], tracking_uri=fake["uri"], frame=3, route=1, speed_frames=2)
    assert sorted(p.name for p in (tmp_path / "tempdir").iterdir()) == []  # downloaded tables and checkpoints removed
    names = {p.name for p in res.files}
    for f in ("iou.md", "iou.tex", "iou.csv", "frame.md", "frame.tex", "frame.csv", "segments.md", "segments.csv", "efficiency.md",
              "inference_grid.png", "loss_curves.png", "route_iou.png", "segment_iou.png", "speed_accuracy.png", "summary.md", "report.md", "report.json"):
        assert f in names, f
        assert (out / f).stat().st_size > 0
    for png in sorted(out.glob("*.png")):
        assert png_is_nonblank(png), png
    # Table 2/3 numbers: mean of the two seeds, with a t CI of the 2 values; each followed by the study's row
    csv = pd.read_csv(out / "iou.csv")
    assert list(csv["source"]) == ["ours", "study"] * 6
    assert list(csv["model"]) == [m for label in T.MODEL_ORDER for m in (label, f"{label} (study)")]
    iou = csv.set_index("model")
    t = fake["truth"]
    for label in T.MODEL_ORDER:
        vals = [t[(label, s, "Town02", "road")] for s in (0, 1)]
        assert iou.at[label, "Road"] == pytest.approx(np.mean(vals))
        assert iou.at[label, "Road ci"] == pytest.approx(T.mean_ci(vals)[1])
        assert iou.at[label, "Road n"] == 2
        assert iou.at[label, "Road Δ"] == pytest.approx(np.mean(vals) - REF.IOU["Town02"][label]["road"])
        assert iou.at[f"{label} (study)", "Trajectory"] == REF.IOU["Town02"][label]["route"]
    md = (out / "iou.md").read_text().splitlines()
    gains = "Road vision gain | Trajectory vision gain | Lane vision gain"
    assert md[0] == f"| Model | Road | Trajectory | Lane | Road Δ | Trajectory Δ | Lane Δ | {gains} | Weights |"
    assert len(md) == 2 + 12 and "±" in md[2] and md[3].startswith("| *cvt-focal-3cam (study)* | 0.898 | 0.779 | 0.297 |")
    assert "**" in md[-2] and "**" not in md[-1]  # unet-l1-4cam best of ours; the study's rows never bold
    # 0.505 - 0.8981, 0.405 - 0.7787, 0.405 - 0.2970; an old sweep: no blind numbers (blank gains), weights from the config
    assert md[2].endswith("| -0.393 | -0.374 | +0.108 |  |  |  | backbone random init (not logged) |")
    assert md[3].endswith(f"|  |  |  | {REF.STUDY_WEIGHTS} |")
    assert csv["Road blind"].isna().all() and csv["Road vision gain"].isna().all()
    tex = (out / "iou.tex").read_text()
    assert r"\textit{cvt-l1-4cam (study)} & 0.914 & 0.781 & 0.316 &  &  &  &  &  &  & " + REF.STUDY_WEIGHTS + r" \\" in tex
    assert r"Road $\Delta$" in tex and "Table 3" in tex and r"95\% CI" in tex
    # Table 1 for route 1 frame 3: route IoU from the per-frame parquet (0.2 + 0.1 i)
    frame = pd.read_csv(out / "frame.csv").set_index("model")
    assert frame.at["cvt-l1-3cam", "Trajectory"] == pytest.approx(0.3)
    assert (res.route, res.frame) == (1, 3)
    eff = pd.read_csv(out / "efficiency.csv").set_index("model")
    assert (eff["Frames/s"] > 0).all() and eff.at["cvt-focal-3cam", "Params (M)"] * 1e6 == pytest.approx(sum(p.numel() for p in TinyNet(3).parameters()))
    # timed once per architecture (model, cameras, model section; not the loss): the two losses share one figure
    assert eff.at["cvt-focal-3cam", "Frames/s"] == eff.at["cvt-l1-3cam", "Frames/s"] and eff.at["cvt-l1-3cam", "Architecture"] == "cvt, 3 cameras"
    assert eff["Architecture"].nunique() == 3 and (eff["timing rounds"] >= 5).all() and (eff["timing batch"] == 1).all()
    effmd = (out / "efficiency.md").read_text()
    assert "| Architecture |" in effmd and "best of 5 timed rounds of 2 frames" in effmd and "timing" not in effmd.splitlines()[0]
    report = (out / "report.md").read_text()
    for png in ("inference_grid.png", "loss_curves.png", "route_iou.png", "segment_iou.png", "speed_accuracy.png"):
        assert f"]({png})" in report
    assert "unet-l1-4cam" in res.summary and "best unet-l1-4cam" in res.summary
    js = json.loads((out / "report.json").read_text())
    assert js["sweep"] == fake["parent"] and len(js["iou"]) == 6
    assert js["reference"]["table"] == "Table 3" and js["reference"]["delta"]["cvt-l1-4cam"]["Lane"] == pytest.approx(iou.at["cvt-l1-4cam", "Lane Δ"])
    # the findings: two seeds 0.01 apart, models 0.05 apart: CIs overlap between neighbours
    verdicts = {f["id"]: f["fixed"]["verdict"] for f in js["findings"]}
    assert list(verdicts) == [f"F{i}" for i in range(0, 8)]
    assert verdicts["F0"] == "not checked" and "F0: not checked" not in res.summary  # no blind numbers in an old sweep
    assert "no blind numbers" in res.summary and any("blind" in n for n in res.notes)
    assert verdicts["F1"] == "not reproduced"  # unet-l1-4cam is best everywhere, several CVTs clearly below
    assert verdicts["F2"] == "inconclusive"  # best UNet 0.655 vs best CVT 0.555, intervals ± 0.064
    assert verdicts["F4"] == "not reproduced"  # UNet's val loss is lower than CVT's here
    assert all(f["valthr"] is None for f in js["findings"])
    # runs evaluated before threshold selection: no val-selected table or curves, and the scorecard says so
    assert "iou_valthr.md" not in names and "iou_threshold.png" not in names
    assert "## Findings" in report and report.count("thresholds absent") == 9  # F0-F7 and the sentence
    assert any("_valthr" in n for n in res.notes) and any("iou_vs_threshold.csv" in n for n in res.notes)
    # logged onto the parent run
    arts = {a.path for a in fake["client"].list_artifacts(fake["parent"], "report/Town02")}
    assert "report/Town02/report.md" in arts and "report/Town02/iou.tex" in arts


def test_build_report_without_dataset_still_writes_tables(fake, tmp_path):
    from bevbench.report.build import build_report

    res = build_report("Town02", out=tmp_path / "r", tracking_uri=fake["uri"], log_to_mlflow=False)
    names = {p.name for p in res.files}
    assert {"iou.md", "frame.md", "route_iou.png", "loss_curves.png"} <= names
    assert "inference_grid.png" not in names
    assert any("--data" in n for n in res.notes)
    assert (res.route, res.frame) == (0, SEGS.index("junction"))  # no dataset: the middle junction frame of the lowest route
    assert "junction" in res.frame_reason


def test_user_errors(fake, tmp_path):
    from bevbench.report.build import build_report

    with pytest.raises(BevbenchError, match="--town.*Town01, Town02"):
        build_report("Town03", out=tmp_path, tracking_uri=fake["uri"], log_to_mlflow=False)
    with pytest.raises(BevbenchError, match="--frame"):
        build_report("Town02", out=tmp_path, tracking_uri=fake["uri"], frame=999, log_to_mlflow=False)
    with pytest.raises(BevbenchError, match="--models"):
        build_report("Town02", out=tmp_path, tracking_uri=fake["uri"], models=["cvt-l2-9cam"], log_to_mlflow=False)
    with pytest.raises(BevbenchError, match="dataset.json"):
        build_report("Town02", out=tmp_path, tracking_uri=fake["uri"], data_dir=tmp_path, log_to_mlflow=False)


def test_cli_one_line_error(fake, capsys):
    from bevbench.cli import main

    assert main(["report", "--town", "Town09", "--tracking-uri", fake["uri"], "--no-log"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("bevbench report: error:") and "Town09" in err[0]
