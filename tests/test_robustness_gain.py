"""The share of the vision gain each corruption keeps, ``(IoU_c - IoU_blind) / (IoU_clean - IoU_blind)``: its columns,
the blind threshold, the summary, and the md / tex / csv / json / png outputs, on made-up rows (no model runs)."""
from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from bevbench.report.figures import png_is_nonblank
from bevbench.robustness import catalogue as cat
from bevbench.robustness import gain as G
from bevbench.robustness import outputs

CORRUPTIONS = ["camera-crash", "extrinsic-yaw", "fog"]
#: clean and blind IoU (road, lane, route) of each made-up model; "blind-model" gains 0.004 mIoU: blind
MODELS = {
    "seeing-model": ((0.80, 0.30, 0.85), (0.50, 0.05, 0.70)),
    "blind-model": ((0.70, 0.20, 0.80), (0.695, 0.20, 0.793)),
}


def _rows() -> pd.DataFrame:
    rows = []
    for m, (clean, blind) in MODELS.items():
        items = [("clean", 0, clean), ("blind", 0, blind)]
        for i, c in enumerate(CORRUPTIONS):
            for s in (1, 3):
                keep = 1.0 - 0.2 * s - 0.05 * i  # the share of every channel's gain kept
                items.append((c, s, tuple(b + keep * (v - b) for v, b in zip(clean, blind))))
        for corr, sev, v in items:
            rows.append({"model": m, "run_id": m, "group": cat.Instance(corr, sev).group, "corruption": corr, "severity": sev,
                         "variant": "all", "applicable": True, "note": "", "iou_road": v[0], "iou_lane": v[1], "iou_route": v[2]})
    return pd.DataFrame(rows)


def test_gain_kept_columns_follow_the_formula_and_the_blind_threshold():
    agg = outputs.aggregate(_rows())
    see = agg[agg["model"] == "seeing-model"].set_index(["corruption", "severity"])
    assert see.loc[("clean", 0), "gain_kept"] == pytest.approx(1.0) and see.loc[("blind", 0), "gain_kept"] == pytest.approx(0.0)
    for c in ("road", "lane", "route"):
        assert see.loc[("fog", 3), f"gain_kept_{c}"] == pytest.approx(1.0 - 0.6 - 0.1)
    (cr, cl, ct), (br, bl, bt) = MODELS["seeing-model"]
    row = see.loc[("camera-crash", 1)]
    expected = (row["mean_iou"] - (br + bl + bt) / 3) / ((cr + cl + ct) / 3 - (br + bl + bt) / 3)  # the mean IoU's share
    assert row["gain_kept"] == pytest.approx(expected) == pytest.approx(0.8)
    blind = agg[agg["model"] == "blind-model"]
    assert blind["gain_kept"].isna().all()  # mIoU gain 0.004 < BLIND_GAIN
    assert blind["gain_kept_lane"].isna().all()  # lane gain 0
    assert blind["gain_kept_route"].isna().all() and blind["gain_kept_road"].isna().all()  # 0.007, 0.005 < 0.01
    assert G.BLIND_GAIN == 0.01


def test_gain_summary_means_over_corruptions_and_marks_blind_models():
    agg = outputs.aggregate(_rows())
    s = G.gain_summary(agg, list(MODELS))
    see, blind = s["seeing-model"], s["blind-model"]
    assert see["vision_gain_road"] == pytest.approx(0.30) and see["vision_gain_lane"] == pytest.approx(0.25)
    assert see["vision_gain"] == pytest.approx((0.30 + 0.25 + 0.15) / 3) and not see["blind_model"]
    per = [np.mean([1.0 - 0.2 * s_ - 0.05 * i for s_ in (1, 3)]) for i in range(3)]
    assert see["mean_gain_kept"] == pytest.approx(np.mean(per)) and see["mean_gain_kept_lane"] == pytest.approx(np.mean(per))
    assert see["mean_gain_kept_sensor"] == pytest.approx(per[0]) and see["mean_gain_kept_image"] == pytest.approx(per[2])
    assert math.isnan(see["mean_gain_kept_scene"])
    assert see["worst_gain"] == "fog" and see["worst_gain_kept"] == pytest.approx(per[2])
    assert blind["blind_model"] and blind["vision_gain"] == pytest.approx(0.004) and math.isnan(blind["mean_gain_kept"])
    assert blind["worst_gain"] == ""


def test_outputs_carry_the_gain_columns_tables_and_figure(tmp_path):
    from bevbench.robustness.runner import RobustnessResult

    sel = cat.make_selection(CORRUPTIONS, [1, 3])
    sweep = SimpleNamespace(parent_name="sweep-x", parent_id="parent")
    result = RobustnessResult(sweep, "Town02", tmp_path, _rows(), 4, sel, {"wall_s": 1.0, "cpu_s": 1.0}, list(MODELS))
    outputs.write_outputs(result)
    for name in outputs.OUTPUT_FILES:
        assert (tmp_path / name).is_file(), name
    assert png_is_nonblank(tmp_path / G.GAIN_FIGURE)
    csv = pd.read_csv(tmp_path / "robustness.csv")
    for col in ("gain_kept", "gain_kept_road", "gain_kept_lane", "gain_kept_route"):
        assert col in csv.columns
    fog = csv[(csv["model"] == "seeing-model") & (csv["corruption"] == "fog") & (csv["severity"] == 1)].iloc[0]
    assert fog["gain_kept"] == pytest.approx(0.7)
    assert csv.loc[csv["model"] == "blind-model", "gain_kept"].isna().all()
    md = (tmp_path / "robustness.md").read_text()
    assert "## Vision gain and the share of it each corruption keeps" in md and "## Share of the mIoU vision gain kept" in md
    assert '"blind", not "robust"' in md and "+0.004 (blind)" in md and G.GAIN_FIGURE in md
    gain_table = md.split("## Share of the mIoU vision gain kept")[1]
    assert "| fog | 1 | **0.70** | – |" in gain_table
    tex = (tmp_path / "robustness.tex").read_text()
    assert "tab:robustness-gain-town02" in tex and "tab:robustness-gain-summary-town02" in tex
    js = json.loads((tmp_path / "robustness.json").read_text())
    assert js["blind_gain_threshold"] == G.BLIND_GAIN and G.GAIN_FIGURE in js["files"]
    assert js["summary"]["blind-model"]["blind_model"] is True and js["summary"]["blind-model"]["mean_gain_kept"] is None
    assert js["summary"]["seeing-model"]["vision_gain_road"] == pytest.approx(0.30)
    assert {"gain_kept", "gain_kept_road"} <= set(js["results"][0])
    assert Path(tmp_path / "robustness.png").stat().st_size > 0
