"""A model registered inside the test goes through train -> evaluate -> report on the smoke data (issue 25): the
registry is the only place the report learns model names from. The tiny model has its own config dataclass
(``model.tiny.width``), no shared backbone, and looks at its cameras (the blind pass changes its output)."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

import pandas as pd
import pytest
import torch
from torch import nn

from bevbench.models import registry
from bevbench.report import tables as T


@dataclass
class TinyConfig:
    width: int = 4


class TinyBev(nn.Module):
    """Logits [B,C,h,w] from the cameras' mean image (pooled to the BEV grid) and the route raster."""

    def __init__(self, out_channels: int, bev_hw: tuple[int, int], width: int):
        super().__init__()
        self.bev_hw = bev_hw
        self.image = nn.Sequential(nn.Conv2d(3, width, 3, padding=1), nn.ReLU(), nn.Conv2d(width, out_channels, 1))
        self.route = nn.Conv2d(1, out_channels, 3, padding=1)

    def forward(self, batch):
        x = batch["images"].mean(dim=1)  # [B,3,H,W]
        x = nn.functional.adaptive_avg_pool2d(self.image(x), self.bev_hw)  # [B,C,h,w]
        return x + self.route(batch["trajectory"])  # [B,C,h,w]


def build_tiny(spec: registry.BuildSpec) -> nn.Module:
    return TinyBev(spec.out_channels, (int(spec.grid.height), int(spec.grid.width)), spec.options.width)


GRID = [{"model": "tiny", "cameras": 3, "loss": "focal"}, {"model": "tiny", "cameras": 3, "loss": "l1"}]


@pytest.fixture(scope="module")
def tiny_report(tmp_path_factory):
    """Generate the smoke data, sweep the two tiny children (train, evaluate on Town01 and Town02), report Town02."""
    from bevbench.cli import main
    from bevbench.config import resolve
    from bevbench.report.build import build_report
    from bevbench.sweep import run_sweep

    registry.register_model("tiny", config=TinyConfig, summary="a few convolutions (test)", replace=True)(build_tiny)
    old_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        root = tmp_path_factory.mktemp("tiny")
        os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
        data, uri = root / "data", f"sqlite:///{root / 'mlflow.db'}"
        assert main(["generate", "--preset", "smoke", "--out", str(data)]) == 0
        cfg = resolve("smoke", {"model.name": "tiny", "model.tiny.width": 6, "train.runs_dir": str(root / "runs")})
        assert cfg.model.tiny.width == 6  # the model's own section of the resolved config
        cfg.sweep.grid = [dict(e) for e in GRID]
        sweep = run_sweep(cfg, data, tracking_uri=uri)
        assert sweep["complete"]
        result = build_report("Town02", out=root / "report", data_dir=data, tracking_uri=uri, speed_frames=1, log_to_mlflow=False)
        yield result
    finally:
        torch.set_num_threads(old_threads)
        registry.unregister_model("tiny")


def test_registered_model_gets_its_rows_vision_gain_and_speed(tiny_report):
    out = tiny_report.out_dir
    csv = pd.read_csv(out / "iou.csv").set_index("model")
    iou = csv[csv["source"] == "ours"]
    assert list(iou.index) == ["tiny-focal-3cam", "tiny-l1-3cam"]  # after the study's rows (its grid first), none of them its own
    assert list(csv.index[:6]) == [f"{m} (study)" for m in T.MODEL_ORDER] and csv["Road Δ"].isna().all()
    for col in ("Road", "Road blind", "Road vision gain", "Lane vision gain", "Trajectory vision gain"):
        assert iou[col].notna().all(), col
    assert iou["Road vision gain"].to_numpy() == pytest.approx((iou["Road"] - iou["Road blind"]).to_numpy(), abs=1e-6)
    assert (iou["Weights"] == "no shared backbone").all()  # a model of its own: its runs say so (weights.source)
    md = (out / "iou.md").read_text()
    assert "| tiny-focal-3cam |" in md and "Road vision gain" in md
    eff = pd.read_csv(out / "efficiency.csv").set_index("model")
    assert (eff["Frames/s"] > 0).all() and eff["Frames/s"].nunique() == 1 and set(eff["Architecture"]) == {"tiny, 3 cameras"}
    js = json.loads((out / "report.json").read_text())
    card = {f["id"]: f for f in js["findings"]}
    assert [c["a"] for c in card["F0"]["fixed"]["checks"]] == ["tiny-focal-3cam", "tiny-l1-3cam"]  # F0 decided for it
    assert card["F0"]["fixed"]["verdict"] in ("reproduced", "not reproduced", "inconclusive")
    assert all(card[f"F{i}"]["fixed"]["verdict"] == "not checked" for i in (1, 2, 3, 4, 5, 6, 7))  # the study's claims: cvt vs unet
    assert set(js["vision"]) == {"tiny-focal-3cam", "tiny-l1-3cam"}
    names = {p.name for p in tiny_report.files}
    assert {"inference_grid.png", "route_iou.png", "speed_accuracy.png", "segment_iou.png", "loss_curves.png"} <= names
    blind = tiny_report.tables["inference_blind_iou"]
    assert list(blind.index) == ["tiny-focal-3cam", "tiny-l1-3cam"] and blind.notna().any().any()
