"""Training/evaluation library on a tiny network and a synthetic format-v1 dataset (fast; no real models).

Covers: MLflow params/tags/metrics/artifacts, deterministic run folder with best/last checkpoints loadable with
``weights_only=True``, same seed -> same metrics, resume of a killed run under the same MLflow run id,
evaluate -> per-frame parquet + summary, and the one-line errors for bad names / folders.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import bevbench.models
from bevbench.config import BevConfig, resolve
from bevbench.data import format as fmt
from bevbench.data.synthetic import write_synthetic_dataset
from bevbench.errors import BevbenchError
from bevbench.training import evaluation as evaluation_mod
from bevbench.training import module as module_mod
from bevbench.training import run as run_mod
from bevbench.training import tracking
from bevbench.training.metrics import FRAME_COLUMNS

ROUTES = [("Town01", 0), ("Town01", 1), ("Town01", 2), ("Town02", 0), ("Town02", 1)]
FRAMES = 6


class TinyNet(nn.Module):
    """Trajectory + mean camera image at BEV size -> 3 logits; enough to learn the synthetic road."""

    def __init__(self, h: int, w: int):
        super().__init__()
        self.size = (h, w)
        self.conv = nn.Conv2d(4, 8, 3, padding=1)
        self.head = nn.Conv2d(8, 3, 1)

    def forward(self, batch):
        traj = batch["trajectory"]  # [B,1,h,w]
        img = F.interpolate(batch["images"].mean(1), size=self.size, mode="bilinear", align_corners=False)  # [B,3,h,w]
        return self.head(F.relu(self.conv(torch.cat([traj, img], 1))))  # [B,3,h,w]


@pytest.fixture(autouse=True)
def tiny_network(monkeypatch):
    monkeypatch.setattr(module_mod, "build_network", lambda cfg: TinyNet(cfg.bev.height, cfg.bev.width))
    if not hasattr(bevbench.models, "MODELS"):  # until the models package lands
        monkeypatch.setattr(bevbench.models, "MODELS", ("cvt", "unet"), raising=False)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    smoke = resolve("smoke")
    b = smoke.bev
    bev = BevConfig(height=b.height, width=b.width, resolution=b.resolution, ego_offset_px=b.ego_offset_px)
    return write_synthetic_dataset(tmp_path_factory.mktemp("data") / "ds", ROUTES, FRAMES, bev=bev, segments=["straight", "turn", "junction"])


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("work")


def _cfg(workdir: Path, **over):
    base = {
        "model.name": "cvt",
        "train.loss": "focal",
        "train.epochs": 2,
        "train.max_steps": -1,
        "train.lr": 1e-2,
        "train.runs_dir": str(workdir / "runs"),
        "train.tracking_uri": f"sqlite:///{workdir / 'mlflow.db'}",
        "train.figure_frames": 2,
        "train.log_every_n_steps": 1,
        "loader.train": "Town01:01-02",
        "loader.val": "Town01:00",
        "loader.workers": 0,
    }
    base.update(over)
    return resolve("smoke", base)


@pytest.fixture(scope="module")
def trained(data_dir, workdir):
    import bevbench.training.module as mm

    mp = pytest.MonkeyPatch()
    mp.setattr(mm, "build_network", lambda cfg: TinyNet(cfg.bev.height, cfg.bev.width))
    if not hasattr(bevbench.models, "MODELS"):
        mp.setattr(bevbench.models, "MODELS", ("cvt", "unet"), raising=False)
    try:
        cfg = _cfg(workdir)
        yield cfg, run_mod.train(cfg, data_dir, tags={"purpose": "test"})
    finally:
        mp.undo()


def test_train_writes_run_folder_and_checkpoints(trained):
    cfg, res = trained
    run_dir = Path(res["run_dir"])
    assert res["run_name"] == "cvt-focal-4cam" and run_dir.name == "cvt-focal-4cam"
    state = json.loads((run_dir / "run.json").read_text())
    assert state["run_id"] == res["run_id"]
    logged = run_mod.with_normalisation(cfg)  # the run fills in its images' normalisation (the weights')
    assert cfg.model.image_mean == [] and logged.model.image_mean == [0.5, 0.5, 0.5]  # Lite0 (smoke): its pretrained_cfg
    assert json.loads((run_dir / "config.json").read_text()) == logged.to_dict()
    for key in ("best_checkpoint", "last_checkpoint"):
        ckpt = torch.load(res[key], map_location="cpu", weights_only=True)  # must not need pickled objects
        assert ckpt["hyper_parameters"]["config"] == logged.to_dict()
        assert any(k.startswith("net.") for k in ckpt["state_dict"])
    assert res["steps"] == 2 * 3  # 2 epochs x 12 frames / batch 4
    for key in ("val/loss", "val/iou_road", "val/iou_lane", "val/iou_route", "train/loss", "train/iou_road"):
        assert key in res["metrics"], key


def test_mlflow_run_has_config_tags_metrics_artifacts(trained):
    cfg, res = trained
    client = tracking.client(res["tracking_uri"])
    run = client.get_run(res["run_id"])
    assert run.info.status == "FINISHED"
    assert run.info.run_name == "cvt-focal-4cam"
    tags = run.data.tags
    assert (tags["model"], tags["loss"], tags["cameras"], tags["seed"], tags["purpose"]) == ("cvt", "focal", "4", "0", "test")
    params = run.data.params
    assert params["train.lr"] == "0.01" and params["bev.height"] == str(cfg.bev.height)
    assert set(cfg.flat()) <= set(params)
    assert not any(k.startswith("config/") for k in params)  # no duplicate Lightning-style params
    for split in ("train", "val"):
        for name in ("loss", "iou_road", "iou_lane", "iou_route"):
            hist = client.get_metric_history(res["run_id"], f"{split}/{name}")
            assert len(hist) == 2, (split, name)  # one value per epoch
    assert client.get_metric_history(res["run_id"], "lr-AdamW")
    arts = {a.path for a in client.list_artifacts(res["run_id"])}
    assert {"config.json", "checkpoints", "predictions"} <= arts
    assert {a.path for a in client.list_artifacts(res["run_id"], "checkpoints")} == {"checkpoints/best.ckpt", "checkpoints/last.ckpt"}
    figs = sorted(a.path for a in client.list_artifacts(res["run_id"], "predictions"))
    assert figs == ["predictions/epoch_000.png", "predictions/epoch_001.png"]
    assert tracking.load_run_config(client, res["run_id"]).to_dict() == run_mod.with_normalisation(cfg).to_dict()


def test_evaluate_writes_per_frame_parquet_and_summary(trained, data_dir):
    cfg, res = trained
    out = run_mod.evaluate(res["run_id"], data_dir, "Town02", tracking_uri=res["tracking_uri"])
    assert out["routes"] == "Town02:00,01" and out["frames"] == 2 * FRAMES
    df = pd.read_parquet(out["parquet"])
    assert tuple(df.columns) == FRAME_COLUMNS and len(df) == 2 * FRAMES
    blind = pd.read_parquet(Path(out["parquet"]).with_name("per_frame_blind.parquet"))  # the blind pass, per frame
    assert tuple(blind.columns) == FRAME_COLUMNS and blind[["town", "route", "frame"]].equals(df[["town", "route", "frame"]])
    assert set(df["town"]) == {"Town02"} and sorted(set(df["route"])) == [0, 1]
    assert set(df["segment"]) == {"straight", "turn", "junction"}
    for name in ("road", "lane", "route"):
        assert 0.0 <= out["metrics"][f"test/iou_{name}"] <= 1.0
        assert df[f"iou_{name}"].dropna().between(0, 1).all()
    client = tracking.client(res["tracking_uri"])
    run = client.get_run(res["run_id"])
    assert run.data.metrics["test/iou_road"] == pytest.approx(out["metrics"]["test/iou_road"])
    assert "test/loss" in run.data.metrics
    arts = {a.path for a in client.list_artifacts(res["run_id"], "eval/test")}
    assert arts == {"eval/test/per_frame.parquet", "eval/test/summary.json", "eval/test/iou_vs_threshold.csv",
                    "eval/test/per_frame_blind.parquet", "eval/test/iou_vs_threshold_blind.csv"}
    for name in ("road", "lane", "route"):  # the blind baseline beside every IoU, and the gain over it
        for sfx in ("", "_valthr"):
            m = run.data.metrics
            assert 0.0 <= m[f"test/blind/iou_{name}{sfx}"] <= 1.0
            assert m[f"test/vision_gain/iou_{name}{sfx}"] == pytest.approx(m[f"test/iou_{name}{sfx}"] - m[f"test/blind/iou_{name}{sfx}"], abs=1e-6)
    # validation-selected thresholds: params, metrics at them, the IoU-vs-threshold table
    params = run.data.params
    grid = cfg.train.threshold_grid
    for name in ("road", "lane", "route"):
        assert float(params[f"eval.threshold_{name}"]) in grid
        assert f"test/iou_{name}_valthr" in run.data.metrics
    curve = pd.read_csv(out["curve_csv"])
    assert list(curve.columns) == ["threshold", "road", "lane", "route"] and curve["threshold"].tolist() == grid
    at_half = curve[curve["threshold"] == 0.5]
    for name in ("road", "lane", "route"):  # the grid at 0.5 is the fixed-threshold headline
        assert float(at_half[name].iloc[0]) == pytest.approx(out["metrics"][f"test/iou_{name}"], abs=1e-6)
        row = curve[curve["threshold"] == float(params[f"eval.threshold_{name}"])]
        assert out["metrics"][f"test/iou_{name}_valthr"] == pytest.approx(float(row[name].iloc[0]))
    assert {a.path for a in client.list_artifacts(res["run_id"], "eval")} >= {"eval/threshold_selection.json"}
    # explicit route list + split name
    out2 = run_mod.evaluate(res["run_id"], data_dir, "Town01:00", tracking_uri=res["tracking_uri"], split_name="Town01")
    assert out2["frames"] == FRAMES and "Town01/iou_route" in client.get_run(res["run_id"]).data.metrics


def _retarget(src: Path, dst: Path, town: str) -> Path:
    """A copy of dataset ``src`` whose ``town`` frames have every BEV target pixel set (other towns unchanged)."""
    import shutil

    from bevbench.data import format as fmt

    shutil.copytree(src, dst)
    for t, rid in fmt.list_routes(dst):
        if t == town:
            rdir = fmt.route_dir(dst, t, rid)
            for k in range(FRAMES):
                path = fmt.bev_path(rdir, k)
                fmt.atomic_write_bytes(path, fmt.encode_bev(np.ones_like(fmt.read_bev(path))))
    return dst


def test_thresholds_selected_once_on_val_only(data_dir, workdir, tmp_path, monkeypatch):
    """Selection uses the validation routes even when the test town is evaluated first, ignores the test data,
    and is read back (never re-selected) by later evaluations."""
    from bevbench.training import metrics as metrics_mod

    import shutil

    cfg = _cfg(workdir, **{"train.log_images": False})
    a, b, c = (run_mod.train(cfg, data_dir, run_name=f"thr-{n}") for n in "abc")
    for other_run in (b, c):  # the same weights in three runs, by construction
        shutil.copyfile(a["best_checkpoint"], other_run["best_checkpoint"])
    other = _retarget(data_dir, tmp_path / "other", "Town02")  # same Town01, different Town02 targets
    passes = []
    real_pass = evaluation_mod._test_pass
    monkeypatch.setattr(evaluation_mod, "_test_pass", lambda m, c, d, spec, split, *x, **k: passes.append((spec, split)) or real_pass(m, c, d, spec, split, *x, **k))
    uri = a["tracking_uri"]
    ea = run_mod.evaluate(a["run_id"], data_dir, "Town02", tracking_uri=uri, split_name="Town02")
    assert passes == [("Town01:00", "val"), ("Town02:00,01", "Town02")]  # val first, though Town02 was asked for
    eb = run_mod.evaluate(b["run_id"], other, "Town02", tracking_uri=uri, split_name="Town02")
    curve_a, curve_b = pd.read_csv(ea["curve_csv"]), pd.read_csv(eb["curve_csv"])
    assert not curve_a.equals(curve_b)  # the test data differ ...
    assert ea["thresholds"] == eb["thresholds"]  # ... the thresholds do not
    best_b = metrics_mod.select_thresholds(curve_b[["road", "lane", "route"]].to_numpy(), cfg.train.threshold_grid)
    assert best_b != list(eb["thresholds"].values())  # selecting on that test data would have picked others
    client = tracking.client(uri)
    params = client.get_run(a["run_id"]).data.params
    assert {c: float(params[f"eval.threshold_{c}"]) for c in ("road", "lane", "route")} == ea["thresholds"]

    # the validation split itself: one pass, and its own curve's argmax is the selection
    passes.clear()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(metrics_mod, "select_thresholds", lambda *x, **k: pytest.fail("re-selected thresholds"))
        ev = run_mod.evaluate(a["run_id"], data_dir, "Town01:00", tracking_uri=uri, split_name="Town01")
    assert passes == [("Town01:00", "Town01")]
    curve_v = pd.read_csv(ev["curve_csv"])
    assert metrics_mod.select_thresholds(curve_v[["road", "lane", "route"]].to_numpy(), cfg.train.threshold_grid) == list(ea["thresholds"].values())
    # a run first evaluated on its validation routes selects in that same pass
    passes.clear()
    ec = run_mod.evaluate(c["run_id"], data_dir, "Town01:00", tracking_uri=uri, split_name="Town01")
    assert passes == [("Town01:00", "Town01")] and ec["thresholds"] == ea["thresholds"]
    for name in ("road", "lane", "route"):
        row = curve_v[curve_v["threshold"] == ea["thresholds"][name]]
        assert ev["metrics"][f"Town01/iou_{name}_valthr"] == pytest.approx(float(row[name].iloc[0]))
        assert ev["metrics"][f"Town01/iou_{name}_valthr"] >= ev["metrics"][f"Town01/iou_{name}"] - 1e-9  # best on val


def test_evaluate_errors(trained, data_dir):
    _, res = trained
    with pytest.raises(BevbenchError, match="unknown town 'Town07'; valid: Town01, Town02"):
        run_mod.evaluate(res["run_id"], data_dir, "Town07", tracking_uri=res["tracking_uri"])
    with pytest.raises(BevbenchError, match="no MLflow run"):
        run_mod.evaluate("0" * 32, data_dir, "Town02", tracking_uri=res["tracking_uri"])


def test_same_seed_same_metrics_other_seed_differs(trained, data_dir, workdir):
    cfg, res = trained
    again = run_mod.train(cfg, data_dir, run_name="cvt-focal-4cam-again")
    assert again["run_id"] != res["run_id"]
    for key in ("val/loss", "val/iou_road", "val/iou_route", "train/loss"):
        assert again["metrics"][key] == res["metrics"][key], key
    other = run_mod.train(_cfg(workdir, **{"train.seed": 1}), data_dir)
    assert other["run_name"] == "cvt-focal-4cam-s1"
    assert other["metrics"]["val/loss"] != res["metrics"]["val/loss"]


def test_resume_continues_killed_run_under_same_mlflow_run(data_dir, workdir, monkeypatch):
    cfg = _cfg(workdir, **{"train.loss": "l1", "train.log_images": False})

    def die_in_second_epoch(self):
        if self.current_epoch == 1:
            raise RuntimeError("killed")

    monkeypatch.setattr(module_mod.BevModule, "on_train_epoch_start", die_in_second_epoch, raising=False)
    with pytest.raises(RuntimeError, match="killed"):
        run_mod.train(cfg, data_dir)
    run_dir = workdir / "runs" / "cvt-l1-4cam"
    run_id = json.loads((run_dir / "run.json").read_text())["run_id"]
    client = tracking.client(cfg.train.tracking_uri)
    assert client.get_run(run_id).info.status == "FAILED"
    assert torch.load(run_dir / "last.ckpt", weights_only=True)["epoch"] == 0

    with pytest.raises(BevbenchError, match="--resume"):
        run_mod.train(cfg, data_dir)  # folder taken
    with pytest.raises(BevbenchError, match="train.lr"):
        run_mod.train(_cfg(workdir, **{"train.loss": "l1", "train.log_images": False, "train.lr": 0.5}), data_dir, resume=True)

    monkeypatch.undo()
    monkeypatch.setattr(module_mod, "build_network", lambda c: TinyNet(c.bev.height, c.bev.width))
    if not hasattr(bevbench.models, "MODELS"):
        monkeypatch.setattr(bevbench.models, "MODELS", ("cvt", "unet"), raising=False)
    res = run_mod.train(cfg, data_dir, resume=True)
    assert res["run_id"] == run_id and res["steps"] == 6
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    steps = sorted(m.step for m in client.get_metric_history(run_id, "val/loss"))
    assert len(steps) == 2 and steps[0] < steps[1]  # epoch 0 from the killed process, epoch 1 from the resume
    assert run.data.tags["resumed_from"].endswith("last.ckpt")


def test_failed_run_on_bad_input_does_not_block_the_next_one(data_dir, workdir, tmp_path):
    """Bad input found at build time leaves no run behind; bad input found during the first epoch leaves a FAILED
    run without checkpoint, and the same command after the fix starts afresh (the failed MLflow run deleted)."""
    import shutil

    data = tmp_path / "ds"
    shutil.copytree(data_dir, data)
    cfg = _cfg(workdir, **{"train.loss": "l1", "train.log_images": False, "train.epochs": 1})
    run_dir = workdir / "runs" / "cvt-l1-4cam-bad-input"
    front = data / "Town01" / "route_02" / "images" / "front" / "000003.jpg"
    good = front.read_bytes()
    front.unlink()
    with pytest.raises(BevbenchError, match="000003.jpg: missing file"):
        run_mod.train(cfg, data, run_name=run_dir.name)
    assert not run_dir.exists()  # found before any run existed
    front.write_bytes(good[:20] + bytes(len(good) // 3))  # exists, does not decode: found while training
    with pytest.raises(BevbenchError, match="000003.jpg: corrupt"):
        run_mod.train(cfg, data, run_name=run_dir.name)
    failed = json.loads((run_dir / "run.json").read_text())["run_id"]
    client = tracking.client(cfg.train.tracking_uri)
    assert client.get_run(failed).info.status == "FAILED" and not list(run_dir.glob("*.ckpt"))
    front.write_bytes(good)  # the input fixed: the same command runs
    res = run_mod.train(cfg, data, run_name=run_dir.name)
    assert res["run_id"] != failed and client.get_run(res["run_id"]).info.status == "FINISHED"
    assert client.get_run(failed).info.lifecycle_stage == "deleted"
    assert json.loads((run_dir / "run.json").read_text())["run_id"] == res["run_id"]
    (inp,) = client.get_run(res["run_id"]).inputs.dataset_inputs  # the dataset it was trained on
    assert inp.dataset.digest == fmt.dataset_digest(data) == fmt.dataset_digest(data_dir) and inp.dataset.name == "ds"
    with pytest.raises(BevbenchError, match="--resume"):  # a run with a checkpoint is never cleared
        run_mod.train(cfg, data, run_name=run_dir.name)


def test_dataset_digest_tells_data_apart(data_dir, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(data_dir, copy)
    assert fmt.dataset_digest(copy) == fmt.dataset_digest(data_dir)  # content, not the path
    rdir = fmt.route_dir(copy, "Town01", 1)
    sums = fmt.read_checksums(rdir)
    path = fmt.bev_path(rdir, 0)
    path.write_bytes(fmt.encode_bev(np.zeros((3, 4, 4), np.uint8)))  # other data, checksums rewritten to match
    sums["bev/000000.png"] = fmt.file_checksum(path)
    fmt.write_checksums(rdir, sums)
    assert fmt.dataset_digest(copy) != fmt.dataset_digest(data_dir)


def test_resume_without_run_and_bad_names(data_dir, workdir):
    with pytest.raises(BevbenchError, match="nothing to resume"):
        run_mod.train(_cfg(workdir, **{"train.loss": "l1"}), data_dir, run_name="never-trained", resume=True)
    with pytest.raises(BevbenchError, match=r"unknown model 'vit'; valid: cvt, (.*, )?unet"):
        run_mod.train(_cfg(workdir, **{"model.name": "vit"}), data_dir)
    with pytest.raises(BevbenchError, match="unknown loss 'dice'; valid: focal, l1"):
        run_mod.train(_cfg(workdir, **{"train.loss": "dice"}), data_dir)
    with pytest.raises(BevbenchError, match="unknown cameras '5'; valid: 3, 4"):
        run_mod.train(_cfg(workdir, **{"loader.cameras": 5}), data_dir)
    with pytest.raises(BevbenchError, match="dataset.json"):
        run_mod.train(_cfg(workdir), workdir / "nowhere")


def test_tracking_uri_resolution(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert tracking.resolve_tracking_uri() == f"sqlite:///{tmp_path.resolve() / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:////elsewhere/x.db")
    assert tracking.resolve_tracking_uri() == "sqlite:////elsewhere/x.db"
    assert tracking.resolve_tracking_uri("http://server:5000") == "http://server:5000"


def test_one_cycle_schedule_stepped_per_iteration(data_dir, workdir):
    """lr goes up from lr/div_factor to lr then down to lr/(div_factor*final_div_factor) over all steps."""
    cfg = _cfg(workdir, **{"train.log_images": False, "train.epochs": 2, "train.lr": 0.01, "train.pct_start": 0.3})
    res = run_mod.train(cfg, data_dir, run_name="schedule")
    client = tracking.client(res["tracking_uri"])
    lrs = [m.value for m in sorted(client.get_metric_history(res["run_id"], "lr-AdamW"), key=lambda m: m.step)]
    assert len(lrs) == 6
    assert lrs[0] == pytest.approx(0.01 / cfg.train.div_factor)
    assert max(lrs) > 0.5 * 0.01 and lrs[-1] < lrs[2]


def test_time_budget_fits_one_cycle_schedule(data_dir, workdir):
    """With train.max_time_min the schedule shrinks to the steps that fit, and training ends with it."""
    cfg = _cfg(workdir, **{"train.log_images": False, "train.epochs": 400, "train.max_time_min": 0.15})
    res = run_mod.train(cfg, data_dir, run_name="budget")
    client = tracking.client(res["tracking_uri"])
    fitted = client.get_metric_history(res["run_id"], "schedule/total_steps")
    assert len(fitted) == 1 and fitted[0].value < 400 * 3
    assert res["steps"] <= fitted[0].value
    assert "val/iou_road" in res["metrics"]  # the last step was validated
    assert res["train_seconds"] < 60
